"""Frame -> measurement: find and verify the face, follow the tip, average its region, hold or lose."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..calibration import Calibration
from ..recording import Frame, Intrinsics
from .face import Candidate, FaceConfig, HeightField, Roi, depth_map, detect_faces
from .nose import (NoseConfig, NoseRegion, TipFix, TipHeight, TipHeightConfig, locate_tip,
                   region_mean)
from .template import default_templates, verify_face


@dataclass(frozen=True)
class TrackerConfig:
    face: FaceConfig = field(default_factory=FaceConfig)
    nose: NoseConfig = field(default_factory=NoseConfig)
    lost_after_s: float = 1.0          # no good reading for this long: status `lost`
    reacquire_after: int = 3           # frames in a row without a nose-like tip: search again
    tip_smoothing: float = 0.5         # weight of the new tip position (the head moves slowly)
    verify_every: int = 15             # while tracking, re-fit the face every N frames
    reacquire_jump_mm: float = 6.0     # a face found again while held must be this near it
    # A face found again while held within this of where the dropped track's tip was takes
    # up that track's region, its reference and the tip's place, when the region still fits
    # it (`_acquire`): a new track's place is its first frame's own tip fit, and the height
    # would step by that fit's noise (up to 1.8 mm on a seated head at 0.85 m). 0: every
    # search starts a new track.
    resume_mm: float = 20.0
    tip: TipHeightConfig = field(default_factory=TipHeightConfig)


@dataclass(frozen=True)
class Measurement:
    """What the tracker measured in one frame (spec/messages.md fields, and why).

    `height_mm` is the nose tip's height above the table (`nose.TipHeight`: a wide region's
    mean displacement plus the tip's track-averaged place in it); `z_mm` is the tip's depth
    the same way; `region_height_mm` is the paper's quantity, the mean height of the nose
    disc. All three are None when `status` is `lost`, and the held values when it is `held`.
    """

    seq: int
    t_s: float
    status: str                               # "ok", "held" or "lost"
    height_mm: float | None
    z_mm: float | None
    region_height_mm: float | None
    tip_uv: tuple[float, float] | None = None  # where the tip was seen in this frame, px
    tip_z_mm: float | None = None             # its depth from the quadratic fit in this frame
    face_score: float | None = None           # the last face fit's score (0..1) on this track
    face_box: tuple[int, int, int, int] | None = None   # x, y, w, h px around the face
    acquired: bool = False                    # a whole-frame search ran in this frame


@dataclass
class FrameDebug:
    """What the tracker saw in the last frame, for the Rerun view and tests."""

    tip_uv: tuple[float, float] | None = None
    roi_box: tuple[int, int, int, int] | None = None     # x, y, w, h around the face
    region: NoseRegion | None = None
    acquired: bool = False                                # a whole-frame search ran
    candidates: list[Candidate] = field(default_factory=list)   # when acquired: all, best first
    face_score: float | None = None


class HeightTracker:
    """Turns frames into measurements (`seq` from 0, +1 per frame), per spec/messages.md."""

    def __init__(self, intrinsics: Intrinsics, calibration: Calibration,
                 config: TrackerConfig | None = None, roi: Roi | None = None):
        self.k = intrinsics
        self.calibration = calibration
        self.cfg = config or TrackerConfig()
        self.roi = roi
        self.field = HeightField(intrinsics, calibration.table_plane)
        default_templates()   # loaded now, not in the first frame's search
        self.seq = 0
        self._tip: tuple[float, float] | None = None
        self._tip_z: float | None = None
        self._smooth = False   # blend new tip positions with the last (not right after a search)
        self._misses = 0
        self._since_verify = 0
        self._failed_verify = 0
        self._face_score: float | None = None
        self._anterior: tuple[float, float, float] = (0.0, 0.0, -1.0)
        self._track_ok = False
        self._tip_height = TipHeight(self.cfg.tip)
        # A dropped track's region, kept while held for its face found again (`resume_mm`).
        self._resumable = False
        self._held: tuple[float, float, float] | None = None   # height, z, region height
        self._last_ok_t: float | None = None
        self.debug = FrameDebug()
        self.counts = {"ok": 0, "held": 0, "lost": 0, "acquisitions": 0}

    def _px_per_mm(self, z_mm: float) -> float:
        return self.k.fx / max(z_mm, 300.0)

    def process(self, frame: Frame) -> Measurement:
        depth = frame.depth_mm
        if depth.shape != (self.k.height, self.k.width):
            from ..errors import InputError
            raise InputError(f"frame {frame.index}: {depth.shape[1]}x{depth.shape[0]} does not "
                             f"match the intrinsics' {self.k.width}x{self.k.height}")
        dbg = FrameDebug()
        got = self._measure(depth, dbg)
        dbg.face_score = self._face_score
        self.debug = dbg
        seq, self.seq = self.seq, self.seq + 1
        extra = dict(tip_uv=dbg.tip_uv, face_score=self._face_score, face_box=dbg.roi_box,
                     acquired=dbg.acquired)
        if got is not None:
            region, fix, height, z = got
            if self._plausible(height):
                self._track_ok = True
                self._held = (height, z, region.height_mm)
                self._last_ok_t = frame.t_s
                self.counts["ok"] += 1
                return Measurement(seq, frame.t_s, "ok", height, z, region.height_mm,
                                   tip_z_mm=fix.z_mm, **extra)
            # Jumped: whatever we follow is not the nose we had (nor is its region).
            self._drop_track(resumable=False)
        if (self._held is not None and self._last_ok_t is not None
                and frame.t_s - self._last_ok_t <= self.cfg.lost_after_s):
            self.counts["held"] += 1
            return Measurement(seq, frame.t_s, "held", *self._held, **extra)
        self.counts["lost"] += 1
        # Lost: a head that comes back is followed wherever it is, not compared with the past.
        self._held = None
        if self._resumable:
            self._resumable = False
            self._tip_height.reset()
        return Measurement(seq, frame.t_s, "lost", None, None, None, **extra)

    def _plausible(self, height_mm: float) -> bool:
        """Finite, and no jump from the last good height while it is still held (a head
        does not move that far within `lost_after_s`; a face found again somewhere else
        then is not this head). After `lost` any height is taken: the head was moved."""
        if not math.isfinite(height_mm):
            return False
        if self._held is None:
            return True
        # A face found again while the last height is still held is the same head only if it
        # is where that head was: tighter than a tracked frame-to-frame jump.
        limit = self.cfg.nose.max_jump_mm if self._track_ok else self.cfg.reacquire_jump_mm
        return abs(height_mm - self._held[0]) <= limit

    def _drop_track(self, resumable: bool = True) -> None:
        """Search the whole frame again; the track's region is kept for a face found again
        where it was (`resume_mm`) unless it is not `resumable` (its height jumped)."""
        self._tip = None
        self._face_score = None
        self._track_ok = False
        self._resumable = (resumable and self.cfg.resume_mm > 0
                           and self._tip_height.ref_h is not None)
        if not self._resumable:
            self._tip_height.reset()

    def _acquire(self, depth: np.ndarray, dbg: FrameDebug) -> bool:
        dbg.acquired = True
        self.counts["acquisitions"] += 1
        cands = detect_faces(depth, self.k, self.cfg.face, self.roi)
        dbg.candidates = cands
        if not cands or not cands[0].fit.accepted:
            return False
        best = cands[0]
        self._tip, self._tip_z = (best.u, best.v), best.z_mm
        self._face_score = best.fit.score
        self._anterior = best.fit.anterior
        self._misses = self._since_verify = self._failed_verify = 0
        self._smooth = False
        self._track_ok = False   # no good frame on this new track yet
        resumable, self._resumable = self._resumable, False
        # (The dropped track's tip is where its region last put it: it is not updated since.)
        last = self._tip_height.tip_uv
        if resumable and math.hypot(best.u - last[0], best.v - last[1]) <= (
                self.cfg.resume_mm * self._px_per_mm(best.z_mm)):
            # The face the dropped track followed, found again where it was: its region takes
            # it up if it still fits (else it starts again at this frame, as a restart does).
            self._tip_height.resume()
        else:
            self._tip_height.reset()
        return True

    def _verify(self, depth: np.ndarray, u: float, v: float, z: float) -> bool:
        """Re-fit the face at the tracked tip (on a crop around it): still a face?"""
        s = self.cfg.face.coarse_step
        half = int(1.3 * self.cfg.face.head_radius_mm * self._px_per_mm(z))
        H, W = depth.shape
        x0, y0 = max(0, int(u) - half), max(0, int(v) - half)
        x1, y1 = min(W, int(u) + half + 1), min(H, int(v) + half + 1)
        zmap = depth_map(depth, slice(y0, y1), slice(x0, x1), s)
        # The templates are anchored where a search finds a face's tip, the surface's most
        # forward point toward the camera: on a turned face that lies a few mm from the
        # pronasale followed here, so the fit is tried there first.
        au, av, az = self._nearest_peak(zmap, s, x0, y0, u, v, z)
        fit = None
        for cu, cv in self._anchors(au, av, u, v, s):
            # The anchor's depth from the same smoothed map, as a search reads a candidate's.
            iy, ix = int(round((cv - y0) / s)), int(round((cu - x0) / s))
            if not (0 <= iy < zmap.shape[0] and 0 <= ix < zmap.shape[1]):
                continue
            cz = az if (cu, cv) == (au, av) else z if (cu, cv) == (u, v) else float(zmap[iy, ix])
            if not math.isfinite(cz):
                continue
            got = verify_face(zmap, s, cu, cv, cz, self.k.fx, self.k.fy, self.cfg.face.verify,
                              origin=(x0, y0))
            if fit is None or got.score > fit.score:
                fit = got
            if got.accepted:
                fit = got
                break
        self._face_score = fit.score if fit is not None else 0.0
        if fit is not None and fit.accepted:
            self._anterior = fit.anterior
        return fit is not None and fit.accepted

    def _anchors(self, au: float, av: float, u: float, v: float, s: int):
        """Where the re-check anchors the templates, in order: the most forward point near
        the tip, the tip, then the forward point's 8 neighbours on the coarse grid.

        On a face turned 30-40 deg from the camera the most forward point lies on the nose's
        side, which is nearly flat along the line of sight: which of its pixels is nearest
        the camera is decided by noise, and the templates (which have no free shift in the
        image) fit one pixel well and the next badly (a turned parametric face's re-check
        failed once every 2 s, and its track was dropped). A face fits at one of the
        anchors a search could have found; a ball, a fist or a hand fits at none (they are
        refused at every candidate a search finds)."""
        yield au, av
        if (au, av) != (u, v):
            yield u, v
        for dv in (0, -s, s):
            for du in (0, -s, s):
                if du or dv:
                    yield au + du, av + dv

    def _nearest_peak(self, zmap: np.ndarray, s: int, x0: int, y0: int, u: float, v: float,
                      z: float) -> tuple[float, float, float]:
        """The most forward point (u, v px, depth mm) of the smoothed map `zmap` (every s-th
        pixel from (x0, y0)) within 10 mm of the tip (u, v); the tip itself if none."""
        r = 10.0 * self._px_per_mm(z) / s
        cu, cv = (u - x0) / s, (v - y0) / s
        i0, i1 = max(0, int(cv - r)), min(zmap.shape[0], int(cv + r) + 2)
        j0, j1 = max(0, int(cu - r)), min(zmap.shape[1], int(cu + r) + 2)
        win = zmap[i0:i1, j0:j1]
        if win.size == 0 or not np.isfinite(win).any():
            return u, v, z
        ii, jj = np.mgrid[i0:i1, j0:j1]
        near = (ii - cv) ** 2 + (jj - cu) ** 2 <= r * r
        cand = np.where(near & np.isfinite(win), win, np.inf)
        j = int(np.argmin(cand))
        if not np.isfinite(cand.flat[j]):
            return u, v, z
        bi, bj = divmod(j, win.shape[1])
        return float(x0 + s * (j0 + bj)), float(y0 + s * (i0 + bi)), float(cand.flat[j])

    def _measure(self, depth: np.ndarray, dbg: FrameDebug
                 ) -> tuple[NoseRegion, TipFix, float, float] | None:
        cfg = self.cfg
        if self._tip is None and not self._acquire(depth, dbg):
            return None
        u0, v0 = self._tip
        ppm = self._px_per_mm(self._tip_z or 700.0)
        fix = locate_tip(depth, u0, v0, ppm, cfg.nose, cfg.face.peak_radius_mm, self.k,
                         self._anterior, follow=self._smooth)
        if fix is None or not (fix.peak_mm >= cfg.face.min_peak_mm) or (
                self.roi is not None and not _inside(self.roi, fix.u, fix.v)):
            self._misses += 1
            if self._misses >= cfg.reacquire_after or self.roi is not None and fix is not None:
                self._drop_track()  # lost the face: search the whole frame again
            return None
        self._misses = 0
        a = cfg.tip_smoothing if self._smooth else 1.0
        u = u0 + a * (fix.u - u0)
        v = v0 + a * (fix.v - v0)
        self._tip, self._tip_z, self._smooth = (u, v), fix.z_mm, True
        self._since_verify += 1
        if self._since_verify >= cfg.verify_every:
            self._since_verify = 0
            if self._verify(depth, u, v, fix.z_mm):
                self._failed_verify = 0
            else:
                # One poor fit in noise is not a lost face; two in a row (3 frames apart) are.
                self._failed_verify += 1
                self._since_verify = cfg.verify_every - 3
                if self._failed_verify >= 2:
                    self._drop_track()
                    return None
        ppm = self._px_per_mm(fix.z_mm)
        dbg.tip_uv = (u, v)
        half = int(cfg.face.head_radius_mm * ppm)
        dbg.roi_box = (int(u) - half, int(v) - half, 2 * half, 2 * half)
        region = region_mean(depth, self.field, u, v, ppm, cfg.nose)
        dbg.region = region
        if region is None:
            return None
        k = self.k
        # The tip's depth read from this frame's fitted cap at the followed (smoothed) tip,
        # not at this frame's own extremum: the extremum of a noisy fit lies nearer the
        # camera than the surface's, by more the noisier the frame (0.3 mm at 0.85 m).
        z_tip = fix.depth_at(u, v)
        tip_h = float(self.field.d + z_tip * (
            self.calibration.table_plane[0] * (u - k.cx) / k.fx
            + self.calibration.table_plane[1] * (v - k.cy) / k.fy
            + self.calibration.table_plane[2]))
        got = self._tip_height.update(depth, self.field, u, v, ppm, tip_h, z_tip, fix)
        if got is None:
            return None
        # The next frame looks for the tip where the face's motion carried it (unless this
        # frame's own tip lay well away from there: `tip_uv` is then the followed tip).
        self._tip = dbg.tip_uv = self._tip_height.tip_uv
        return region, fix, got[0], got[1]


def _inside(roi: Roi, u: float, v: float) -> bool:
    return roi.x <= u < roi.x + roi.w and roi.y <= v < roi.y + roi.h
