"""Face verification: a least-squares fit of generic face depth templates around a candidate tip.

A template is the depth of a face behind its nose tip, mm, sampled on a regular grid of
image-plane offsets (mm) around the tip, for a few head orientations (pitch, yaw). At a
candidate the grid is scaled to pixels at the candidate's own depth (a face is accepted
only where its size in pixels fits its depth) and rotated in the image (roll, the whole
circle: a supine head may lie either way up). The fit has a free depth offset and plane
tilt; it is scored only over known pixels (outside the image and depth 0 are unknown, never
evidence), robustly (a hand, a blanket or hair over part of the face is trimmed), and only
when enough of the face is known.

The templates ship as `face_templates.npz` beside this module, built by
`python -m tracker.vision.make_templates` from a photo-scanned real head and from
parametric faces.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

try:   # np.linalg.solve's own gufuncs and error handling, without its argument checks
    from numpy.linalg import _umath_linalg as _ul
    from numpy.linalg._linalg import _raise_linalgerror_singular
except ImportError:   # pragma: no cover - another numpy
    _ul = None

TEMPLATE_FILE = Path(__file__).with_name("face_templates.npz")
MAX_TEMPLATE_DEPTH_MM = 45.0   # template samples deeper behind the tip (the head's sides) are left out


@dataclass(frozen=True)
class VerifyConfig:
    """Acceptance limits of the face fit."""

    min_coverage: float = 0.45        # share of the template's samples known and fitted
    max_rms_mm: float = 4.0           # RMS residual of the fitted (inlier) samples
    min_explained: float = 0.55       # 1 - SSR(face) / SSR(plane) over the same samples
    min_score: float = 0.55           # the face score needed to accept a candidate
    good_score: float = 0.8           # ... and one that needs no second opinion
    trim_mm: float = 6.0              # residuals beyond max(this, 3 robust sigmas) are outliers
    roll_step_deg: float = 30.0       # coarse roll steps (the robust fit tries +-half a step)
    # The template's relief may be scaled between these (against its relief at the fitted
    # size: `FaceFit.scale / FaceFit.size`). Every face kind's accepted fits
    # scale 0.89-1.72 (faces 130-165 mm wide, supine and seated, still and moving); a seated
    # torso's rounded front at the lower image edge (no head) fitted a face at 0.5-0.8, and
    # once accepted at 0.51 was followed as a face for 3 s (see also `FaceConfig.min_over_quadric`).
    min_scale: float = 0.7
    max_scale: float = 2.0
    # ... and its nose's: the templates' noses stand ~20 mm out, a real one 12-30 mm; a brow
    # or a lip taken for a nose fits one of well under half that.
    min_nose_scale: float = 0.55
    max_nose_scale: float = 2.0
    # The fitted face's tip lies this close behind the candidate (mm); a face whose tip would
    # stand in front of the candidate has its nose elsewhere: the candidate is a cheek or chin.
    min_offset_mm: float = -5.0
    max_offset_mm: float = 10.0
    # Every template is also fitted at these sizes in the image plane (`FaceConfig.wide`).
    sizes: tuple[float, ...] = ()


@dataclass
class FaceTemplates:
    """Templates `depth_mm` (M, N): depth behind the tip at grid offsets `xy_mm` (N, 2), x to
    the face's left-right, y toward the crown; NaN where the face has no surface. `names` (M,)."""

    depth_mm: np.ndarray
    xy_mm: np.ndarray
    names: list[str]
    spacing_mm: float
    nose_mm: np.ndarray | None = None    # (M, N): the nose's own relief, part of depth_mm

    def __post_init__(self):
        if self.nose_mm is None:
            self.nose_mm = _nose_part(self.depth_mm, self.xy_mm)

    @classmethod
    def load(cls, path: Path = TEMPLATE_FILE) -> "FaceTemplates":
        with np.load(path, allow_pickle=False) as z:
            depth = z["depth_mm"].astype(np.float32)
            # Beyond the cheeks a head's side turns away from the camera: seen edge-on, without
            # readings, and where faces differ most.
            depth[~(depth <= MAX_TEMPLATE_DEPTH_MM)] = np.nan
            return cls(depth, z["xy_mm"].astype(np.float32),
                       [str(n) for n in z["names"]], float(z["spacing_mm"]))

    def subsample(self, step: int) -> "FaceTemplates":
        """Every `step`-th grid point in x and y (a coarser, faster fit)."""
        if step == 1:
            return self
        s = self.spacing_mm
        ix = np.round(self.xy_mm[:, 0] / s).astype(int)
        iy = np.round(self.xy_mm[:, 1] / s).astype(int)
        keep = (ix % step == 0) & (iy % step == 0)
        return FaceTemplates(self.depth_mm[:, keep], self.xy_mm[keep], self.names, s * step,
                             self.nose_mm[:, keep])


def _nose_part(depth_mm: np.ndarray, xy_mm: np.ndarray) -> np.ndarray:
    """The nose's relief in each template (M, N): in front of the face around it, faded out
    from 15 to 30 mm from the tip. Noses differ between people far more than the rest of
    the face does (12 to 30 mm of protrusion), so the fit scales the two apart."""
    rho = np.hypot(xy_mm[:, 0], xy_mm[:, 1])
    ring = (rho >= 25.0) & (rho <= 35.0)
    base = np.array([np.nanmean(t[ring]) for t in depth_mm], np.float32)[:, None]
    w = np.clip((30.0 - rho) / 15.0, 0.0, 1.0).astype(np.float32)
    w = w * w * (3 - 2 * w)
    return np.where(np.isfinite(depth_mm), w * np.minimum(depth_mm - base, 0.0), np.nan)


@lru_cache(maxsize=1)
def default_templates() -> FaceTemplates:
    return FaceTemplates.load()


@dataclass
class FaceFit:
    """The best fit at one candidate."""

    score: float            # 0..1: explained share x coverage x fit quality
    accepted: bool
    coverage: float
    rms_mm: float
    explained: float
    roll_deg: float
    template: str
    offset_mm: float        # depth offset of the fitted template's tip from the candidate
    scale: float = 1.0      # the fitted depth scale of the template (faces are deep or flat)
    nose_scale: float = 1.0  # ... and of its nose (12 to 30 mm noses)
    # The face's anterior direction (3,), camera frame (X right, Y down, Z away), unit, from
    # the template's pose, the roll and the fitted tilt: the nose tip is the face's most
    # anterior point along it.
    anterior: tuple[float, float, float] = (0.0, 0.0, -1.0)
    explained_quadric: float = float("nan")   # 1 - SSR(face) / SSR(a quadric: a smooth blob)
    size: float = 1.0        # the face's size in the image plane against the template's
    # The coarse pass's rolls at this candidate (deg), ordered by their best fit (at the
    # templates' size), the best first, up to 4: where a wider search looks again
    # (`FaceConfig.wide_rolls`).
    coarse_rolls_deg: tuple[float, ...] = ()


def _sample_each(z_map: np.ndarray, step: int, u: np.ndarray, v: np.ndarray, z_c: np.ndarray,
                 fx: float, fy: float, xy_mm: np.ndarray, rolls_rad: np.ndarray,
                 origin: tuple[int, int], size: np.ndarray) -> np.ndarray:
    """Depth (K, N) at the template grid for every row k: around tip (u, v) at depth z_c,
    rotated by its roll and scaled by its size (all (K,)); NaN where unknown or outside.

    Image v points down while the template's y points to the crown, hence the minus sign.
    """
    c, s = np.cos(rolls_rad)[:, None], np.sin(rolls_rad)[:, None]
    x, y = xy_mm[None, :, 0], xy_mm[None, :, 1]
    px = (fx * size / z_c)[:, None]
    py = (fy * size / z_c)[:, None]
    du = (c * x - s * y) * px
    dv = -(s * x + c * y) * py
    iu = np.rint((u[:, None] - origin[0] + du) / step).astype(np.int64)
    iv = np.rint((v[:, None] - origin[1] + dv) / step).astype(np.int64)
    hh, ww = z_map.shape
    inside = (iu >= 0) & (iu < ww) & (iv >= 0) & (iv < hh)
    out = np.full(iu.shape, np.nan, np.float32)
    out[inside] = z_map[iv[inside], iu[inside]]
    return out


def _coarse_design(templ: np.ndarray, nose: np.ndarray, xy_mm: np.ndarray) -> tuple:
    """What `_coarse_fit` needs of the templates alone (the basis, its known mask and the
    template-only products), made once per template set: the same arrays, the same values."""
    key = (id(templ), id(nose), id(xy_mm))
    got = _COARSE.get(key)
    if got is None or got[0] is not templ or got[1] is not nose or got[2] is not xy_mm:
        n = len(xy_mm)
        a_mat = np.column_stack([np.ones(n, np.float32), xy_mm / 50.0]).astype(np.float32)
        kt = np.isfinite(templ).astype(np.float32)
        tn = np.nan_to_num(nose).astype(np.float32)
        tf = np.nan_to_num(templ).astype(np.float32) - tn
        t_basis = (tf, tn)
        tt = {(i, j): (t_basis[i] * t_basis[j]).T for i in range(2) for j in range(i, 2)}
        aa = {(i, j): a_mat[:, i] * a_mat[:, j] for i in range(3) for j in range(i, 3)}
        got = _COARSE[key] = (templ, nose, xy_mm, a_mat, kt, t_basis, tt, aa)
    return got[3:]


_COARSE: dict[tuple[int, int, int], tuple] = {}


def _coarse_fit(obs_rel: np.ndarray, templ: np.ndarray, nose: np.ndarray, xy_mm: np.ndarray):
    """Least squares of obs = k (templ - nose) + k_n nose + a + b x + c y for every (roll,
    template) at once.

    obs_rel (R, N); templ, nose (M, N); NaN unknown. Through the normal equations as matrix
    products (no (R, M, N) arrays): mean squared residual (R, M), samples used (R, M) and
    the face and nose depth scales (R, M)."""
    a_mat, kt, t_basis, tt, aa = _coarse_design(templ, nose, xy_mm)
    known = np.isfinite(obs_rel)
    ko = known.astype(np.float32)
    if obs_rel.dtype == np.float32 and not np.isinf(obs_rel).any():
        o = np.where(known, obs_rel, np.float32(0.0))   # NaN only: nan_to_num's values
    else:
        o = np.nan_to_num(obs_rel).astype(np.float32)
    # Unknowns (k, k_n, a, b, c); basis columns tf, tn, 1, x, y. The normal equations as
    # 15 + 5 arrays (R, M), solved all at once (`_solve_spd5`).
    g = [[None] * 5 for _ in range(5)]
    h = [None] * 5
    for i in range(2):
        for j in range(i, 2):
            g[j][i] = ko @ tt[i, j]
        h[i] = o @ t_basis[i].T
        for j in range(3):
            g[j + 2][i] = (ko * a_mat[:, j]) @ t_basis[i].T
    for i in range(3):
        ai = a_mat[:, i]
        for j in range(i, 3):
            g[j + 2][i + 2] = (ko * aa[i, j]) @ kt.T
        h[i + 2] = (o * ai) @ kt.T
    yy = (o * o) @ kt.T
    n_used = g[2][2]
    p, y = _solve_spd5(g, h, 1e-3)
    # The residual of the least-squares fit: y'y - p'h, and p'h = |L^-1 h|^2.
    ssr = np.maximum(yy - sum(yi * yi for yi in y), 0.0)
    return ssr / np.maximum(n_used, 1.0), n_used, p[0], p[1]


def _solve_spd5(g: list, h: list, ridge: float) -> tuple[list, list]:
    """Solve (G + ridge I) p = h for many symmetric positive definite 5 x 5 G at once, G's
    lower triangle given as arrays g[i][j] (i >= j) and h as 5 arrays of one shape, by
    Cholesky G = L L' in float64: p, and y = L^-1 h. Elementwise on whole arrays: 1.8 times
    as fast as a batched np.linalg.solve on (12, 75, 5, 5), 3.7 times on (72, 75, 5, 5)."""
    n = 5
    lo = [[None] * n for _ in range(n)]
    inv = [None] * n
    for j in range(n):
        d = g[j][j].astype(np.float64) + ridge
        for k in range(j):
            d = d - lo[j][k] * lo[j][k]
        # A Gram matrix plus the ridge: positive, but for rounding on an all-unknown row.
        inv[j] = 1.0 / np.sqrt(np.maximum(d, ridge))
        for i in range(j + 1, n):
            e = g[i][j].astype(np.float64)
            for k in range(j):
                e = e - lo[i][k] * lo[j][k]
            lo[i][j] = e * inv[j]
    y = [None] * n
    for i in range(n):
        e = h[i].astype(np.float64)
        for k in range(i):
            e = e - lo[i][k] * y[k]
        y[i] = e * inv[i]
    p = [None] * n
    for i in reversed(range(n)):
        e = y[i]
        for k in range(i + 1, n):
            e = e - lo[k][i] * p[k]
        p[i] = e * inv[i]
    return p, y


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.linalg.solve(a, b) for float32 or float64 (..., n, n) a and (..., n) or (..., n, k)
    b of a's own type: the same gufunc, in float64, the same errors and the same values,
    without the argument checks that cost more than a 5 x 5 solve itself."""
    if _ul is None:   # pragma: no cover
        return np.linalg.solve(a, b)
    with np.errstate(call=_raise_linalgerror_singular, invalid="call", over="ignore",
                     divide="ignore", under="ignore"):
        r = (_ul.solve1 if b.ndim == 1 else _ul.solve)(a, b, signature="dd->d")
    if a.dtype == np.float32 and b.dtype == np.float32:
        return r.astype(np.float32)
    return r


@lru_cache(maxsize=8)
def _ridge(n: int) -> np.ndarray:
    """1e-6 * np.eye(n), made once (read only)."""
    r = 1e-6 * np.eye(n)
    r.flags.writeable = False
    return r


def verify_face(z_map: np.ndarray, step: int, u: float, v: float, z_c: float, fx: float,
                fy: float, cfg: VerifyConfig, templates: FaceTemplates | None = None,
                rolls_deg: np.ndarray | None = None, origin: tuple[int, int] = (0, 0)) -> FaceFit:
    """Fit the face templates at the candidate tip (u, v) full-resolution pixels, depth z_c mm.

    `z_map` is a smoothed depth map (mm, NaN unknown) sampled every `step` pixels from the
    full-resolution pixel `origin` (u, v) on. A coarse pass over every roll and template
    (non-robust; what lies far behind any face, such as the pillow beside a cheek, counts as
    unknown there) picks the best few; a robust pass on the full grid scores them.
    """
    return verify_faces(z_map, step, [(u, v, z_c, rolls_deg)], fx, fy, cfg, templates, origin)[0]


def verify_faces(z_map: np.ndarray, step: int, tips: list, fx: float, fy: float,
                 cfg: VerifyConfig, templates: FaceTemplates | None = None,
                 origin: tuple[int, int] = (0, 0)) -> list[FaceFit]:
    """`verify_face` at every candidate of `tips`, (u, v, z_c, rolls_deg or None) each: one
    fit each, the same as one by one, with each pass's arithmetic done for all of them at
    once (a whole-frame search fits 6-15 candidates; one by one, numpy's per-call overhead
    was most of its time)."""
    full = templates or default_templates()
    coarse, fine = _grids_of(full)
    sizes = (1.0,) + tuple(cfg.sizes)
    rolls_of = [np.radians(np.arange(0.0, 360.0, cfg.roll_step_deg) if r is None else r)
                for _, _, _, r in tips]
    # Every candidate's every roll at every size, as rows: candidate i's row r is roll
    # r % R_i at size r // R_i.
    each = [(u, v, z_c, roll, sz) for (u, v, z_c, _), rolls in zip(tips, rolls_of)
            for sz in sizes for roll in rolls]
    u_r, v_r, z_r, roll_r, size_r = (np.array(c, np.float64) for c in zip(*each))
    obs = _sample_each(z_map, step, u_r, v_r, z_r, fx, fy, coarse.xy_mm, roll_r, origin, size_r) \
        - z_r.astype(np.float32)[:, None]
    obs[~(np.abs(obs) < 2.0 * MAX_TEMPLATE_DEPTH_MM)] = np.nan
    msr, n_used, scale, nose = _coarse_fit(obs, coarse.depth_mm, coarse.nose_mm, coarse.xy_mm)
    n_templ = np.isfinite(coarse.depth_mm).sum(-1)[None, :]
    cover = n_used / np.maximum(n_templ, 1)
    # The relief against the template's at the row's size (a face smaller by s is shallower
    # by s as well).
    relief = scale / np.concatenate([np.repeat(np.asarray(sizes, np.float32), len(r))
                                     for r in rolls_of])[:, None]
    good = (cover >= cfg.min_coverage) & (relief >= cfg.min_scale) & (relief <= cfg.max_scale)
    good &= (nose >= cfg.min_nose_scale) & (nose <= cfg.max_nose_scale)
    # Far from any face already without trimming: not worth a robust fit.
    good &= msr <= (2.5 * cfg.max_rms_mm) ** 2
    rank = np.where(good, msr, np.inf)
    # The coarse pass is not robust: each candidate's best three (roll, size, template) are
    # fitted robustly, ...
    picks, best, coarse_rolls, row0 = [], [], [], 0
    for i, ((u, v, z_c, _), rolls) in enumerate(zip(tips, rolls_of)):
        n_r = len(rolls)
        mine = rank[row0:row0 + n_r * len(sizes)]
        for flat in np.argsort(mine, axis=None)[:3]:
            r, m = np.unravel_index(int(flat), mine.shape)
            if not np.isfinite(mine[r, m]):
                break
            picks.append((i, u, v, z_c, int(m), float(rolls[r % n_r]), sizes[r // n_r]))
        best.append(FaceFit(0.0, False, float(min(cover[row0:row0 + n_r * len(sizes)].max(), 1.0)),
                            float("nan"), float("nan"), 0.0, "", 0.0))
        # Its rolls ordered by their best coarse fit at size 1, the best first.
        by_roll = mine[:n_r].min(axis=1)
        coarse_rolls.append(tuple(float(np.degrees(rolls[r]))
                                  for r in np.argsort(by_roll, kind="stable")[:4]
                                  if np.isfinite(by_roll[r])))
        row0 += n_r * len(sizes)
    fits = _robust_fits(z_map, step, fx, fy, fine, [p[1:] for p in picks], cfg, origin)
    best_rm: list = [None] * len(tips)
    done = [False] * len(tips)

    def better(i: int, fit: FaceFit) -> bool:
        b = best[i]
        return (fit.accepted, fit.score) > (b.accepted, b.score) or np.isnan(b.rms_mm)

    # ... in order, to the first clear face (the other coarse picks cannot change the verdict),
    for pick, fit in zip(picks, fits):
        i = pick[0]
        if done[i]:
            continue
        if better(i, fit):
            best[i], best_rm[i] = fit, pick
        done[i] = best[i].accepted and best[i].score >= cfg.good_score
    # ... and each winner that is not clear again half a roll step either side (the coarse
    # roll steps are wide).
    half = np.radians(cfg.roll_step_deg) / 2
    again = [(i, u, v, z_c, m, roll + d, size) for i, u, v, z_c, m, roll, size
             in (best_rm[i] for i in range(len(tips)) if best_rm[i] is not None and not done[i])
             for d in (-half, half)]
    for pick, fit in zip(again, _robust_fits(z_map, step, fx, fy, fine,
                                             [p[1:] for p in again], cfg, origin)):
        if better(pick[0], fit):
            best[pick[0]] = fit
    for b, rolls in zip(best, coarse_rolls):
        b.coarse_rolls_deg = rolls
    return best


_GRIDS: dict[int, tuple[FaceTemplates, FaceTemplates, FaceTemplates]] = {}


def _grids_of(full: FaceTemplates) -> tuple[FaceTemplates, FaceTemplates]:
    """The 12 mm (search) and 8 mm (scoring) grids of a template set, made once per set."""
    got = _GRIDS.get(id(full))
    if got is None or got[0] is not full:
        got = _GRIDS[id(full)] = (full, full.subsample(3), full.subsample(2))
    return got[1], got[2]


_DESIGNS: dict[int, tuple] = {}


def _designs_of(full: FaceTemplates) -> tuple:
    """What the robust fit needs of a template set, made once per set: every template's
    known samples (M, N) bool and their counts (M,), its design (M, N, 5) float64 (face
    less nose, nose, 1, x/50, y/50), the grid point nearest the tip, and the null models'
    designs (N, 3) and (N, 6): a tilted plane and a quadric, the same for every template."""
    got = _DESIGNS.get(id(full))
    if got is None or got[0] is not full:
        tn = np.nan_to_num(full.nose_mm).astype(np.float64)
        tf = np.nan_to_num(full.depth_mm).astype(np.float64) - tn
        xy = (full.xy_mm / 50.0).astype(np.float64)   # the float32 quotient, as ever
        ones = np.ones(len(full.xy_mm))
        a_all = np.stack([tf, tn, np.broadcast_to(ones, tf.shape),
                          np.broadcast_to(xy[:, 0], tf.shape), np.broadcast_to(xy[:, 1], tf.shape)], -1)
        known = np.isfinite(full.depth_mm)
        i0 = int(np.argmin(np.hypot(full.xy_mm[:, 0], full.xy_mm[:, 1])))
        plane = np.column_stack([ones, xy])
        quad = np.column_stack([ones, xy, xy[:, 0] ** 2, xy[:, 0] * xy[:, 1], xy[:, 1] ** 2])
        got = _DESIGNS[id(full)] = (full, known, known.sum(-1), a_all, _products(a_all), i0,
                                    plane, _products(plane), quad, _products(quad))
    return got[1:]


def _wlsq(y: np.ndarray, a: np.ndarray, aa: np.ndarray, w: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Least squares y = a p over the samples where w (K, N) holds, for K systems at once
    (y (K, N), a (K, N, P) or (N, P), and `aa` its column products `_products(a)`):
    parameters (K, P) and residuals (K, N) everywhere. The normal equations as stacked
    vector-matrix products: 3 times as fast as a stacked (K, P, N) @ (K, N, P)."""
    wf = w.astype(np.float64)
    n_p = a.shape[-1]
    if a.ndim == 3:
        gq = (wf[:, None, :] @ aa)[:, 0]
        b = ((wf * y)[:, None, :] @ a)[:, 0]
    else:
        gq = wf @ aa
        b = (wf * y) @ a
    g = gq[:, _symmetric(n_p)] + _ridge(n_p)
    p = _solve(g, b[..., None])[..., 0]
    fitted = (a @ p[..., None])[..., 0] if a.ndim == 3 else p @ a.T
    return p, y - fitted


def _products(a: np.ndarray) -> np.ndarray:
    """a's column products a_i a_j, i <= j, on the last axis (..., N, P (P + 1) / 2)."""
    i, j = np.triu_indices(a.shape[-1])
    return a[..., i] * a[..., j]


@lru_cache(maxsize=8)
def _symmetric(n: int) -> np.ndarray:
    """The (n, n) index of each entry into `_products`' upper-triangle order (read only)."""
    i, j = np.triu_indices(n)
    at = np.zeros((n, n), np.int64)
    at[i, j] = at[j, i] = np.arange(len(i))
    at.flags.writeable = False
    return at


def _row_medians(x: np.ndarray, w: np.ndarray, n: np.ndarray) -> np.ndarray:
    """np.median of each row's samples where w holds (n of them, n >= 1; finite), bit for
    bit: the middle order statistics, averaged as np.mean averages two."""
    srt = np.sort(np.where(w, x, np.inf), axis=1)
    k = np.arange(len(x))
    lo, hi = srt[k, (n - 1) // 2], srt[k, n // 2]
    return np.where(n % 2 == 1, 0.0 + lo, (0.0 + lo + hi) / 2.0)


def _robust_fits(z_map, step, fx, fy, full: FaceTemplates, jobs: list, cfg: VerifyConfig,
                 origin) -> list[FaceFit]:
    """The robust fit of template m at (u, v, z_c), rolled and sized, for every job of
    `jobs`, (u, v, z_c, m, roll, size) each, at once: a least-squares fit of face, nose,
    offset and tilt, twice trimmed of outliers beyond max(`trim_mm`, 3 robust sigmas), and
    scored against a tilted plane's and a quadric's fits of the same samples."""
    if not jobs:
        return []
    t_known, t_count, a_full, aa_full, i0, plane, pp, quad, qq = _designs_of(full)
    u, v, z_c, m, roll, size = (np.array(c) for c in zip(*jobs))
    m = m.astype(np.int64)
    obs = _sample_each(z_map, step, u, v, z_c, fx, fy, full.xy_mm, roll, origin, size) \
        - z_c.astype(np.float32)[:, None]
    known = t_known[m] & np.isfinite(obs)
    n_known = known.sum(1)
    n_templ = np.maximum(t_count[m], 1)
    y_all = np.where(known, obs, np.float32(0.0)).astype(np.float64)
    a_all, aa = a_full[m], aa_full[m]
    alive = n_known >= 10
    use = known
    p, res = _wlsq(y_all, a_all, aa, use)
    n = n_known
    for _ in range(2):
        nn = np.maximum(n, 1)
        med = _row_medians(res, use, nn)
        sigma = 1.4826 * _row_medians(np.abs(res - med[:, None]), use, nn)
        thr = np.maximum(cfg.trim_mm, 3.0 * sigma)
        use = known & (np.abs(res) <= thr[:, None])
        n = use.sum(1)
        alive &= n >= 10
        p, res = _wlsq(y_all, a_all, aa, use)
    ssr = np.add.reduce(np.where(use, res, 0.0) ** 2, axis=1)
    rms = np.sqrt(ssr / np.maximum(n, 1))
    # The null models: a tilted plane through the same samples, nothing of a face, and a
    # quadric, a smooth blob.
    ssr0 = np.add.reduce(np.where(use, _wlsq(y_all, plane, pp, use)[1], 0.0) ** 2, axis=1)
    ssrq = np.add.reduce(np.where(use, _wlsq(y_all, quad, qq, use)[1], 0.0) ** 2, axis=1)
    # The scores on whole arrays, then each fit's record from Python floats (the same values).
    coverage_l = (n / n_templ).tolist()
    explained_l = (1.0 - ssr / np.maximum(ssr0, 1e-6)).tolist()
    quadric_l = (1.0 - ssr / np.maximum(ssrq, 1e-6)).tolist()
    rms_l = rms.tolist()
    fade_l = np.exp(-(rms / 6.0) ** 2).tolist()
    p_l = p.tolist()
    # Where each fitted face puts its nose tip, relative to the candidate (template origin).
    offset_l = [float(a_full[mj, i0] @ pj) for mj, pj in zip(m.tolist(), p)]
    out = []
    for j, (mj, rj, sj) in enumerate(zip(m.tolist(), roll.tolist(), size.tolist())):
        name, roll_deg = full.names[mj], float(np.degrees(rj))
        if not alive[j]:
            out.append(FaceFit(0.0, False, float(n_known[j] / n_templ[j]), float("nan"),
                               float("nan"), roll_deg, name, 0.0))
            continue
        coverage, explained, r_mm, pj = coverage_l[j], explained_l[j], rms_l[j], p_l[j]
        scale, nose, offset = pj[0], pj[1], offset_l[j]
        score = max(0.0, explained) * min(1.0, coverage / 0.8) * fade_l[j]
        accepted = (coverage >= cfg.min_coverage and r_mm <= cfg.max_rms_mm
                    and explained >= cfg.min_explained and score >= cfg.min_score
                    and cfg.min_scale <= scale / sj <= cfg.max_scale
                    and cfg.min_nose_scale <= nose <= cfg.max_nose_scale
                    and cfg.min_offset_mm <= offset <= cfg.max_offset_mm)
        out.append(FaceFit(score, accepted, coverage, r_mm, explained, roll_deg, name, offset,
                           scale, nose, _anterior(name, rj, pj[3] / 50.0, pj[4] / 50.0),
                           quadric_l[j], sj))
    return out


def _anterior(name: str, roll: float, slope_x: float, slope_y: float) -> tuple[float, float, float]:
    """The face's anterior unit vector in the camera frame for template `name` (its "pitch P
    yaw Y"), image roll (rad) and fitted depth slopes (mm/mm along the template's x, y)."""
    a = _template_anterior(name)
    # Depth (behind the tip) growing along +x: the surface recedes there, it faces more to +x.
    a = a + np.array([slope_x, slope_y, 0.0]) * a[2]
    a /= np.sqrt(a.dot(a))            # np.linalg.norm's own arithmetic, without its checks
    a0, a1, a2 = a.tolist()           # the same IEEE products as on numpy scalars
    c, s = float(np.cos(roll)), float(np.sin(roll))
    cam = np.array([c * a0 - s * a1, -(s * a0 + c * a1), -a2])
    return tuple((cam / np.sqrt(cam.dot(cam))).tolist())


@lru_cache(maxsize=256)
def _template_anterior(name: str) -> np.ndarray:
    """The head's +z as make_templates posed template `name`, R = Ry(yaw) Rx(pitch) (3,)
    (read only: made once per template)."""
    words = name.split()
    pitch = np.radians(float(words[words.index("pitch") + 1]))
    yaw = np.radians(float(words[words.index("yaw") + 1]))
    a = np.array([np.sin(yaw) * np.cos(pitch), -np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    a.flags.writeable = False
    return a
