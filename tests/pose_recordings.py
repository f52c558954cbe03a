"""Test helpers for the head pose: synthetic Kinect recordings of given 6-DoF head poses."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence


def write_pose_recording(path: Path, poses: Sequence, *, covered: Sequence[int] = (),
                         fps: float = 30.0, seed: int = 0, **rig_options) -> Path:
    """Frame i shows the head at `poses[i]` (tracker.synth.HeadPose), at i / fps s, with its
    truth_camera_from_head; frames in `covered` have the synthetic Kinect's hand over the face
    (the same scene otherwise)."""
    from tracker.recording import RecordingWriter
    from tracker.synth import KinectRig

    rig = KinectRig(seed=seed, **rig_options)
    hand = KinectRig(seed=seed + 1, hand_over_face=True, **rig_options) if covered else None
    with RecordingWriter(path, rig.intrinsics, table_plane=rig.table_plane,
                         camera_height_mm=rig.camera_height_mm, meta={"test": "pose"}) as w:
        for i, pose in enumerate(poses):
            r = hand if i in covered else rig
            depth, _, truth = r.render(pose, colour=False)
            w.append(depth, i / fps, None, truth, r.camera_from_head(pose))
    return path


def capture_reference(folder: Path, n_frames: int, seconds: float) -> tuple[Path, Path]:
    """`tracker reference` from a still head (noise seed 3) of n_frames: (recording, reference)."""
    from tracker.synth import HeadPose

    from .util import run_cli

    still = write_pose_recording(folder / "still.npz", [HeadPose()] * n_frames, seed=3)
    ref = folder / "rest-ref.npz"
    proc = run_cli("reference", "--source", str(still), "--out", str(ref), "--seconds", str(seconds),
                   "--quiet", timeout=120)
    assert proc.returncode == 0, proc.stderr
    return still, ref
