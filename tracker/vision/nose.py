"""The nose: its tip followed from frame to frame by a quadratic fit, and the mean of its region."""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from .face import HeightField, nan_box_mean, peak_check, ring_peak_of, ring_points
from .smoothing import DisplacementFilter, SmoothingConfig


@dataclass(frozen=True)
class NoseConfig:
    search_radius_mm: float = 20.0     # how far the tip may move between two frames
    # The tip's quadratic is fitted with weights falling from 1 at its centre to 0 at this
    # radius: wider flattens a pointed tip (the mannequin reads 0.2 mm low at 8 mm, 0.1 at
    # 6), narrower is noisier. A fit that fails is tried again 1.5 times as wide.
    tip_fit_radius_mm: float = 6.0
    turned_fit_share: float = 0.625    # ... and this share of it on a face turned 20 deg or more
    region_radius_mm: float = 14.0     # the nose region: a disc around the tip ...
    min_region_px: int = 700           # ... widened on a far camera to hold this many pixels,
    max_region_radius_mm: float = 20.0  # ... but never beyond the nose (its half-width)
    min_valid_fraction: float = 0.5    # fewer readings than this in the disc: a missing reading
    max_jump_mm: float = 15.0          # a jump beyond this from the held height is not this nose


@dataclass
class TipFix:
    u: float            # subpixel column of the tip
    v: float
    z_mm: float         # the tip's depth: the extremum of the fitted cap
    peak_mm: float      # how far it stands out of the 25 mm ring (`ring_peak`), NaN when unknown
    cap: "_Cap | None" = None   # the fitted cap, to read the tip's depth at a nearby point

    def depth_at(self, u: float, v: float) -> float:
        """The fitted cap's depth mm at pixel (u, v) (within its disc; else the tip's)."""
        if self.cap is None:
            return self.z_mm
        return self.cap.depth_at(u, v)


@dataclass(frozen=True)
class _Cap:
    """A quadratic z = c . (1, x, y, x^2, xy, y^2) fitted around a subpixel centre, with
    x = (u - cu) / a, y = (v - cv) / a; z is depth along the face's backward direction, so
    depth is z / w (`w_at`)."""

    cu: float
    cv: float
    a: float
    c: tuple[float, ...]
    w_coef: tuple[float, float, float] | None   # w = A u + B v + C = -n . ray (None: w = 1)

    def z_at(self, u: float, v: float) -> float:
        x, y = (u - self.cu) / self.a, (v - self.cv) / self.a
        c = self.c
        return c[0] + c[1] * x + c[2] * y + c[3] * x * x + c[4] * x * y + c[5] * y * y

    def w_at(self, u: float, v: float) -> float:
        if self.w_coef is None:
            return 1.0
        a, b, c = self.w_coef
        return a * u + b * v + c

    def depth_at(self, u: float, v: float) -> float:
        x, y = (u - self.cu) / self.a, (v - self.cv) / self.a
        if x * x + y * y > 1.0:
            u, v = self.cu, self.cv
        return self.z_at(u, v) / self.w_at(u, v)


_EYE6 = 1e-9 * np.eye(6)


try:   # np.count_nonzero's C function (the wrapper costs as much as the count on ~900 points)
    from numpy._core.multiarray import count_nonzero as _count
except ImportError:   # pragma: no cover - another numpy
    _count = np.count_nonzero

try:   # numpy's own solver without np.linalg.solve's checks: a fifth of its time at 6 x 6
    from numpy.linalg import _umath_linalg as _ul
    _solve1 = _ul.solve1
except (ImportError, AttributeError):   # pragma: no cover - another numpy
    _solve1 = None


def _solve_spd(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """x with a x = b for a small well-conditioned (ridged, positive definite) a (6 x 6), float64,
    as an array and as a list.

    At this size np.linalg.solve's argument checks cost four times the solve; the checks
    are not needed here, and a non-finite answer falls back to it."""
    if _solve1 is not None:
        x = _solve1(a, b, signature="dd->d")
        xs = x.tolist()
        if all(map(math.isfinite, xs)):
            return x, xs
    x = np.linalg.solve(a, b)
    return x, x.tolist()


def _joined(z_mm: np.ndarray, known: np.ndarray, centre: int, jump_mm: float) -> np.ndarray:
    """The points of `known` (a square grid, bool) joined to the grid's centre through
    4-neighbours whose depths `z_mm` differ by at most `jump_mm`; all of `known` when the
    centre is not known."""
    if not known[centre, centre]:
        return known
    img = np.where(known, z_mm, 1e7).astype(np.float32)   # an unknown point joins nothing
    h, w = img.shape
    mask = np.zeros((h + 2, w + 2), np.uint8)
    cv2.floodFill(img, mask, (centre, centre), 0.0, jump_mm, jump_mm,
                  4 | cv2.FLOODFILL_MASK_ONLY | (1 << 8))
    return mask[1:-1, 1:-1].astype(bool) & known


@lru_cache(maxsize=8)
def _column_pair(a: float, b: float) -> np.ndarray:
    """(2, 1) float64 [[a], [b]] (read-only, shared)."""
    out = np.array([[a], [b]], dtype=np.float64)
    out.flags.writeable = False
    return out


@lru_cache(maxsize=8)
def _row(a: float, b: float, c: float) -> np.ndarray:
    """(3,) float64 [a, b, c] (read-only, shared)."""
    out = np.array([a, b, c], dtype=np.float64)
    out.flags.writeable = False
    return out


@lru_cache(maxsize=32)
def _offsets(ri: int) -> np.ndarray:
    """Integer column and row offsets (2, P) float64 of a (2 ri + 1)^2 window (read-only)."""
    dy, dx = np.mgrid[-ri:ri + 1, -ri:ri + 1]
    out = np.stack((dx.ravel(), dy.ravel())).astype(np.float64)
    out.flags.writeable = False
    return out


def _cap_fit(zd: np.ndarray, x0: int, y0: int, cu: float, cv: float, a: float
             ) -> tuple[tuple[float, ...], float, float] | None:
    """Weighted least-squares quadratic of `zd` (a crop whose pixel [0, 0] is image pixel
    (x0, y0); NaN: no reading) around the subpixel centre (cu, cv), radius a px.

    The weights (1 - r^2 / a^2)^2 fall smoothly to 0 at the disc's edge, so the fit moves
    smoothly with its centre: a hard-edged disc at the nearest pixel changes the tip's depth
    by up to 0.5 mm when the centre crosses from one pixel to the next. Returns the
    coefficients and the stationary point (sx, sy) in units of a from the centre, or None
    when too few pixels are known or the surface is not a cap toward the camera."""
    ri = int(a) + 1
    iu, iv = int(round(cu)) - x0, int(round(cv)) - y0
    hh, ww = zd.shape
    if iv - ri < 0 or iu - ri < 0 or iv + ri >= hh or iu + ri >= ww:
        return None   # too near the crop's edge (the crop reaches well beyond the tip)
    win = zd[iv - ri:iv + ri + 1, iu - ri:iu + ri + 1]
    return _cap_window(win, cu - x0 - iu, cv - y0 - iv, a)


def _cap_window(win: np.ndarray, fu: float, fv: float, a: float
                ) -> tuple[tuple[float, ...], float, float] | None:
    """`_cap_fit` on the (2 ri + 1)^2 window `win` (ri = int(a) + 1, NaN: no reading) whose
    centre pixel lies (fu, fv) px from the fit's centre."""
    ri = int(a) + 1
    win = win.reshape(-1)
    inv_a = 1.0 / a
    # The monomials (1, x, y, x^2, xy, y^2) at every window pixel, then the disc's known ones.
    full = np.empty((6, win.size))
    full[0] = 1.0
    xy = full[1:3]
    np.subtract(_offsets(ri), _column_pair(fu, fv), out=xy)
    xy *= inv_a
    np.multiply(xy[0], xy, out=full[3:5])
    np.multiply(xy[1], xy[1], out=full[5])
    r2 = full[3] + full[5]
    m = r2 < 1.0
    m &= win == win
    n = _count(m)
    if n < 12:
        return None
    am = np.compress(m, full, axis=1)   # C-ordered, as the products below expect
    wt = 1.0 - r2[m]
    wt *= wt
    aw = am * wt
    # (The window's readings cast once: a mixed-type product casts them through buffers.)
    c = _solve_spd(aw @ am.T + _EYE6, aw @ win[m].astype(np.float64))[1]
    h00, h01, h11 = 2 * c[3], c[4], 2 * c[5]
    det = h00 * h11 - h01 * h01
    if not (h00 > 0 and det > 0):
        return None
    sx = (-c[1] * h11 + c[2] * h01) / det
    sy = (c[1] * h01 - c[2] * h00) / det
    return tuple(c), sx, sy


def _w_coef(k, n) -> tuple[float, float, float] | None:
    """w = A u + B v + C = -n . ray(u, v): depth times w is depth along the face's backward
    direction (None: the face looks along the optical axis, w = 1)."""
    if k is None or (n[0] == 0.0 and n[1] == 0.0):
        return None
    return (-n[0] / k.fx, -n[1] / k.fy, n[0] * k.cx / k.fx + n[1] * k.cy / k.fy - n[2])


def _fit_radii(cfg: NoseConfig, u0: float, v0: float, k, n) -> tuple[float, ...]:
    """The cap's radii mm to try, in order."""
    rf_mm = cfg.tip_fit_radius_mm
    if k is not None:
        # A face turned from the line of sight shows its nose's steep side within the fit's
        # disc: a smaller disc there (from 10 deg of turn on, down to a share at 20 deg).
        rx, ry = (u0 - k.cx) / k.fx, (v0 - k.cy) / k.fy
        cos_turn = -(n[0] * rx + n[1] * ry + n[2]) / math.sqrt(rx * rx + ry * ry + 1.0)
        turn = math.degrees(math.acos(min(1.0, max(-1.0, cos_turn))))
        rf_mm *= 1.0 - (1.0 - cfg.turned_fit_share) * min(1.0, max(0.0, (turn - 10.0) / 10.0))
    return tuple(dict.fromkeys((rf_mm, cfg.tip_fit_radius_mm, 1.5 * cfg.tip_fit_radius_mm)))


def _refine(zr: np.ndarray, x0: int, y0: int, start: tuple[float, float], radii_mm, px_per_mm,
            max_move_px: float = math.inf):
    """The cap fitted around `start` (re-centred while its extremum lies more than a pixel
    away), for the first of `radii_mm` that fits: (coefficients, centre u, v, stationary
    point sx, sy, radius px), or None; also None when the centre would move further than
    `max_move_px` from the start."""
    for radius_mm in radii_mm:
        a = max(3.0, radius_mm * px_per_mm)
        cu, cv = start
        fit = None
        for _ in range(4):
            got = _cap_fit(zr, x0, y0, cu, cv, a)
            if got is None:
                fit = None
                break
            c, sx, sy = got
            s = math.hypot(sx, sy)
            fit = (c, cu, cv, sx, sy, a) if s <= 0.5 else None
            if s * a <= max(1.0, 0.3 * a):
                break
            if s > 0.5:   # the extremum lies outside: step toward it
                sx, sy = 0.5 * sx / s, 0.5 * sy / s
            cu, cv = cu + sx * a, cv + sy * a
            if abs(cu - start[0]) + abs(cv - start[1]) > max_move_px:
                return None
        if fit is not None:
            return fit
    return None


def _tip_fix(fit, w_coef, peak_ring: tuple[float, int]) -> TipFix:
    c, cu, cv, sx, sy, a = fit
    cap = _Cap(cu, cv, a, c, w_coef)
    u, v = cu + sx * a, cv + sy * a
    z_tip = (c[0] + 0.5 * (c[1] * sx + c[2] * sy)) / cap.w_at(u, v)
    peak, n_ring = peak_ring
    # A verified face is followed with one ring sample fewer than a new candidate needs.
    return TipFix(u, v, z_tip, peak if n_ring >= 5 else float("nan"), cap)


def locate_tip(depth_mm: np.ndarray, u0: float, v0: float, px_per_mm: float, cfg: NoseConfig,
               peak_radius_mm: float, k=None,
               anterior: tuple[float, float, float] = (0.0, 0.0, -1.0), follow: bool = False
               ) -> TipFix | None:
    """Find the tip near (u0, v0): the face's most anterior point within the search radius
    (on the smoothed surface), refined to the extremum of a quadratic fitted to the raw depth.

    `anterior` is the face's forward direction in the camera frame (from the face fit): a
    turned face's nose tip (the pronasale) is not the point nearest the camera but the one
    farthest forward along it. `k` (Intrinsics) is needed unless it is (0, 0, -1).
    `follow`: (u0, v0) is where the tip is expected; the quadratic is fitted there first,
    and the search runs only when its extremum lies more than 2 px (3/4 of its radius) away."""
    n = anterior
    w_coef = _w_coef(k, n)
    radii = _fit_radii(cfg, float(u0), float(v0), k, n)
    if follow:
        fix = _follow_tip(depth_mm, float(u0), float(v0), px_per_mm, radii, peak_radius_mm, w_coef)
        if fix is not None:
            return fix
    H, W = depth_mm.shape
    r = max(3, int(np.ceil(cfg.search_radius_mm * px_per_mm)))
    ring = int(np.ceil(peak_radius_mm * px_per_mm)) + 2
    reach = max(r, ring) + 2
    u0, v0 = float(u0), float(v0)
    iu, iv = int(round(u0)), int(round(v0))
    y0, y1 = max(0, iv - reach), min(H, iv + reach + 1)
    x0, x1 = max(0, iu - reach), min(W, iu + reach + 1)
    if y1 - y0 < 3 or x1 - x0 < 3:
        return None
    raw = depth_mm[y0:y1, x0:x1]
    z = raw.astype(np.float32)
    z[raw == 0] = np.nan
    zs = nan_box_mean(z, _box_px(px_per_mm))  # ~3 mm against noise
    ys = np.arange(y0, y1, dtype=np.float64)[:, None]
    xs = np.arange(x0, x1, dtype=np.float64)[None, :]
    dy, dx = ys - v0, xs - u0
    fin = np.isfinite(zs)
    # Depth along the face's backward direction: Z w(u, v) with w = -anterior . ray(u, v).
    if w_coef is None:
        w = None
        zd = zs
    else:
        w = (w_coef[0] * xs + w_coef[1] * ys + w_coef[2]).astype(np.float32)
        zd = zs * w
    cand = np.where((dy * dy + dx * dx <= r * r) & fin, zd, np.inf)
    j = int(np.argmin(cand))
    if not np.isfinite(cand.flat[j]):
        return None
    jy, jx = divmod(j, cand.shape[1])
    u, v = float(x0 + jx), float(y0 + jy)
    # The fit's disc is centred on the last (smoothed) tip when the surface's most forward
    # pixel is near it, and moved only when this frame's extremum lies more than a pixel
    # away: a disc that follows each frame's noisy extremum would move the reading with it
    # (an asymmetric nose fits differently from a disc a pixel away).
    start = (u0, v0) if abs(u - u0) + abs(v - v0) <= 2.0 else (u, v)
    fit = _refine(z if w is None else z * w, x0, y0, start, radii, px_per_mm)
    if fit is None:
        return None
    tu, tv = fit[1] + fit[3] * fit[5], fit[2] + fit[4] * fit[5]
    peak = peak_check(zs, int(round(tv)) - y0, int(round(tu)) - x0, peak_radius_mm * px_per_mm)
    return _tip_fix(fit, w_coef, peak)


def _box_px(px_per_mm: float) -> int:
    return max(3, int(round(3.0 * px_per_mm)) | 1)


def _follow_tip(depth_mm: np.ndarray, u0: float, v0: float, px_per_mm: float, radii,
                peak_radius_mm: float, w_coef) -> TipFix | None:
    """`locate_tip` from the last tip, on a small window: None when the cap's extremum is
    not within 2 px (or 3/4 of its radius) of it (then the search runs)."""
    H, W = depth_mm.shape
    half = int(max(radii) * px_per_mm) + 5
    iu, iv = int(round(u0)), int(round(v0))
    y0, x0 = iv - half, iu - half
    if y0 < 0 or x0 < 0 or iv + half >= H or iu + half >= W:
        return None
    # One fit at the last tip, for the first radius that fits (no re-centring: the height is
    # read at the followed tip, which this frame's extremum only nudges), on the fit's own
    # window of the frame (within the crop above, which the search's fit needs).
    fit = None
    for radius_mm in radii:
        a = max(3.0, radius_mm * px_per_mm)
        ri = int(a) + 1
        wy0, wx0 = iv - ri, iu - ri
        raw = depth_mm[wy0:iv + ri + 1, wx0:iu + ri + 1]
        if w_coef is not None:
            # (The cast is exact; unbuffered, unlike a mixed-type product.)
            w = _w_window(w_coef, wx0, wy0, 2 * ri + 1) * raw.astype(np.float32)
        else:
            w = raw.astype(np.float32)
        z = np.where(raw == 0, _NAN32, w)
        got = _cap_window(z, u0 - iu, v0 - iv, a)
        if got is not None:
            c, sx, sy = got
            if sx * sx + sy * sy <= 0.75 ** 2:
                fit = (c, u0, v0, sx, sy, a)
            break
    if fit is None:
        return None
    tu, tv = fit[1] + fit[3] * fit[5], fit[2] + fit[4] * fit[5]
    if math.hypot(tu - u0, tv - v0) > max(2.0, 0.75 * fit[5]):
        return None
    # The ring test on box means (the search's smoothed surface) at its nine points only.
    iy, ix = int(round(tv)), int(round(tu))
    pts = [(iy, ix)] + ring_points(iy, ix, peak_radius_mm * px_per_mm)
    b = _box_px(px_per_mm)
    means = _box_means(depth_mm, pts, b)
    return _tip_fix(fit, w_coef, ring_peak_of(means[0], means[1:]))


@lru_cache(maxsize=16)
def _w_window(w_coef: tuple[float, float, float], x0: int, y0: int, n: int) -> np.ndarray:
    """w = (A x + B y) + C in float32 on the n x n window from pixel (x0, y0), as on a whole
    crop (read-only; a still head's tip keeps its window from frame to frame)."""
    a32, b32, c32 = _float32s(*w_coef)
    w = np.add((np.arange(x0, x0 + n, dtype=np.float32) * a32)[None, :],
               (np.arange(y0, y0 + n, dtype=np.float32) * b32)[:, None])
    w += c32
    w.flags.writeable = False
    return w


@lru_cache(maxsize=8)
def _box_offsets(b: int) -> tuple[np.ndarray, np.ndarray]:
    o = np.arange(b) - b // 2
    return o[:, None].repeat(b, 1).ravel(), o[None, :].repeat(b, 0).ravel()


@lru_cache(maxsize=8)
def _box_flat_offsets(b: int, width: int) -> np.ndarray:
    """(1, b * b) flat offsets of a b x b box's pixels from its centre in an image `width` wide."""
    oy, ox = _box_offsets(b)
    return (oy * width + ox).astype(np.intp)[None, :]


def _box_means(depth_mm: np.ndarray, pts: list[tuple[int, int]], b: int) -> list[float]:
    """Mean of the readings in a b x b box around each (row, column), NaN where none."""
    H, W = depth_mm.shape
    h = b // 2
    rows = [p[0] for p in pts]
    cols = [p[1] for p in pts]
    if min(rows) - h >= 0 and min(cols) - h >= 0 and max(rows) + h < H and \
            max(cols) + h < W and depth_mm.flags.c_contiguous:
        centres = np.array([r * W + c for r, c in pts], dtype=np.intp)[:, None]
        # Nine small boxes: their integer sums and counts on Python ints (exact, as the
        # float64 sums of integers below are), without numpy's reduction machinery.
        out = []
        for box in depth_mm.reshape(-1).take(centres + _box_flat_offsets(b, W)).tolist():
            n = len(box) - box.count(0)
            out.append(float(sum(box)) / n if n else float("nan"))
        return out
    else:   # outside the image is no reading
        oy, ox = _box_offsets(b)
        p = np.array(pts)
        yy = p[:, :1] + oy[None, :]
        xx = p[:, 1:] + ox[None, :]
        inside = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
        vals = np.where(inside, depth_mm[np.clip(yy, 0, H - 1), np.clip(xx, 0, W - 1)], 0)
    cnt = np.count_nonzero(vals, axis=1)   # depth is unsigned: a reading is > 0
    tot = vals.sum(1, dtype=np.float64)
    return [float(t / c) if c else float("nan") for t, c in zip(tot.tolist(), cnt.tolist())]


@dataclass
class NoseRegion:
    z_mm: float          # mean depth of the valid pixels in the region
    height_mm: float     # mean height above the table of the same pixels (the plane distance)
    n_valid: int
    n_total: int
    rows: slice          # the crop the mask lies in
    cols: slice
    mask: np.ndarray     # (h, w) bool: valid region pixels


def region_mean(depth_mm: np.ndarray, field: HeightField, u: float, v: float,
                px_per_mm: float, cfg: NoseConfig) -> NoseRegion | None:
    """Mean depth and height of the nose disc around (u, v); None when too few readings."""
    H, W = depth_mm.shape
    # Kinect noise grows with Z^2 while the nose shrinks in pixels: on a far camera the disc
    # widens so that the mean still averages enough readings.
    r = max(cfg.region_radius_mm * px_per_mm,
            min(math.sqrt(cfg.min_region_px / math.pi), cfg.max_region_radius_mm * px_per_mm), 2.0)
    ri = math.ceil(r)
    iu, iv = int(round(u)), int(round(v))
    y0, y1 = max(0, iv - ri), min(H, iv + ri + 1)
    x0, x1 = max(0, iu - ri), min(W, iu + ri + 1)
    if y1 <= y0 or x1 <= x0:
        return None
    z = depth_mm[y0:y1, x0:x1]
    at = _aranges(max(H, W))
    dy = at[y0:y1] - v
    dx = at[x0:x1] - u
    dy *= dy
    dx *= dx
    disc = np.add(dy[:, None], dx[None, :]) <= r * r
    # The part of the disc outside the image counts as missing, not as absent.
    n_total = int(np.pi * r * r) if (y1 - y0, x1 - x0) != (2 * ri + 1, 2 * ri + 1) \
        else _count(disc)
    valid = z > 0
    valid &= disc
    n_valid = _count(valid)
    if n_total == 0 or n_valid < cfg.min_valid_fraction * n_total:
        return None
    zf = z[valid].astype(np.float64)
    g = field.g[y0:y1, x0:x1][valid]
    # The plane distance is linear in the point, so the mean of the heights is the height
    # of the mean nose-region point: right under tilt, y_h - Z when looking straight down.
    # (Sums over the count: np.mean's own arithmetic, without its overhead.)
    height = float((zf * g).sum() / n_valid + field.d)
    return NoseRegion(float(zf.sum() / n_valid), height, n_valid, n_total, slice(y0, y1),
                      slice(x0, x1), valid)


def _median(x: np.ndarray) -> float:
    """np.median of a non-empty 1-D array of finite values, bit for bit (its middle order
    statistics, two averaged as np.mean averages them), without np.median's first call
    importing numpy.ma: 38 ms of a process's run, on the first jump it follows."""
    n = x.size
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    p = np.partition(x, (k - 1, k))
    return float((p[k - 1] + p[k]) / 2.0)


@lru_cache(maxsize=4)
def _aranges(n: int) -> np.ndarray:
    """0, 1, ..., n - 1 as float64 (read-only, shared)."""
    out = np.arange(n, dtype=np.float64)
    out.flags.writeable = False
    return out


@lru_cache(maxsize=8)
def _float32s(*values: float) -> tuple[np.float32, ...]:
    return tuple(np.float32(x) for x in values)


_NAN32 = np.float32(np.nan)


@dataclass(frozen=True)
class TipHeightConfig:
    """The wide region whose displacement carries the tip's height from frame to frame."""

    # The region's radius around the tip. A rigid motion fitted to more of the face is
    # better determined: 60 mm, where 25 mm was used on a face up to 0.6 m away (growing as
    # Z^3 to 60 mm at 0.8 m), took the sigma of the scanned head under the six-degree-of-
    # freedom motion from 0.10-0.11 to 0.073-0.079 mm, of the supine mannequin from 0.028 to
    # 0.016 and of the scanned head turned 25 deg from 0.052-0.062 to 0.024-0.026 (3
    # renderings each, every 2nd pixel). Beyond 60 mm the seated parametric face's sigma
    # doubled (0.14 -> 0.33 mm at 75).
    radius_mm: float = 60.0
    # Nearer than this the grid thins beyond `fit_stride`, its stride growing as
    # (dense_depth_mm / Z)^2 (a tip at 0.47 m: every 6th pixel): a point's noise falls as Z^2,
    # so a near face needs fewer of them, and the fit's time stays about that of a far face
    # (60 mm on every 2nd pixel of a tip at 0.47 m would be ~4400 points, a supine frame's
    # tracking 0.3 ms longer; at every 6th, ~500). Every 3rd pixel on the seated kinds at
    # 0.85-0.9 m raised their sigma by 0.01-0.02 mm.
    dense_depth_mm: float = 800.0
    # The region is the surface joined to the tip: grid neighbours whose depths differ by
    # more than this are not joined. Past a turned face's silhouette lies the pillow, which
    # does not move with the head: on the 30 deg-turned face it was a third of the region,
    # within the 8 mm outlier gate of an 8.1 mm step, and the fit read the step 2.3 mm of
    # 4.5 short (noise-free frames). 0: every known point of the disc.
    edge_jump_mm: float = 15.0
    # The fit takes a point only with its mirror through the tip, while at least this share
    # of the points are mirrored: asymmetric edges (a nose's shadowed side) then cannot pull
    # the fitted motion sideways, which carries the followed tip. Below it (a face turned
    # so far that its nose hides one side: 50 of the 30 deg-turned face's 284 points) every
    # point is fitted; on the mirrored ones alone its 8.1 mm step read 2.2 mm short of 4.5.
    min_mirrored_share: float = 0.5
    outlier_mm: float = 8.0           # a pixel this far from the face's own shape is not the face
    # ... nor one more than this many robust sigmas of the last frame's residuals (at least
    # `min_outlier_mm`): where the face hides itself as it moves (a nose's side over a cheek)
    # the readings change in ways no rigid motion does.
    outlier_sigmas: float = 4.0
    min_outlier_mm: float = 1.5
    max_slope: float = 2.5            # points steeper than this (mm per mm) are left out of the fit
    min_valid_fraction: float = 0.4   # of the disc with readings, for a reference
    # Of the reference's points seen in a frame: of its mirrored pairs while those are fitted
    # (symmetric through the tip), else of all its points.
    min_seen_fraction: float = 0.6
    # The frames' own tip fits, averaged over this many frames, may disagree with the height
    # by this much before the track's tip place is corrected by their mean (`_drift_guard`),
    # at `ref_depth_mm` and nearer; beyond, by more, as the Kinect's depth step grows with
    # Z^2: there the tip fits themselves are off by up to ~1 mm at 0.85 m, by the rounding at
    # the tip and the pose, and a 1 mm limit "corrected" heights that were right (seated
    # kinds: sigma 0.15 -> 0.23-0.31 mm).
    drift_frames: int = 15
    max_drift_mm: float = 1.0
    ref_depth_mm: float = 600.0
    # Fits in a row that fail (too little of the reference seen: a face that moves shows other
    # parts of itself, as a turned face's nose shadows a moving band of its cheek) before the
    # reference starts again at this frame. At once is best: on the 30 deg-turned face, 3
    # held frames each time cost 2 % of its frames, and re-anchoring the reference before it
    # failed (the height carried over) drifted by 2.5 mm (sigma 0.64 mm against 0.21).
    restart_after: int = 1
    reference_frames: int = 30        # the reference shape follows the face over about this many
    # The track's tip point in the reference's pose (where the height is read and what the
    # rotations carry) is the average of the frames' tip fits moved back, over up to this many
    # frames: a head point, averaged long. Over the last 30 only, it wandered with the fits'
    # noise (~1.5 px a frame at 0.85 m), and a turning head read that wander as height:
    # sigma of the six-DoF seated head 0.110 -> 0.102 mm, of the scanned one 0.083 -> 0.078.
    tip_point_frames: int = 300
    max_tip_dev_mm: float = 3.0       # a frame's tip fit this far from the track's is left out
    # The tip's place in the region is a property of the face: averaged over this many frames
    # of a track, then kept. Averaging on would mix in the Kinect's depth rounding at the
    # tip, which changes with the tip's depth (+-0.3 mm as the head rises 8 mm).
    tip_frames: int = 30
    # ... but the published place is the track's first frame's, moved only by what the
    # average comes to beyond this band around it: a move of the place is a move of the
    # published height with no move of the head, and the first frame's tip fit is off by
    # 0.2-0.4 mm rms on a supine head at 0.7 m and ~1 mm on a seated one at 0.85 m (the
    # Kinect's depth noise and step at the tip). Following the average moved a still head's
    # height by that much over its first second (max |e - bias| 0.5-2.2 mm on 50 of 78 of
    # the benchmark's renderings); kept within the band, the place's error is a fixed
    # offset within the 1.5 mm budget. 0: the average, followed from the first frame.
    offset_band_mm: float = 1.0
    # The displacement at the tip from a small rigid motion of the reference shape, not the
    # region's mean: a face is not symmetric above and below its nose, so a pitch of the head
    # moves the region's mean by ~0.2 mm per degree while the tip stays.
    rigid: bool = True
    fit_stride: int = 2               # the region is sampled every n-th pixel (the noise is correlated)
    # Gauss-Newton steps per frame, from the motion predicted from the last frames: one, and
    # more (up to this many) while a step is large (a jump, a dropped frame).
    fit_iterations: int = 3
    # A step is small, and the fit done, below these. The rotation's bound moves the region's
    # rim (25-60 mm from the tip) by about 1 mm, as the translation's: a step of 0.01 rad
    # (0.6 deg) was the frames' noise, and 40 % of them took a second step for nothing.
    step_done_mm: float = 1.0
    step_done_rad: float = 0.03
    columns_every: int = 8            # frames between re-derivations of the fit from the reference
    # A causal Kalman filter on the region's displacement D (`smoothing.py`): a still head's
    # height quieter, a step followed within a frame or two, a jump passed on at once. Off:
    # D as fitted, frame by frame.
    smooth: bool = True
    smoothing: SmoothingConfig = dataclasses.field(default_factory=SmoothingConfig)


class TipHeight:
    """The nose tip's height over one track: a wide face region's motion, plus the tip.

    The first frame of a track anchors a reference: the heights of the face region around
    the tip on a grid of every `fit_stride`-th pixel. Each later frame, the reference's
    points are moved by a small rigid motion of the face (three translations and three
    rotations about the tip, in the camera's perspective) and looked up in the frame, and
    the motion is fitted by least squares to the height differences (`_fit`, two
    Gauss-Newton steps from the last frame's motion); the region is the surface joined to
    the tip (`edge_jump_mm`), and points more than `outlier_mm` off the moved shape (a hand
    or a blanket edge) are left out. The tip's height change under that
    motion is the region's displacement `D` since the reference. The reference is the
    running average of the frames moved back into its pose (their residuals: they carry no
    motion, so the reference gets quieter without drifting). The tip's height is `D` plus
    the tip's height in the reference, the average over the track's first `tip_frames`
    frames of (tip fit - D): averaging many pixels makes it quiet, the tip fit makes it the
    tip's. The place published is the first frame's, moved only by what the average comes to
    beyond `offset_band_mm` from it, so that the height does not move while the average settles.
    """

    def __init__(self, cfg: TipHeightConfig | None = None):
        self.cfg = cfg or TipHeightConfig()
        self.restarts = 0   # references started again within a track (`restart_after`)
        self.reset()

    def reset(self) -> None:
        self.r_px: int | None = None
        self.ref_h = self.ref_n = None
        self._grid_stale = False
        self.tip_uv: tuple[float, float] | None = None
        self._motion = np.zeros(6)   # t (mm), w (rad): the face since the reference, camera frame
        self._rate = np.zeros(6)     # its change over the last frame
        self._res_sigma: float | None = None   # robust sigma of the last fit's residuals, mm
        self._cols = None            # the fit's columns, from the reference's shape
        self._since_cols = 0
        self.n_tip = 0
        self.tip_h = self.tip_z = 0.0           # the tip's place: the track's average ...
        self.pub_h = self.pub_z = math.nan      # ... and the one published (`offset_band_mm`)
        # After a restart within a track: the published place's offset from the average, kept.
        self._kept_offset: tuple[float, float] | None = None
        self._last_d: float | None = None
        self._fails = 0              # fits in a row that saw too little of the reference
        # The last frames' (tip fit - height, tip fit - depth).
        self._dis: deque[tuple[float, float]] = deque(maxlen=self.cfg.drift_frames)
        self.drift_corrections = 0
        # A new reference: the filter starts again with it.
        self.smoother = DisplacementFilter(self.cfg.smoothing) if self.cfg.smooth else None

    def resume(self) -> None:
        """Take the track up again after frames it did not see (a dropped track's face found
        again): the next fit starts from the last motion, not moved on at its last rate."""
        self._rate = np.zeros(6)

    def _start(self, depth_mm: np.ndarray, field: HeightField, u: float, v: float,
               px_per_mm: float, tip_z_mm: float) -> bool:
        """Anchor the reference grid at the tip; False when too little of it is seen."""
        c = self.cfg
        r_px = c.radius_mm * px_per_mm
        thin = int(round(c.fit_stride * (c.dense_depth_mm / tip_z_mm) ** 2))
        st = self._st = max(c.fit_stride, thin)
        self.r_px = max(3 * st, st * int(round(r_px / st)))
        nk = self.r_px // st
        k = field.k
        o = np.arange(-nk, nk + 1, dtype=np.float64) * st
        iu, iv = int(round(u)), int(round(v))
        us, vs = np.meshgrid(iu + o, iv + o)
        H, W = depth_mm.shape
        inside = (us >= 0) & (us < W) & (vs >= 0) & (vs < H)
        z = np.zeros(us.shape, np.float64)
        z[inside] = depth_mm[vs[inside].astype(np.intp), us[inside].astype(np.intp)]
        valid = _disc_grid(nk) & (z > 0)
        if c.edge_jump_mm > 0:
            valid &= _joined(z, valid, nk, c.edge_jump_mm)
        if valid.sum() < c.min_valid_fraction * _disc_grid_count(nk):
            self.r_px = None
            return False
        nx, ny, nz = field.normal
        self._xn, self._yn = (us - k.cx) / k.fx, (vs - k.cy) / k.fy
        self._g = nx * self._xn + ny * self._yn + nz
        self.ref_h = np.where(valid, z * self._g + float(field.d), 0.0)
        self.ref_n = valid.astype(np.float64)
        # The rotations are about the tip's point in the reference pose.
        self._tip_ref = (tip_z_mm * (u - k.cx) / k.fx, tip_z_mm * (v - k.cy) / k.fy, tip_z_mm)
        self._centre = np.array(self._tip_ref)
        self._tip_ref0 = tuple(self._centre.tolist())   # the centre as floats
        self._tip_count = 1
        # The reference's known points (only these are fitted), and each one's mirror through
        # the tip among them (-1: not known).
        self._idx = np.flatnonzero(valid)
        where = np.full(valid.size, -1)
        where[self._idx] = np.arange(self._idx.size)
        self._mirror = where[valid.size - 1 - self._idx]
        # The reference at its known points (P,): updated there each frame (`_ref_grids`).
        self._ref_hc = self.ref_h.reshape(-1)[self._idx]
        self._ref_nc = self.ref_n.reshape(-1)[self._idx]
        self._grid_stale = False
        self._has_mirror = self._mirror >= 0
        self._n_mirror = int(np.count_nonzero(self._has_mirror))
        self._motion = np.zeros(6)
        self._rate = np.zeros(6)
        self._res_sigma = None
        self._cols = None
        return True

    def _ref_grids(self) -> None:
        """`ref_h` and `ref_n` (grids) brought up to date from their known points."""
        if self._grid_stale:
            self.ref_h.reshape(-1)[self._idx] = self._ref_hc
            self.ref_n.reshape(-1)[self._idx] = self._ref_nc
            self._grid_stale = False

    def _columns(self, field: HeightField
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """The reference's known points Q (3, P) relative to the rotation centre, mm; the
        fit's columns (6, P): how the height read at a point's image position changes with
        each motion parameter; which points are fitted (P,) bool; and whether those are
        fitted only in pairs mirrored through the tip (`min_mirrored_share`).

        Linearised in the camera's perspective: a reference point P (depth Z, normalised image
        coordinates xn, yn) moved by dP = w x (P - P_tip) + t changes its height by n . dP
        (n the table's normal) and moves in the image by du = fx (dX - xn dZ) / Z,
        dv = fy (dY - yn dZ) / Z, so the height read there changes by K . dP with
        K = n - H_u fx / Z e_x - H_v fy / Z e_y + (H_u fx xn + H_v fy yn) / Z e_z, H_u, H_v the
        reference's height gradients per pixel. So a lift toward the camera also magnifies
        the face about the principal point (an 8.1 mm lift read 0.2 mm long at 0.47 m without
        it), and a nod about the tip, seen off the optical axis, changes the heights it reads
        by more than a parallel projection says (0.3 mm at 5 deg)."""
        self._ref_grids()
        f, ok = self.ref_h, self.ref_n > 0
        st = float(self._st)
        k = field.k
        h_u = np.zeros_like(f)
        h_v = np.zeros_like(f)
        h_u[:, 1:-1] = (f[:, 2:] - f[:, :-2]) / (2 * st)
        h_v[1:-1] = (f[2:] - f[:-2]) / (2 * st)
        inner = np.zeros_like(ok)
        # A gradient is only known where its neighbours are too.
        inner[1:-1, 1:-1] = (ok[1:-1, 1:-1] & ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1]
                             & ok[:-2, 1:-1])
        nx, ny, nz = field.normal
        z_r = np.where(ok, (f - float(field.d)) / self._g, self._tip_ref[2])
        gu = h_u * k.fx / z_r
        gv = h_v * k.fy / z_r
        # Where the face is seen nearly edge-on (its nose's sides on a turned head, the rim of
        # an occluded cheek) a reading moves a lot with a small shift and the gradient is
        # poorly known: left out.
        inner &= gu * gu + gv * gv <= self.cfg.max_slope ** 2
        kx, ky, kz = nx - gu, ny - gv, nz + gu * self._xn + gv * self._yn
        c = self._centre
        qx, qy, qz = z_r * self._xn - c[0], z_r * self._yn - c[1], z_r - c[2]
        cols = np.stack((kx, ky, kz, qy * kz - qz * ky, qz * kx - qx * kz, qx * ky - qy * kx))
        i = self._idx
        inner = inner.ravel()[i]
        inner_m = inner & self._has_mirror
        paired = _count(inner_m) >= self.cfg.min_mirrored_share * _count(inner)
        return (np.stack((qx, qy, qz)).reshape(3, -1)[:, i], cols.reshape(6, -1)[:, i],
                inner_m if paired else inner, paired)

    def _residual(self, depth_mm: np.ndarray, field: HeightField, q: np.ndarray,
                  motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Height read in this frame where each reference point lands under `motion`, minus
        its moved height, mm (P,), and whether the frame has a reading there (P,) bool.

        `q` (3, P): the points relative to the rotation centre. (The points are moved and
        projected in the same steps as ever: a reference point on a pixel's centre lands
        exactly there at zero motion, and which neighbours are read depends on it.)"""
        k = field.k
        p = _rotation(motion[3:]) @ q
        p += (self._centre + motion[:3])[:, None]
        inv_z = 1.0 / p[2]
        uv = p[:2] * inv_z
        f, c = _column_pair(k.fx, k.fy), _column_pair(k.cx, k.cy)
        uv *= f
        uv += c
        uu, vv = uv
        H, W = depth_mm.shape
        hi_u, hi_v = uv.max(1).tolist()
        inside = uv.min() >= 0.0 and hi_u < W - 1 and hi_v < H - 1   # the usual case
        fl = np.floor(uv)   # (a point outside the image reads some pixel, and is not `ok`)
        ax, ay = uv - fl
        i = fl[1] * W
        i += fl[0]
        # The four neighbours (4, P) z00, z10, z01, z11: one lookup of the pixels 0, W, 1 and
        # W + 1 on ("clip": outside the image reads some pixel; inside, every one is there).
        flat = depth_mm.reshape(-1)
        i4 = _shifts(W) + i.astype(np.intp)
        z4 = flat.take(i4, mode="clip")
        ok = z4.all(0)   # every neighbour has a reading (depth is unsigned: > 0)
        if not inside:
            ok &= (uu >= 0.0) & (uu < W - 1) & (vv >= 0.0) & (vv < H - 1)
        z4 = z4.astype(np.float64)
        z01 = z4[2:] - z4[:2]
        z01 *= ax
        z01 += z4[:2]   # the rows y0 and y0 + 1 interpolated along x
        z = z01[0] + ay * (z01[1] - z01[0])
        # The height read there is z n . ray = z (n . p) / Z', the point's own n . p + d.
        return _row(*field.normal) @ p * (z * inv_z - 1.0), ok

    def _fit(self, depth_mm: np.ndarray, field: HeightField) -> np.ndarray | None:
        """The face's motion since the reference (t mm, w rad), or None when too little of
        the region is seen. Sets `_last_res`: the residuals after the fit (P,) and the
        points (P,) bool that update the reference."""
        c = self.cfg
        self._since_cols += 1
        if self._cols is None or self._since_cols >= c.columns_every:
            # The reference settles over its first frames: its gradients are taken again.
            self._cols = self._columns(field)
            self._since_cols = 0
        q, cols, fitted, paired = self._cols
        mirror = self._mirror
        has_mirror = self._has_mirror
        n_mirror = self._n_mirror
        # Enough of the reference must be seen again, and symmetric through the tip.
        n_min = c.min_seen_fraction * n_mirror
        # From the last motion moved on at its last rate (a head moves smoothly).
        motion = self._motion + self._rate
        gate = c.outlier_mm if self._res_sigma is None else min(
            c.outlier_mm, max(c.min_outlier_mm, c.outlier_sigmas * self._res_sigma))
        for it in range(c.fit_iterations):
            res, m = self._residual(depth_mm, field, q, motion)
            a = np.abs(res)
            inl = a <= gate
            inl &= m
            if it == 0:
                n_m = _count(m)
                if _count(inl) < 0.5 * n_m and n_m:
                    # A jump since the last frame (a step, a held gap): judged around the median.
                    med = _median(res[m])
                    motion[:3] += med * np.asarray(field.normal)
                    res, m = self._residual(depth_mm, field, q, motion)
                    gate = c.outlier_mm
                    a = np.abs(res)
                    inl = m & (a <= gate)
            if not paired:
                # Every point is fitted, so every point counts: on the 30 deg-turned face 90 %
                # of them were seen where only 60 % of its few mirrored pairs were, and the
                # reference restarted through the 8.1 mm step (the place learnt again from
                # frames of a moving face: max |e - bias| 1.3 mm, now 0.23).
                if _count(m) < c.min_seen_fraction * m.size:
                    return None
            else:
                seen = m & has_mirror
                # Each unseen point takes at most itself and its mirror from the pairs seen:
                # when even that bound is enough, the pairs need no count.
                if 2 * _count(seen) - n_mirror < n_min and _count(seen[mirror] & seen) < n_min:
                    return None   # too little of the region seen (symmetric through the tip)
            # A point and its mirror are both fitted, or neither (`min_mirrored_share`).
            inl &= fitted
            use = inl[mirror] & inl if paired else inl
            if _count(use) < 50:
                return None
            aw = cols * use.astype(np.float64)   # 1 or 0: cast once, not per row
            ata = aw @ cols.T
            diag = ata.reshape(-1)[::7]   # a view: no flat iterator
            d0, d1, d2, d3, d4, d5 = diag.tolist()
            diag += 1e-9 * (d0 + d1 + d2 + d3 + d4 + d5)   # the trace, summed as numpy's
            step, (s0, s1, s2, s3, s4, s5) = _solve_spd(ata, aw @ res)
            motion += step
            if (max(abs(s0), abs(s1), abs(s2)) < c.step_done_mm
                    and max(abs(s3), abs(s4), abs(s5)) < c.step_done_rad):
                break
        # The residuals after the last step, to first order.
        res = res - step @ cols
        a = np.abs(res)
        am = a[m]
        k = am.size // 2
        am.partition(k)
        self._res_sigma = 1.4826 * float(am[k])
        self._last_res = (res, m & (a <= gate))
        return motion

    def update(self, depth_mm: np.ndarray, field: HeightField, u: float, v: float,
               px_per_mm: float, tip_height_mm: float, tip_z_mm: float,
               fix: TipFix | None = None) -> tuple[float, float] | None:
        """(tip height, tip depth) mm for this frame, or None when the region is too empty
        (or no tip fit of this reference has been finite yet).

        (u, v) is the followed tip and `tip_height_mm`, `tip_z_mm` this frame's tip fit
        there. With `fix` (this frame's tip fit) the tip is instead placed where the face's
        fitted motion carries the track's tip (`tip_uv`, px): far less noisy than a frame's
        own tip (a pixel at 0.85 m), and the fit's depth is read there."""
        c = self.cfg
        self.tip_uv = (u, v)
        if self.ref_h is None:
            if not self._start(depth_mm, field, u, v, px_per_mm, tip_z_mm):
                return None
            d_h = d_z = 0.0
        else:
            if c.rigid:
                motion = self._fit(depth_mm, field)
                if motion is None:
                    self._fails += 1
                    if self._fails < c.restart_after:
                        return None
                    # The face is still followed (its tip and face checks hold) but its
                    # region no longer fits: a new reference here, as at a track's start,
                    # but its published place follows its average at the offset the last
                    # reference's had. (A restart comes as the face moves: on the 30
                    # deg-turned face, which restarted through its step while only its few
                    # mirrored pairs counted as seen (`min_seen_fraction`), a place kept within
                    # the band of a moving frame's tip fit, or of the height given last, was
                    # up to 1 mm off the last reference's for the rest of the track: sigma
                    # 0.8 mm against 0.3.)
                    kept = (self.pub_h - self.tip_h, self.pub_z - self.tip_z)
                    self.reset()
                    self.restarts += 1
                    if all(map(math.isfinite, kept)):
                        self._kept_offset = kept
                    return self.update(depth_mm, field, u, v, px_per_mm, tip_height_mm,
                                       tip_z_mm, fix)
                self._fails = 0
                rate = motion - self._motion
                # A head moves smoothly; a jump (after a gap, or a step) is not a rate.
                r0, r1, r2, r3, r4, r5 = rate.tolist()
                smooth = max(abs(r0), abs(r1), abs(r2)) <= 2.0 and max(abs(r3), abs(r4), abs(r5)) <= 0.02
                self._rate = rate if smooth else np.zeros(6)
                self._motion = motion
                res, upd = self._last_res
            else:
                # The plain mean of the height change at fixed pixels (no motion model).
                res, upd = self._plain(depth_mm, field)
                if res is None:
                    return None
            # The reference: the running average of the frames moved back into its pose.
            # (On the known points, `_ref_hc` and `_ref_nc`; the grids follow when read.)
            n = self._ref_nc + 1.0
            np.minimum(n, c.reference_frames, out=n)
            np.add(self._ref_hc, res / n, out=self._ref_hc, where=upd)
            np.copyto(self._ref_nc, n, where=upd)
            self._grid_stale = True
            nx, ny, nz = field.normal
            if c.rigid:
                tx, ty, tz, wx, wy, wz = self._motion.tolist()
                r = _rotation_rows(wx, wy, wz)
                cx, cy, cz = self._tip_ref0
                k = field.k
                if fix is not None:
                    # The track's tip in the reference's pose: the average of the frames' tip
                    # fits moved back by the face's motion (over the last `tip_point_frames`
                    # of them, so that a drift of the motion cannot carry the tip away).
                    px = fix.z_mm * (fix.u - k.cx) / k.fx - cx - tx
                    py = fix.z_mm * (fix.v - k.cy) / k.fy - cy - ty
                    pz = fix.z_mm - cz - tz
                    back = (r[0][0] * px + r[1][0] * py + r[2][0] * pz + cx,
                            r[0][1] * px + r[1][1] * py + r[2][1] * pz + cy,
                            r[0][2] * px + r[1][2] * py + r[2][2] * pz + cz)
                    self._tip_count = min(self._tip_count + 1, c.tip_point_frames)
                    f = 1.0 / self._tip_count
                    a0, a1, a2 = self._tip_ref
                    self._tip_ref = (a0 + (back[0] - a0) * f, a1 + (back[1] - a1) * f,
                                     a2 + (back[2] - a2) * f)
                # (Unrolled: generator expressions cost more than this arithmetic.)
                ref0, ref1, ref2 = self._tip_ref
                qx, qy, qz = ref0 - cx, ref1 - cy, ref2 - cz
                (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
                now = (r00 * qx + r01 * qy + r02 * qz + cx + tx,
                       r10 * qx + r11 * qy + r12 * qz + cy + ty,
                       r20 * qx + r21 * qy + r22 * qz + cz + tz)
                dx, dy, dz = now[0] - ref0, now[1] - ref1, now[2] - ref2
                d_h = nx * dx + ny * dy + nz * dz
                d_z = dz
                tu = k.fx * now[0] / now[2] + k.cx
                tv = k.fy * now[1] / now[2] + k.cy
                # Read there, unless this frame's tip lies well away (then the given reading).
                if fix is not None and abs(tu - fix.u) + abs(tv - fix.v) <= 4.0:
                    tip_z_mm = fix.depth_at(tu, tv)
                    tip_height_mm = float(field.d) + tip_z_mm * (
                        nx * (tu - k.cx) / k.fx + ny * (tv - k.cy) / k.fy + nz)
                    self.tip_uv = (tu, tv)
            else:
                d_h = self._plain_d
                d_z = d_h / float(np.mean(self._g))
        a_h, a_z = tip_height_mm - d_h, tip_z_mm - d_z
        if math.isfinite(a_h) and math.isfinite(a_z) and self.n_tip < c.tip_frames and (
                self.n_tip < 5 or abs(a_h - self.tip_h) <= c.max_tip_dev_mm):
            self.n_tip += 1
            self.tip_h += (a_h - self.tip_h) / self.n_tip
            self.tip_z += (a_z - self.tip_z) / self.n_tip
        self._last_d = d_h
        f_h, f_z = (d_h, d_z) if self.smoother is None else self.smoother.update(d_h, d_z)
        if not self.n_tip:
            pass   # no tip fit on this reference yet: the place stays as it was (NaN: none)
        elif self._kept_offset is not None:
            self.pub_h, self.pub_z = self.tip_h + self._kept_offset[0], self.tip_z + self._kept_offset[1]
        elif math.isnan(self.pub_h):
            self.pub_h, self.pub_z = self.tip_h, self.tip_z
        else:
            band = c.offset_band_mm
            self.pub_h = self.tip_h - min(band, max(-band, self.tip_h - self.pub_h))
            self.pub_z = self.tip_z - min(band, max(-band, self.tip_z - self.pub_z))
        out = f_h + self.pub_h, f_z + self.pub_z
        if math.isnan(out[0]):
            return None
        if math.isfinite(a_h) and math.isfinite(a_z) and self.n_tip >= c.tip_frames:
            # Judged against the average place (the published one may sit within the band).
            out = self._drift_guard(tip_height_mm - (f_h + self.tip_h),
                                    tip_z_mm - (f_z + self.tip_z), out)
        return out

    def _drift_guard(self, dis_h: float, dis_z: float, out: tuple[float, float]
                     ) -> tuple[float, float]:
        """`out` corrected when the frames' own tip fits disagree with the height at the
        average place (`dis_h`), on average over the last `drift_frames`, by more than
        `max_drift_mm`: the region's motion has drifted.
        The tip's place in the region is then averaged again over the next `tip_frames`.

        A one-frame tip fit is noisy (0.2-0.8 mm) but has no memory; the region's motion is
        quiet but summed over the track. On the face turned 30 deg about every axis the
        region's fit once read the 8.1 mm step 2.5 mm short for the rest of the track while
        the tip fits stayed within 0.3 mm (the pillow past the silhouette was in the region,
        and only mirrored pairs were fitted: `edge_jump_mm`, `min_mirrored_share`); the
        guard stays for whatever else drifts."""
        c = self.cfg
        self._dis.append((dis_h, dis_z))
        if len(self._dis) < c.drift_frames:
            return out
        m_h = sum(d[0] for d in self._dis) / len(self._dis)
        if abs(m_h) <= c.max_drift_mm * max(1.0, (out[1] / c.ref_depth_mm) ** 2):
            return out
        m_z = sum(d[1] for d in self._dis) / len(self._dis)
        self.tip_h += m_h
        self.tip_z += m_z
        # A drift is an error of the height, not the first frame's noise: the published place
        # follows the average from here on (the band's offset goes with the correction).
        shift_h, shift_z = self.tip_h - self.pub_h, self.tip_z - self.pub_z
        self.pub_h, self.pub_z = self.tip_h, self.tip_z
        self._kept_offset = (0.0, 0.0)
        # ... and learnt again from the next frames, as at a track's start (the window's
        # mean may hold frames from before the drift).
        self.n_tip = 0
        self._dis.clear()
        self.drift_corrections += 1
        return out[0] + shift_h, out[1] + shift_z

    def _plain(self, depth_mm: np.ndarray, field: HeightField):
        """Without the motion model: the mean height change at the reference's own pixels."""
        self._ref_grids()
        c = self.cfg
        st = self._st
        nk = self.r_px // st
        k = field.k
        us = np.rint(self._xn * k.fx + k.cx).astype(np.intp)
        vs = np.rint(self._yn * k.fy + k.cy).astype(np.intp)
        H, W = depth_mm.shape
        inside = (us >= 0) & (us < W) & (vs >= 0) & (vs < H)
        z = np.zeros(us.shape)
        z[inside] = depth_mm[vs[inside], us[inside]]
        h = z * self._g + float(field.d)
        known = (z > 0) & (self.ref_n > 0)
        diff = h - self.ref_h
        last = self._last_d or 0.0
        inl = known & (np.abs(diff - last) <= c.outlier_mm)
        use = inl & inl[::-1, ::-1]
        if use.sum() < c.min_valid_fraction * _disc_grid_count(nk):
            return None, None
        self._plain_d = float(diff[use].mean())
        return (diff - self._plain_d).ravel()[self._idx], use.ravel()[self._idx]


def _rotation(w) -> np.ndarray:
    """The rotation matrix (3, 3) of the rotation vector w, rad (Rodrigues)."""
    return np.array(_rotation_rows(*w.tolist()))


@lru_cache(maxsize=4)
def _shifts(width: int) -> np.ndarray:
    """(4, 1) flat offsets 0, W, 1, W + 1 of a pixel's bilinear neighbours (read-only)."""
    out = np.array([[0], [width], [1], [width + 1]], dtype=np.intp)
    out.flags.writeable = False
    return out


def _rotation_rows(wx: float, wy: float, wz: float) -> tuple[tuple[float, float, float], ...]:
    """Rodrigues' rotation matrix of (wx, wy, wz) rad as three row tuples (plain floats: at
    3 x 3 much faster than numpy)."""
    a = math.sqrt(wx * wx + wy * wy + wz * wz)
    if a < 1e-12:
        return ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    x, y, z = wx / a, wy / a, wz / a
    s, c = math.sin(a), 1.0 - math.cos(a)
    return ((1.0 - c * (y * y + z * z), c * x * y - s * z, c * x * z + s * y),
            (c * x * y + s * z, 1.0 - c * (x * x + z * z), c * y * z - s * x),
            (c * x * z - s * y, c * y * z + s * x, 1.0 - c * (x * x + y * y)))


@lru_cache(maxsize=16)
def _disc_grid(nk: int) -> np.ndarray:
    """(2 nk + 1)^2 bool: the grid points within nk steps of the centre."""
    yy, xx = np.mgrid[-nk:nk + 1, -nk:nk + 1]
    return xx * xx + yy * yy <= nk * nk


@lru_cache(maxsize=16)
def _disc_grid_count(nk: int) -> int:
    return int(_disc_grid(nk).sum())
