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


def _sample(z_map: np.ndarray, step: int, u: float, v: float, z_c: float, fx: float,
            fy: float, xy_mm: np.ndarray, rolls_rad: np.ndarray,
            origin: tuple[int, int] = (0, 0), size: float = 1.0) -> np.ndarray:
    """Depth (R, N) at the template grid rotated by each roll (and scaled by `size`), NaN
    where unknown or outside.

    Image v points down while the template's y points to the crown, hence the minus sign.
    """
    c, s = np.cos(rolls_rad)[:, None], np.sin(rolls_rad)[:, None]
    x, y = xy_mm[None, :, 0], xy_mm[None, :, 1]
    du = (c * x - s * y) * (fx * size / z_c)
    dv = -(s * x + c * y) * (fy * size / z_c)
    iu = np.rint((u - origin[0] + du) / step).astype(np.int64)
    iv = np.rint((v - origin[1] + dv) / step).astype(np.int64)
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


def _lsq(y: np.ndarray, a_mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares y = a_mat p: parameters and residuals (normal equations: tiny systems)."""
    p = _solve(a_mat.T @ a_mat + _ridge(a_mat.shape[1]), a_mat.T @ y)
    return p, y - a_mat @ p


@lru_cache(maxsize=8)
def _ridge(n: int) -> np.ndarray:
    """1e-6 * np.eye(n), made once (read only)."""
    r = 1e-6 * np.eye(n)
    r.flags.writeable = False
    return r


def _median(x: np.ndarray) -> float:
    """np.median of a 1-D float64 array, the same value bit for bit (its middle order
    statistics, averaged as np.mean averages two), without np.median's overhead."""
    n = x.size
    if n == 0:
        return float(np.median(x))
    h = n // 2
    if n % 2:
        part = np.partition(x, (h, n - 1))
        m = 0.0 + float(part[h])   # np.add.reduce starts from 0.0 (-0.0 becomes 0.0)
    else:
        part = np.partition(x, (h - 1, h, n - 1))
        m = (0.0 + float(part[h - 1]) + float(part[h])) / 2.0
    return float("nan") if np.isnan(part[n - 1]) else m


def verify_face(z_map: np.ndarray, step: int, u: float, v: float, z_c: float, fx: float,
                fy: float, cfg: VerifyConfig, templates: FaceTemplates | None = None,
                rolls_deg: np.ndarray | None = None, origin: tuple[int, int] = (0, 0)) -> FaceFit:
    """Fit the face templates at the candidate tip (u, v) full-resolution pixels, depth z_c mm.

    `z_map` is a smoothed depth map (mm, NaN unknown) sampled every `step` pixels from the
    full-resolution pixel `origin` (u, v) on. A coarse pass over every roll and template
    (non-robust; what lies far behind any face, such as the pillow beside a cheek, counts as
    unknown there) picks the best few; a robust pass on the full grid scores them.
    """
    full = templates or default_templates()
    coarse, fine = _grids_of(full)
    if rolls_deg is None:
        rolls_deg = np.arange(0.0, 360.0, cfg.roll_step_deg)
    rolls = np.radians(rolls_deg)
    sizes = (1.0,) + tuple(cfg.sizes)
    # Every roll at every size, as rows: row r is roll r % R at size r // R.
    obs = np.concatenate([_sample(z_map, step, u, v, z_c, fx, fy, coarse.xy_mm, rolls, origin, sz)
                          for sz in sizes]) - np.float32(z_c)
    obs[~(np.abs(obs) < 2.0 * MAX_TEMPLATE_DEPTH_MM)] = np.nan
    msr, n_used, scale, nose = _coarse_fit(obs, coarse.depth_mm, coarse.nose_mm, coarse.xy_mm)
    n_templ = np.isfinite(coarse.depth_mm).sum(-1)[None, :]
    cover = n_used / np.maximum(n_templ, 1)
    # The relief against the template's at the row's size (a face smaller by s is shallower
    # by s as well).
    relief = scale / np.repeat(np.asarray(sizes, np.float32), len(rolls))[:, None]
    good = (cover >= cfg.min_coverage) & (relief >= cfg.min_scale) & (relief <= cfg.max_scale)
    good &= (nose >= cfg.min_nose_scale) & (nose <= cfg.max_nose_scale)
    # Far from any face already without trimming: not worth a robust fit.
    good &= msr <= (2.5 * cfg.max_rms_mm) ** 2
    rank = np.where(good, msr, np.inf)
    order = np.argsort(rank, axis=None)[:3]
    best = FaceFit(0.0, False, float(min(cover.max(), 1.0)), float("nan"), float("nan"), 0.0, "", 0.0)
    best_rm = None

    def better(fit: FaceFit) -> bool:
        return (fit.accepted, fit.score) > (best.accepted, best.score) or np.isnan(best.rms_mm)

    # The coarse pass is not robust: the best three (roll, size, template) are fitted robustly,
    # and the winner again half a roll step either side (the coarse roll steps are wide).
    n_r = len(rolls)
    for flat in order:
        r, m = np.unravel_index(int(flat), rank.shape)
        if not np.isfinite(rank[r, m]):
            break
        roll, size = float(rolls[r % n_r]), sizes[r // n_r]
        fit = _robust_fit(z_map, step, u, v, z_c, fx, fy, fine, int(m), roll, cfg, origin, size)
        if better(fit):
            best, best_rm = fit, (roll, int(m), size)
        if best.accepted and best.score >= cfg.good_score:
            break   # a clear face: the other coarse picks cannot change the verdict
    if best_rm is not None and not (best.accepted and best.score >= cfg.good_score):
        half = np.radians(cfg.roll_step_deg) / 2
        for roll in (best_rm[0] - half, best_rm[0] + half):
            fit = _robust_fit(z_map, step, u, v, z_c, fx, fy, fine, best_rm[1], roll, cfg,
                              origin, best_rm[2])
            if better(fit):
                best = fit
    return best


_GRIDS: dict[int, tuple[FaceTemplates, FaceTemplates, FaceTemplates]] = {}


def _grids_of(full: FaceTemplates) -> tuple[FaceTemplates, FaceTemplates]:
    """The 12 mm (search) and 8 mm (scoring) grids of a template set, made once per set."""
    got = _GRIDS.get(id(full))
    if got is None or got[0] is not full:
        got = _GRIDS[id(full)] = (full, full.subsample(3), full.subsample(2))
    return got[1], got[2]


_DESIGNS: dict[tuple[int, int], tuple] = {}


def _design_of(full: FaceTemplates, m: int) -> tuple[np.ndarray, int, np.ndarray, int]:
    """Template `m`'s known samples (N,) bool, their count, its robust-fit design (N, 5)
    float64 (face less nose, nose, 1, x/50, y/50) and its grid point nearest the tip: they
    depend on the template only, so each is made once (verification runs every few frames)."""
    key = (id(full), m)
    got = _DESIGNS.get(key)
    if got is None or got[0] is not full:
        templ = full.depth_mm[m]
        tn = np.nan_to_num(full.nose_mm[m]).astype(np.float64)
        tf = np.nan_to_num(templ).astype(np.float64) - tn
        a_all = np.column_stack([tf, tn, np.ones(len(templ)), full.xy_mm / 50.0])
        known = np.isfinite(templ)
        i0 = int(np.argmin(np.hypot(full.xy_mm[:, 0], full.xy_mm[:, 1])))
        got = _DESIGNS[key] = (full, known, int(known.sum()), a_all, i0)
    return got[1], got[2], got[3], got[4]


def _robust_fit(z_map, step, u, v, z_c, fx, fy, full: FaceTemplates, m: int, roll: float,
                cfg: VerifyConfig, origin, size: float = 1.0) -> FaceFit:
    obs = _sample(z_map, step, u, v, z_c, fx, fy, full.xy_mm, np.array([roll]),
                  origin, size)[0] - np.float32(z_c)
    templ_known, n_templ, a_all, i0 = _design_of(full, m)
    known = templ_known & np.isfinite(obs)
    n_known = known.sum()

    def fail() -> FaceFit:   # made only when it is the answer
        return FaceFit(0.0, False, n_known / max(n_templ, 1), float("nan"), float("nan"),
                       float(np.degrees(roll)), full.names[m], 0.0)

    if n_known < 10:
        return fail()
    if np.isinf(obs).any():
        y_all = np.nan_to_num(obs).astype(np.float64)
    else:   # NaN only: the same values as nan_to_num, without its overhead
        y_all = obs.astype(np.float64)
        y_all[~np.isfinite(obs)] = 0.0
    use = known
    p, res = _lsq(y_all[use], a_all[use])
    for _ in range(2):
        sigma = 1.4826 * _median(np.abs(res - _median(res)))
        thr = max(cfg.trim_mm, 3.0 * sigma)
        r_all = np.where(known, y_all - a_all @ p, np.inf)
        use = np.abs(r_all) <= thr
        n = int(np.count_nonzero(use))
        if n < 10:
            return fail()
        a_use = a_all[use]
        y_use = y_all[use]
        p, res = _lsq(y_use, a_use)
    coverage = n / max(n_templ, 1)
    ssr = np.add.reduce(res ** 2)   # what np.sum and np.mean add up
    rms = float(np.sqrt(ssr / res.size))
    # The null model: a tilted plane through the same samples, nothing of a face.
    _, res0 = _lsq(y_use, a_use[:, 2:])
    explained = 1.0 - float(ssr) / max(float(np.add.reduce(res0 ** 2)), 1e-6)
    xq, yq = a_use[:, 3], a_use[:, 4]
    _, resq = _lsq(y_use, np.column_stack([a_use[:, 2], xq, yq, xq * xq, xq * yq, yq * yq]))
    explained_quadric = 1.0 - float(ssr) / max(float(np.add.reduce(resq ** 2)), 1e-6)
    scale, nose = float(p[0]), float(p[1])
    # Where the fitted face puts its nose tip, relative to the candidate (template origin).
    offset = float(a_all[i0] @ p)
    score = max(0.0, explained) * min(1.0, coverage / 0.8) * float(np.exp(-(rms / 6.0) ** 2))
    accepted = (coverage >= cfg.min_coverage and rms <= cfg.max_rms_mm
                and explained >= cfg.min_explained and score >= cfg.min_score
                and cfg.min_scale <= scale / size <= cfg.max_scale
                and cfg.min_nose_scale <= nose <= cfg.max_nose_scale
                and cfg.min_offset_mm <= offset <= cfg.max_offset_mm)
    return FaceFit(score, accepted, coverage, rms, explained, float(np.degrees(roll)),
                   full.names[m], offset, scale, nose,
                   _anterior(full.names[m], roll, float(p[3]) / 50.0, float(p[4]) / 50.0),
                   explained_quadric, size)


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
