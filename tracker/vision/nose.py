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
    # The tip's quadratic is fitted with weights falling from 1 at its centre to 0 at this
    # radius: wider flattens a pointed tip (the mannequin reads 0.2 mm low at 8 mm, 0.05 at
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
    for radius_mm in dict.fromkeys((rf_mm, cfg.tip_fit_radius_mm, 1.5 * cfg.tip_fit_radius_mm)):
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
    fit_stride: int = 2               # the region is sampled every n-th pixel (the noise is correlated)


class TipHeight:
    """The nose tip's height over one track: a wide face region's displacement, plus the tip.

    Each frame, the region around the tip (a grid of pixel offsets from it, every
    `fit_stride`-th pixel) is compared with the track's own reference shape of that region:
    over pixels valid at both an offset and its mirror through the tip and within
    `outlier_mm` of the moved shape (a hand or a blanket edge moving in is left out), a small
    rigid motion of the reference shape is fitted to the height differences (`_rigid_fit`,
    in the camera's perspective); the height change of the tip under it is the region's
    displacement `D` since the reference. The tip's height is `D` plus the tip's height in
    the reference, the average over the track's first `tip_frames` frames of (tip fit - D):
    averaging many pixels makes it quiet, the tip fit makes it the tip's.
    """

    def __init__(self, cfg: TipHeightConfig | None = None):
        self.cfg = cfg or TipHeightConfig()
        self.reset()

    def reset(self) -> None:
        self.r_px: int | None = None
        self.ref_h = self.ref_n = None
        self.n_tip = 0
        self.tip_h = self.tip_z = 0.0
        self._last_d: float | None = None

    def radius_mm(self, z_mm: float) -> float:
        c = self.cfg
        r = c.radius_at_ref_mm * (z_mm / c.ref_depth_mm) ** 3
        return float(min(max(r, c.min_radius_mm), c.max_radius_mm))

    def _rigid_fit(self, res_h: np.ndarray, known: np.ndarray, use: np.ndarray, z_r: np.ndarray,
                   xn: np.ndarray, yn: np.ndarray, field: HeightField
                   ) -> tuple[float, np.ndarray] | None:
        """The tip's height change mm under the least-squares small rigid motion of the
        reference shape onto this frame, and the factor m (per grid point) by which a height
        displacement D of the tip changes the height read at that fixed pixel (D m).

        Linearised in the camera's perspective: a reference point P (depth `z_r`, normalised
        image coordinates `xn`, `yn`) moves by dP = w x (P - P_tip) + t; its height changes
        by n . dP (n the table's normal) and it moves in the image by du = fx (dX - xn dZ) / Z,
        dv = fy (dY - yn dZ) / Z, so the height read at a fixed pixel changes by
        res = (n - H_u fx / Z e_x - H_v fy / Z e_y + (H_u fx xn + H_v fy yn) / Z e_z) . dP with
        H_u, H_v the reference's height gradients per pixel. A lift toward the camera thus
        also magnifies the face about the principal point (an 8.1 mm lift read 0.2 mm long at
        0.47 m without it), and a nod about the tip, seen off the optical axis, changes the
        heights it reads by more than a parallel projection says (0.3 mm at 5 deg). The tip's
        height change is n . t. Fitted on `use`, then again on the points of `known` within
        `outlier_mm` of the moved shape. None when too few points."""
        f, ok = self.ref_h, self.ref_n > 0
        st = np.float32(self.cfg.fit_stride)
        k = field.k
        h_u = np.zeros_like(f)
        h_v = np.zeros_like(f)
        h_u[:, 1:-1] = (f[:, 2:] - f[:, :-2]) / (2 * st)
        h_v[1:-1] = (f[2:] - f[:-2]) / (2 * st)
        inner = np.zeros_like(ok)
        # A gradient is only known where its neighbours are too.
        inner[1:-1, 1:-1] = (ok[1:-1, 1:-1] & ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1]
                             & ok[:-2, 1:-1])
        nx, ny, nz = (np.float32(c) for c in field.normal)
        inv_z = np.float32(1.0) / np.maximum(z_r, np.float32(100.0))
        gu = h_u * (np.float32(k.fx) * inv_z)
        gv = h_v * (np.float32(k.fy) * inv_z)
        kx = nx - gu
        ky = ny - gv
        kz = nz + gu * xn + gv * yn
        # The reference point relative to the tip's, mm.
        c = self.r_px // self.cfg.fit_stride
        zt = z_r[c, c]
        qz = z_r - zt
        qx = z_r * xn - zt * xn[c, c]
        qy = z_r * yn - zt * yn[c, c]
        cols = np.stack((kx, ky, kz, qy * kz - qz * ky, qz * kx - qx * kz, qx * ky - qy * kx))
        cols = cols.reshape(6, -1).astype(np.float64)
        res = res_h.ravel().astype(np.float64)
        coef = None
        m = (use & inner).ravel()
        for second in (False, True):
            if second:   # outliers judged again from the moved shape
                near = np.abs(res - coef @ cols) <= self.cfg.outlier_mm
                m2 = (known & inner).ravel() & near
                m = m2 & m2[::-1]   # the grid is symmetric through the tip: its mirror
            if m.sum() < 50:
                break
            aw = cols * m
            ata = aw @ cols.T
            ata[np.diag_indices(6)] += 1e-6 * np.trace(ata) / 6.0
            coef = np.linalg.solve(ata, aw @ res)
        if coef is None:
            return None
        # A displacement D n of the tip, seen at a fixed pixel: (K . n) D.
        mag = kx * nx + ky * ny + kz * nz
        return float(nx * coef[0] + ny * coef[1] + nz * coef[2]), mag

    def update(self, depth_mm: np.ndarray, field: HeightField, u: float, v: float,
               px_per_mm: float, tip_height_mm: float, tip_z_mm: float
               ) -> tuple[float, float] | None:
        """(tip height, tip depth) mm for this frame, or None when the region is too empty."""
        c = self.cfg
        st = c.fit_stride
        if self.r_px is None:
            self.r_px = max(3 * st, st * int(round(self.radius_mm(tip_z_mm) * px_per_mm / st)))
        r = self.r_px
        nk = r // st
        H, W = depth_mm.shape
        iu, iv = int(round(u)), int(round(v))
        # The grid's rows and columns inside the image.
        j0, j1 = max(0, -((iu - r) // st)), min(2 * nk + 1, (W - 1 - (iu - r)) // st + 1)
        i0, i1 = max(0, -((iv - r) // st)), min(2 * nk + 1, (H - 1 - (iv - r)) // st + 1)
        if j1 <= j0 or i1 <= i0:
            return None
        n = 2 * nk + 1
        z = np.zeros((n, n), np.float32)
        g = np.zeros_like(z)
        rows = slice(iv - r + st * i0, iv - r + st * (i1 - 1) + 1, st)
        cols = slice(iu - r + st * j0, iu - r + st * (j1 - 1) + 1, st)
        z[i0:i1, j0:j1] = depth_mm[rows, cols]
        g[i0:i1, j0:j1] = field.g[rows, cols]
        disc = _disc_grid(nk)
        valid = disc & (z > 0)
        h = z * g + field.d
        n_min = c.min_valid_fraction * _disc_grid_count(nk)
        if self.ref_h is None:
            if valid.sum() < n_min:
                return None
            self.ref_h = np.where(valid, h, np.float32(0))
            self.ref_n = valid.astype(np.float32)
            self._g_mean = float(g[valid].mean())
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
            got = None
            if c.rigid:
                k = field.k
                o = _offsets_f32(nk)
                xn = (o[0] * np.float32(st) + np.float32(iu - k.cx)) / np.float32(k.fx)
                yn = (o[1] * np.float32(st) + np.float32(iv - k.cy)) / np.float32(k.fy)
                # The reference's depth, seen from here (h = g Z + d).
                gg = np.where(g != 0, g, np.float32(self._g_mean))
                z_r = np.where(self.ref_n > 0, (self.ref_h - field.d) / gg, np.float32(tip_z_mm))
                got = self._rigid_fit(res_h, known, use, z_r, np.broadcast_to(xn, z_r.shape),
                                      np.broadcast_to(yn, z_r.shape), field)
            if got is None:
                d_h, mag = float(res_h[use].mean()), np.float32(1.0)
            else:
                d_h, mag = got
            # The reference follows the face's shape (a slow turn) but not its displacement
            # (nor the magnification that comes with it).
            upd = valid & ((self.ref_n == 0) | (np.abs(res_h - d_h) <= c.outlier_mm))
            nn = np.minimum(self.ref_n + 1, np.float32(c.reference_frames))
            self.ref_h += np.where(upd, (h - np.float32(d_h) * mag - self.ref_h) / nn, np.float32(0))
            self.ref_n = np.where(upd, nn, self.ref_n)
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
def _disc_grid(nk: int) -> np.ndarray:
    """(2 nk + 1)^2 bool: the grid points within nk steps of the centre."""
    yy, xx = np.mgrid[-nk:nk + 1, -nk:nk + 1]
    return xx * xx + yy * yy <= nk * nk


@lru_cache(maxsize=16)
def _disc_grid_count(nk: int) -> int:
    return int(_disc_grid(nk).sum())
