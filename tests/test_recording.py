"""Recordings per spec/recording-npz.md: round trips, streaming, and every way a file can break it."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tracker.errors import RecordingError
from tracker.recording import Intrinsics, RecordingReader, RecordingWriter

from .util import run_cli

K = Intrinsics(580.0, 580.0, 31.5, 23.5, 64, 48)


def good_members(n: int = 5, h: int = 48, w: int = 64) -> dict:
    rng = np.random.default_rng(0)
    return {
        "format_version": np.array(1),
        "depth": rng.integers(400, 900, (n, h, w)).astype(np.uint16),
        "timestamps": np.arange(n) / 30.0,
        "intrinsics": np.array([580.0, 580.0, w / 2 - 0.5, h / 2 - 0.5]),
        "camera_height_mm": np.array(710.0),
    }


def test_round_trip_keeps_every_member(tmp_path):
    path = tmp_path / "r.npz"
    rng = np.random.default_rng(1)
    depth = rng.integers(0, 3000, (7, 48, 64)).astype(np.uint16)
    rgb = rng.integers(0, 255, (7, 48, 64, 3)).astype(np.uint8)
    plane = np.array([0.0, 0.6, -0.8, 700.0])
    with RecordingWriter(path, K, table_plane=plane, camera_height_mm=700.0,
                         meta={"device": "test"}, compress=True) as w:
        for i in range(7):
            w.append(depth[i], 100.0 + i / 30, rgb[i], 245.0 + i)
    # Any numpy reader sees a plain spec file.
    with np.load(path) as z:
        assert int(z["format_version"]) == 1
        np.testing.assert_array_equal(z["depth"], depth)
        np.testing.assert_array_equal(z["rgb"], rgb)
        np.testing.assert_allclose(z["table_plane"], plane)
        assert z["timestamps"].dtype == np.float64 and z["intrinsics"].dtype == np.float64
    with RecordingReader(path) as r:
        assert r.header.n_frames == 7 and r.header.meta == {"device": "test"}
        frames = list(r.frames())
    assert [f.index for f in frames] == list(range(7))
    np.testing.assert_array_equal(np.stack([f.depth_mm for f in frames]), depth)
    np.testing.assert_array_equal(np.stack([f.rgb for f in frames]), rgb)
    np.testing.assert_allclose([f.truth_height_mm for f in frames], 245.0 + np.arange(7))


@pytest.mark.parametrize("saver", [np.savez, np.savez_compressed])
def test_files_written_by_others_play(tmp_path, saver):
    m = good_members()
    m["extra_member_we_ignore"] = np.arange(3)
    m["meta"] = np.array("free text, not JSON")
    saver(tmp_path / "o.npz", **m)
    with RecordingReader(tmp_path / "o.npz") as r:
        got = np.stack([f.depth_mm for f in r.frames()])
        assert r.header.meta == {"text": "free text, not JSON"}
    np.testing.assert_array_equal(got, m["depth"])


def test_big_endian_and_fortran_order_still_play(tmp_path):
    m = good_members()
    depth = m["depth"]
    m["depth"] = np.asfortranarray(depth.astype(">u2"))
    np.savez(tmp_path / "f.npz", **m)
    with RecordingReader(tmp_path / "f.npz") as r:
        got = np.stack([f.depth_mm for f in r.frames()])
    np.testing.assert_array_equal(got, depth)


@pytest.mark.parametrize("saver", [np.savez, np.savez_compressed])
def test_fortran_ordered_members_play_in_bounded_memory(tmp_path, saver, monkeypatch):
    """Readers must stream (spec/recording-npz.md): a Fortran-ordered member's frames are
    strided across all of it, and loading it whole held the whole recording in memory
    (here 7.9-8.5 MB at the peak; now 0.4 MB)."""
    import tracemalloc

    import tracker.recording as recording

    n = 480
    m = good_members(n)
    depth = m["depth"]
    rgb = np.random.default_rng(2).integers(0, 255, (n, 48, 64, 3)).astype(np.uint8)
    m["depth"] = np.asfortranarray(depth.astype(">u2"))
    m["rgb"] = np.asfortranarray(rgb)
    saver(tmp_path / "f.npz", **m)
    monkeypatch.setattr(recording, "FORTRAN_CHUNK_BYTES", 64 * 1024)
    got_d, got_c = [], []
    with RecordingReader(tmp_path / "f.npz") as r:
        tracemalloc.start()
        for f in r.frames():
            assert f.depth_mm.flags.c_contiguous and f.rgb.flags.c_contiguous
            got_d.append(f.depth_mm[::7, ::5].copy())
            got_c.append(f.rgb[::7, ::5].copy())
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    np.testing.assert_array_equal(np.stack(got_d), depth[:, ::7, ::5])
    np.testing.assert_array_equal(np.stack(got_c), rgb[:, ::7, ::5])
    # The colour member alone is 4.4 MB: a few chunks and frames are held, never the member.
    assert peak < rgb.nbytes / 8, peak


def test_fortran_order_falls_back_to_the_system_folder_when_there_is_no_room_beside(
        tmp_path, monkeypatch):
    """The frame-order copy goes beside the recording; a full disk there (ENOSPC) read as a
    corrupt archive."""
    import errno

    import tracker.recording as recording

    m = good_members(6)
    m["depth"] = np.asfortranarray(m["depth"])
    (tmp_path / "rec").mkdir()
    np.savez(tmp_path / "rec" / "f.npz", **m)
    real = recording._FrameFiles._frame_order
    used = []

    def full_beside(self, member):
        used.append(self.tmp.parent)
        if self.tmp.parent == tmp_path / "rec":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, member)

    monkeypatch.setattr(recording._FrameFiles, "_frame_order", full_beside)
    with RecordingReader(tmp_path / "rec" / "f.npz") as r:
        got = np.stack([f.depth_mm for f in r.frames()])
    np.testing.assert_array_equal(got, m["depth"])
    assert used[0] == tmp_path / "rec" and used[1] != tmp_path / "rec"
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == ["f.npz"]


def test_a_recording_that_cannot_be_written_keeps_its_frames(tmp_path, monkeypatch):
    """A full disk at the assembly: a failure (exit 1, not bad input), the frames' folder kept
    and the error names the line that rebuilds the file from it."""
    import errno

    import tracker.recording as recording
    from tracker.errors import InputError, TrackerError

    m = good_members(4)
    w = RecordingWriter(tmp_path / "r.npz", K)
    for i in range(4):
        w.append(m["depth"][i], i / 30.0)
    real = recording._assemble

    def full(*_args, **_kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recording, "_assemble", full)
    with pytest.raises(TrackerError) as got:
        w.close()
    assert not isinstance(got.value, InputError)
    assert "No space left on device" in str(got.value) and "4 frames are kept" in str(got.value)
    (partial,) = [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    assert f"tracker recover {partial} --out NEW.npz" in str(got.value)
    monkeypatch.setattr(recording, "_assemble", real)
    assert recording.recover_partial(partial, tmp_path / "back.npz") == 4
    with RecordingReader(tmp_path / "back.npz") as r:
        np.testing.assert_array_equal(np.stack([f.depth_mm for f in r.frames()]), m["depth"])


def test_recover_refuses_a_folder_still_written_and_an_out_inside_it(tmp_path):
    """`tracker recover` on the folder of a recorder that still runs took its frames away (the
    recorder then said they were kept, and 92 of 141 were lost); an --out inside the folder was
    removed with it. Both are refused in one line, and the folder stays as it was."""
    import os

    from .util import run_cli

    m = good_members(3)
    w = RecordingWriter(tmp_path / "r.npz", K)
    for i in range(3):
        w.append(m["depth"][i], i / 30.0)
    (partial,) = [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    before = sorted((p.name, p.stat().st_size) for p in partial.iterdir())
    busy = run_cli("recover", str(partial), "--out", "x.npz", cwd=tmp_path)
    assert busy.returncode == 2 and len(busy.stderr.strip().splitlines()) == 1, busy.stderr
    assert "still being written by a running recorder" in busy.stderr
    assert f"pid {os.getpid()}" in busy.stderr
    os.close(w._lock)   # as a hard kill does: the kernel lets the lock go with the process
    inside = run_cli("recover", str(partial), "--out", str(partial / "x.npz"), cwd=tmp_path)
    assert inside.returncode == 2 and len(inside.stderr.strip().splitlines()) == 1, inside.stderr
    assert "inside the folder" in inside.stderr
    assert sorted((p.name, p.stat().st_size) for p in partial.iterdir()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [partial.name]
    ok = run_cli("recover", str(partial), "--out", "x.npz", cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    with RecordingReader(tmp_path / "x.npz") as r:
        np.testing.assert_array_equal(np.stack([f.depth_mm for f in r.frames()]), m["depth"][:3])
    assert not partial.exists()


def test_recover_builds_beside_its_out_and_keeps_the_frames_when_that_fails(tmp_path, monkeypatch):
    """The recording was assembled inside the partial folder, so a folder on a full disk could
    not be recovered onto another one (three chained tracebacks). Now it is built beside --out;
    a failure there is one line, exit 1, with the frames kept and nothing left beside --out."""
    import errno
    import os

    import tracker.recording as recording
    from tracker.errors import InputError, TrackerError

    m = good_members(4)
    w = RecordingWriter(tmp_path / "r.npz", K)
    for i in range(4):
        w.append(m["depth"][i], i / 30.0)
    for fp in (w._depth, w._frames):
        fp.close()
    os.close(w._lock)   # a hard kill
    (partial,) = [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    elsewhere = tmp_path / "other"
    elsewhere.mkdir()
    real, parts = recording._write_npz, []

    def full(part, *args):
        parts.append(part)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recording, "_write_npz", full)
    with pytest.raises(TrackerError) as got:
        recording.recover_partial(partial, elsewhere / "back.npz")
    assert not isinstance(got.value, InputError)
    assert "No space left on device" in str(got.value) and str(partial) in str(got.value)
    assert parts[0].parent == elsewhere and list(elsewhere.iterdir()) == []
    assert partial.is_dir()

    def spy(part, *args):
        parts.append(part)
        return real(part, *args)

    monkeypatch.setattr(recording, "_write_npz", spy)
    assert recording.recover_partial(partial, elsewhere / "back.npz") == 4
    assert parts[1].parent == elsewhere and not partial.exists()
    assert [p.name for p in elsewhere.iterdir()] == ["back.npz"]


def test_a_timestamps_header_claiming_a_huge_shape_is_refused_before_it_is_read(tmp_path):
    """A timestamps member whose header claims 10^12 values asked numpy for 7 TiB (exit 1, a
    traceback): its shape is judged from the header, in one line and exit 2."""
    from numpy.lib import format as npformat

    m = good_members(3)
    path = tmp_path / "huge.npz"
    with zipfile.ZipFile(path, "w") as zf:
        for name, arr in m.items():
            with zf.open(name + ".npy", "w") as fp:
                if name == "timestamps":
                    npformat.write_array_header_1_0(
                        fp, {"descr": "<f8", "fortran_order": False, "shape": (10 ** 12,)})
                    fp.write(arr.astype("<f8").tobytes())
                else:
                    npformat.write_array(fp, arr)
    with pytest.raises(RecordingError, match=r"timestamps has shape \(1000000000000,\), expected \(3,\)"):
        RecordingReader(path)
    proc = run_cli("--source", str(path), "--fast", "--no-zenoh", cwd=tmp_path)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_meta_nested_beyond_the_json_decoder_is_kept_as_text(tmp_path):
    """`meta` is free JSON text (spec): one nested 100000 deep ended in a RecursionError."""
    m = good_members(2)
    m["meta"] = np.array("[" * 100000 + "]" * 100000)
    np.savez(tmp_path / "deep.npz", **m)
    with RecordingReader(tmp_path / "deep.npz") as r:
        assert r.header.meta["text"].startswith("[[[") and len(list(r.frames())) == 2


def test_writer_refuses_what_the_spec_forbids(tmp_path):
    with RecordingWriter(tmp_path / "w.npz", K) as w:
        w.append(np.zeros((48, 64), np.uint16), 1.0)
        with pytest.raises(RecordingError, match="not after"):
            w.append(np.zeros((48, 64), np.uint16), 1.0)
        with pytest.raises(RecordingError, match="depth is"):
            w.append(np.zeros((10, 10), np.uint16), 2.0)
    assert RecordingReader(tmp_path / "w.npz").header.n_frames == 1
    # No frames: nothing is written, and no temporary folder is left behind.
    assert RecordingWriter(tmp_path / "empty.npz", K).close() is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.npz"]


def _zip_without(src: dict, drop: str, path: Path) -> None:
    np.savez(path, **{k: v for k, v in src.items() if k != drop})


def _bad_files(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, a word the error line must contain)."""
    out: dict[str, tuple[Path, str]] = {}
    good = good_members()

    def variant(name, word, **changes):
        m = dict(good)
        for k, v in changes.items():
            if v is None:
                m.pop(k)
            else:
                m[k] = v
        p = tmp / f"{name}.npz"
        np.savez(p, **m)
        out[name] = (p, word)

    (tmp / "notzip.npz").write_text("this is not a zip archive\n")
    out["not_a_zip"] = (tmp / "notzip.npz", "not a zip")
    (tmp / "empty.npz").write_bytes(b"")
    out["empty_file"] = (tmp / "empty.npz", "empty")
    out["missing_file"] = (tmp / "nowhere.npz", "no such file")
    variant("missing_depth", "missing", depth=None)
    variant("missing_intrinsics", "missing", intrinsics=None)
    variant("depth_float", "dtype", depth=good["depth"].astype(np.float32))
    variant("depth_int16", "dtype", depth=good["depth"].astype(np.int16))
    variant("depth_2d", "shape", depth=good["depth"][0])
    variant("ts_float32", "dtype", timestamps=good["timestamps"].astype(np.float32))
    variant("ts_short", "shape", timestamps=good["timestamps"][:3])
    variant("ts_decreasing", "increasing", timestamps=good["timestamps"][::-1].copy())
    variant("ts_repeated", "increasing", timestamps=np.array([0.0, 0.1, 0.1, 0.2, 0.3]))
    variant("ts_nan", "NaN", timestamps=np.array([0.0, np.nan, 0.2, 0.3, 0.4]))
    variant("intrinsics_neg", "intrinsics", intrinsics=np.array([-580.0, 580.0, 31.5, 23.5]))
    variant("intrinsics_3", "shape", intrinsics=np.array([580.0, 580.0, 31.5]))
    variant("intrinsics_pp", "principal point", intrinsics=np.array([580.0, 580.0, 900.0, 23.5]))
    variant("version_2", "format_version", format_version=np.array(2))
    variant("zero_frames", "no frames", depth=np.zeros((0, 48, 64), np.uint16),
            timestamps=np.zeros(0))
    variant("rgb_shape", "rgb", rgb=np.zeros((5, 48, 64), np.uint8))
    variant("plane_not_unit", "unit", table_plane=np.array([0.0, 0.0, -2.0, 700.0]))
    variant("plane_camera_below", "below", table_plane=np.array([0.0, 0.0, 1.0, -700.0]))
    variant("camera_height_neg", "camera_height_mm", camera_height_mm=np.array(-3.0))
    variant("truth_shape", "truth_height_mm", truth_height_mm=np.zeros(2))
    # Truncated: the archive cut in the middle of the depth member, and at its very end.
    whole = io.BytesIO()
    np.savez(whole, **good)
    data = whole.getvalue()
    (tmp / "trunc_mid.npz").write_bytes(data[: len(data) // 2])
    out["truncated_mid"] = (tmp / "trunc_mid.npz", "truncated")
    (tmp / "trunc_end.npz").write_bytes(data[:-30])
    out["truncated_end"] = (tmp / "trunc_end.npz", "truncated")
    # A member that is not an .npy array at all.
    p = tmp / "garbage_member.npz"
    with zipfile.ZipFile(p, "w") as zf:
        for k, v in good.items():
            if k == "depth":
                zf.writestr("depth.npy", b"garbage, not npy")
            else:
                buf = io.BytesIO()
                np.save(buf, v)
                zf.writestr(k + ".npy", buf.getvalue())
    out["garbage_member"] = (p, "depth")
    return out


def test_every_broken_file_is_refused_in_the_reader(tmp_path):
    for name, (path, word) in _bad_files(tmp_path).items():
        with pytest.raises(RecordingError) as info:
            with RecordingReader(path) as r:
                for _ in r.frames():
                    pass
        assert word.lower() in str(info.value).lower(), (name, str(info.value))


def test_every_broken_file_gets_one_line_and_exit_2_from_the_cli(tmp_path):
    for name, (path, word) in _bad_files(tmp_path).items():
        proc = run_cli("--source", str(path), "--fast", "--no-zenoh", cwd=tmp_path)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, (name, proc.stderr)
        assert len(lines) == 1 and "Traceback" not in proc.stderr, (name, proc.stderr)
        assert word.lower() in lines[0].lower(), (name, lines[0])


def test_a_file_corrupt_mid_play_keeps_what_was_published(tmp_path, step_recording):
    """Damage deep inside the depth data shows only when the member's CRC is checked, at its
    end: every row published before that stays in the CSV, and the exit is 2 with one line."""
    data = bytearray(step_recording.read_bytes())
    with zipfile.ZipFile(step_recording) as zf:
        info = zf.getinfo("depth.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    middle = start + info.compress_size // 2
    data[middle:middle + 64] = bytes(64)
    bad = tmp_path / "damaged.npz"
    bad.write_bytes(bytes(data))
    proc = run_cli("--source", str(bad), "--fast", "--no-zenoh", "--quiet", "--csv", "h.csv",
                   cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "corrupt" in lines[0], proc.stderr
    rows = (tmp_path / "h.csv").read_text().splitlines()
    assert rows[0] == "seq,t,height_mm,status,z_mm,region_height_mm"
    assert len(rows) > 10 and all(r.count(",") == 5 for r in rows)


def test_damage_in_the_last_frame_stops_before_it_is_published(tmp_path, step_recording):
    """The depth member's CRC-32 covers every byte, the last frame's too: the damage is
    found before that frame is played, so the CSV has a row for every frame but the last."""
    data = bytearray(step_recording.read_bytes())
    with zipfile.ZipFile(step_recording) as zf:
        info = zf.getinfo("depth.npy")
    with RecordingReader(step_recording) as r:
        n_frames = r.header.n_frames
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    end = start + info.compress_size
    data[end - 40:end - 8] = bytes(b ^ 0x5A for b in data[end - 40:end - 8])
    bad = tmp_path / "damaged-end.npz"
    bad.write_bytes(bytes(data))
    proc = run_cli("--source", str(bad), "--fast", "--no-zenoh", "--quiet", "--csv", "h.csv",
                   cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "corrupt" in lines[0] and "Traceback" not in proc.stderr, proc.stderr
    rows = (tmp_path / "h.csv").read_text().splitlines()
    assert len(rows) == 1 + n_frames - 1


def test_a_file_cut_short_while_playing_stops_at_the_frame_it_lost(tmp_path):
    """The file checked when opened, then cut inside frame 13 while playing (another
    program overwrote it): frames 0-12 play, then one clear error."""
    import os
    rng = np.random.default_rng(1)
    p = tmp_path / "cut.npz"
    with RecordingWriter(p, K, camera_height_mm=700.0) as w:
        for i in range(20):
            w.append(rng.integers(0, 2000, (48, 64)).astype(np.uint16), i / 30.0)
    with zipfile.ZipFile(p) as zf:
        info = zf.getinfo("depth.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    with RecordingReader(p) as r:
        data_start = start + r._members["depth"].data_offset
        os.truncate(p, data_start + 13 * 48 * 64 * 2 + 100)
        got = []
        with pytest.raises(RecordingError, match="truncated archive: depth ends at frame 13"):
            for f in r.frames():
                got.append(f.index)
    assert got == list(range(13))
