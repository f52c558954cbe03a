"""Face finding in depth: candidate tips that stand out toward the camera, verified by the face.

Pure functions on arrays. Heights come from `HeightField`: for every pixel, height above
the table = Z * g(u, v) + d, so a tilted camera and a straight-down one share one path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..recording import Intrinsics
from .template import FaceFit, VerifyConfig, verify_faces

# Eight unit directions for the ring tests.
_DIRS = np.array([(np.cos(a), np.sin(a)) for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
# The ring plane's basis products per direction (8, 6): 1, cx, cy, cx^2, cx cy, cy^2.
_RING_BASIS = np.column_stack([np.ones(8), _DIRS[:, 0], _DIRS[:, 1], _DIRS[:, 0] ** 2,
                               _DIRS[:, 0] * _DIRS[:, 1], _DIRS[:, 1] ** 2])


@dataclass(frozen=True)
class FaceConfig:
    """Shape limits of a face, mm. Defaults fit adult faces, supine or seated."""

    peak_radius_mm: float = 25.0       # ring on which the nose tip stands out toward the camera
    # A nose stands at least this much out of that ring. A 12 mm nose (the smallest)
    # pitched -9 deg and rolled -12 deg at 860 mm stood out 7.8 mm on one frame of fresh
    # starts and 11.4 on the next; at 7 mm instead of 8 the no-face and covered kinds still
    # find no face (0 of 48 fresh starts each) and the face fits refuse the bumps let in.
    min_peak_mm: float = 7.0
    min_ring_known: int = 6            # of 8 ring samples; unknown ones are no evidence
    max_ring_drop_mm: float = 60.0     # a ring sample further behind is off the face (falls away)
    min_depth_mm: float = 350.0        # a Kinect v1 sees 0.4-3.5 m
    max_depth_mm: float = 3500.0
    max_candidates: int = 6            # the strongest few are verified by the face fit
    max_alternates: int = 3            # ... and of each, its strongest suppressed neighbours,
    max_alternate_fits: int = 4        # ... of which this many are fitted when no face is found
    min_over_quadric: float = -0.3     # a new face explains about as much as a smooth blob, or more
    # ... and one found by the wide pass (below), its score plus that (`_new_face_fits`).
    min_wide_evidence: float = 0.95
    depth_noise_at_1m_mm: float = 1.6  # Kinect v1: one depth reading's sigma at 1 m (grows as Z^2)
    noise_sigmas: float = 3.0          # a nose stands out of its ring by this many of them
    head_radius_mm: float = 90.0       # half the face box shown in the view, and a face's reach
    max_ahead_mm: float = 5.0          # no candidate of the same face stands further forward
    # ... beyond this much more per mm between the two along the face (sin 8 deg): the forward
    # direction is the fitted template's, which lies up to ~10 deg from the face's own
    # (pitch and yaw in 15 deg steps, roll in 30). A head pitched up 23 deg and yawed 22
    # had its own tip refused for a point 78 mm away "8.4 mm ahead"; the chins, lips and
    # brows refused over 920 fresh-start frames stood 0.33-0.86 mm ahead per mm away, or
    # were refused by their nose's stronger peak as well.
    ahead_per_mm: float = 0.139
    # A new face is refused when, of `embed_samples` points at `embed_radius_mm` around its
    # tip (past a head's sides), at least `max_embedded` are known and within
    # `embed_near_mm` of the tip's depth: it would lie in a surface as wide as a torso. A
    # head's sides fall away, or are unseen (unknown is no evidence either way). The chest
    # below a seated head with a hand over its face fitted a face turned sideways (score
    # 0.64, quadric share 0.43) and was followed, 93 mm off; its candidates had 8-13 such
    # points, the true tips of 200 fresh-start frames 0-6 (0-2 on 94 %).
    embed_radius_mm: float = 100.0
    embed_near_mm: float = 30.0
    embed_samples: int = 16
    max_embedded: int = 8
    coarse_step: int = 2               # detection runs on every 2nd pixel
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    # When no candidate is clearly a face (`VerifyConfig.good_score`) at the templates' size
    # in 30 deg roll steps, the candidates are fitted again at three sizes in 15 deg steps:
    # head breadths differ (130-165 mm against the templates' 145-150) and a face's features
    # lie 20-45 mm behind its tip.
    wide: VerifyConfig = field(default_factory=lambda: VerifyConfig(roll_step_deg=15.0,
                                                                    sizes=(0.9, 1.1)))
    # ... at the rolls of the first pass's best coarse fits, their upside-down twins and a
    # step either side of each: a head pitched up fits one pitched down rolled 180 deg, and
    # two faces of the fresh-start benchmark that the first pass missed ranked their twin's
    # rolls first and their own roll's neighbours 3rd and 4th, ...
    wide_rolls: int = 2
    # ... and only at candidates whose first fit explains this much beyond a plane: the true tips that
    # only the wide pass found explained 0.54-0.9 at the first (one, 0.17, of 79); of a hand
    # alone's, a fist's and a bare pillow's candidates 0-20 % reach 0.5.
    wide_from: float = 0.5
    # ... and, when that found no face either, at the candidates explained from this much.
    wide_last_from: float = 0.1


@dataclass(frozen=True)
class Roi:
    """A pixel box `x, y, w, h` (the paper's hand-set ROI)."""

    x: int
    y: int
    w: int
    h: int

    @classmethod
    def parse(cls, text: str, width: int | None = None, height: int | None = None) -> "Roi":
        from ..errors import InputError
        try:
            x, y, w, h = (int(p) for p in text.split(","))
        except ValueError:
            raise InputError(f"--roi {text!r}: expected x,y,w,h in pixels, e.g. 220,140,200,200") from None
        if w <= 0 or h <= 0 or x < 0 or y < 0:
            raise InputError(f"--roi {text!r}: x, y must be >= 0 and w, h > 0")
        roi = cls(x, y, w, h)
        if width is not None and height is not None and (x + w > width or y + h > height):
            raise InputError(f"--roi {text!r} reaches outside the {width}x{height} image")
        return roi

    def slices(self) -> tuple[slice, slice]:
        return slice(self.y, self.y + self.h), slice(self.x, self.x + self.w)


class HeightField:
    """Per-pixel factors turning depth into height above the table: `h = Z * g + d`."""

    def __init__(self, k: Intrinsics, table_plane: np.ndarray):
        a, b, c, d = (float(v) for v in table_plane)
        u = (np.arange(k.width, dtype=np.float64) - k.cx) / k.fx
        v = (np.arange(k.height, dtype=np.float64) - k.cy) / k.fy
        self.g = (a * u[None, :] + b * v[:, None] + c).astype(np.float32)
        self.d = np.float32(d)
        self.normal = (a, b, c)   # the table's unit normal toward the camera, camera frame
        self.k = k

    def heights(self, depth_mm: np.ndarray, rows: slice, cols: slice, step: int = 1) -> np.ndarray:
        """Heights above the table of a crop, float32 mm, NaN where there is no reading."""
        z = depth_mm[rows, cols][::step, ::step].astype(np.float32)
        h = z * self.g[rows, cols][::step, ::step] + self.d
        h[z == 0] = np.nan
        return h


def nan_box_mean(a: np.ndarray, size: int) -> np.ndarray:
    """Mean of the valid values in a size x size box around each pixel (NaN: none valid)."""
    valid = np.isfinite(a)
    filled = np.where(valid, a, 0).astype(np.float32, copy=False)
    s = cv2.boxFilter(filled, -1, (size, size), normalize=False, borderType=cv2.BORDER_CONSTANT)
    # The counts summed as integers straight from the mask (the same whole numbers).
    n = cv2.boxFilter(valid.view(np.uint8), cv2.CV_32F, (size, size), normalize=False,
                      borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = s / n
    out[n < 0.5] = np.nan
    return out


def depth_map(depth_mm: np.ndarray, rows: slice, cols: slice, step: int, box: int = 3) -> np.ndarray:
    """Depth of a crop every `step` pixels, float32 mm, smoothed over `box` samples; NaN unknown."""
    z = depth_mm[rows, cols][::step, ::step].astype(np.float32)
    z[z == 0] = np.nan
    return nan_box_mean(z, box) if box > 1 else z


@dataclass
class Candidate:
    u: float            # full-resolution pixel column of the candidate tip
    v: float
    z_mm: float         # its (smoothed) depth
    peak_mm: float      # how far it stands out toward the camera of its ring (`ring_peak`)
    n_known: int        # ring samples that were known (unknown ones are no evidence)
    fit: FaceFit | None = None   # the face-template fit, when verified
    # Weaker points that stand out as well, within this one's nose length (suppressed by it),
    # strongest first: tried in its place when its face fit is refused (`detect_faces`).
    alternates: list["Candidate"] = field(default_factory=list)

    @property
    def face_score(self) -> float:
        return float("nan") if self.fit is None else self.fit.score


def ring_peak(drops: np.ndarray) -> np.ndarray:
    """How far a point stands out of its ring: the third smallest of the known drops (..., 8).

    A nose tip stands out in every direction of a face seen from the front; with the head
    pitched or turned by 30 deg, the direction toward the chin (or the far cheek) drops
    little, so two directions are let off. Unknown samples are never counted as drops.
    """
    d = np.where(np.isfinite(drops), drops, np.inf)
    third = np.partition(d, 2, axis=-1)[..., 2]
    return np.where(np.isfinite(third), third, np.nan)


def detrend_ring(drops: np.ndarray, max_drop_mm: float = 60.0) -> np.ndarray:
    """Ring drops (..., 8) less the tilt of the plane through the known ones.

    A face turned or pitched toward the camera tilts its surroundings: the chin side comes
    nearer, the forehead side goes away. Protrusion is measured from the plane that the ring
    itself lies on, so that a nose stands out along the face's own normal, not the camera's.
    A sample more than `max_drop_mm` behind (past a turned face's outline, the pillow) is
    known to fall away but does not tilt the plane. NaN (no reading) stays unknown.
    """
    w = np.isfinite(drops) & (drops <= max_drop_mm)
    d = np.where(w, drops, 0.0)
    cx, cy = _DIRS[:, 0], _DIRS[:, 1]
    # The plane's normal equations (3 x 3, ridge 1e-6) as matrix products over the 8
    # directions, solved by Cramer's rule on whole arrays (a batched np.linalg.solve and
    # nine elementwise sums cost 2/3 of a search's candidates on a frame of 2000 local
    # minima): only the tilt (p1, p2) is needed.
    g = w.astype(np.float64) @ _RING_BASIS                 # (..., 6): 1, cx, cy, cx^2, cx cy, cy^2
    h = d @ _RING_BASIS[:, :3]                             # (..., 3)
    g00, g01, g02 = g[..., 0] + 1e-6, g[..., 1], g[..., 2]
    g11, g12, g22 = g[..., 3] + 1e-6, g[..., 4], g[..., 5] + 1e-6
    h0, h1, h2 = h[..., 0], h[..., 1], h[..., 2]
    c00 = g11 * g22 - g12 * g12
    c01 = g02 * g12 - g01 * g22
    c02 = g01 * g12 - g02 * g11
    det = g00 * c00 + g01 * c01 + g02 * c02
    p1 = (c01 * h0 + (g00 * g22 - g02 * g02) * h1 + (g01 * g02 - g00 * g12) * h2) / det
    p2 = (c02 * h0 + (g01 * g02 - g00 * g12) * h1 + (g00 * g11 - g01 * g01) * h2) / det
    # Too few samples on the face to tell a tilt: none.
    few = (g[..., 0] < 4)[..., None]
    tilt = np.where(few, 0.0, p1[..., None] * cx + p2[..., None] * cy)
    return np.where(w, drops - tilt, np.where(np.isfinite(drops), np.inf, np.nan))


def find_candidates(z: np.ndarray, step: int, origin: tuple[int, int], k: Intrinsics,
                    cfg: FaceConfig) -> list[Candidate]:
    """Points that stand out toward the camera of a ring of `peak_radius_mm` around them.

    `z` is a smoothed depth map sampled every `step` pixels from full-resolution `origin`.
    Protrusion toward the camera is what a nose tip has whether the person lies under the
    camera or sits facing it; no table plane is needed. A ring sample outside the image or
    without depth is unknown: a candidate needs `min_ring_known` of 8 known samples, and all
    but two of the known ones must lie at least `min_peak_mm` behind it (`ring_peak`).
    """
    filled = np.where(np.isfinite(z), z, np.float32(1e6))
    local_min = filled <= cv2.erode(filled, np.ones((5, 5), np.uint8))
    ok = local_min & (z > cfg.min_depth_mm) & (z < cfg.max_depth_mm)
    iy, ix = np.nonzero(ok)
    if iy.size == 0:
        return []
    zc = z[iy, ix]
    r_px = cfg.peak_radius_mm * k.fx / zc / step                       # per-candidate ring
    hh, ww = z.shape
    ry = np.rint(iy[:, None] + _DIRS[None, :, 1] * r_px[:, None]).astype(np.int64)
    rx = np.rint(ix[:, None] + _DIRS[None, :, 0] * r_px[:, None]).astype(np.int64)
    inside = (ry >= 0) & (ry < hh) & (rx >= 0) & (rx < ww)
    ring = np.full(ry.shape, np.nan, np.float32)
    ring[inside] = z[ry[inside], rx[inside]]
    drops = ring - zc[:, None]
    n_known = np.isfinite(drops).sum(1)
    peak = ring_peak(detrend_ring(drops, cfg.max_ring_drop_mm))
    # Far away, noise alone makes bumps of several mm: a nose must stand out of the noise too,
    # and the candidates are ranked by how far they do.
    noise = cfg.depth_noise_at_1m_mm * (zc / 1000.0) ** 2
    good = ((n_known >= cfg.min_ring_known) & (peak >= cfg.min_peak_mm)
            & (peak >= cfg.noise_sigmas * noise))
    strength = peak / np.maximum(noise, 1.0)
    order = np.flatnonzero(good)[np.argsort(-strength[good])]
    out: list[Candidate] = []
    for i in order:
        u = origin[0] + ix[i] * step
        v = origin[1] + iy[i] * step
        # One candidate per nose: suppress weaker ones within a nose's length of a kept one.
        sep = cfg.peak_radius_mm * k.fx / zc[i]
        cand = Candidate(float(u), float(v), float(zc[i]), float(peak[i]), int(n_known[i]))
        keeper = next((c for c in out if (c.u - u) ** 2 + (c.v - v) ** 2 < sep * sep), None)
        if keeper is not None:
            if len(keeper.alternates) < cfg.max_alternates:
                keeper.alternates.append(cand)
            continue
        out.append(cand)
        if len(out) >= cfg.max_candidates:
            break
    return out


def detect_faces(depth_mm: np.ndarray, k: Intrinsics, cfg: FaceConfig,
                 roi: Roi | None = None) -> list[Candidate]:
    """Every candidate tip of a whole frame (or a hand-set ROI), each with its face fit,
    best face score first."""
    s = cfg.coarse_step
    rows, cols = roi.slices() if roi else (slice(0, depth_mm.shape[0]), slice(0, depth_mm.shape[1]))
    z = depth_map(depth_mm, rows, cols, s)
    origin = (cols.start, rows.start)
    cands = find_candidates(z, s, origin, k, cfg)
    for c, fit in zip(cands, _new_face_fits(z, s, cands, k, cfg, origin)):
        c.fit = fit
    if cands and not any(c.fit.accepted for c in cands):
        # On a face turned 30 deg the strongest point near the nose may be a brow, a cheek
        # or the nose's side, and the tip a few mm away was suppressed by it: with no face
        # found, the suppressed points are tried in their keepers' places, up to
        # `max_alternate_fits` fits, and only around keepers whose surroundings fit a face's
        # shape (a hand, a ball or a pillow fit none, and cost nothing more). Round robin:
        # each such keeper's strongest alternate, the best-scored keeper's first, then the
        # next ones.
        faces = [i for i in range(len(cands))
                 if cands[i].fit.explained >= cfg.verify.min_explained]
        order = sorted(faces, key=lambda i: -cands[i].fit.score)
        tries = [(i, cands[i].alternates[j]) for j in range(cfg.max_alternates) for i in order
                 if j < len(cands[i].alternates)][:cfg.max_alternate_fits]
        # The same face's roll, about: the rolls near its keeper's only (a third of a
        # search's fits).
        step = cfg.verify.roll_step_deg
        rolls = [np.array([r - step, r, r + step]) for r in (cands[i].fit.roll_deg for i, _ in tries)]
        for (i, alt), fit in zip(tries, _new_face_fits(z, s, [a for _, a in tries], k, cfg,
                                                       origin, rolls)):
            alt.fit = fit
        for i, alt in tries:   # the first accepted, in the round robin's order
            if alt.fit.accepted:
                cands[i] = alt
                break
    if cands and not any(c.fit.accepted and c.fit.score >= cfg.verify.good_score for c in cands):
        # No clear face: a face of another size, or rolled between the coarse steps (a head
        # smaller than the templates', pitched up 20 deg and rolled 10, fits them at 4-6 mm
        # RMS), so the candidates are fitted again wide and the best fit wins (a seated
        # torso's front once fitted a sideways face at 0.60 in the first pass while that
        # head's own tip, fitted at 0.50 there, fits at 0.74 and more). Only where the first
        # fit found something of a face's shape (`wide_from`): a hand, a fist or a pillow
        # mostly fit none. Near the first pass's best rolls only (`wide_rolls`): 10-12 rolls
        # where all 24 cost 3 times the first pass.
        again = [c for c in cands if c.fit.explained >= cfg.wide_from]
        rest = [c for c in cands if cfg.wide_last_from <= c.fit.explained < cfg.wide_from]
        _wide(z, s, again, k, cfg, origin, cfg.wide_rolls)
        if rest and not any(c.fit.accepted for c in cands):
            # Still no face: the candidates whose first fit found less of a face's shape,
            # too (`wide_last_from`). Four scanned heads rolled 9-15 deg (three of them also
            # pitched 8-25 and yawed 16-22) fitted the first pass's 30 deg rolls at their tips
            # at explained 0.17-0.47, and the wide pass at 0.83-0.86, near their best coarse
            # roll. Near that one only (6 rolls, not up to 12): this costs a search more only
            # where nothing was found.
            _wide(z, s, rest, k, cfg, origin, 1)
    _not_behind(cands, k, cfg)
    _not_embedded(z, s, origin, cands, k, cfg)
    cands.sort(key=lambda c: (c.fit.accepted, c.fit.score), reverse=True)
    return cands


def _wide(z: np.ndarray, s: int, cands: list[Candidate], k: Intrinsics, cfg: FaceConfig,
          origin: tuple[int, int], n_rolls: int) -> None:
    """The wide pass at `cands`, near each one's `n_rolls` best coarse rolls and their
    upside-down twins: a better fit replaces its first."""
    if not cands:
        return
    step = cfg.wide.roll_step_deg
    near = (-step, 0.0, step, 180.0 - step, 180.0, 180.0 + step)
    rolls = [np.unique(np.round(np.add.outer(c.fit.coarse_rolls_deg[:n_rolls], near),
                                6) % 360.0) for c in cands]
    for c, fit in zip(cands, _new_face_fits(z, s, cands, k, cfg, origin, rolls, wide=True)):
        if (fit.accepted, fit.score) > (c.fit.accepted, c.fit.score):
            c.fit = fit


def _new_face_fits(z: np.ndarray, s: int, cands: list[Candidate], k: Intrinsics,
                   cfg: FaceConfig, origin: tuple[int, int], rolls_deg: list | None = None,
                   wide: bool = False) -> list[FaceFit]:
    """The face fit at each candidate for a new track (at its own `rolls_deg`, or every
    roll): refused, too, where a smooth blob (a quadric) explains the surface clearly better
    than the face does (`min_over_quadric`);
    in the `wide` pass, unless its score and its `explained_quadric` add up to
    `min_wide_evidence`.

    A face's nose, eye sockets and mouth are what no quadric has: a face's fit explains most
    of the quadric's residual (1 - SSR(face) / SSR(quadric) is 0.4-0.9 on nearly every fit of
    every face kind; the worst seen, -0.16, a small-nosed face's first frame), while a
    seated torso's rounded front at the lower image edge, which passed the face's own limits
    in 5 of 64 frames of 16 renderings, fitted at -0.02 to -0.76 (those above -0.3 have a
    relief under 0.7 of the templates': `VerifyConfig.min_scale`). The wide pass's sizes and
    rolls fit that torso as a sideways face at scores of 0.55-0.72 and q up to 0.25, so it
    asks more: over 400 fresh-start frames of random faces (scanned and parametric, 130-165
    mm, noses 12-30 mm, pitch, yaw and roll up to 30 deg, supine and seated, 600-1000 mm,
    hands and blankets) every wide fit at the true tip in its true pose scored score + q of
    1.07 or more (0.73 once: an upside-down fit), the torso's 0.83 or less, and 93 % of the
    chins and brows that fitted a face under 0.95. A track already followed is re-checked
    without either rule (a 30 deg-turned face's re-checks come near 0)."""
    if not cands:
        return []
    rolls_deg = rolls_deg or [None] * len(cands)
    fits = verify_faces(z, s, [(c.u, c.v, c.z_mm, r) for c, r in zip(cands, rolls_deg)],
                        k.fx, k.fy, cfg.wide if wide else cfg.verify, origin=origin)
    for fit in fits:
        if fit.accepted and not (fit.score + fit.explained_quadric >= cfg.min_wide_evidence
                                 if wide else fit.explained_quadric >= cfg.min_over_quadric):
            fit.accepted = False
    return fits


def _not_behind(cands: list[Candidate], k: Intrinsics, cfg: FaceConfig) -> None:
    """Refuse a face whose tip has another candidate on the same face in front of it, or one
    that stands out of its ring far more.

    The nose tip is the face's most forward and most prominent point: when a chin, a lip, a
    cheek or a brow fits the face (the real tip missed, or seen edge-on on a turned head),
    another candidate within the face lies ahead of it along the fitted face's own forward
    direction, or is a much stronger peak.
    """
    pts = {id(c): c.z_mm * np.array([(c.u - k.cx) / k.fx, (c.v - k.cy) / k.fy, 1.0]) for c in cands}
    for c in cands:
        if not c.fit.accepted:
            continue
        a = np.array(c.fit.anterior)
        for o in cands:
            d = pts[id(o)] - pts[id(c)]
            dist = float(np.linalg.norm(d))
            if o is c or dist >= cfg.head_radius_mm:
                continue
            # Ahead of it along the face's forward direction, or standing out of its ring far
            # more (the nose is the face's most prominent feature): this is not the nose.
            if (d @ a > cfg.max_ahead_mm + cfg.ahead_per_mm * dist
                    or o.peak_mm > max(2.0 * c.peak_mm, c.peak_mm + 10.0)):
                c.fit.accepted = False
                break


def _not_embedded(z: np.ndarray, s: int, origin: tuple[int, int], cands: list[Candidate],
                  k: Intrinsics, cfg: FaceConfig) -> None:
    """Refuse a face that lies in a wider surface (`FaceConfig.max_embedded`): `z` is the
    search's smoothed depth map (every `s`-th pixel from `origin`, NaN unknown)."""
    n = cfg.embed_samples
    a = 2.0 * np.pi * np.arange(n) / n
    cos, sin = np.cos(a), np.sin(a)
    h, w = z.shape
    for c in cands:
        if not c.fit.accepted:
            continue
        r_px = cfg.embed_radius_mm * k.fx / c.z_mm
        iu = np.rint((c.u + r_px * cos - origin[0]) / s).astype(np.intp)
        iv = np.rint((c.v + r_px * sin - origin[1]) / s).astype(np.intp)
        inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        depth = z[iv[inside], iu[inside]]
        # (NaN, unknown, is never near.)
        if np.count_nonzero(np.abs(depth - c.z_mm) <= cfg.embed_near_mm) >= cfg.max_embedded:
            c.fit.accepted = False


def detect_nose(depth_mm: np.ndarray, field_or_k, cfg: FaceConfig,
                roi: Roi | None = None) -> Candidate | None:
    """The candidate tip whose surroundings fit a face best; None when no face fits.

    The nearest thing to the camera is often not the nose (a chest, a shoulder, a hand, the
    edge of a torso cut by the image border): candidates that stand out of their ring are
    kept only when the whole face around them fits a face template at their depth.
    """
    k = field_or_k.k if isinstance(field_or_k, HeightField) else field_or_k
    cands = detect_faces(depth_mm, k, cfg, roi)
    if cands and cands[0].fit.accepted:
        return cands[0]
    return None


_DIRS_F = tuple((float(cx), float(cy)) for cx, cy in _DIRS)   # Python floats: same values, faster


def peak_check(z_smooth: np.ndarray, iy: int, ix: int, radius_px: float,
               max_drop_mm: float = 60.0) -> tuple[float, int]:
    """`ring_peak` of the detrended drops from (iy, ix) to a ring of radius_px in a smoothed
    depth crop (positive: it stands out), and how many ring points were known."""
    hh, ww = z_smooth.shape
    ring = []
    for cx, cy in _DIRS_F:
        y, x = int(round(iy + cy * radius_px)), int(round(ix + cx * radius_px))
        ring.append(float(z_smooth[y, x]) if 0 <= y < hh and 0 <= x < ww else float("nan"))
    return ring_peak_of(float(z_smooth[iy, ix]), ring, max_drop_mm)


def ring_points(iy: int, ix: int, radius_px: float) -> list[tuple[int, int]]:
    """The 8 (row, column) pixels of `peak_check`'s ring around (iy, ix)."""
    return [(int(round(iy + cy * radius_px)), int(round(ix + cx * radius_px))) for cx, cy in _DIRS_F]


def ring_peak_of(centre_mm: float, ring_mm: list[float], max_drop_mm: float = 60.0
                 ) -> tuple[float, int]:
    """`peak_check` from the smoothed depth at the centre and at the 8 ring points (NaN:
    unknown, which is no evidence either way)."""
    pts, n_far = [], 0
    for (cx, cy), z in zip(_DIRS_F, ring_mm):
        d = z - centre_mm
        if d > max_drop_mm:
            n_far += 1          # past the face's outline: falls away, tilts nothing
        elif d == d:
            pts.append((d, cx, cy))
    n = len(pts) + n_far
    if n < 3:
        return float("nan"), n
    d = [p[0] for p in pts]
    if len(pts) >= 4:
        # The ring's own plane (least squares over the known points), as detrend_ring does:
        # its normal equations (3 x 3, ridge 1e-6) solved in closed form.
        t0 = t1 = t2 = 0.0
        for dz, cx, cy in pts:
            t0 += dz
            t1 += dz * cx
            t2 += dz * cy
        # The matrix depends only on which directions are known: all 8 (the usual case) once.
        m, det = _RING_FULL if len(pts) == 8 else _ring_matrix([(p[1], p[2]) for p in pts])
        b1 = _det3(((m[0][0], t0, m[0][2]), (m[1][0], t1, m[1][2]), (m[2][0], t2, m[2][2])))
        b2 = _det3(((m[0][0], m[0][1], t0), (m[1][0], m[1][1], t1), (m[2][0], m[2][1], t2)))
        b1, b2 = b1 / det, b2 / det
        d = [dz - b1 * cx - b2 * cy for dz, cx, cy in pts]
    rest = sorted(d + [math.inf] * n_far)
    return float(rest[2]), n


def _ring_matrix(dirs) -> tuple[tuple[tuple[float, ...], ...], float]:
    """The ring plane's normal matrix (3 x 3, ridge 1e-6) over the known directions, and its
    determinant."""
    s1 = s2 = s11 = s12 = s22 = 0.0
    for cx, cy in dirs:
        s1 += cx
        s2 += cy
        s11 += cx * cx
        s12 += cx * cy
        s22 += cy * cy
    m = ((len(dirs) + 1e-6, s1, s2), (s1, s11 + 1e-6, s12), (s2, s12, s22 + 1e-6))
    return m, _det3(m)


def _det3(m) -> float:
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


_RING_FULL = _ring_matrix(_DIRS_F)
