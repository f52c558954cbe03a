"""The nose: its tip followed from frame to frame by a quadratic fit, and the mean of its region."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .face import HeightField, nan_box_mean, peak_check


@dataclass(frozen=True)
class NoseConfig:
    search_radius_mm: float = 20.0     # how far the tip may move between two frames
    tip_fit_radius_mm: float = 8.0     # the quadratic of the tip is fitted over this disc
    region_radius_mm: float = 14.0     # the nose region: a disc around the tip ...
    min_region_px: int = 700           # ... widened on a far camera to hold this many pixels,
    max_region_radius_mm: float = 20.0  # ... but never beyond the nose (its half-width)
    min_valid_fraction: float = 0.5    # fewer readings than this in the disc: a missing reading
    max_jump_mm: float = 25.0          # a height jump beyond this between frames is not the nose


@dataclass
class TipFix:
    u: float            # subpixel column of the tip
    v: float
    z_mm: float         # the tip's depth: the minimum of the fitted quadratic
    peak_mm: float      # how far it stands out of the 25 mm ring (smallest of 8), NaN when unknown


def _quadratic_min(z: np.ndarray, xx: np.ndarray, yy: np.ndarray, u0: float, v0: float,
                   r: float) -> tuple[float, float, float] | None:
    """Fit z = quadratic(u, v) to the valid pixels within r of (u0, v0); its minimum (u, v, z).

    None when the surface there is not a cap facing the camera (no minimum inside the disc)."""
    dx, dy = xx - u0, yy - v0
    m = (dx * dx + dy * dy <= r * r) & (z > 0)
    if m.sum() < 12:
        return None
    x, y, zz = dx[m] / r, dy[m] / r, z[m].astype(np.float64)
    a = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    c, *_ = np.linalg.lstsq(a, zz, rcond=None)
    hess = np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])
    if not (hess[0, 0] > 0 and np.linalg.det(hess) > 0):
        return None
    s = np.linalg.solve(hess, -c[1:3])
    if s @ s > 1.0:
        return None
    zmin = c[0] + c[1] * s[0] + c[2] * s[1] + c[3] * s[0] ** 2 + c[4] * s[0] * s[1] + c[5] * s[1] ** 2
    return u0 + s[0] * r, v0 + s[1] * r, float(zmin)


def locate_tip(depth_mm: np.ndarray, u0: float, v0: float, px_per_mm: float, cfg: NoseConfig,
               peak_radius_mm: float) -> TipFix | None:
    """Find the tip near (u0, v0): the nearest point of the smoothed surface within the search
    radius, refined to the minimum of a quadratic fitted to the raw depth around it."""
    H, W = depth_mm.shape
    r = max(3, int(np.ceil(cfg.search_radius_mm * px_per_mm)))
    ring = int(np.ceil(peak_radius_mm * px_per_mm)) + 2
    reach = max(r, ring) + 2
    iu, iv = int(round(u0)), int(round(v0))
    y0, y1 = max(0, iv - reach), min(H, iv + reach + 1)
    x0, x1 = max(0, iu - reach), min(W, iu + reach + 1)
    if y1 - y0 < 3 or x1 - x0 < 3:
        return None
    raw = depth_mm[y0:y1, x0:x1]
    z = raw.astype(np.float32)
    z[raw == 0] = np.nan
    zs = nan_box_mean(z, max(3, int(round(3.0 * px_per_mm)) | 1))  # ~3 mm against noise
    yy, xx = np.mgrid[y0:y1, x0:x1]
    inside = (yy - v0) ** 2 + (xx - u0) ** 2 <= r * r
    cand = np.where(inside & np.isfinite(zs), zs, np.inf)
    if not np.isfinite(cand).any():
        return None
    jy, jx = np.unravel_index(int(np.argmin(cand)), cand.shape)
    u, v = float(xx[jy, jx]), float(yy[jy, jx])
    rf = max(2.5, cfg.tip_fit_radius_mm * px_per_mm)
    q = None
    for _ in range(2):   # re-centred once: the fit is best balanced around its own minimum
        q2 = _quadratic_min(raw, xx, yy, u, v, rf)
        if q2 is None:
            break
        q = q2
        u, v = q[0], q[1]
    if q is None:
        return None
    peak, n = peak_check(zs, int(round(v)) - y0, int(round(u)) - x0, peak_radius_mm * px_per_mm)
    return TipFix(u, v, q[2], peak if n >= 5 else float("nan"))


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
    yy, xx = np.mgrid[y0:y1, x0:x1]
    disc = (yy - v) ** 2 + (xx - u) ** 2 <= r * r
    # The part of the disc outside the image counts as missing, not as absent.
    gy, gx = np.mgrid[iv - ri:iv + ri + 1, iu - ri:iu + ri + 1]
    n_total = int(((gy - v) ** 2 + (gx - u) ** 2 <= r * r).sum())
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
