"""Faster helpers of the per-frame path give the values of what they replace: bit for bit, or to rounding where the maths changed form."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.vision import template


def _bits(x: float) -> bytes:
    return np.float64(x).tobytes()


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 288, 289])
def test_row_medians_are_numpys_bit_for_bit(n):
    """Each row's median over its own samples (the robust fit's sigma), as np.median gives."""
    rng = np.random.default_rng(n)
    x = rng.normal(0.0, 3.0, (50, n + 40)) * rng.choice([1e-3, 1.0, 1e3], (50, 1))
    x[rng.random(x.shape) < 0.2] = np.round(x[0, 0], 1)   # ties
    x[:, :3] = [-0.0, 0.0, -0.0]                          # signed zeros
    w = np.zeros(x.shape, bool)
    for row in w:
        row[rng.choice(x.shape[1], n, replace=False)] = True
    before = x.copy()
    got = template._row_medians(x, w, w.sum(1))
    for g, xi, wi in zip(got, x, w):
        assert _bits(g) == _bits(float(np.median(xi[wi])))
    assert np.array_equal(x, before)


def test_ridge_is_read_only():
    r = template._ridge(5)
    assert np.array_equal(r, 1e-6 * np.eye(5))
    with pytest.raises(ValueError):
        r[0, 0] = 1.0


def _nan_box_mean_before(a, size):
    """face.nan_box_mean as it was (float counts): the reference for the faster one."""
    import cv2
    valid = np.isfinite(a)
    filled = np.where(valid, a, 0).astype(np.float32, copy=False)
    s = cv2.boxFilter(filled, -1, (size, size), normalize=False, borderType=cv2.BORDER_CONSTANT)
    n = cv2.boxFilter(valid.astype(np.float32), -1, (size, size), normalize=False,
                      borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = s / n
    out[n < 0.5] = np.nan
    return out


def _peak_check_before(z_smooth, iy, ix, radius_px, max_drop_mm=60.0):
    """face.peak_check as it was (numpy least squares and sort): the reference for the faster one."""
    from tracker.vision.face import _DIRS_F
    _EYE3 = 1e-6 * np.eye(3)
    hh, ww = z_smooth.shape
    c = float(z_smooth[iy, ix])
    pts, n_far = [], 0
    for cx, cy in _DIRS_F:
        y, x = int(round(iy + cy * radius_px)), int(round(ix + cx * radius_px))
        if 0 <= y < hh and 0 <= x < ww:
            d = float(z_smooth[y, x]) - c
            if d > max_drop_mm:
                n_far += 1
            elif d == d:
                pts.append((d, cx, cy))
    n = len(pts) + n_far
    if n < 3:
        return float("nan"), n
    d = np.array([p[0] for p in pts])
    if len(pts) >= 4:
        a = np.array([[1.0, cx, cy] for _, cx, cy in pts])
        coef = np.linalg.solve(a.T @ a + _EYE3, a.T @ d)
        d = d - a[:, 1:] @ coef[1:]
    rest = np.sort(np.concatenate([d, np.full(n_far, np.inf)]))
    return float(rest[2]), n


def _depth_crops(seed: int, count: int):
    """Smooth-ish Kinect-like depth crops (float32 mm, NaN holes, far background)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        h, w = rng.integers(9, 90, 2)
        yy, xx = np.mgrid[:h, :w]
        z = 700.0 - 30.0 * np.exp(-((yy - h / 2) ** 2 + (xx - w / 2) ** 2) / (0.1 * h * w))
        z = np.rint(z + rng.normal(0, 1.5, z.shape)).astype(np.float32)
        z[rng.random(z.shape) < rng.uniform(0, 0.5)] = np.nan
        z[:, : rng.integers(0, w // 3 + 1)] += 200.0          # fallen away past an outline
        yield z


def test_nan_box_mean_is_the_same_bit_for_bit():
    from tracker.vision.face import nan_box_mean
    for z in _depth_crops(3, 60):
        for size in (3, 5, 7):
            a, b = nan_box_mean(z, size), _nan_box_mean_before(z, size)
            assert a.dtype == b.dtype and np.array_equal(a.view(np.uint32), b.view(np.uint32))


def test_peak_check_in_closed_form_is_the_least_squares_one():
    from tracker.vision.face import nan_box_mean, peak_check
    rng = np.random.default_rng(4)
    for z in _depth_crops(5, 60):
        zs = nan_box_mean(z, 3)
        h, w = zs.shape
        for _ in range(20):
            iy, ix = int(rng.integers(0, h)), int(rng.integers(0, w))
            r = float(rng.uniform(2.0, 0.7 * max(h, w)))
            got, want = peak_check(zs, iy, ix, r), _peak_check_before(zs, iy, ix, r)
            # The ring's plane is solved in closed form now: the same to rounding.
            assert got[1] == want[1], (got, want)
            assert (np.isnan(got[0]) and np.isnan(want[0])) or got[0] == want[0] \
                or abs(got[0] - want[0]) <= 1e-9 * max(1.0, abs(want[0])), (got, want)


def _detrend_ring_before(drops, max_drop_mm=60.0):
    """face.detrend_ring as it was (nine elementwise sums, a batched np.linalg.solve): the
    reference for the one in closed form."""
    from tracker.vision.face import _DIRS
    w = np.isfinite(drops) & (drops <= max_drop_mm)
    d = np.where(w, drops, 0.0)
    cx, cy = _DIRS[:, 0], _DIRS[:, 1]
    wf = w.astype(np.float64)
    g = np.empty(drops.shape[:-1] + (3, 3))
    basis = (np.ones(8), cx, cy)
    for i in range(3):
        for j in range(3):
            g[..., i, j] = (wf * basis[i] * basis[j]).sum(-1)
    h = np.stack([(d * b).sum(-1) for b in basis], -1)
    g += np.eye(3) * 1e-6
    p = np.linalg.solve(g, h[..., None])[..., 0]
    p = np.where((w.sum(-1) >= 4)[..., None], p, 0.0)
    tilt = p[..., 1:2] * cx + p[..., 2:3] * cy
    return np.where(w, drops - tilt, np.where(np.isfinite(drops), np.inf, np.nan))


def test_the_ring_plane_in_closed_form_is_the_least_squares_one():
    """Rings of every kind: all 8 drops known, some unknown (NaN), some past the face's
    outline (beyond 60 mm: known, but no tilt), fewer than 4 left (no tilt at all)."""
    from tracker.vision.face import detrend_ring
    rng = np.random.default_rng(8)
    drops = (rng.normal(10.0, 15.0, (4000, 8)) + rng.normal(0, 20, (4000, 1))
             * np.cos(np.arange(8) * np.pi / 4)).astype(np.float32)
    drops[rng.random(drops.shape) < 0.15] = np.nan
    drops[rng.random(drops.shape) < 0.1] = 80.0
    drops[:200, 3:] = np.nan                                    # 3 left
    got, want = detrend_ring(drops), _detrend_ring_before(drops)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.array_equal(np.isinf(got), np.isinf(want))
    fin = np.isfinite(want)
    assert np.allclose(got[fin], want[fin], rtol=0, atol=1e-9)
    assert np.array_equal(got[:200][fin[:200]], drops[:200][fin[:200]])   # no tilt
    # (The rings' tilts are what the test is about: most of them are far from flat.)
    assert np.abs(got[fin] - drops[fin]).max() > 10.0


def _anterior_before(name, roll, slope_x, slope_y):
    """template._anterior as it was (numpy scalars, np.linalg.norm): the reference."""
    words = name.split()
    pitch = np.radians(float(words[words.index("pitch") + 1]))
    yaw = np.radians(float(words[words.index("yaw") + 1]))
    a = np.array([np.sin(yaw) * np.cos(pitch), -np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    a = a + np.array([slope_x, slope_y, 0.0]) * a[2]
    a /= np.linalg.norm(a)
    c, s = np.cos(roll), np.sin(roll)
    cam = np.array([c * a[0] - s * a[1], -(s * a[0] + c * a[1]), -a[2]])
    return tuple(float(x) for x in cam / np.linalg.norm(cam))


def test_face_direction_is_the_same_bit_for_bit():
    rng = np.random.default_rng(6)
    names = template.default_templates().names
    for _ in range(500):
        name = names[int(rng.integers(len(names)))]
        args = (float(rng.uniform(-7, 7)), float(rng.normal(0, 0.3)), float(rng.normal(0, 0.3)))
        got, want = template._anterior(name, *args), _anterior_before(name, *args)
        assert [_bits(x) for x in got] == [_bits(x) for x in want]


def test_solve_is_numpys_bit_for_bit_and_refuses_a_singular_system():
    rng = np.random.default_rng(8)
    for shape, b_shape, dtype in (((5, 5), (5,), np.float64), ((12, 75, 5, 5), (12, 75, 5, 1), np.float32),
                                  ((3, 3), (3, 2), np.float64), ((4, 4), (4,), np.float32)):
        for _ in range(20):
            a = rng.normal(size=shape).astype(dtype)
            a = a @ np.swapaxes(a, -1, -2) + np.eye(shape[-1], dtype=dtype)
            b = rng.normal(size=b_shape).astype(dtype)
            got, want = template._solve(a, b), np.linalg.solve(a, b)
            assert got.dtype == want.dtype and got.shape == want.shape
            assert got.tobytes() == want.tobytes()
    with pytest.raises(np.linalg.LinAlgError):
        template._solve(np.zeros((5, 5)), np.ones(5))


def test_the_coarse_passs_cholesky_solves_what_numpy_solves():
    """`template._solve_spd5` (every (roll, size, template) system of the coarse pass at once,
    elementwise) gives np.linalg.solve's answer to float64 rounding, and y = L^-1 h with
    |y|^2 = p'h (what the residual is taken from)."""
    rng = np.random.default_rng(12)
    x = rng.normal(size=(40, 30, 200, 5))
    x[rng.random(x.shape[:-1]) < 0.4] = 0.0          # unknown samples: rows of zeros
    g = np.einsum("...ni,...nj->...ij", x, x)
    h = rng.normal(size=(40, 30, 5)) * 50.0
    p, y = template._solve_spd5([[g[..., i, j] for j in range(5)] for i in range(5)],
                                [h[..., i] for i in range(5)], 1e-3)
    want = np.linalg.solve(g + 1e-3 * np.eye(5), h[..., None])[..., 0]
    np.testing.assert_allclose(np.stack(p, -1), want, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(sum(yi * yi for yi in y), (want * h).sum(-1), rtol=1e-9)


def test_coarse_fit_of_nan_holes_is_the_nan_to_num_one():
    """The NaN-only fast path of `_coarse_fit` gives what np.nan_to_num gives (the path a
    float64 or infinite observation takes), bit for bit."""
    coarse, _ = template._grids_of(template.default_templates())
    rng = np.random.default_rng(9)
    for _ in range(10):
        obs = rng.normal(0.0, 20.0, (12, coarse.xy_mm.shape[0])).astype(np.float32)
        obs[rng.random(obs.shape) < 0.3] = np.nan
        got = template._coarse_fit(obs, coarse.depth_mm, coarse.nose_mm, coarse.xy_mm)
        want = template._coarse_fit(obs.astype(np.float64), coarse.depth_mm, coarse.nose_mm,
                                    coarse.xy_mm)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype and g.tobytes() == w.tobytes()


def test_the_per_frame_solve_is_numpys_bit_for_bit():
    """`nose._solve_spd` (numpy's own gufunc without np.linalg.solve's checks) gives what
    np.linalg.solve gives, as an array and as its list; a system numpy refuses is refused."""
    from tracker.vision import nose
    rng = np.random.default_rng(11)
    for _ in range(50):
        a = rng.normal(size=(6, 6))
        a = a @ a.T + 1e-3 * np.eye(6)
        b = rng.normal(size=6)
        x, xs = nose._solve_spd(a, b)
        want = np.linalg.solve(a, b)
        assert x.tobytes() == want.tobytes() and xs == want.tolist()
    # (The check-free gufunc warns of the NaNs it returns before the fallback refuses them.)
    with pytest.raises(np.linalg.LinAlgError), np.errstate(invalid="ignore"):
        nose._solve_spd(np.zeros((6, 6)), np.ones(6))


def _robust_fit_before(z_map, step, u, v, z_c, fx, fy, full, m, roll, cfg, origin, size):
    """template._robust_fit as it was (one fit at a time): the reference for the batch."""
    def lsq(y, a):
        p = np.linalg.solve(a.T @ a + 1e-6 * np.eye(a.shape[1]), a.T @ y)
        return p, y - a @ p

    obs = template._sample_each(z_map, step, np.array([u]), np.array([v]), np.array([z_c]), fx,
                                fy, full.xy_mm, np.array([roll]), origin,
                                np.array([size]))[0] - np.float32(z_c)
    templ = full.depth_mm[m]
    tn = np.nan_to_num(full.nose_mm[m]).astype(np.float64)
    a_all = np.column_stack([np.nan_to_num(templ).astype(np.float64) - tn, tn,
                             np.ones(len(templ)), full.xy_mm / 50.0])
    known = np.isfinite(templ) & np.isfinite(obs)
    n_templ = int(np.isfinite(templ).sum())
    if known.sum() < 10:
        return None
    y_all = np.nan_to_num(obs).astype(np.float64)
    p, res = lsq(y_all[known], a_all[known])
    for _ in range(2):
        sigma = 1.4826 * np.median(np.abs(res - np.median(res)))
        r_all = np.where(known, y_all - a_all @ p, np.inf)
        use = np.abs(r_all) <= max(cfg.trim_mm, 3.0 * sigma)
        if use.sum() < 10:
            return None
        a_use, y_use = a_all[use], y_all[use]
        p, res = lsq(y_use, a_use)
    ssr = np.sum(res ** 2)
    rms = float(np.sqrt(ssr / res.size))
    explained = 1.0 - ssr / max(np.sum(lsq(y_use, a_use[:, 2:])[1] ** 2), 1e-6)
    xq, yq = a_use[:, 3], a_use[:, 4]
    quad = np.column_stack([a_use[:, 2], xq, yq, xq * xq, xq * yq, yq * yq])
    explained_q = 1.0 - ssr / max(np.sum(lsq(y_use, quad)[1] ** 2), 1e-6)
    i0 = int(np.argmin(np.hypot(full.xy_mm[:, 0], full.xy_mm[:, 1])))
    return dict(coverage=use.sum() / n_templ, rms_mm=rms, explained=explained,
                explained_quadric=explained_q, scale=p[0], nose_scale=p[1],
                offset_mm=float(a_all[i0] @ p))


def _scene_candidates():
    """Candidates of whole-frame searches on rendered scenes (a face, a turned one, a hand
    alone, a headless torso): the smoothed map and the candidates' tips."""
    from tracker.synth import HeadPose, KinectRig
    from tracker.synth.scenes import scene_kind
    from tracker.vision import face
    for kind in ("seated", "param-turned", "hand-alone", "shoulders-alone"):
        kw = {k: v for k, v in scene_kind(kind).items() if k not in ("motion", "calib")}
        rig = KinectRig(seed=3, **kw)
        depth = rig.render(HeadPose(), colour=False)[0]
        z = face.depth_map(depth, slice(0, depth.shape[0]), slice(0, depth.shape[1]), 2)
        yield rig.intrinsics, z, face.find_candidates(z, 2, (0, 0), rig.intrinsics, face.FaceConfig())


def test_the_batched_robust_fits_are_the_one_at_a_time_ones():
    """`template._robust_fits` (every fit of a search pass at once) gives each fit's values
    as the one-at-a-time fit did, to float64 rounding: at real candidates of rendered scenes,
    every template, rolls between the coarse steps and three sizes."""
    cfg = template.VerifyConfig()
    _, fine = template._grids_of(template.default_templates())
    rng = np.random.default_rng(5)
    checked = 0
    for k, z, cands in _scene_candidates():
        jobs = [(c.u, c.v, c.z_mm, int(m), float(rng.uniform(0, 2 * np.pi)), size)
                for c in cands for m in range(0, len(fine.names), 7) for size in (0.9, 1.0, 1.1)]
        for job, got in zip(jobs, template._robust_fits(z, 2, k.fx, k.fy, fine, jobs, cfg, (0, 0))):
            want = _robust_fit_before(z, 2, job[0], job[1], job[2], k.fx, k.fy, fine, job[3],
                                      job[4], cfg, (0, 0), job[5])
            if want is None:
                assert not got.accepted and np.isnan(got.rms_mm)
                continue
            checked += 1
            for name, value in want.items():
                assert getattr(got, name) == pytest.approx(value, rel=1e-9, abs=1e-9), name
    assert checked > 500


def test_a_batch_of_tips_fits_as_each_tip_alone():
    """`verify_faces` over a search's candidates, each with rolls of its own, gives what
    `verify_face` gives at each one alone."""
    cfg = template.VerifyConfig(sizes=(0.9, 1.1))
    for k, z, cands in _scene_candidates():
        tips = [(c.u, c.v, c.z_mm, None if i % 2 else np.array([20.0 * i, 20.0 * i + 30.0]))
                for i, c in enumerate(cands)]
        for tip, got in zip(tips, template.verify_faces(z, 2, tips, k.fx, k.fy, cfg)):
            want = template.verify_face(z, 2, *tip[:3], k.fx, k.fy, cfg, rolls_deg=tip[3])
            assert (got.accepted, got.template, got.roll_deg, got.size) == \
                (want.accepted, want.template, want.roll_deg, want.size)
            assert got.score == pytest.approx(want.score, rel=1e-9, abs=1e-12)
