"""What limits one frame's head pose: single-frame fits under variants of the synthetic Kinect.

    python benchmarks/pose_noise_study.py [--scene param-1000-tilt4] [--frames 40]

A diagnostic, not a benchmark of the product: at three fixed poses of the six-DoF motion, fresh
noise per frame, each frame is registered alone (from the tracker's own fit of the first one,
no filter) and the spread of its pose is printed per axis, for:

- the tracker as it is, and every 2nd pixel instead (what "more points" buys);
- the same rig with its disparity noise made white (same per-pixel sigma), and with its 1/8 px
  disparity steps made 1/1024 px (the sensor model changed here only, to see what limits);
- a noise-free reference (the rig's ideal depth) instead of the captured one.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import numpy as np  # noqa: E402

import bench_pose  # noqa: E402
from tracker import reference as reference_cmd  # noqa: E402
from tracker.calibration import Calibration  # noqa: E402
from tracker.pose_eval import true_pose  # noqa: E402
from tracker.recording import Frame  # noqa: E402
from tracker.synth import KinectRig  # noqa: E402
from tracker.synth import rig as rig_module  # noqa: E402
from tracker.synth.motion import six  # noqa: E402
from tracker.synth.writer import synthesize  # noqa: E402
from tracker.vision import pose as P  # noqa: E402
from tracker.vision.pipeline import HeightTracker  # noqa: E402


def spread(ref: reference_cmd.Reference, surface: P.ReferenceSurface, rig: KinectRig,
           cfg: P.PoseConfig, n_frames: int, step: int | None = None) -> np.ndarray:
    """Per axis, the spread (6,) of single-frame poses about their mean at each pose, pooled."""
    devs = []
    for t_s in (0.0, 2.0, 5.0):
        pose = six(t_s, 10.0)
        z, label, cos, shadow, win = rig._trace(pose)
        frames = [rig._depth_physics(z, label, cos, shadow, win) for _ in range(n_frames)]
        tip_uv = HeightTracker(rig.intrinsics, Calibration(rig.table_plane, "rig")).process(
            Frame(0, 0.0, frames[0])).tip_uv
        tracker = P.PoseTracker(surface, cfg)
        tracker.process(frames[0], 0.0, tip_uv)
        start = tracker._last
        truth = true_pose(ref, rig.camera_from_head(pose))
        errs = []
        for depth in frames:
            tip = P.surface_point(depth, surface.k, *tip_uv)
            live = P.live_points(depth, surface.k, tip_uv, float(tip[2]), cfg,
                                 step or P.live_step(surface, cfg), tip_xyz_mm=tip,
                                 max_points=None if step else cfg.fine_points)
            fit = P.register(surface, live, start, cfg)
            motion = P.inverse(fit.ref_from_live)
            errs.append(P.motion_to_table(motion, surface.tip_camera_mm, surface.table_plane).as_array()
                        - truth)
        e = np.array(errs)
        devs.append(e - e.mean(axis=0))
    return np.concatenate(devs).std(axis=0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="param-1000-tilt4", choices=[s for s, _ in bench_pose.SCENES])
    ap.add_argument("--frames", type=int, default=40, help="noise draws per pose")
    args = ap.parse_args()
    kw = dict(bench_pose.SCENES)[args.scene]
    cfg = P.PoseConfig(filter_jerk=0.0)
    with tempfile.TemporaryDirectory() as tmp:
        still, ref_path = Path(tmp) / "still.npz", Path(tmp) / "ref.npz"
        synthesize(still, 1.2, "still", seed=11, rgb=False, drop_rate=0.0, zero_rate=0.0, **kw)
        reference_cmd.run(SimpleNamespace(source=str(still), calib=None, mode=None, frame_timeout=None,
                                          roi=None, min_nose_mm=6.0, lost_after_s=1.0, out=str(ref_path),
                                          seconds=1.0, quiet=True, max_frames=None))
        ref = reference_cmd.load(ref_path)
    s = ref.surface
    print(f"{args.scene}: single-frame pose spread (1 sigma), {args.frames} frames at each of 3 poses")
    print(f"{'':44}" + "".join(f"{a:>10}" for a in bench_pose.P_AXES))

    def line(label: str, sd: np.ndarray) -> None:
        print(f"{label:44}" + "".join(f"{v:10.3f}" for v in sd), flush=True)

    line("the tracker", spread(ref, s, KinectRig(seed=77, **kw), cfg, args.frames))
    line("every 2nd pixel", spread(ref, s, KinectRig(seed=77, **kw), cfg, args.frames, step=2))
    white = KinectRig(seed=77, noise_correlation_px=0.0, **kw)
    line("white disparity noise (same sigma)", spread(ref, s, white, cfg, args.frames))
    line("white noise, every 2nd pixel", spread(ref, s, white, cfg, args.frames, step=2))
    rig = KinectRig(seed=77, **kw)
    z, _ = rig.render_ideal(six(0.0, 10.0))
    ideal = P.ReferenceSurface(np.where(np.isfinite(s.depth_mm) & np.isfinite(z), z, 0.0).astype(np.float32),
                               s.k, s.tip_camera_mm, s.table_plane, s.noise_mm, s.n_frames)
    line("noise-free reference", spread(ref, ideal, KinectRig(seed=77, **kw), cfg, args.frames))
    step_px = rig_module.DISPARITY_STEP_PX
    try:
        rig_module.DISPARITY_STEP_PX = 1.0 / 1024.0
        line("disparity steps 1/1024 px instead of 1/8", spread(ref, s, KinectRig(seed=77, **kw), cfg,
                                                                args.frames))
    finally:
        rig_module.DISPARITY_STEP_PX = step_px
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
