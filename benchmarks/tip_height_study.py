"""Where a moving head's height error comes from: one axis at a time, noise-free and noisy.

    python benchmarks/tip_height_study.py [--kind six-seated] [--seconds 6.5] [--axes lift_mm,pitch_deg,...]

A diagnostic, not a benchmark of the product (issue 8's targets are `bench_perception`'s). For
the face of a scene kind (default `six-seated`: the scanned head 850 mm in front of the camera),
each motion is rendered twice, with the synthetic Kinect's noise and dropouts and without them
(the same seed, so the same head and motion), and played through the tracker as `tracker
--source` plays it. The motions: a sine of +-12 mm or +-5 deg (period 6.1 s) on one axis at a
time, and the six-degree-of-freedom motion of `tracker synth --motion six`. Per run, from 1 s on:

- sigma of the published height's error against the model's nose tip (`truth_height_mm`) and of
  the region's raw displacement D (before the filter) against the truth's change;
- the part of the error linear in the head's rotation: its slope (um per deg of turn) and the
  sigma left without it. A rigid turn moves two points of the head by different heights, so a
  tracked tip point that is not the model's pronasale (the mesh's most anterior vertex) reads a
  turn as a height change, in proportion;
- where the tracked tip point lies, in the head's frame, relative to that vertex (mm: x to the
  head's left-right, y to the crown, z anterior);

and for the six-DoF motion once more, noisy, with the tip point taken from the noise-free run
(what a tip place unbiased by noise would give).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from tracker.service import open_tracker  # noqa: E402
from tracker.sources.npz import NpzSource  # noqa: E402
from tracker.synth import motion as motions  # noqa: E402
from tracker.synth.rig import HeadPose  # noqa: E402
from tracker.synth.scenes import FACE_KINDS, scene_kind  # noqa: E402
from tracker.synth.writer import synthesize  # noqa: E402
from tracker.vision.face import FaceConfig  # noqa: E402

AXES = ("lift_mm", "tx_mm", "slide_mm", "roll_deg", "pitch_deg", "yaw_deg", "six")
PERIOD_S = 6.1


def one_axis(axis: str):
    amp = motions.SIX_TRANSLATION_MM if axis.endswith("_mm") else motions.SIX_ROTATION_DEG
    return lambda t_s, duration_s: HeadPose(**{axis: amp * math.sin(2.0 * math.pi * t_s / PERIOD_S)})


def render(folder: Path, kind: str, axis: str, clean: bool, seconds: float) -> Path:
    opts = scene_kind(kind)
    opts.pop("motion", None)
    if clean:
        opts.update(disparity_noise_px=0.0, dropout_rate=0.0)
    name = f"study-{axis}"
    if axis != "six":
        motions.MOTIONS[name] = one_axis(axis)   # this process's own motion, for synthesize
    path = folder / f"{axis}-{'clean' if clean else 'noisy'}.npz"
    synthesize(path, seconds, "six" if axis == "six" else name, seed=5, rgb=False,
               drop_rate=0.0, zero_rate=0.0, **opts)
    return path


def rotation_deg(r: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """The head's turn since the first frame as a rotation vector (N, 3), deg, camera frame."""
    rel = np.einsum("nij,kj->nik", r, r0)
    w = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                  rel[:, 1, 0] - rel[:, 0, 1]], 1) / 2.0
    return np.degrees(w)


def play(path: Path, tip_head_mm: np.ndarray | None = None) -> dict:
    """Track the recording; errors and the tracked tip point. With `tip_head_mm` the tip point
    is held there (head frame) instead of learnt."""
    with np.load(path) as z:
        pronasale = np.array(json.loads(str(z["meta"]))["head_nose_tip_mm"])
    args = SimpleNamespace(calib=None, roi=None, lost_after_s=1.0, min_nose_mm=FaceConfig.min_peak_mm)
    rows, first = [], None
    with NpzSource(str(path)) as source:
        tracker, frames = open_tracker(args, source, iter(source.frames()), None)
        th = tracker._tip_height
        for frame in frames:
            pose = frame.truth_camera_from_head
            first = pose if first is None else first
            if tip_head_mm is not None and th.ref_h is not None:
                th._tip_ref = tuple(float(c) for c in first[:3, :3] @ tip_head_mm + first[:3, 3])
                th._tip_count = 1 << 30
            m = tracker.process(frame)
            ok = m.status == "ok"
            rows.append((frame.t_s, m.height_mm if ok else math.nan, frame.truth_height_mm,
                         th._last_d if ok and th._last_d is not None else math.nan, *pose[:3, :3].ravel()))
        tip_head = first[:3, :3].T @ (np.array(th._tip_ref) - first[:3, 3]) if th.ref_h is not None \
            else np.full(3, math.nan)
    a = np.array(rows, float)
    t = a[:, 0] - a[0, 0]
    err = a[:, 1] - a[:, 2]
    late = np.isfinite(err) & (t >= 1.0)
    d_err = a[:, 3] - (a[:, 2] - a[np.flatnonzero(np.isfinite(a[:, 3]))[0], 2])
    turn = rotation_deg(a[:, 4:].reshape(-1, 3, 3), a[0, 4:].reshape(3, 3))
    x = np.c_[np.ones(late.sum()), turn[late]]
    coef, *_ = np.linalg.lstsq(x, err[late], rcond=None)
    left = err[late] - x @ coef
    return {"sigma": float(np.std(err[late], ddof=1)), "d_sigma": float(np.nanstd(d_err[late], ddof=1)),
            "slope_um_per_deg": float(1e3 * np.linalg.norm(coef[1:])),
            "sigma_without_turn": float(np.std(left, ddof=1)), "tip_minus_pronasale": tip_head - pronasale,
            "tip_head": tip_head, "ok": float(np.mean(np.isfinite(err)))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", default="six-seated", help="the scene kind whose face and camera are used")
    ap.add_argument("--seconds", type=float, default=6.5, help="length of each motion (default 6.5)")
    ap.add_argument("--axes", default=",".join(AXES), help=f"comma-separated, of {', '.join(AXES)}")
    a = ap.parse_args()
    axes = a.axes.split(",")
    bad = [x for x in axes if x not in AXES]
    if a.kind not in FACE_KINDS or bad or not 2.0 <= a.seconds <= 60.0:
        print(f"tip_height_study: --kind must be a face kind, --axes of {', '.join(AXES)}, "
              "--seconds 2-60", file=sys.stderr)
        return 2
    print(f"{a.kind}: sines of +-{motions.SIX_TRANSLATION_MM:g} mm / +-{motions.SIX_ROTATION_DEG:g} deg, "
          f"period {PERIOD_S} s, and the six-DoF motion; {a.seconds} s each, figures from 1 s on")
    print(f"{'motion':10} {'sensor':6} {'sigma mm':>8} {'raw D':>6} {'um/deg':>7} {'w/o turn':>8}"
          f"   tip point - pronasale (head frame, mm)")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        for axis in axes:
            runs = {}
            for clean in (True, False):
                path = render(Path(tmp), a.kind, axis, clean, a.seconds)
                r = runs[clean] = play(path)
                print(f"{axis:10} {'clean' if clean else 'noisy':6} {r['sigma']:8.3f} {r['d_sigma']:6.3f} "
                      f"{r['slope_um_per_deg']:7.1f} {r['sigma_without_turn']:8.3f}   "
                      f"{np.array2string(r['tip_minus_pronasale'], precision=2, sign='+')}"
                      f"   ({time.monotonic() - t0:.0f} s)", flush=True)
                if axis == "six" and not clean:
                    held = play(path, tip_head_mm=runs[True]["tip_head"])
                    print(f"{'six':10} {'noisy':6} {held['sigma']:8.3f} {held['d_sigma']:6.3f} "
                          f"{held['slope_um_per_deg']:7.1f} {held['sigma_without_turn']:8.3f}   "
                          "(the tip point held at the noise-free run's)", flush=True)
                path.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
