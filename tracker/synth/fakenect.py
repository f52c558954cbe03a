"""A recording as a fakenect dump: INDEX.txt and d-WALLTIME-TICKS.pgm of raw 11-bit disparity, as a Kinect v1 sends it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..recording import RecordingReader
from ..sources import freenect_raw as raw

# The recorder names files by its wall clock; any positive base keeps fakenect pacing.
WALL_BASE_S = 1_000_000.0


def check_target(folder: str | os.PathLike, width: int, height: int) -> None:
    """Refuse a dump folder or size that `write_dump` would refuse, before anything is rendered."""
    out = Path(folder)
    if (width, height) != (raw.WIDTH, raw.HEIGHT):
        raise InputError(f"--fakenect needs 640x480 frames (fakenect plays no other size), "
                         f"not {width}x{height}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"--fakenect {out}: exists and is not an empty folder")
    if not out.parent.is_dir():
        raise InputError(f"--fakenect {out}: folder {out.parent} does not exist")


def write_dump(recording: str | os.PathLike, folder: str | os.PathLike) -> int:
    """Write the .npz `recording`'s depth frames into `folder` as a fakenect dump; frame count.

    Depth mm becomes the raw value whose libfreenect table depth is nearest (0 -> 2047, no
    reading), in host byte order behind record.c's one-line PGM header; frame i's file name
    carries the recorder wall time 1e6 + t_s and the Kinect timestamp t_s * 60 MHz (32 bits),
    so fakenect replays it at the recorded pace with the recorded stamps. Only 640x480
    recordings (the one mode fakenect plays).
    """
    out = Path(folder)
    with RecordingReader(recording) as rec:
        hd = rec.header
        check_target(out, hd.width, hd.height)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--fakenect {out}: {exc.strerror}") from None
        names = []
        for frame in rec.frames():
            name = f"d-{WALL_BASE_S + frame.t_s:f}-{raw.ticks_of(frame.t_s)}.pgm"
            disparity = raw.mm_to_raw(frame.depth_mm).astype(np.uint16)   # native order, as a Kinect
            with open(out / name, "wb") as f:
                f.write(raw.PGM_HEADER)
                f.write(np.ascontiguousarray(disparity).tobytes())
            names.append(name)
    (out / "INDEX.txt").write_text("".join(n + "\n" for n in names))
    return len(names)
