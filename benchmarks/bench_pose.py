"""Head-pose benchmark: accuracy per synthetic scene, registration time, relative rotations.

    python benchmarks/bench_pose.py [--seconds 10] [--quick] [--scenes A,B] [--motions six,still]

For each scene: a still recording gives the reference (`tracker reference`, 1 s), a recording
of the six-degree-of-freedom motion (+-12 mm, +-5 deg on every axis) is registered against it,
and the errors against truth_camera_from_head are printed per axis (bias, sigma, max |e - bias|)
with the issue's targets; then the same for a head lying still (other noise than the
reference's), as a patient mostly is during treatment. Registration time per 640x480 frame (p50, p99) on one core. Then the
relative-rotation check: a reference from one still frame of the scanned head, a second frame
turned 7-15 deg about a random axis, registered from a fresh start (no track).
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

import numpy as np  # noqa: E402

from tracker import reference as reference_cmd  # noqa: E402
from tracker.errors import InputError  # noqa: E402
from tracker.evaluate import evaluate  # noqa: E402
from tracker.synth import HeadPose, KinectRig  # noqa: E402
from tracker.synth.writer import synthesize  # noqa: E402
from tracker.vision import pose as P  # noqa: E402

# name, synthesize() keywords (the face kinds of the perception issue, camera 600-1000 mm)
SCENES = [
    ("mannequin-650", {"camera_height_mm": 650.0}),   # the nose at 405 mm: the Kinect's near limit
    ("mannequin-710", {}),
    ("mannequin-1000-tilt5", {"camera_height_mm": 1000.0, "tilt_deg": 5.0, "tilt_axis_deg": 30.0}),
    ("scan-800", {"face": "scan", "camera_height_mm": 800.0}),
    ("scan-1000", {"face": "scan", "camera_height_mm": 1000.0}),
    ("param-small-nose-700", {"face": "param", "nose_mm": 12.0, "face_width_mm": 130.0}),
    ("param-large-nose-900", {"face": "param", "nose_mm": 30.0, "face_width_mm": 160.0,
                              "camera_height_mm": 900.0}),
    ("param-1000-tilt4", {"face": "param", "nose_mm": 20.0, "camera_height_mm": 1000.0, "tilt_deg": 4.0}),
    ("seated-scan-850", {"scene": "seated", "face": "scan", "camera_distance_mm": 850.0,
                         "clip_mm": 1100.0}),
]
TARGETS = {"sigma_mm": 0.10, "sigma_deg": 0.10, "bias_mm": 0.3, "bias_deg": 0.2,
           "dev_mm": 0.5, "dev_deg": 0.4, "p50_ms": 4.0, "p99_ms": 10.0, "relative_deg": 3.0}


def eval_args(reference: str) -> SimpleNamespace:
    return SimpleNamespace(calib=None, roi=None, lost_after_s=1.0, min_nose_mm=6.0,
                           reference=reference, reference_seconds=1.0)


def scene_figures(name: str, kw: dict, seconds: float, folder: Path, motion: str = "six") -> dict:
    still = folder / f"{name}-reference-capture.npz"
    moved = folder / f"{name}-{motion}.npz"
    ref = folder / f"{name}-ref.npz"
    if not ref.exists():
        synthesize(still, 1.2, "still", seed=11, rgb=False, drop_rate=0.0, zero_rate=0.0, **kw)
        reference_cmd.run(SimpleNamespace(source=str(still), calib=None, mode=None, frame_timeout=None,
                                          roi=None, min_nose_mm=6.0, lost_after_s=1.0, out=str(ref),
                                          seconds=1.0, quiet=True, max_frames=None))
    synthesize(moved, seconds, motion, seed=12, rgb=False, **kw)
    _, series = evaluate(str(moved), eval_args(str(ref)))
    return series["pose"]


def check(fig) -> list[str]:
    fails = []
    if fig.bias is None:
        return ["no ok pose"]
    for i, axis in enumerate(P_AXES):
        unit = "mm" if axis.endswith("_mm") else "deg"
        if fig.sigma[i] > TARGETS[f"sigma_{unit}"]:
            fails.append(f"sigma {axis}")
        if abs(fig.bias[i]) > TARGETS[f"bias_{unit}"]:
            fails.append(f"bias {axis}")
        if fig.max_dev[i] > TARGETS[f"dev_{unit}"]:
            fails.append(f"max|e-b| {axis}")
    return fails


P_AXES = ("tx_mm", "ty_mm", "tz_mm", "roll_deg", "pitch_deg", "yaw_deg")


def relative_rotations(n_pairs: int, seed: int = 3) -> list[tuple[str, float, float, str]]:
    """(scene, true angle, |measured - true| angle of the relative rotation, status) per pair."""
    rng = np.random.default_rng(seed)
    out = []
    for scene, kw in (("scan-supine-750", {"face": "scan", "camera_height_mm": 750.0}),
                      ("scan-seated-850", {"face": "scan", "scene": "seated",
                                           "camera_distance_mm": 850.0, "clip_mm": 1100.0})):
        rig = KinectRig(seed=int(rng.integers(1 << 30)), **kw)
        from tracker.calibration import Calibration
        from tracker.recording import Frame
        from tracker.vision.pipeline import HeightTracker
        k = rig.intrinsics
        calib = Calibration(rig.table_plane, "rig")
        for _ in range(n_pairs):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            angle = float(rng.uniform(7.0, 15.0))
            # Pose A a little off rest, pose B turned by `angle` about `axis` from A.
            a = HeadPose(roll_deg=float(rng.uniform(-3, 3)), pitch_deg=float(rng.uniform(-3, 3)))
            ra = P.rotation_rpy_deg(a.roll_deg, a.pitch_deg, a.yaw_deg)
            rb = P.exp_so3(np.radians(angle) * axis) @ ra
            roll, pitch, yaw = P.rpy_deg(rb)
            b = HeadPose(roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw,
                         tx_mm=float(rng.uniform(-5, 5)), slide_mm=float(rng.uniform(-5, 5)))
            ht = HeightTracker(k, calib)
            da, _, _ = rig.render(a, colour=False)
            ma = ht.process(Frame(0, 0.0, da))
            if ma.tip_uv is None:
                out.append((scene, angle, float("nan"), "no face in frame A"))
                continue
            ref = P.average_surface([da], k, [ma.tip_uv], rig.table_plane)
            ht2 = HeightTracker(k, calib)
            db, _, _ = rig.render(b, colour=False)
            mb = ht2.process(Frame(0, 0.0, db))
            res = P.PoseTracker(ref).process(db, 0.0, mb.tip_uv)
            if res.status != "ok":
                out.append((scene, angle, float("nan"), f"{res.status}: {res.reason}"))
                continue
            true_motion = rig.camera_from_head(b) @ np.linalg.inv(rig.camera_from_head(a))
            err = P.rotation_angle_deg(res.camera_from_ref_motion[:3, :3].T @ true_motion[:3, :3])
            out.append((scene, angle, err, "ok"))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each six-DoF recording")
    ap.add_argument("--quick", action="store_true", help="3 scenes, 4 s, 3 pairs per scene")
    ap.add_argument("--scenes", help="comma-separated scene names (default: all)")
    ap.add_argument("--motions", default="six,still",
                    help="the head's motions, each a recording per scene (default six,still)")
    args = ap.parse_args()
    motions = [m for m in args.motions.split(",") if m]
    unknown = [m for m in motions if m not in ("six", "still")]
    if unknown or not motions:
        print(f"bench_pose: --motions takes six and/or still, not {args.motions!r}", file=sys.stderr)
        return 2
    scenes = SCENES
    if args.scenes:
        scenes = [s for s in SCENES if s[0] in args.scenes.split(",")]
    seconds, pairs = args.seconds, 8
    if args.quick:
        scenes, seconds, pairs = [SCENES[1], SCENES[3], SCENES[7]], 4.0, 3
    print(f"targets: sigma <= {TARGETS['sigma_mm']} mm / {TARGETS['sigma_deg']} deg, |bias| <= "
          f"{TARGETS['bias_mm']} mm / {TARGETS['bias_deg']} deg, max|e-b| <= {TARGETS['dev_mm']} mm / "
          f"{TARGETS['dev_deg']} deg; registration p50 <= {TARGETS['p50_ms']} ms, p99 <= "
          f"{TARGETS['p99_ms']} ms")
    wall_ok = cpu_ok = True
    with tempfile.TemporaryDirectory() as tmp:
        for (name, kw), motion in [(s, m) for m in motions for s in scenes]:
            try:
                fig = scene_figures(name, kw, seconds, Path(tmp), motion)
            except InputError as exc:
                print(f"\n{name} ({motion}): NOT measured: {exc}")
                continue
            fails = check(fig)
            print(f"\n{name} ({motion}): {fig.ok_frames} ok / {fig.held_frames} held / {fig.lost_frames} lost of "
                  f"{fig.frames};  registration p50 {fig.register_p50_ms:.2f} ms, p99 "
                  f"{fig.register_p99_ms:.2f} ms wall clock; CPU p50 {fig.register_cpu_p50_ms:.2f} ms, "
                  f"p99 {fig.register_cpu_p99_ms:.2f} ms")
            for line in fig.lines():
                if line.startswith(("pose error", "  ")):
                    print("   " + line)
            if fig.ok_frames > 2:
                # A sigma from n frames of white error is itself uncertain by 1 / sqrt(2 (n - 1)).
                print(f"   (each sigma from {fig.ok_frames} poses: +-{100 / np.sqrt(2 * (fig.ok_frames - 1)):.0f} % "
                      "one standard error)")
            print("   targets: " + ("met" if not fails else "NOT met: " + ", ".join(fails)))
            wall_ok &= fig.register_p50_ms <= TARGETS["p50_ms"] and fig.register_p99_ms <= TARGETS["p99_ms"]
            cpu_ok &= (fig.register_cpu_p50_ms <= TARGETS["p50_ms"]
                       and fig.register_cpu_p99_ms <= TARGETS["p99_ms"])
    print(f"\nspeed targets, one thread: CPU time {'met' if cpu_ok else 'NOT met'}; wall clock "
          f"{'met' if wall_ok else 'NOT met'} (load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores while it ran)")
    rel = relative_rotations(pairs)
    print(f"\nrelative rotation 7-15 deg, fresh start (target: within {TARGETS['relative_deg']} deg):")
    for scene, angle, err, status in rel:
        print(f"   {scene:16} true {angle:5.1f} deg   error {err:5.2f} deg   {status}")
    errs = np.array([e for _, _, e, s in rel if s == "ok"])
    n_ok = int(np.sum(errs <= TARGETS["relative_deg"])) if errs.size else 0
    print(f"   {n_ok} of {len(rel)} within {TARGETS['relative_deg']} deg"
          + (f"; max error {errs.max():.2f} deg" if errs.size else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
