"""The nose: its tip followed from frame to frame by a quadratic fit, and the mean of its region."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .face import HeightField, nan_box_mean, peak_check


@dataclass(frozen=True)
class NoseConfig:
    search_radius_mm: float = 20.0     # how far the tip may move between two frames
    tip_fit_radius_mm: float = 8.0     # the quadratic of the tip is fitted over this disc,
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


@lru_cache(maxsize=32)
def _offsets(ri: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer row and column offsets (P,) float64 of a (2 ri + 1)^2 window."""
    dy, dx = np.mgrid[-ri:ri + 1, -ri:ri + 1]
    return dy.ravel().astype(np.float64), dx.ravel().astype(np.float64)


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
    win = zd[iv - ri:iv + ri + 1, iu - ri:iu + ri + 1].ravel()
    dy, dx = _offsets(ri)
    inv_a = 1.0 / a
    x = (dx - (cu - x0 - iu)) * inv_a
    y = (dy - (cv - y0 - iv)) * inv_a
    r2 = x * x + y * y
    m = (r2 < 1.0) & (win == win)
    if m.sum() < 12:
        return None
    x, y, r2 = x[m], y[m], r2[m]
    wt = 1.0 - r2
    wt *= wt
    am = np.stack((np.ones_like(x), x, y, x * x, x * y, y * y))
    aw = am * wt
    c = np.linalg.solve(aw @ am.T + _EYE6, aw @ win[m].astype(np.float64)).tolist()
    h00, h01, h11 = 2 * c[3], c[4], 2 * c[5]
    det = h00 * h11 - h01 * h01
    if not (h00 > 0 and det > 0):
        return None
    sx = (-c[1] * h11 + c[2] * h01) / det
    sy = (c[1] * h01 - c[2] * h00) / det
    return tuple(c), sx, sy


def locate_tip(depth_mm: np.ndarray, u0: float, v0: float, px_per_mm: float, cfg: NoseConfig,
               peak_radius_mm: float, k=None,
               anterior: tuple[float, float, float] = (0.0, 0.0, -1.0)) -> TipFix | None:
    """Find the tip near (u0, v0): the face's most anterior point within the search radius
    (on the smoothed surface), refined to the extremum of a quadratic fitted to the raw depth.

    `anterior` is the face's forward direction in the camera frame (from the face fit): a
    turned face's nose tip (the pronasale) is not the point nearest the camera but the one
    farthest forward along it. `k` (Intrinsics) is needed unless it is (0, 0, -1)."""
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
    zs = nan_box_mean(z, max(3, int(round(3.0 * px_per_mm)) | 1))  # ~3 mm against noise
    ys = np.arange(y0, y1, dtype=np.float64)[:, None]
    xs = np.arange(x0, x1, dtype=np.float64)[None, :]
    dy, dx = ys - v0, xs - u0
    fin = np.isfinite(zs)
    # Depth along the face's backward direction: Z w(u, v) with w = -anterior . ray(u, v).
    n = anterior
    if k is None or (n[0] == 0.0 and n[1] == 0.0):
        w = None
        zd = zs
    else:
        w = -(n[0] * (xs - k.cx) / k.fx + n[1] * (ys - k.cy) / k.fy + n[2])
        zd = zs * w
    cand = np.where((dy * dy + dx * dx <= r * r) & fin, zd, np.inf)
    j = int(np.argmin(cand))
    if not np.isfinite(cand.flat[j]):
        return None
    jy, jx = divmod(j, cand.shape[1])
    u, v = float(x0 + jx), float(y0 + jy)
    rf_mm = cfg.tip_fit_radius_mm
    w_coef = None
    if w is not None:
        w_coef = (-n[0] / k.fx, -n[1] / k.fy, n[0] * k.cx / k.fx + n[1] * k.cy / k.fy - n[2])
    if k is not None:
        # A face turned from the line of sight shows its nose's steep side within the fit's
        # disc: a smaller disc there (from 10 deg of turn on, down to a share at 20 deg).
        ray = np.array([(u0 - k.cx) / k.fx, (v0 - k.cy) / k.fy, 1.0])
        cos_turn = -float(np.dot(n, ray)) / float(np.linalg.norm(ray))
        turn = np.degrees(np.arccos(min(1.0, max(-1.0, cos_turn))))
        rf_mm *= 1.0 - (1.0 - cfg.turned_fit_share) * min(1.0, max(0.0, (turn - 10.0) / 10.0))
    # The fit's disc is centred on the last (smoothed) tip when the surface's most forward
    # pixel is near it, and moved only when this frame's extremum lies more than a pixel
    # away: a disc that follows each frame's noisy extremum would move the reading with it
    # (an asymmetric nose fits differently from a disc a pixel away).
    start = (u0, v0) if abs(u - u0) + abs(v - v0) <= 2.0 else (u, v)
    zr = z if w is None else z * w
    fit = None
    for radius_mm in dict.fromkeys((rf_mm, cfg.tip_fit_radius_mm)):   # the full disc if need be
        a = max(3.0, radius_mm * px_per_mm)
        cu, cv = start
        for _ in range(4):
            got = _cap_fit(zr, x0, y0, cu, cv, a)
            if got is None:
                fit = None
                break
            c, sx, sy = got
            s = math.hypot(sx, sy)
            fit = (c, cu, cv, sx, sy) if s <= 0.5 else None
            if s * a <= 1.0:
                break
            if s > 0.5:   # the extremum lies outside: step toward it
                sx, sy = 0.5 * sx / s, 0.5 * sy / s
            cu, cv = cu + sx * a, cv + sy * a
        if fit is not None:
            break
    if fit is None:
        return None
    c, cu, cv, sx, sy = fit
    cap = _Cap(cu, cv, a, c, w_coef)
    u, v = cu + sx * a, cv + sy * a
    z_tip = (c[0] + 0.5 * (c[1] * sx + c[2] * sy)) / cap.w_at(u, v)
    peak, n_ring = peak_check(zs, int(round(v)) - y0, int(round(u)) - x0, peak_radius_mm * px_per_mm)
    # A verified face is followed with one ring sample fewer than a new candidate needs.
    return TipFix(u, v, z_tip, peak if n_ring >= 5 else float("nan"), cap)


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
            min(float(np.sqrt(cfg.min_region_px / np.pi)), cfg.max_region_radius_mm * px_per_mm), 2.0)
    ri = int(np.ceil(r))
    iu, iv = int(round(u)), int(round(v))
    y0, y1 = max(0, iv - ri), min(H, iv + ri + 1)
    x0, x1 = max(0, iu - ri), min(W, iu + ri + 1)
    if y1 <= y0 or x1 <= x0:
        return None
    z = depth_mm[y0:y1, x0:x1]
    dy = (np.arange(y0, y1) - v)[:, None]
    dx = (np.arange(x0, x1) - u)[None, :]
    disc = dy * dy + dx * dx <= r * r
    # The part of the disc outside the image counts as missing, not as absent.
    n_total = int(np.pi * r * r) if (y1 - y0, x1 - x0) != (2 * ri + 1, 2 * ri + 1) else int(disc.sum())
    valid = disc & (z > 0)
    n_valid = int(valid.sum())
    if n_total == 0 or n_valid < cfg.min_valid_fraction * n_total:
        return None
    zf = z[valid].astype(np.float64)
    g = field.g[y0:y1, x0:x1][valid]
    # The plane distance is linear in the point, so the mean of the heights is the height
    # of the mean nose-region point: right under tilt, y_h - Z when looking straight down.
    height = float(np.mean(zf * g) + field.d)
    return NoseRegion(float(zf.mean()), height, n_valid, n_total, slice(y0, y1), slice(x0, x1), valid)


@dataclass(frozen=True)
class TipHeightConfig:
    """The wide region whose displacement carries the tip's height from frame to frame."""

    min_radius_mm: float = 25.0
    max_radius_mm: float = 50.0
    # Kinect v1 noise grows with Z^2 and the region shrinks in pixels as 1/Z, so the mean's
    # noise grows as Z^3 / radius: the radius follows Z^3 (25 mm at 600 mm holds ~0.05 mm).
    radius_at_ref_mm: float = 25.0
    ref_depth_mm: float = 600.0
    outlier_mm: float = 8.0           # a pixel this far from the face's own shape is not the face
    min_valid_fraction: float = 0.4   # of the disc, after symmetry and outliers
    reference_frames: int = 30        # the reference shape follows the face over about this many
    max_tip_dev_mm: float = 3.0       # a frame's tip fit this far from the track's is left out
    # The tip's place in the region is a property of the face: averaged over this many frames
    # of a track, then kept. Averaging on would mix in the Kinect's depth rounding at the
    # tip, which changes with the tip's depth (+-0.3 mm as the head rises 8 mm).
    tip_frames: int = 30
    # The displacement at the tip from a small rigid motion of the reference shape, not the
    # region's mean: a face is not symmetric above and below its nose, so a pitch of the head
    # moves the region's mean by ~0.2 mm per degree while the tip stays.
    rigid: bool = True
    fit_stride: int = 2               # the fit uses every n-th pixel (the noise is correlated)


class TipHeight:
    """The nose tip's height over one track: a wide face region's displacement, plus the tip.

    Each frame, the region around the tip (pixel offsets from it) is compared with the
    track's own reference shape of that region: over pixels valid at both an offset and its
    mirror through the tip and within `outlier_mm` of the moved shape (a hand or a blanket
    edge moving in is left out), a small rigid motion of the reference shape is fitted to
    the differences (`_rigid_fit`); its height shift at the tip is the region's displacement
    `D` since the reference. The tip's height is `D` plus the tip's height in the reference,
    which is the track's average of (quadratic tip fit - D): averaging many pixels makes it
    quiet, the tip fit makes it the tip's.
    """

    def __init__(self, cfg: TipHeightConfig | None = None):
        self.cfg = cfg or TipHeightConfig()
        self.reset()

    def reset(self) -> None:
        self.r_px: int | None = None
        self.ref_h = self.ref_n = None
        self._g_mean = -1.0
        self._ref_z = 0.0   # the tip's depth when the reference was made, mm
        self.n_tip = 0
        self.tip_h = self.tip_z = 0.0
        self._last_d: float | None = None

    def _magnification(self, cu: float, cv: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per pixel of the reference grid: its height gradient (per pixel, 0 where a
        neighbour is unknown) along columns and rows, where both are known, and the factor m by which a height
        displacement t of the face changes the height read at that fixed pixel, t m.

        A face moved by dZ toward the camera is magnified in the image, by dZ / Z at depth Z,
        about the principal point (cu, cv: the tip's offset from it, px): the grid, centred on
        the tip, then sees points that lay nearer the tip, higher on a convex face. Without
        it a lift of 8.1 mm reads 0.2 mm long at 0.47 m."""
        r = self.r_px
        f, ok = self.ref_h, self.ref_n > 0
        f_u = np.zeros_like(f)
        f_v = np.zeros_like(f)
        grad_ok = np.zeros_like(ok)
        both_u = ok[:, 2:] & ok[:, :-2]
        f_u[:, 1:-1] = np.where(both_u, (f[:, 2:] - f[:, :-2]) * np.float32(0.5), np.float32(0))
        both_v = ok[2:] & ok[:-2]
        f_v[1:-1] = np.where(both_v, (f[2:] - f[:-2]) * np.float32(0.5), np.float32(0))
        grad_ok[1:-1, 1:-1] = both_u[1:-1] & both_v[:, 1:-1] & ok[1:-1, 1:-1]
        g, zt = np.float32(self._g_mean), np.float32(self._ref_z)
        z_p = np.where(ok, zt + (f - f[r, r] if ok[r, r] else f - self.tip_h) / g, zt)
        du, dv = _offsets_f32(r)
        inv_z = np.float32(1.0) / np.maximum(z_p, np.float32(100.0))
        # The image position of each reference point relative to the principal point, over
        # its depth, minus the tip's: how far it moves in the image per mm of depth change.
        su = (du + np.float32(cu)) * inv_z - np.float32(cu) / zt
        sv = (dv + np.float32(cv)) * inv_z - np.float32(cv) / zt
        mag = np.float32(1.0) + (f_u * su + f_v * sv) / g
        return f_u, f_v, grad_ok, mag

    def _rigid_fit(self, res_h: np.ndarray, known: np.ndarray, use: np.ndarray,
                   px_per_mm: float, f_u: np.ndarray, f_v: np.ndarray, grad_ok: np.ndarray,
                   mag: np.ndarray) -> float | None:
        """Height change mm at the tip from a least-squares small rigid motion of the
        reference shape f onto this frame (point to plane, linearised): res = t_z m
        + w_x (y + f f_y) - w_y (x + f f_x) - t_x f_x - t_y f_y, x, y mm from the tip, m the
        magnification factor (`_magnification`), on a grid of every `fit_stride`-th pixel
        through the tip (the noise is correlated over ~1.5 px, so the others add little).
        Fitted on `use`, then again on the pixels of `known` within `outlier_mm` of the
        moved shape (a turn moves the face's steep sides by more than the margin around the
        plain shift). None when too few pixels."""
        r, st = self.r_px, self.cfg.fit_stride
        k = (r - 1) // st
        n = 2 * k + 1
        a0 = r - st * k
        at = (slice(a0, a0 + st * (n - 1) + 1, st), slice(a0, a0 + st * (n - 1) + 1, st))
        f, ok = self.ref_h, self.ref_n > 0
        ppm = np.float32(px_per_mm)
        fx, fy = f_u[at] * ppm, f_v[at] * ppm   # per mm
        inner = grad_ok[at]   # a gradient is only known where its neighbours are too
        fc = f[at] - f[r, r]
        step_mm = np.float32(st / px_per_mm)
        yy, xx = (g * step_mm for g in _grid(n))
        cols = np.stack((mag[at], yy + fc * fy, xx + fc * fx, fx, fy)).reshape(5, -1)
        cols = cols.astype(np.float64)
        res = res_h[at].ravel().astype(np.float64)
        coef = None
        m = (use[at] & inner).ravel()
        for second in (False, True):
            if second:   # outliers judged again from the moved shape
                near = np.abs(res - coef @ cols) <= self.cfg.outlier_mm
                m2 = (known[at] & inner).ravel() & near
                m = m2 & m2[::-1]   # the grid is symmetric through the tip: its mirror
            if m.sum() < 50:
                break
            aw = cols * m
            ata = aw @ cols.T
            ata[np.diag_indices(5)] += 1e-6
            coef = np.linalg.solve(ata, aw @ res)
        return None if coef is None else float(coef[0])

    def radius_mm(self, z_mm: float) -> float:
        c = self.cfg
        r = c.radius_at_ref_mm * (z_mm / c.ref_depth_mm) ** 3
        return float(min(max(r, c.min_radius_mm), c.max_radius_mm))

    def update(self, depth_mm: np.ndarray, field: HeightField, u: float, v: float,
               px_per_mm: float, tip_height_mm: float, tip_z_mm: float
               ) -> tuple[float, float] | None:
        """(tip height, tip depth) mm for this frame, or None when the region is too empty."""
        c = self.cfg
        if self.r_px is None:
            self.r_px = max(3, int(round(self.radius_mm(tip_z_mm) * px_per_mm)))
        r = self.r_px
        H, W = depth_mm.shape
        iu, iv = int(round(u)), int(round(v))
        z = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
        y0, y1 = max(0, iv - r), min(H, iv + r + 1)
        x0, x1 = max(0, iu - r), min(W, iu + r + 1)
        if y1 <= y0 or x1 <= x0:
            return None
        z[y0 - (iv - r):y1 - (iv - r), x0 - (iu - r):x1 - (iu - r)] = depth_mm[y0:y1, x0:x1]
        g = np.zeros_like(z)
        g[y0 - (iv - r):y1 - (iv - r), x0 - (iu - r):x1 - (iu - r)] = field.g[y0:y1, x0:x1]
        disc = _disc(r)
        valid = disc & (z > 0)
        h = z * g + field.d
        n_min = c.min_valid_fraction * _disc_count(r)
        if self.ref_h is None:
            if valid.sum() < n_min:
                return None
            self.ref_h = np.where(valid, h, np.float32(0))
            self.ref_n = valid.astype(np.float32)
            self._g_mean = float(g[valid].mean())
            self._ref_z = float(tip_z_mm)
            d_h = 0.0
        else:
            known = valid & (self.ref_n > 0)
            res_h = h - self.ref_h
            # Outliers are judged from the last displacement (the head moves little between
            # frames), or from the median right after the reference was made.
            centres = ([] if self._last_d is None else [self._last_d]) + [None]
            for med in centres:   # a step of the head: judged again around the median
                if med is None:
                    if not known.any():
                        return None
                    med = float(np.median(res_h[known]))
                inl = known & (np.abs(res_h - med) <= c.outlier_mm)
                use = inl & inl[::-1, ::-1]
                if use.sum() >= n_min:
                    break
            else:
                return None
            k = field.k
            f_u, f_v, grad_ok, mag = self._magnification(iu - k.cx, iv - k.cy)
            d_h = (self._rigid_fit(res_h, known, use, px_per_mm, f_u, f_v, grad_ok, mag)
                   if c.rigid else None)
            if d_h is None:
                mag = np.ones_like(mag)
                d_h = float(res_h[use].mean())
            # The reference follows the face's shape (a slow turn) but not its displacement
            # (nor the magnification that comes with it).
            upd = valid & ((self.ref_n == 0) | (np.abs(res_h - d_h) <= c.outlier_mm))
            n = np.minimum(self.ref_n + 1, np.float32(c.reference_frames))
            self.ref_h += np.where(upd, (h - np.float32(d_h) * mag - self.ref_h) / n, np.float32(0))
            self.ref_n = np.where(upd, n, self.ref_n)
        # h = g Z + d per pixel: a displacement d_h in height is d_h / g in depth.
        d_z = d_h / self._g_mean
        a_h, a_z = tip_height_mm - d_h, tip_z_mm - d_z
        if math.isfinite(a_h) and math.isfinite(a_z) and self.n_tip < c.tip_frames and (
                self.n_tip < 5 or abs(a_h - self.tip_h) <= c.max_tip_dev_mm):
            self.n_tip += 1
            self.tip_h += (a_h - self.tip_h) / self.n_tip
            self.tip_z += (a_z - self.tip_z) / self.n_tip
        self._last_d = d_h
        return d_h + self.tip_h, d_z + self.tip_z


@lru_cache(maxsize=16)
def _offsets_f32(r: int) -> tuple[np.ndarray, np.ndarray]:
    """(1, 2r+1) column and (2r+1, 1) row offsets float32 of a grid from its centre."""
    o = np.arange(-r, r + 1, dtype=np.float32)
    return o[None, :], o[:, None]


@lru_cache(maxsize=16)
def _disc_count(r: int) -> int:
    return int(_disc(r).sum())


@lru_cache(maxsize=16)
def _disc(r: int) -> np.ndarray:
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return xx * xx + yy * yy <= r * r


@lru_cache(maxsize=16)
def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, n) float32 row and column offsets of an odd grid from its centre."""
    yy, xx = np.mgrid[:n, :n].astype(np.float32) - np.float32((n - 1) // 2)
    return yy, xx
