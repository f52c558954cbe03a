"""Test helpers: the real CLI in a subprocess, and small synthetic recordings on disk."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 120,
            module: str = "tracker", check: bool = False) -> subprocess.CompletedProcess:
    """Run `python -m tracker ARGS` as a user would; returns the finished process."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\n{proc.stderr}")
    return proc


def write_rig_recording(path: Path, n_frames: int, *, lift_mm=lambda i: 0.0, zero_frames=(),
                        calib: str = "plane", rgb: bool = True, skip: int = 0,
                        **rig_options) -> Path:
    """A recording rendered by the synthetic Kinect, frame i at i/30 s; `skip` frames are
    rendered (depth only, as `benchmarks/bench_acquisition.py` renders) and left out first."""
    from tracker.recording import RecordingWriter
    from tracker.synth import HeadPose, KinectRig

    rig = KinectRig(**rig_options)
    for _ in range(skip):
        rig.render(HeadPose(), colour=False)
    plane = rig.table_plane if calib == "plane" else None
    height = rig.camera_height_mm if calib in ("plane", "height") else None
    with RecordingWriter(path, rig.intrinsics, table_plane=plane, camera_height_mm=height,
                         meta={"test": True}) as w:
        for i in range(n_frames):
            depth, colour, truth = rig.render(HeadPose(lift_mm=lift_mm(i)))
            if i in zero_frames:
                depth = np.zeros_like(depth)
            w.append(depth, i / 30.0, colour if rgb else None, truth)
    return path


def write_kind_recording(path: Path, kind: str, seconds: float = 0.5, *, width: int = 320,
                         height: int = 240, **overrides) -> Path:
    """A recording of the named scene kind (tracker.synth.scenes.SCENES), `overrides` on top:
    synthesize() keywords, e.g. motion="six", rgb=False, drop_rate=0.0."""
    from tracker.synth import synthesize
    from tracker.synth.scenes import scene_kind

    opts = scene_kind(kind)
    opts.update(overrides)
    motion = opts.pop("motion", "step")
    return synthesize(path, seconds, motion, width=width, height=height, kind=kind, **opts)


def stop_processes(procs, grace_s: float = 15.0) -> None:
    """SIGTERM every process still running, wait up to grace_s for each, SIGKILL the stragglers."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
