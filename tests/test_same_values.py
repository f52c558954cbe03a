"""Faster helpers of the per-frame path give the values of what they replace: bit for bit, or to rounding where the maths changed form."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.vision import template


def _bits(x: float) -> bytes:
    return np.float64(x).tobytes()


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 288, 289])
def test_median_is_numpys_bit_for_bit(n):
    rng = np.random.default_rng(n)
    for _ in range(50):
        x = rng.normal(0.0, 3.0, n) * rng.choice([1e-3, 1.0, 1e3])
        x[rng.random(n) < 0.2] = np.round(x[0], 1)   # ties
        assert _bits(template._median(x)) == _bits(float(np.median(x)))
    # and never touches its input
    x = rng.normal(size=n)
    before = x.copy()
    template._median(x)
    assert np.array_equal(x, before)


def test_median_of_signed_zeros_infinities_nan_and_empty_is_numpys():
    for x in ([-0.0], [-0.0, -0.0], [-0.0, 0.0, -0.0], [np.inf, 1.0], [-np.inf, np.inf],
              [1e16, 1.0], [5.0, -np.inf, 2.0]):
        x = np.array(x)
        with np.errstate(invalid="ignore"):   # inf - inf
            assert _bits(template._median(x)) == _bits(float(np.median(x))), x
    x = np.array([1.0, np.nan, 3.0, 2.0])
    assert np.isnan(template._median(x)) and np.isnan(np.median(x))
    with pytest.warns(RuntimeWarning):
        assert np.isnan(template._median(np.array([])))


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
