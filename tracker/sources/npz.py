"""`--source FILE.npz`: a spec recording, streamed."""

from __future__ import annotations

from typing import Iterator

import numpy as np

from ..recording import Frame, RecordingReader
from .base import Source


class NpzSource(Source):
    def __init__(self, path: str):
        self.reader = RecordingReader(path)
        hd = self.reader.header
        self.intrinsics = hd.intrinsics
        self.table_plane = hd.table_plane
        self.camera_height_mm = hd.camera_height_mm
        self.meta = hd.meta
        self.n_frames = hd.n_frames
        self.description = f"{path} ({hd.n_frames} frames, {hd.width}x{hd.height})"

    @property
    def nominal_fps(self) -> float:
        # Worked out when asked: np.median's first call imports numpy.ma (~12 ms of start-up),
        # and playing a file needs only its timestamps.
        dt = np.diff(self.reader.header.timestamps_s)
        return float(1.0 / np.median(dt)) if dt.size else 30.0

    def frames(self) -> Iterator[Frame]:
        return self.reader.frames()

    def close(self) -> None:
        self.reader.close()
