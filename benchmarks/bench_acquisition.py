"""Fresh-start acquisition on random faces: is the first frame's reading the nose tip's?

    python benchmarks/bench_acquisition.py [--scenes 100] [--first 0] [--frames 2]

Each scene is drawn at random (seeded by its index, so a run is repeatable): 60 % seated
facing the camera 780-920 mm away with the background beyond 1.05-1.2 m removed, head pitched
-10..30 deg (half of them 13-26 deg up), 40 % supine under a camera 600-1000 mm from the nose
(mannequin too), blanket in 20 %; every head yawed and rolled (+-25..30, +-15 deg), a camera
tilt of 0-5 deg, a hand near the face in 20 %; the scanned head and the parametric face at
head breadths of 130-165 mm, noses 12-30 mm. Every frame is tracked by a new tracker, as the
issue's real frames were ("each frame a fresh start"). Prints, per frame kind, the share of
frames with a reading, readings whose tip is more than 10 mm (3-D) from the true tip, the
worst tip error, and the whole-frame search's time.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# One OpenBLAS thread, as the service runs (`tracker/cli.py`): with two on a busy machine the
# wide pass's coarse fit took 16-57 ms of the calling thread's CPU, with one 7-12 ms.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tracker.calibration import Calibration  # noqa: E402
from tracker.recording import Frame  # noqa: E402
from tracker.synth import HeadPose, KinectRig  # noqa: E402
from tracker.vision.pipeline import HeightTracker  # noqa: E402

TIP_LIMIT_MM = 10.0   # issue 8: the tip within 10 mm on every frame of a real person


def random_scene(i: int) -> dict:
    """KinectRig keywords of scene `i` (the same every run)."""
    rng = np.random.default_rng(1000 + i)
    seated = rng.random() < 0.6
    face = str(rng.choice(["scan", "param"] if seated else ["scan", "param", "mannequin"]))
    kw: dict = dict(seed=int(i), face=face)
    if face != "mannequin":
        kw["face_width_mm"] = float(rng.uniform(130, 165))
    if face == "param":
        kw["nose_mm"] = float(rng.uniform(12, 30))
    if seated:
        kw.update(scene="seated", camera_distance_mm=float(rng.uniform(780, 920)),
                  clip_mm=float(rng.uniform(1050, 1200)),
                  head_pitch_deg=float(rng.choice([rng.uniform(-10, 30), rng.uniform(13, 26)])),
                  head_yaw_deg=float(rng.uniform(-25, 25)), head_roll_deg=float(rng.uniform(-15, 15)),
                  tilt_deg=float(rng.uniform(0, 5)), hand_near_face=bool(rng.random() < 0.2))
    else:
        kw.update(camera_distance_mm=float(rng.uniform(600, 1000)), tilt_deg=float(rng.uniform(0, 5)),
                  head_pitch_deg=float(rng.uniform(-25, 25)), head_yaw_deg=float(rng.uniform(-30, 30)),
                  head_roll_deg=float(rng.uniform(-15, 15)), hand_near_face=bool(rng.random() < 0.2),
                  blanket=bool(rng.random() < 0.2))
    return kw


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=100, help="random scenes (default 100)")
    ap.add_argument("--first", type=int, default=0, help="index of the first scene (default 0)")
    ap.add_argument("--frames", type=int, default=2, help="fresh-start frames per scene (default 2)")
    a = ap.parse_args()
    if a.scenes < 1 or a.frames < 1 or a.first < 0:
        print("bench_acquisition: --scenes and --frames must be >= 1, --first >= 0", file=sys.stderr)
        return 2
    rows = []   # (kind, got a reading, tip error mm, search ms)
    t0 = time.monotonic()
    for n, i in enumerate(range(a.first, a.first + a.scenes)):
        kw = random_scene(i)
        rig = KinectRig(**kw)
        k = rig.intrinsics
        kind = f"{kw.get('scene', 'supine')} {kw['face']}"

        def point(u: float, v: float, z: float) -> np.ndarray:
            return np.array([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z])

        for _ in range(a.frames):
            depth, _, _ = rig.render(HeadPose(), colour=False)
            tracker = HeightTracker(k, Calibration(rig.table_plane, "bench"))
            c0 = time.thread_time()
            m = tracker.process(Frame(0, 0.0, depth))
            ms = 1e3 * (time.thread_time() - c0)
            err = (float(np.linalg.norm(point(*m.tip_uv, m.z_mm) - point(*rig.nose_tip_pixel(HeadPose()))))
                   if m.status == "ok" else float("nan"))
            rows.append((kind, m.status == "ok", err, ms))
            if m.status != "ok" or err > TIP_LIMIT_MM:
                print(f"  scene {i}: {'no reading' if m.status != 'ok' else f'tip {err:.1f} mm off'}: {kw}",
                      flush=True)
        if (n + 1) % 10 == 0:
            print(f"  {n + 1}/{a.scenes} scenes, {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    print(f"\n{'frames':22} {'n':>4} {'reading':>8} {'>10 mm':>7} {'worst mm':>9} {'search ms p50/max':>18}")
    for kind in sorted({r[0] for r in rows}) + ["all"]:
        sel = [r for r in rows if kind in ("all", r[0])]
        got = np.array([r[1] for r in sel])
        err = np.array([r[2] for r in sel if r[1]])
        ms = np.array([r[3] for r in sel])
        worst = f"{err.max():.1f}" if err.size else "-"
        print(f"{kind:22} {len(sel):4d} {100 * got.mean():7.1f}% {int((err > TIP_LIMIT_MM).sum()):7d} "
              f"{worst:>9} {np.median(ms):8.1f} / {ms.max():.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
