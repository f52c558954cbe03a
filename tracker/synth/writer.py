"""Write a whole synthetic recording, streaming, with Kinect timing: jitter, drops, empty frames."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError
from ..recording import RecordingReader, RecordingWriter
from .motion import get_motion
from .rig import HeadPose, KinectRig

CALIB_MODES = ("plane", "height", "none")


def frame_times(seconds: float, fps: float, jitter_ms: float, drop_rate: float,
                rng: np.random.Generator) -> np.ndarray:
    """Capture times (N,) s of the frames kept: nominal 1/fps slots with Gaussian jitter,
    a share `drop_rate` of slots dropped (absent), strictly increasing."""
    n_slots = max(1, int(round(seconds * fps)))
    period = 1.0 / fps
    jitter = rng.normal(0.0, jitter_ms * 1e-3, n_slots)
    # Clip to under half a period so the order of frames never changes.
    jitter = np.clip(jitter, -0.45 * period, 0.45 * period)
    t = np.arange(n_slots) * period + jitter
    t -= min(0.0, t[0])
    keep = rng.random(n_slots) >= drop_rate
    keep[0] = True  # a recording starts with its first frame
    return t[keep]


def synthesize(out_path: str | os.PathLike, seconds: float = 10.0, motion: str = "step", *,
               camera_height_mm: float = 710.0, tilt_deg: float = 0.0, pillow: bool = True,
               distractor: bool = False, calib: str = "plane", fps: float = 30.0,
               jitter_ms: float = 2.0, drop_rate: float = 0.02, zero_rate: float = 0.01,
               seed: int = 0, rgb: bool = True, compress: bool = False, width: int = 640,
               height: int = 480, progress: Callable[[int, int], None] | None = None,
               kind: str | None = None, **rig_options) -> Path:
    """Render `seconds` of `motion` to a spec recording at `out_path`; returns the path.

    Frames are written as they are rendered (memory does not grow with length). `calib`:
    "plane" stores table_plane and camera_height_mm, "height" only camera_height_mm,
    "none" neither. `progress(done, total)` is called after each frame. `rig_options` go to
    KinectRig (face, scene, clip_mm, ...); `kind` names the scene kind (only recorded in meta).
    Every frame carries truth_height_mm and truth_camera_from_head.
    """
    if calib not in CALIB_MODES:
        raise InputError(f"unknown calib mode {calib!r}: expected one of {', '.join(CALIB_MODES)}")
    if not (seconds > 0 and np.isfinite(seconds)):
        raise InputError(f"seconds must be positive, got {seconds}")
    if not 1.0 <= fps <= 120.0:
        raise InputError(f"fps {fps} is outside 1..120")
    for name, rate in (("drop rate", drop_rate), ("zero rate", zero_rate)):
        if not 0.0 <= rate < 1.0:
            raise InputError(f"{name} {rate} is outside [0, 1)")
    if jitter_ms < 0:
        raise InputError(f"jitter {jitter_ms} ms is negative")
    move = get_motion(motion)
    out = Path(out_path)
    # Refuse a bad output path before the scene is built, not after.
    if out.suffix != ".npz":
        raise InputError(f"{out}: a recording's name must end in .npz")
    from ..paths import check_outputs
    check_outputs({"--out": out})   # a folder, one that does not exist or cannot be written
    rig = KinectRig(camera_height_mm=camera_height_mm, tilt_deg=tilt_deg, pillow=pillow,
                    distractor=distractor, seed=seed, width=width, height=height, **rig_options)
    timing_rng = np.random.default_rng([seed, 1])
    times_s = frame_times(seconds, fps, jitter_ms, drop_rate, timing_rng)
    zero = timing_rng.random(len(times_s)) < zero_rate
    zero[0] = False  # the first frame shows the scene, so a tracker can find the head

    meta = {
        "device": "synthetic Kinect v1 (tracker.synth)",
        "motion": motion, "seconds": seconds, "fps": fps, "jitter_ms": jitter_ms,
        "drop_rate": drop_rate, "zero_rate": zero_rate, "seed": seed,
        "camera_height_mm": camera_height_mm, "tilt_deg": tilt_deg, "pillow": pillow,
        "distractor": distractor, "calib": calib, "width": width, "height": height,
        "kind": kind, "scene": rig.scene, "face": rig.face,
        "reference_plane": ("the table top" if rig.scene == "supine" else
                            "a vertical plane behind the head, touching the back of the skull at "
                            "rest; heights are distances toward the camera"),
        "disparity_noise_px": rig.disparity_noise_px, "dropout_rate": rig.dropout_rate,
        "rig_options": {k: v for k, v in rig_options.items() if isinstance(v, (bool, int, float, str))},
        "nose_tip_pixel_at_rest": ([round(c, 2) for c in rig.nose_tip_pixel(HeadPose())]
                                   if rig.has_head else None),
        "notes": "truth_height_mm is the nose-tip point's plane distance above the table; "
                 "truth_camera_from_head maps head-model points (head_nose_tip_mm is the tip) "
                 "to the camera frame",
        "head_nose_tip_mm": [float(c) for c in rig.head.nose_tip_mm] if rig.has_head else None,
    }
    writer = RecordingWriter(
        out_path, rig.intrinsics,
        table_plane=rig.table_plane if calib == "plane" else None,
        camera_height_mm=rig.camera_height_mm if calib in ("plane", "height") else None,
        meta=meta, compress=compress)
    blank = np.zeros((height, width), dtype=np.uint16)
    try:
        for i, t_s in enumerate(times_s):
            pose = move(float(t_s), float(seconds))
            depth, colour, truth = rig.render(pose, colour=rgb)
            writer.append(blank if zero[i] else depth, float(t_s), colour if rgb else None, truth,
                          rig.camera_from_head(pose))
            if progress is not None:
                progress(i + 1, len(times_s))
    except KeyboardInterrupt:
        writer.close()  # Ctrl-C keeps the frames rendered so far as a readable recording
        raise
    except BaseException:
        writer.abort()
        raise
    writer.close()
    return Path(out_path)


def repeat_recording(src: str | os.PathLike, dst: str | os.PathLike, n_frames: int) -> None:
    """A long recording at `dst`: `src`'s depth frames (and truth heights) repeated to `n_frames`
    at 30 Hz, uncompressed, no colour (rendering thousands of frames is slow; benchmarks)."""
    with RecordingReader(src) as r:
        frames = [(f.depth_mm.copy(), f.truth_height_mm) for f in r.frames()]
        k, plane = r.header.intrinsics, r.header.table_plane
    with RecordingWriter(dst, k, table_plane=plane) as w:
        for i in range(n_frames):
            d, t = frames[i % len(frames)]
            w.append(d, i / 30.0, None, t)
