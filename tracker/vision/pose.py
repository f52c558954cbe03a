"""Head pose by surface registration: robust point-to-plane ICP of the live face on a reference."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..recording import Intrinsics

# Kinect v1 disparity: focal length x baseline, px mm, and the disparity noise, px. Only used to
# judge a fit's residual against the noise a correct fit would show at that depth.
_FB_PX_MM = 580.0 * 75.0
_DISPARITY_SIGMA_PX = 0.09
# Depth comes in whole millimetres (uint16 mm).
_DEPTH_STEP_MM = 1.0


@dataclass(frozen=True)
class PoseConfig:
    """Limits of the registration. Distances mm, angles deg."""

    face_radius_mm: float = 110.0      # the face: surface within this of the nose tip ...
    face_depth_mm: float = 90.0        # ... and at most this far behind it along the view
    fine_points: int = 5000            # live face points of the fine iterations (of every pixel
                                       # of a far face, every 2nd of a near one)
    coarse_points: int = 1000          # ... and of the coarse ones (a share of those)
    max_iterations: int = 12           # coarse iterations at most (then the fine ones)
    fine_iterations: int = 1
    converged_mm: float = 0.005        # an update smaller than this (and the angle below): done
    converged_deg: float = 0.002
    outlier_mm: float = 8.0            # a residual beyond this is never the face (hand, hair)
    tukey_sigmas: float = 4.0          # Tukey's biweight cut-off, in robust sigmas
    min_cos: float = 0.3               # surfaces seen more edge-on than this are not used
    min_overlap: float = 0.6           # share of the reference face matched by inliers
    max_noise_ratio: float = 1.5       # residual sigma beyond this times a correct fit's: poor
    min_sigma_limit_mm: float = 0.3    # ... (never stricter than this)
    max_step_mm: float = 20.0          # a frame-to-frame move beyond this is not the head
    max_step_deg: float = 12.0
    start_deg: float = 9.0             # acquisition also starts from +-this about each axis
    lost_after_s: float = 1.0          # no good fit for this long: `lost`
    filter_jerk: float = 30.0          # the pose filter's head jerk, mm/s^3 and deg/s^3
                                       # (0: no filter, every pose is the frame's own fit)
    # A still head beside the moving one in the pose filter (`PoseFilter`), as in the tip
    # height's (`smoothing.SmoothingConfig`): a patient lying still, as one mostly is during
    # treatment, is averaged over many frames. Its value's noise per frame relative to the
    # measurement's (0: the moving model alone), the chance per frame that the head stays in
    # the model it is in, and the chance that it is still when the filter starts.
    filter_still_index: float = 0.005
    filter_stay_probability: float = 0.999
    filter_still_at_start: float = 0.1


# -- rigid motions -----------------------------------------------------------------------------

def rotation_rpy_deg(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (3, 3), right-handed, degrees."""
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rpy_deg(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) deg of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) of the rotation vector w (3,), rad."""
    a = float(np.linalg.norm(w))
    if a < 1e-12:
        return np.eye(3)
    k = w / a
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * (kx @ kx)


def rotation_angle_deg(r: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0))))


def rigid(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def inverse(m: np.ndarray) -> np.ndarray:
    r, t = m[:3, :3], m[:3, 3]
    return rigid(r.T, -r.T @ t)


def table_from_camera(table_plane: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) taking camera-frame vectors into the table frame of spec/messages.md:
    z the table's normal toward the camera, x the camera's X projected on the table, y = z x x."""
    z = np.asarray(table_plane[:3], dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


@dataclass(frozen=True)
class PoseValues:
    """The six numbers of spec/messages.md: tip displacement mm, rotation deg (table frame)."""

    tx_mm: float
    ty_mm: float
    tz_mm: float
    roll_deg: float
    pitch_deg: float
    yaw_deg: float

    def as_array(self) -> np.ndarray:
        return np.array([self.tx_mm, self.ty_mm, self.tz_mm, self.roll_deg, self.pitch_deg, self.yaw_deg])


def motion_to_table(motion_camera: np.ndarray, tip_camera_mm: np.ndarray,
                    table_plane: np.ndarray) -> PoseValues:
    """Express a rigid motion of the head in the camera frame (4, 4: reference head points ->
    live ones) as the spec's pose: the reference tip's displacement and the rotation
    Rz(yaw) Ry(pitch) Rx(roll) of the table frame about that tip."""
    c = table_from_camera(table_plane)
    r, t = motion_camera[:3, :3], motion_camera[:3, 3]
    tip = np.asarray(tip_camera_mm, dtype=np.float64)
    disp = c @ (r @ tip + t - tip)
    roll, pitch, yaw = rpy_deg(c @ r @ c.T)
    return PoseValues(float(disp[0]), float(disp[1]), float(disp[2]), roll, pitch, yaw)


def table_to_motion(values: PoseValues, tip_camera_mm: np.ndarray, table_plane: np.ndarray) -> np.ndarray:
    """The inverse of motion_to_table: the camera-frame motion (4, 4) of a pose."""
    c = table_from_camera(table_plane)
    r = c.T @ rotation_rpy_deg(values.roll_deg, values.pitch_deg, values.yaw_deg) @ c
    tip = np.asarray(tip_camera_mm, dtype=np.float64)
    disp = c.T @ np.array([values.tx_mm, values.ty_mm, values.tz_mm])
    return rigid(r, tip + disp - r @ tip)


# -- the reference surface ---------------------------------------------------------------------

def expected_sigma_mm(z_mm: float) -> float:
    """Kinect v1 depth noise (disparity noise and 1/8 px steps) at depth z_mm, mm."""
    step = z_mm * z_mm / _FB_PX_MM
    return math.hypot(_DISPARITY_SIGMA_PX * step, step / 8.0 / math.sqrt(12.0))


def face_mask(depth_mm: np.ndarray, k: Intrinsics, tip_camera_mm: np.ndarray,
              cfg: PoseConfig) -> np.ndarray:
    """Pixels (H, W) bool of the face around the tip: within `face_radius_mm` of it in 3D and
    at most `face_depth_mm` behind it along the optical axis (not the pillow, neck or chest)."""
    z = depth_mm.astype(np.float64)
    u = (np.arange(k.width) - k.cx) / k.fx
    v = (np.arange(k.height) - k.cy) / k.fy
    tx, ty, tz = (float(c) for c in tip_camera_mm)
    d2 = (u[None, :] * z - tx) ** 2 + (v[:, None] * z - ty) ** 2 + (z - tz) ** 2
    # Nothing of a face stands 30 mm before its nose tip (a hand would).
    return (z > 0) & (d2 <= cfg.face_radius_mm ** 2) & (z - tz <= cfg.face_depth_mm) & (z - tz >= -30.0)


class ReferenceSurface:
    """The reference face: depth (H, W) mm of the face pixels (NaN elsewhere), its normals,
    the nose tip (3,) camera mm, the intrinsics and table plane it was taken under."""

    def __init__(self, depth_mm: np.ndarray, k: Intrinsics, tip_camera_mm: np.ndarray,
                 table_plane: np.ndarray, noise_mm: float | None = None, n_frames: int = 1):
        z = np.asarray(depth_mm, dtype=np.float32).copy()
        z[~(z > 0)] = np.nan
        self.k = k
        self.depth_mm = z
        self.tip_camera_mm = np.asarray(tip_camera_mm, dtype=np.float64)
        self.table_plane = np.asarray(table_plane, dtype=np.float64)
        # One frame's depth noise on the face, mm (measured over the capture, else the Kinect
        # model's); a correct fit's residual sigma is that of a frame against the average,
        # plus the rounding to whole millimetres: a still head's frames share most of theirs
        # (a near face's noise is well under 1 mm), so the capture's frame-to-frame noise
        # misses it, but a frame at another pose rounds afresh against the average.
        self.n_frames = int(n_frames)
        self.noise_mm = float(noise_mm) if noise_mm else expected_sigma_mm(float(self.tip_camera_mm[2]))
        self.fit_sigma_mm = math.sqrt(self.noise_mm ** 2 * (1.0 + 1.0 / max(self.n_frames, 1))
                                      + _DEPTH_STEP_MM ** 2 / 12.0)
        self.model_sigma_mm = expected_sigma_mm(float(self.tip_camera_mm[2]))
        self.normals = _normals(z, k)
        # Bilinear gathers read one row of a (H*W, 4) table: the 2x2 block's depths from each
        # pixel, NaN where a corner is missing or the block straddles a depth edge.
        h, w = z.shape
        ok = np.isfinite(self.normals[..., 0])
        zn = np.where(ok, z, np.nan).astype(np.float32)
        zp = np.full((h + 1, w + 1), np.nan, np.float32)
        zp[:h, :w] = zn
        blocks = np.stack([zp[:h, :w], zp[:h, 1:], zp[1:, :w], zp[1:, 1:]], axis=-1).reshape(-1, 4)
        with np.errstate(invalid="ignore"):
            spread = blocks.max(axis=1) - blocks.min(axis=1)
            bad = ~(spread < 0.03 * blocks[:, 0])
        blocks[bad] = np.nan
        # The image border stays empty: points projected off the image are clipped onto it.
        edge = np.zeros((h, w), bool)
        edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = True
        blocks[edge.ravel()] = np.nan
        # ... and the block's normal (the mean of its corners', renormalised): one gather
        # per point reads both.
        npad = np.zeros((h + 1, w + 1, 3), np.float32)
        npad[:h, :w] = np.where(ok[..., None], self.normals, 0.0)
        nb = (npad[:h, :w] + npad[:h, 1:] + npad[1:, :w] + npad[1:, 1:]).reshape(-1, 3)
        with np.errstate(invalid="ignore", divide="ignore"):
            nb /= np.linalg.norm(nb, axis=1, keepdims=True)
        nb[~np.isfinite(nb).all(axis=1)] = 0.0
        table = np.zeros((h * w, 8), np.float32)
        table[:, :4] = blocks
        table[:, 4:7] = nb
        self._table = np.ascontiguousarray(table)
        self.n_face_px = int(ok.sum())
        self._kmat = np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy]], dtype=np.float32)

    def lookup(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For camera points q (N, 3) float32: the reference depth (N,) along each one's ray
        (NaN where there is none) and the reference normal (N, 3) there (its 2x2 block's)."""
        k = self.k
        qz = q[:, 2]
        # Points behind the camera (only a wild estimate puts them there) land off the image.
        uv = (q @ self._kmat.T) / np.maximum(qz, np.float32(1e-3))[:, None]
        # Outside the image: clipped onto the NaN border of the table.
        np.clip(uv[:, 0], 0.0, k.width - 1.001, out=uv[:, 0])
        np.clip(uv[:, 1], 0.0, k.height - 1.001, out=uv[:, 1])
        i0 = uv.astype(np.int32)
        f = uv - i0.astype(np.float32)
        b = self._table[i0[:, 1] * k.width + i0[:, 0]]
        fu, fv = f[:, 0], f[:, 1]
        top = b[:, 0] + fu * (b[:, 1] - b[:, 0])
        bot = b[:, 2] + fu * (b[:, 3] - b[:, 2])
        return top + fv * (bot - top), b[:, 4:7]


def _normals(z: np.ndarray, k: Intrinsics, r: int = 2) -> np.ndarray:
    """Unit normals (H, W, 3) float32 of a depth map (NaN = none), toward the camera; NaN at
    a depth edge. Central differences over +-r px of a lightly smoothed surface
    (one-sided where a neighbour is missing)."""
    valid = np.isfinite(z)
    zf = np.where(valid, z, 0).astype(np.float32)
    wsum = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), 1.2)
    with np.errstate(invalid="ignore", divide="ignore"):
        zs = cv2.GaussianBlur(zf, (0, 0), 1.2) / wsum
    zs[~valid] = np.nan
    h, w = z.shape
    u = ((np.arange(w) - k.cx) / k.fx).astype(np.float32)
    v = ((np.arange(h) - k.cy) / k.fy).astype(np.float32)
    p = np.stack([u[None, :] * zs, v[:, None] * zs, zs], axis=-1)
    du = np.full_like(p, np.nan)
    dv = np.full_like(p, np.nan)
    du[:, r:-r] = p[:, 2 * r:] - p[:, :-2 * r]
    dv[r:-r] = p[2 * r:] - p[:-2 * r]
    # At the face's rim (a neighbour missing on one side): one-sided differences, scaled to
    # the same span, so the rim's steep pixels, which say most about a sideways shift or a
    # turn, keep their normals and so meet the reference. (Rougher there: the smoothing leans
    # on the inner side. Unsmoothed differences, truer on a noise-free sphere, did worse on
    # the synthetic Kinect's noisy faces.)
    fwd_u = np.full_like(p, np.nan)
    bwd_u = np.full_like(p, np.nan)
    fwd_u[:, :-r] = 2.0 * (p[:, r:] - p[:, :-r])
    bwd_u[:, r:] = 2.0 * (p[:, r:] - p[:, :-r])
    fwd_v = np.full_like(p, np.nan)
    bwd_v = np.full_like(p, np.nan)
    fwd_v[:-r] = 2.0 * (p[r:] - p[:-r])
    bwd_v[r:] = 2.0 * (p[r:] - p[:-r])
    for d, f, b in ((du, fwd_u, bwd_u), (dv, fwd_v, bwd_v)):
        miss = ~np.isfinite(d[..., 2])
        d[miss] = f[miss]
        miss = ~np.isfinite(d[..., 2])
        d[miss] = b[miss]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    # Toward the camera: n . p < 0.
    flip = np.sum(n * p, axis=-1) > 0
    n[flip] *= -1
    # Steps across a depth edge make nonsense normals: more than 4 % of the depth over 2r px.
    edge = (np.abs(du[..., 2]) > 0.04 * zs) | (np.abs(dv[..., 2]) > 0.04 * zs)
    n[edge | ~valid] = np.nan
    return n.astype(np.float32)


# -- registration ------------------------------------------------------------------------------

@dataclass
class Fit:
    """One registration: `ref_from_live` (4, 4) maps live camera points onto the reference."""

    ref_from_live: np.ndarray
    rms_mm: float          # RMS of the inliers' point-to-plane residuals
    sigma_mm: float        # robust (MAD) sigma of all matched residuals
    overlap: float         # inliers, as a share of the reference face (same sampling)
    n_inliers: int
    iterations: int
    score: float = 0.0     # sum of robust weights: how much of the face agrees
    points_mm: np.ndarray | None = None     # (N, 3) the live points of the last iteration, camera
    residual_mm: np.ndarray | None = None   # (N,) their depth residuals, NaN where unmatched


@dataclass
class LivePoints:
    """Live face points (N, 3) camera mm, the pixel step they were sampled at, and the share of
    that sampling's points they are (1: all of them)."""

    points: np.ndarray
    step: int
    share: float = 1.0


def live_step(ref: "ReferenceSurface", cfg: PoseConfig) -> int:
    """The pixel step that leaves about `cfg.fine_points` of the face (the reference's count of
    face pixels tells how many there are at every pixel); `live_points` thins the rest."""
    return max(1, int(round(math.sqrt(ref.n_face_px / max(cfg.fine_points, 1)))))


def live_points(depth_mm: np.ndarray, k: Intrinsics, tip_uv: tuple[float, float], tip_z_mm: float,
                cfg: PoseConfig, step: int = 1, box_mm: float | None = None,
                tip_xyz_mm: np.ndarray | None = None, max_points: int | None = None) -> LivePoints:
    """Sample the live face around a tip pixel: a box of side 2.2 `face_radius_mm` (at the
    tip's depth), every `step`-th pixel, cut to the depths a face can have (and to the sphere
    a face fills around the tip `tip_xyz_mm` (3,) camera mm, when given); evenly thinned to
    `max_points` when there are more."""
    half_mm = box_mm if box_mm is not None else cfg.face_radius_mm * 1.1
    half = int(math.ceil(half_mm * k.fx / max(tip_z_mm, 300.0)))
    u0, v0 = int(round(tip_uv[0])), int(round(tip_uv[1]))
    x0, x1 = max(0, u0 - half), min(k.width, u0 + half + 1)
    y0, y1 = max(0, v0 - half), min(k.height, v0 + half + 1)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return LivePoints(np.zeros((0, 3)), 1)
    step = max(1, int(step))
    z = depth_mm[y0:y1:step, x0:x1:step]
    lo, hi = tip_z_mm - 60.0, tip_z_mm + cfg.face_depth_mm + 20.0
    keep = (z > lo) & (z < hi)
    zf = z.astype(np.float32)
    ux = ((np.arange(x0, x1, step) - k.cx) / k.fx).astype(np.float32)
    vy = ((np.arange(y0, y1, step) - k.cy) / k.fy).astype(np.float32)
    xs = zf * ux[None, :]
    ys = zf * vy[:, None]
    if tip_xyz_mm is not None:
        # Only what can be the face: within its radius of the tip (and a frame's move more).
        cx, cy, cz = (np.float32(c) for c in tip_xyz_mm)
        d2 = np.square(xs - cx)
        d2 += np.square(ys - cy)
        d2 += np.square(zf - cz)
        keep &= d2 <= np.float32((cfg.face_radius_mm + 15.0) ** 2)
    pts = np.empty((int(np.count_nonzero(keep)), 3), np.float32)
    pts[:, 0] = xs[keep]
    pts[:, 1] = ys[keep]
    pts[:, 2] = zf[keep]
    n = pts.shape[0]
    if max_points is not None and n > 1.1 * max_points:
        # Spatially correlated noise: every pixel of a far face gives little more than a good
        # share of them (evenly spread), at a cost that grows with the count.
        return LivePoints(pts[np.linspace(0, n - 1, max_points).astype(np.intp)], step, max_points / n)
    return LivePoints(pts, step)


def _gn_step(ref: ReferenceSurface, p: np.ndarray, r: np.ndarray, t: np.ndarray, it: int,
             cfg: PoseConfig, zsig: float, j: np.ndarray):
    """One robust Gauss-Newton step from (r, t): returns the rotation vector and translation
    of the update (6,), the residuals (N,) mm, the weights (N,) and the robust sigma, or None
    when too few points meet the reference."""
    q = p @ r.T.astype(np.float32) + t.astype(np.float32)
    zr, nrm = ref.lookup(q)
    # The reference point on q's own ray is (zr / qz) q: the residual is the depth difference
    # along the ray, where the Kinect's noise lies, linearised through the point-to-plane
    # distance n . (q - (zr / qz) q) = -c (qz - zr), c = |n . q| / qz. Steep surfaces (nose
    # sides, cheeks) thus keep the lateral information that plain point-to-plane weights
    # down by c^2.
    qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
    nx, ny, nz = nrm[:, 0], nrm[:, 1], nrm[:, 2]
    cos = np.abs(nx * qx + ny * qy + nz * qz) / qz
    valid = np.isfinite(zr) & (cos >= cfg.min_cos)
    n_valid = int(np.count_nonzero(valid))
    if n_valid < 30:
        return None
    d = qz - zr
    d[~valid] = 0.0
    ad = np.abs(d)
    ad[~valid] = np.inf
    med = float(np.partition(ad, n_valid // 2)[n_valid // 2])
    sigma = max(1.4826 * med, 0.25 * zsig)
    # Graduated: wide at first so that a start off the optimum is pulled back by the whole
    # face, not locked in by the points that happen to agree with it; then Tukey's.
    c = min(max(cfg.tukey_sigmas * sigma, cfg.outlier_mm / 2 ** (it - 1)), cfg.outlier_mm)
    w = 1.0 - (d * np.float32(1.0 / c)) ** 2
    np.maximum(w, 0.0, out=w)
    w *= w
    w[~valid] = 0.0
    # d(qz - zr) / d(pose) = -(point-to-plane Jacobian) / c.
    sc = np.where(valid, -1.0 / np.maximum(cos, cfg.min_cos), 0.0).astype(np.float32)
    j[:, 0] = (qy * nz - qz * ny) * sc
    j[:, 1] = (qz * nx - qx * nz) * sc
    j[:, 2] = (qx * ny - qy * nx) * sc
    j[:, 3], j[:, 4], j[:, 5] = nx * sc, ny * sc, nz * sc
    jw = j * w[:, None]
    h = (jw.T @ j).astype(np.float64)
    g = (jw.T @ d).astype(np.float64)
    try:
        delta = -np.linalg.solve(h + 1e-6 * np.eye(6), g)
    except np.linalg.LinAlgError:
        return None
    return delta, d, w, sigma, valid


def register(ref: ReferenceSurface, live: LivePoints, ref_from_live: np.ndarray, cfg: PoseConfig,
             max_iterations: int | None = None, subsample: int = 1) -> Fit:
    """Robust Gauss-Newton from `ref_from_live` (4, 4), with projective data association:
    each live point, moved by the current estimate, is projected into the reference depth
    image and compared with the surface there, along its ray and normal. O(N) numpy, no
    search tree. Tukey weights drop hands, hair and a moving mouth.

    Coarse to fine: iterations on about `cfg.coarse_points` of the points until they settle,
    then at most `cfg.fine_iterations` on all of them (`subsample` thins both)."""
    p_all = np.ascontiguousarray(live.points[::subsample], dtype=np.float32)
    r = ref_from_live[:3, :3].copy()
    t = ref_from_live[:3, 3].copy()
    n_iter = max_iterations or cfg.max_iterations
    conv_rad = math.radians(cfg.converged_deg)
    zsig = ref.model_sigma_mm
    c_sub = max(1, int(math.ceil(p_all.shape[0] / max(cfg.coarse_points, 30))))
    stages = [(p_all, n_iter, 1.0)]
    if c_sub > 1 and cfg.fine_iterations > 0:
        # The coarse points settle to 20 times the fine tolerance (0.1 mm, 0.04 deg): closer
        # is their own noise, which the fine iteration on all the points then removes.
        stages = [(p_all[::c_sub], n_iter, 20.0), (p_all, cfg.fine_iterations, 1.0)]
    it = 0
    d = w = np.zeros(0, np.float32)
    valid = np.zeros(0, bool)
    sigma = float("nan")
    p = p_all
    for p, stage_iterations, loose in stages:
        j = np.empty((p.shape[0], 6), np.float32)
        for _ in range(stage_iterations):
            it += 1
            step = _gn_step(ref, p, r, t, it, cfg, zsig, j)
            if step is None:
                return Fit(rigid(r, t), float("inf"), float("inf"), 0.0, 0, it)
            delta, d, w, sigma, valid = step
            dr = exp_so3(delta[:3])
            r = dr @ r
            t = dr @ t + delta[3:]
            if (np.linalg.norm(delta[:3]) < loose * conv_rad
                    and np.linalg.norm(delta[3:]) < loose * cfg.converged_mm):
                break
    inl = w > 0
    n_in = int(np.count_nonzero(inl))
    sw = float(w.sum())
    rms = float(np.sqrt(float(np.dot(w, d * d)) / max(sw, 1e-9))) if n_in else float("inf")
    per_px = float(live.step ** 2 * subsample) / live.share
    overlap = min(1.0, n_in * per_px / max(ref.n_face_px, 1))
    return Fit(rigid(r, t), rms, sigma, float(overlap), n_in, it, sw * per_px,
               p, np.where(valid, d, np.nan))


# -- the pose filter ---------------------------------------------------------------------------

class PoseFilter:
    """A constant-acceleration Kalman filter per axis of the six pose values (position,
    velocity and acceleration; the head's jerk, `jerk` per axis, is the process noise), whose
    gain follows each axis's own measurement noise, estimated online from second differences
    of the raw poses (smooth motion leaves them to the noise). A quiet axis (the height) is
    barely smoothed, a noisy one (lateral, at a far camera) more. Modelling the acceleration,
    not only the velocity, lets a smoothly moving head be followed without lag under heavier
    smoothing. An innovation beyond 5 noise sigmas is a real move: that axis jumps to the
    measurement at once.

    With `still_index` > 0 each axis also has a still model, a constant with a little process
    noise, and the two are mixed by their evidence (an interacting multiple-model filter, the
    same mixing as the tip height's `smoothing.StillOrMovingChannel`, here over the six axes at
    once): a still head is averaged over many frames, while a moving one is followed by the
    moving model alone. The moving model alone cannot average a still head long: its jerk must
    stay free for a head that moves (a still head's sigma x0.55-0.65 of the raw fits', with
    the still model about x0.2)."""

    GATE_SIGMAS = 5.0
    MAX_GAP_S = 0.2
    # The spread, per axis and second, of a (re)started axis's velocity and acceleration:
    # wide, so that the first frames after a start follow the measurements.
    START_SPEED = 30.0
    START_ACCEL = 300.0
    FRAME_S = 1.0 / 30.0   # the still model's process noise is per frame of this length

    def __init__(self, jerk: float, still_index: float = 0.0,
                 stay_probability: float = PoseConfig.filter_stay_probability,
                 still_at_start: float = PoseConfig.filter_still_at_start):
        if still_index < 0 or not 0.0 < stay_probability < 1.0 or not 0.0 < still_at_start < 1.0:
            raise ValueError("the still model needs still_index >= 0 and chances strictly "
                             "between 0 and 1")
        self.jerk = float(jerk)
        self.still_index = float(still_index)
        self.stay = float(stay_probability)
        self.still_at_start = float(still_at_start)
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None       # (3, 6): position, velocity, acceleration
        self._p: np.ndarray | None = None       # (6, 3, 3) their covariance per axis
        self._xs: np.ndarray | None = None      # (6,) the still model's value, its variance ...
        self._ps: np.ndarray | None = None
        self._mu: np.ndarray | None = None      # ... and the chance that the axis is still
        self._t: float | None = None
        self._raw: list[np.ndarray] = []
        self._abs_d2: np.ndarray | None = None
        self._n_d2 = 0

    def _restart(self, z: np.ndarray, var: np.ndarray, axes: np.ndarray) -> None:
        self._x[:, axes] = 0.0
        self._x[0, axes] = z[axes]
        self._p[axes] = 0.0
        self._p[axes, 0, 0] = var[axes]
        self._p[axes, 1, 1] = self.START_SPEED ** 2
        self._p[axes, 2, 2] = self.START_ACCEL ** 2
        self._xs[axes] = z[axes]
        self._ps[axes] = var[axes]
        self._mu[axes] = self.still_at_start

    def _mix(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Each model's start for this frame from the two models' states, weighted by the
        chance that the axis came from each (the still model has no velocity or
        acceleration): the moving state (3, 6) and covariance (6, 3, 3), the still value and
        variance (6,), and the chance (6,) that the axis is still before this frame."""
        stay = self.stay
        mu_s = self._mu
        c_s = stay * mu_s + (1.0 - stay) * (1.0 - mu_s)
        x, p, xs, ps = self._x, self._p, self._xs, self._ps
        e0 = x[0] - xs
        w = stay * mu_s / c_s                          # into the still model: from the still one
        xs0 = xs + (1.0 - w) * e0
        ps0 = w * ps + (1.0 - w) * p[:, 0, 0] + w * (1.0 - w) * e0 * e0
        w = (1.0 - stay) * mu_s / (1.0 - c_s)          # into the moving one: from the still one
        v = 1.0 - w
        e = np.stack((e0, x[1], x[2]))                 # the moving state less the still one
        pm = v[:, None, None] * p + (v * w)[:, None, None] * (e.T[:, :, None] * e.T[:, None, :])
        pm[:, 0, 0] += w * ps
        xm = np.stack((x[0] - w * e0, v * x[1], v * x[2]))
        return xm, pm, xs0, ps0, c_s

    def update(self, z: np.ndarray, t_s: float) -> np.ndarray:
        """The filtered pose (6,) after the raw measurement z (6,) at t_s."""
        z = np.asarray(z, dtype=np.float64)
        if self._t is None or not 0 < t_s - self._t <= self.MAX_GAP_S:
            self.reset()
            self._t = t_s
            self._raw = [z]
            return z.copy()
        dt = t_s - self._t
        self._t = t_s
        self._raw = (self._raw + [z])[-3:]
        if len(self._raw) == 3:
            d2 = np.abs(self._raw[2] - 2.0 * self._raw[1] + self._raw[0])
            self._n_d2 = min(self._n_d2 + 1, 60)
            self._abs_d2 = d2 if self._abs_d2 is None else self._abs_d2 + (d2 - self._abs_d2) / self._n_d2
        if self._abs_d2 is None or self._n_d2 < 5:
            return z.copy()   # not yet a noise estimate: pass through
        # Mean |second difference| of white noise sigma s is sqrt(6) s sqrt(2 / pi).
        sv = np.maximum(self._abs_d2 / (math.sqrt(6.0) * math.sqrt(2.0 / math.pi)), 1e-3)
        var = sv * sv
        if self._x is None:
            self._x, self._p = np.zeros((3, 6)), np.zeros((6, 3, 3))
            self._xs, self._ps, self._mu = np.zeros(6), np.zeros(6), np.zeros(6)
            self._restart(z, var, np.ones(6, bool))
            return z.copy()
        still = self.still_index > 0
        if still:
            x, p, xs, ps, c_s = self._mix()
        else:
            x, p = self._x, self._p
        f = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        g = np.array([dt ** 3 / 6.0, 0.5 * dt * dt, dt])
        x = f @ x
        p = f @ p @ f.T + (self.jerk ** 2) * np.outer(g, g)
        inn = z - x[0]
        s = p[:, 0, 0] + var
        gain = p[:, :, 0] / s[:, None]            # (6, 3)
        self._x = x + (gain * inn[:, None]).T
        self._p = p - gain[:, :, None] * p[:, 0, None, :]
        out = self._x[0].copy()
        if still:
            ps = ps + self.still_index ** 2 * var * (dt / self.FRAME_S)
            inn_s = z - xs
            s_s = ps + var
            k_s = ps / s_s
            self._xs = xs + k_s * inn_s
            self._ps = ps * (1.0 - k_s)
            # The models' chances, by how likely each made this frame's value (never quite
            # certain: either model can take over again).
            l_s = c_s * np.exp(-0.5 * inn_s * inn_s / s_s) / np.sqrt(s_s)
            l_m = (1.0 - c_s) * np.exp(-0.5 * inn * inn / s) / np.sqrt(s)
            total = l_s + l_m
            mu = np.divide(l_s, total, out=np.full(6, 0.5), where=total > 0.0)
            self._mu = np.clip(mu, 1e-6, 1.0 - 1e-6)
            out = self._mu * self._xs + (1.0 - self._mu) * out
        # Judged against the innovation's own spread (the prediction's and the noise's): just
        # after a (re)start the prediction is loose, and a merely noisy frame is no move.
        jump = np.abs(inn) > self.GATE_SIGMAS * np.sqrt(s)
        if np.any(jump):
            self._restart(z, var, jump)
            out[jump] = z[jump]
        return out


# -- the pose tracker --------------------------------------------------------------------------

@dataclass
class PoseResult:
    """One frame's pose: status `ok` / `held` / `lost`, the values (None when lost), the fit."""

    status: str
    values: PoseValues | None
    rms_mm: float | None
    fit: Fit | None = None
    reason: str = ""                 # why a fit was refused ("" when ok)
    camera_from_ref_motion: np.ndarray | None = None   # (4, 4) reference head -> live head
    raw: PoseValues | None = None    # this frame's own fit, before the pose filter


class PoseTracker:
    """Frames -> poses against a reference: tracked from the last pose, re-acquired from the
    nose tip with a few rotated starts; a poor or implausible fit is not `ok` (held, then lost)."""

    def __init__(self, reference: ReferenceSurface, config: PoseConfig | None = None):
        self.ref = reference
        self.cfg = config or PoseConfig()
        self._last: np.ndarray | None = None      # ref_from_live of the last ok fit
        self._last_ok_t: float | None = None
        self._held: PoseResult | None = None
        self.counts = {"ok": 0, "held": 0, "lost": 0, "acquisitions": 0}
        self.last_fit: Fit | None = None
        self.last_live: LivePoints | None = None
        c = self.cfg
        self.filter = PoseFilter(c.filter_jerk, c.filter_still_index, c.filter_stay_probability,
                                 c.filter_still_at_start) if c.filter_jerk > 0 else None

    def reset(self, reference: ReferenceSurface) -> None:
        """A new reference: forget the track."""
        self.ref = reference
        self._last = None
        self._last_ok_t = None
        self._held = None
        if self.filter is not None:
            self.filter.reset()

    def _sigma_limit(self) -> float:
        return max(self.cfg.min_sigma_limit_mm, self.cfg.max_noise_ratio * self.ref.fit_sigma_mm)

    def _judge(self, fit: Fit, start: np.ndarray | None) -> str:
        """Why `fit` is not a pose ("" when it is)."""
        cfg = self.cfg
        if fit.overlap < cfg.min_overlap:
            return f"overlap {fit.overlap:.2f} < {cfg.min_overlap}"
        limit = self._sigma_limit()
        if not fit.sigma_mm <= limit:
            return f"residual sigma {fit.sigma_mm:.2f} mm > {limit:.2f} mm"
        if not fit.rms_mm <= limit:
            return f"inlier rms {fit.rms_mm:.2f} mm > {limit:.2f} mm"
        if start is not None:
            step = fit.ref_from_live @ inverse(start)
            if (rotation_angle_deg(step[:3, :3]) > cfg.max_step_deg
                    or np.linalg.norm(step[:3, :3] @ self.ref.tip_camera_mm + step[:3, 3]
                                      - self.ref.tip_camera_mm) > cfg.max_step_mm):
                return "implausible jump from the last pose"
        return ""

    def _starts(self, live_tip: np.ndarray | None) -> list[np.ndarray]:
        """Acquisition starts: the tip on the reference tip, unrotated and turned +-start_deg
        about each table axis (about the tip)."""
        tip = self.ref.tip_camera_mm
        base = np.eye(4)
        if live_tip is not None:
            base = rigid(np.eye(3), tip - live_tip)
        out = [base]
        c = table_from_camera(self.ref.table_plane)
        for axis in range(3):
            for sgn in (-1.0, 1.0):
                wv = np.zeros(3)
                wv[axis] = sgn * math.radians(self.cfg.start_deg)
                rc = c.T @ exp_so3(wv) @ c
                turn = rigid(rc, tip - rc @ tip)
                out.append(turn @ base)
        return out

    def _project(self, p: np.ndarray) -> tuple[float, float] | None:
        k = self.ref.k
        if not p[2] > 0:
            return None
        return (k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy)

    def _seed(self, depth_mm: np.ndarray, uv: tuple[float, float] | None):
        """(pixel, camera point (3,) mm) of the surface at pixel uv, or None (off the image or
        no reading there)."""
        if uv is None:
            return None
        k = self.ref.k
        if not (0 <= uv[0] < k.width and 0 <= uv[1] < k.height):
            return None
        p = surface_point(depth_mm, k, uv[0], uv[1])
        return None if p is None else (uv, p)

    def _live(self, depth_mm: np.ndarray, seed) -> LivePoints | None:
        live = live_points(depth_mm, self.ref.k, seed[0], float(seed[1][2]), self.cfg,
                           live_step(self.ref, self.cfg), tip_xyz_mm=seed[1],
                           max_points=self.cfg.fine_points)
        self.last_live = live
        return live if live.points.shape[0] >= 50 else None

    def _acquire(self, live: LivePoints, live_tip: np.ndarray | None) -> Fit:
        """Coarse fits from every start on a quarter of the points, the best refined fully."""
        self.counts["acquisitions"] += 1
        starts = self._starts(live_tip)
        if self._last is not None:
            starts.insert(0, self._last)
        coarse = [register(self.ref, live, s, self.cfg, max_iterations=8, subsample=4) for s in starts]
        best = max(coarse, key=lambda f: f.score if np.isfinite(f.rms_mm) else -1.0)
        return register(self.ref, live, best.ref_from_live, self.cfg)

    def process(self, depth_mm: np.ndarray, t_s: float, tip_uv: tuple[float, float] | None) -> PoseResult:
        """One frame (H, W) uint16 mm at t_s; `tip_uv` is the perception core's nose tip pixel
        (None: predicted from the last pose)."""
        cfg = self.cfg
        tracking = self._last is not None and self._last_ok_t is not None
        perceived = self._seed(depth_mm, tip_uv)
        predicted = None
        if self._last is not None:
            m = inverse(self._last)
            # Where the track puts the tip, whether or not the camera reads it (a nose nearer
            # than the Kinect's 400 mm, a hole at the tip).
            tip = m[:3, :3] @ self.ref.tip_camera_mm + m[:3, 3]
            uv = self._project(tip)
            if uv is not None and 0 <= uv[0] < self.ref.k.width and 0 <= uv[1] < self.ref.k.height:
                predicted = (uv, tip)
        fit, reason = None, "no face"
        if tracking and (perceived or predicted):
            live = self._live(depth_mm, perceived or predicted)
            if live is not None:
                fit = register(self.ref, live, self._last, cfg)
                reason = self._judge(fit, self._last)
        if fit is None or reason:
            # (Re-)acquire around the perceived tip, else where the track predicts it; with no
            # track, also where the reference's tip was (a detector that missed the nose, or
            # picked something else, must not lose a head that is where it was set up).
            seeds = [sd for sd in (perceived, predicted if tracking else None) if sd is not None][:1]
            if not tracking:
                at_ref = (self._project(self.ref.tip_camera_mm), self.ref.tip_camera_mm.copy())
                if not seeds or np.linalg.norm(seeds[0][1] - self.ref.tip_camera_mm) > 30.0:
                    seeds.append(at_ref)
            best = None
            for seed in seeds:
                live = self._live(depth_mm, seed)
                if live is None:
                    continue
                f = self._acquire(live, seed[1])
                r = self._judge(f, self._last if tracking else None)
                if not r:
                    best = (f, r)
                    break
                if best is None or f.score > best[0].score:
                    best = (f, r)
            if best is not None:
                fit, reason = best
        self.last_fit = fit
        if fit is not None and not reason:
            self._last = fit.ref_from_live
            self._last_ok_t = t_s
            motion = inverse(fit.ref_from_live)
            values = motion_to_table(motion, self.ref.tip_camera_mm, self.ref.table_plane)
            raw = values
            if self.filter is not None:
                values = PoseValues(*(float(v) for v in self.filter.update(values.as_array(), t_s)))
            res = PoseResult("ok", values, fit.rms_mm, fit, "", motion, raw)
            self._held = res
            self.counts["ok"] += 1
            return res
        if self._held is not None and self._last_ok_t is not None and t_s - self._last_ok_t <= cfg.lost_after_s:
            self.counts["held"] += 1
            return PoseResult("held", self._held.values, self._held.rms_mm, fit, reason,
                              self._held.camera_from_ref_motion)
        # Lost: the next fit starts afresh from the tip, wherever the head is now.
        if self.filter is not None:
            self.filter.reset()
        self._last_ok_t = None
        self._held = None
        self._last = None
        self.counts["lost"] += 1
        return PoseResult("lost", None, None, fit, reason)


def average_surface(depth_frames: list[np.ndarray], k: Intrinsics, tips_uv: list[tuple[float, float]],
                    table_plane: np.ndarray, cfg: PoseConfig | None = None,
                    min_valid_share: float = 0.5) -> ReferenceSurface:
    """The reference from a still head: per pixel, the mean of the frames' readings (where at
    least `min_valid_share` of them read), cut to the face around the mean tip pixel.

    `depth_frames` (H, W) uint16 mm and `tips_uv` (the perception core's tip per frame) pair up.
    """
    cfg = cfg or PoseConfig()
    if not depth_frames:
        raise ValueError("no frames to average")
    s = np.zeros(depth_frames[0].shape, np.float64)
    n = np.zeros(depth_frames[0].shape, np.int32)
    for d in depth_frames:
        valid = d > 0
        s += np.where(valid, d, 0)
        n += valid
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n >= max(1, math.ceil(min_valid_share * len(depth_frames))), s / n, 0.0)
    tips = [tp for tp in tips_uv if tp is not None]
    if not tips:
        raise ValueError("no nose tip was found in the frames")
    u, v = np.mean(np.asarray(tips, dtype=np.float64), axis=0)
    tip = surface_point(mean, k, float(u), float(v))
    if tip is None:
        raise ValueError("no surface at the nose tip")
    mask = face_mask(mean, k, tip, cfg)
    noise = None
    if len(depth_frames) >= 3:
        # A frame's noise from its spread about the mean (robust: MAD), corrected for the
        # mean's own share of it.
        devs = [1.4826 * float(np.median(np.abs(d[mask & (d > 0)] - mean[mask & (d > 0)])))
                for d in depth_frames]
        noise = float(np.median(devs)) * math.sqrt(len(depth_frames) / (len(depth_frames) - 1))
    return ReferenceSurface(np.where(mask, mean, 0.0).astype(np.float32), k, tip, table_plane,
                            noise, len(depth_frames))


def surface_point(depth_mm: np.ndarray, k: Intrinsics, u: float, v: float, r: int = 2) -> np.ndarray | None:
    """The camera point (3,) mm at pixel (u, v): the median depth of the (2r+1)^2 pixels there."""
    iu, iv = int(round(u)), int(round(v))
    patch = depth_mm[max(0, iv - r):iv + r + 1, max(0, iu - r):iu + r + 1]
    vals = patch[patch > 0]
    if vals.size == 0:
        return None
    z = float(np.median(vals))
    return np.array([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z])
