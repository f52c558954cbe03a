"""Test helpers for the head pose: synthetic Kinect recordings of given 6-DoF head poses."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np


def write_pose_recording(path: Path, poses: Sequence, *, paint: Callable | None = None,
                         fps: float = 30.0, seed: int = 0, **rig_options) -> Path:
    """Frame i shows the head at `poses[i]` (tracker.synth.HeadPose), at i / fps s, with its
    truth_camera_from_head; `paint(i, depth, rig, pose)` may change a frame's depth in place
    (a hand over the face)."""
    from tracker.recording import RecordingWriter
    from tracker.synth import KinectRig

    rig = KinectRig(seed=seed, **rig_options)
    with RecordingWriter(path, rig.intrinsics, table_plane=rig.table_plane,
                         camera_height_mm=rig.camera_height_mm, meta={"test": "pose"}) as w:
        for i, pose in enumerate(poses):
            depth, _, truth = rig.render(pose, colour=False)
            if paint is not None:
                paint(i, depth, rig, pose)
            w.append(depth, i / fps, None, truth, rig.camera_from_head(pose))
    return path


def hand_over_face(depth: np.ndarray, rig, pose, cover: float = 1.0, seed: int = 0) -> None:
    """A flat hand 50 mm in front of the nose tip, 110 x 90 mm (times `cover`), over the face."""
    u, v, z = rig.nose_tip_pixel(pose)
    k = rig.intrinsics
    ru = 55.0 * cover * k.fx / (z - 50.0)
    rv = 45.0 * cover * k.fy / (z - 50.0)
    vv, uu = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    inside = ((uu - u) / ru) ** 2 + ((vv - v) / rv) ** 2 <= 1.0
    rng = np.random.default_rng(seed)
    palm = z - 50.0 + 0.02 * (uu - u) + rng.normal(0.0, 1.0, depth.shape)
    depth[inside] = np.rint(palm[inside]).astype(np.uint16)
