"""Colour is read only when asked for: playback that never looks at it does not decode it."""

from __future__ import annotations

import numpy as np

from tracker.recording import Intrinsics, RecordingReader, RecordingWriter

K = Intrinsics(58.0, 58.0, 31.5, 23.5, 64, 48)


def _write(path, compress: bool):
    rng = np.random.default_rng(0)
    depth = [rng.integers(500, 900, (48, 64), dtype=np.uint16) for _ in range(5)]
    rgb = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(5)]
    with RecordingWriter(path, K, camera_height_mm=700.0, compress=compress) as w:
        for i in range(5):
            w.append(depth[i], i / 30, rgb[i])
    return depth, rgb


def test_uncompressed_colour_is_read_in_place_only_when_asked(tmp_path):
    depth, rgb = _write(tmp_path / "u.npz", compress=False)
    with RecordingReader(tmp_path / "u.npz") as r:
        frames = []
        for f in r.frames():
            assert f.rgb_loader is not None           # nothing decoded yet
            np.testing.assert_array_equal(f.depth_mm, depth[f.index])
            if f.index % 2 == 0:                       # every other frame asks for its colour
                np.testing.assert_array_equal(f.rgb, rgb[f.index])
                assert f.rgb_loader is None
            frames.append(f)
    assert [f.index for f in frames] == list(range(5))


def test_compressed_colour_is_still_there(tmp_path):
    _, rgb = _write(tmp_path / "c.npz", compress=True)
    with RecordingReader(tmp_path / "c.npz") as r:
        for f in r.frames():
            np.testing.assert_array_equal(f.rgb, rgb[f.index])
