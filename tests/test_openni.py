"""OpenNI2 sources against the real runtime: its DummyDevice, `.oni` recordings of it, and the errors."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from tracker.errors import DeviceError, InputError
from tracker.recording import RecordingReader
from tracker.sources import openni as oni_src
from tracker.sources import openni_oni

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 60      # every runtime call runs in a child process under this limit
# Every test here may start a child process: each is bounded (two child runs at most).
pytestmark = pytest.mark.timeout(2 * TIMEOUT_S + 30)


def _runtime_missing() -> str | None:
    if importlib.util.find_spec("openni") is None:
        return "the openni Python bindings are not installed (pip install openni)"
    from tracker.sources import openni_runtime
    try:
        openni_runtime.find_library()
    except DeviceError as exc:
        return str(exc)
    return None


MISSING = _runtime_missing()
needs_runtime = pytest.mark.skipif(MISSING is not None, reason=f"OpenNI2 runtime: {MISSING}")


def run_py(tmp_path: Path, code: str, *args: str, env_extra: dict | None = None,
           name: str = "script.py") -> subprocess.CompletedProcess:
    """Run `code` as a script in a child process (OpenNI2 can crash or hang its process)."""
    script = tmp_path / name
    script.write_text(textwrap.dedent(code))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.update(env_extra or {})
    return subprocess.run([sys.executable, str(script), *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=TIMEOUT_S)


def run_tracker(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "tracker", *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=TIMEOUT_S)


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    return lines[0]


# The spec is opened the way the CLI opens it: one line and exit status 2 on bad input.
GUARDED_OPEN = """
    import sys
    from tracker.cli import guarded
    from tracker.sources import open_source

    def run():
        with open_source(sys.argv[1]) as src:
            for _ in src.frames():
                pass
        return 0
    raise SystemExit(guarded("tracker", run))
"""

# Frames of a source saved raw (np.savez), so the checks below run on what the source gave.
CAPTURE = """
    import json, sys
    import numpy as np
    from tracker.sources import open_source

    spec, out, n_max = sys.argv[1], sys.argv[2], int(sys.argv[3])
    src = open_source(spec)
    depth, rgb, t = [], [], []
    try:
        for fr in src.frames():
            depth.append(fr.depth_mm); rgb.append(fr.rgb); t.append(fr.t_s)
            assert fr.index == len(t) - 1
            if len(t) >= n_max:
                break
        info = {"description": src.description, "meta": src.meta, "live": src.live,
                "nominal_fps": src.nominal_fps, "intrinsics": list(src.intrinsics.as_array()),
                "size": [src.intrinsics.width, src.intrinsics.height],
                "temp_dir": str(getattr(src, "_temp_dir", None))}
    finally:
        src.close()
    info["temp_dir_left"] = info["temp_dir"] != "None" and __import__("os").path.exists(info["temp_dir"])
    colour = {"rgb": np.stack(rgb)} if rgb and all(c is not None for c in rgb) else {}
    np.savez(out, depth=np.stack(depth), t=np.array(t), **colour)
    print(json.dumps(info))
"""

RECORD_ONI = """
    import sys, time
    from tracker.sources import openni_runtime

    path, n_frames = sys.argv[1], int(sys.argv[2])
    openni2 = openni_runtime.acquire()
    dev = openni2.Device(b"Dummy")
    depth, colour = dev.create_depth_stream(), dev.create_color_stream()
    rec = openni2.Recorder(path.encode())
    rec.attach(depth, False)
    rec.attach(colour, False)
    depth.start(); colour.start(); rec.start()
    n, t_end = 0, time.monotonic() + 20
    while n < n_frames and time.monotonic() < t_end:
        if openni2.wait_for_any_stream([depth], 1.0) is not None:
            depth.read_frame().close()
            n += 1
    # Streams stop before the recorder is destroyed: destroying it while frames still
    # arrive deadlocked OpenNI2 2.2 (1 run in 15 here: oniRecorderDestroy against the
    # DummyDevice thread's frame callback); stopped first, 45 of 45 runs finished.
    rec.stop()
    depth.stop(); colour.stop(); time.sleep(0.1)
    rec.close()
    depth.close(); colour.close(); dev.close()
    openni_runtime.release()
    print(n)
"""


def check_dummy_depth(depth: np.ndarray) -> None:
    """DummyDevice's depth: row 0 is 2000 mm; a disc whose pixel (x, y) is 1000 + 3 (x - y) mm."""
    assert depth.dtype == np.uint16 and depth.ndim == 3 and depth.shape[1:] == (240, 320)
    assert np.all(depth[:, 0, :] == 2000)
    for d in depth:
        ys, xs = np.nonzero(d[1:])
        ys = ys + 1
        assert xs.size > 0, "no disc in a frame"
        # Un-mirrored and in mm: a flipped image or a 100 um scale would break this equality.
        np.testing.assert_array_equal(d[ys, xs].astype(int), 1000 + 3 * (xs - ys))


def check_dummy_rgb(rgb: np.ndarray) -> None:
    """DummyDevice's colour: a disc with r = 255 x / 320, g = 255 y / 240, b = 255 (320 - x) / 320."""
    assert rgb.dtype == np.uint8 and rgb.shape[1:] == (240, 320, 3)
    assert np.all(rgb[:, 0, 0, 2] == 255)
    for c in rgb:
        mask = c.any(axis=2)
        mask[0, 0] = False
        ys, xs = np.nonzero(mask)
        assert xs.size > 0
        np.testing.assert_array_equal(c[ys, xs, 0], (255 * xs) // 320)
        np.testing.assert_array_equal(c[ys, xs, 1], (255 * ys) // 240)
        np.testing.assert_array_equal(c[ys, xs, 2], (255 * (320 - xs)) // 320)


def disc_centres(depth: np.ndarray) -> np.ndarray:
    """(N, 2) x, y of the DummyDevice depth disc's centre in each frame, pixels.

    The disc is the pixels within sqrt(70) of the centre, so its lowest-right pixel is the
    centre + 8 (the disc starts clipped at the top-left corner, so a mean would be biased).
    """
    out = []
    for d in depth:
        ys, xs = np.nonzero(d[1:])
        out.append((xs.max() - 8, ys.max() + 1 - 8))
    return np.array(out)


# -- pure helpers ---------------------------------------------------------------------------
def test_parse_mode_reads_and_refuses():
    assert oni_src.parse_mode("320x240@60") == oni_src.Mode(320, 240, 60)
    assert oni_src.parse_mode(" 640X480 ") == oni_src.Mode(640, 480, 30)
    for bad in ("640x480@", "vga", "0x480@30", "640x480@0", "640*480"):
        with pytest.raises(InputError, match="WIDTHxHEIGHT@FPS"):
            oni_src.parse_mode(bad)


def test_nearest_mode_prefers_size_then_fps_then_format():
    M = oni_src.Mode
    offered = [M(320, 240, 30, 100), M(640, 480, 30, 101), M(640, 480, 30, 100),
               M(640, 480, 60, 100), M(1280, 1024, 30, 100), M(640, 480, 30, 102)]
    pick = oni_src.nearest_mode
    assert pick(M(640, 480, 30), offered, oni_src.DEPTH_FORMATS) == M(640, 480, 30, 100)
    assert pick(M(640, 480, 55), offered, oni_src.DEPTH_FORMATS) == M(640, 480, 60, 100)
    assert pick(M(300, 200, 30), offered, oni_src.DEPTH_FORMATS) == M(320, 240, 30, 100)
    only_shift = [M(640, 480, 30, 102), M(640, 480, 30, 103)]
    assert pick(M(640, 480, 30), only_shift, oni_src.DEPTH_FORMATS) is None


def test_intrinsics_from_fov_matches_the_pinhole_relation():
    k = oni_src.intrinsics_from_fov(640, 480, math.radians(58.5), math.radians(45.6))
    assert k.width == 640 and k.height == 480 and (k.cx, k.cy) == (320.0, 240.0)
    # The image edge sits at half the field of view.
    assert math.degrees(2 * math.atan(320 / k.fx)) == pytest.approx(58.5)
    assert math.degrees(2 * math.atan(240 / k.fy)) == pytest.approx(45.6)


def test_depth_conversion_handles_stride_and_100um():
    w, h, stride = 4, 3, 12                          # 4 bytes of row padding
    raw = np.zeros((h, stride // 2), np.uint16)
    raw[:, :w] = [[0, 10, 14, 15], [16, 25, 9995, 65535], [1, 4, 5, 6]]
    raw[:, w:] = 7777                                # padding must not leak in
    buf = np.frombuffer(raw.tobytes(), np.uint8)
    mm = oni_src.depth_to_mm(buf, w, h, stride, oni_src.PF_DEPTH_1_MM)
    np.testing.assert_array_equal(mm, raw[:, :w])
    um = oni_src.depth_to_mm(buf, w, h, stride, oni_src.PF_DEPTH_100_UM)
    np.testing.assert_array_equal(um, [[0, 1, 1, 2], [2, 3, 1000, 6554], [0, 0, 1, 1]])
    assert um.dtype == np.uint16
    with pytest.raises(DeviceError, match="SHIFT_9_2"):
        oni_src.depth_to_mm(buf, w, h, stride, oni_src.PF_SHIFT_9_2)


def test_colour_conversion_rgb_with_stride_and_yuyv():
    w, h, stride = 2, 2, 9
    rows = np.arange(h * stride, dtype=np.uint8).reshape(h, stride)
    rgb = oni_src.colour_to_rgb(rows.reshape(-1), w, h, stride, oni_src.PF_RGB888)
    np.testing.assert_array_equal(rgb, rows[:, :6].reshape(h, w, 3))
    # A grey YUYV image (U = V = 128) is its luma in every channel.
    yuyv = np.array([[100, 128, 100, 128], [200, 128, 200, 128]], np.uint8)
    grey = oni_src.colour_to_rgb(yuyv.reshape(-1), 2, 2, 4, oni_src.PF_YUYV)
    assert grey.shape == (2, 2, 3)
    assert np.all(np.abs(grey[0].astype(int) - 100) <= 16) and np.all(np.abs(grey[1].astype(int) - 200) <= 30)
    assert np.all(grey[1] > grey[0])


# -- the DummyDevice through the source -------------------------------------------------------
@needs_runtime
def test_dummy_device_delivers_real_frames(tmp_path):
    proc = run_py(tmp_path, CAPTURE, "openni:Dummy", str(tmp_path / "f.npz"), "12")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout.splitlines()[-1])
    data = np.load(tmp_path / "f.npz")
    depth, t = data["depth"], data["t"]
    assert depth.shape == (12, 240, 320)
    check_dummy_depth(depth)
    # The DummyDevice cannot register depth to colour, so its colour (another camera's view)
    # is left out: a recording's rgb lies on the depth grid (spec/recording-npz.md).
    assert "rgb" not in data
    assert info["meta"]["colour"] == ("left out: not registered to the depth grid "
                                      "(registration off (not supported by the device))")
    assert "no colour (not registered to depth: left out)" in info["description"]
    # Device timestamps: DummyDevice stamps frame k at k * 33000 us.
    assert np.all(np.diff(t) > 0)
    ticks = t * 1e6 / 33000
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)
    # The disc starts at (0, 0) and moves one pixel a frame: frame k (stamped k * 33 ms)
    # shows it at (k - 1, k - 1), so the timestamps belong to these very frames.
    centres = disc_centres(depth)
    np.testing.assert_array_equal(centres[:, 0], np.round(ticks) - 1)
    np.testing.assert_array_equal(centres[:, 1], np.round(ticks) - 1)
    assert info["live"] is True and info["nominal_fps"] == 30
    assert info["meta"]["depth_mode"] == "320x240@30 DEPTH_1_MM"
    assert "nearest to the requested 640x480@30" in info["description"]
    assert info["meta"]["device"]["uri"] == "Dummy"
    fx, fy, cx, cy = info["intrinsics"]
    assert info["size"] == [320, 240] and (cx, cy) == (160, 120)
    assert fx == pytest.approx(320 / (2 * math.tan(math.radians(58.5) / 2)))
    assert "nominal Kinect v1" in info["meta"]["intrinsics_source"]


@needs_runtime
def test_device_going_quiet_ends_with_error_and_keeps_the_frames(tmp_path):
    code = """
        import sys
        from tracker.cli import guarded
        from tracker.sources import open_source
        from tracker.recording import RecordingWriter

        def run():
            with open_source("openni:Dummy", frame_timeout_s=1.0) as src:
                with RecordingWriter(sys.argv[1], src.intrinsics, meta=src.meta) as out:
                    for fr in src.frames():
                        out.append(fr.depth_mm, fr.t_s, fr.rgb)
                        if out.n_frames == 5:
                            src._depth.stop()     # the camera stops sending, as when unplugged
            return 0
        raise SystemExit(guarded("tracker", run))
    """
    out = tmp_path / "cut.npz"
    proc = run_py(tmp_path, code, str(out))
    assert proc.returncode == 2, proc.stderr
    line = one_error_line(proc)
    assert "openni:Dummy stopped sending frames" in line and "after 5 frames" in line
    with RecordingReader(out) as rec:
        hd = rec.header
        assert hd.n_frames == 5 and not hd.has_rgb   # unregistered colour is left out
        frames = list(rec.frames())
    check_dummy_depth(np.stack([f.depth_mm for f in frames]))
    assert np.all(np.diff(hd.timestamps_s) > 0)


@needs_runtime
def test_a_runtime_call_that_never_returns_still_exits_2_promptly(tmp_path):
    code = """
        import time
        from openni import openni2
        from tracker.cli import guarded
        from tracker.sources import open_source

        def run():
            with open_source("openni:Dummy", frame_timeout_s=1.0, first_frame_timeout_s=1.0) as src:
                # The wait inside the runtime hangs, as one DummyDevice run in ten did here.
                openni2.wait_for_any_stream = lambda streams, timeout=None: time.sleep(3600)
                for _ in src.frames():
                    pass
            return 0
        status = guarded("tracker", run)
        print("returned", status, flush=True)
        raise SystemExit(0)     # the exit hook must still make this process end with status 2
    """
    proc = run_py(tmp_path, code)      # under the child-process timeout, like every runtime test
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert proc.stdout.strip() == "returned 2"
    assert "sent no frame within 1 s" in one_error_line(proc)


@needs_runtime
def test_bogus_uri_is_one_line_exit_2(tmp_path):
    proc = run_py(tmp_path, GUARDED_OPEN, "openni:no-such-camera")
    assert proc.returncode == 2
    line = one_error_line(proc)
    assert "cannot open OpenNI2 device openni:no-such-camera" in line
    assert "openni:Dummy" in line


@needs_runtime
def test_kinect_without_a_device_says_what_to_check(tmp_path):
    probe = run_py(tmp_path, """
        from tracker.sources import openni_runtime
        print(len(openni_runtime.acquire().Device.enumerate_uris()))
    """, name="probe.py")
    assert probe.returncode == 0, probe.stderr
    if int(probe.stdout.strip()) > 0:
        pytest.skip("an OpenNI2 device is plugged in here")
    proc = run_py(tmp_path, GUARDED_OPEN, "kinect")
    assert proc.returncode == 2
    line = one_error_line(proc)
    # `kinect` tries OpenNI2, then libfreenect: the line gives both reasons.
    assert line.startswith("tracker: error: no Kinect: OpenNI2: no OpenNI2 device found")
    assert "; libfreenect: " in line
    for what in ("lsusb", "udev", "libFreenectDriver.so", "libPS1080.so"):
        assert what in line


def test_missing_bindings_say_how_to_install(tmp_path):
    code = "import sys\nsys.modules['openni'] = None\n" + textwrap.dedent(GUARDED_OPEN)
    proc = run_py(tmp_path, code, "openni:Dummy")
    assert proc.returncode == 2
    line = one_error_line(proc)
    assert "pip install openni" in line and "apt install libopenni2-0" in line


@needs_runtime
def test_bad_redist_folder_is_named(tmp_path):
    proc = run_py(tmp_path, GUARDED_OPEN, "openni:Dummy", env_extra={"OPENNI2_REDIST64": str(tmp_path)})
    assert proc.returncode == 2
    assert f"OPENNI2_REDIST64={tmp_path} holds no libOpenNI2.so" in one_error_line(proc)


@needs_runtime
@pytest.mark.slow
def test_record_cli_from_dummy(tmp_path):
    proc = run_tracker(tmp_path, "record", "--source", "openni:Dummy", "--out", "x.npz",
                       "--max-frames", "10")
    assert proc.returncode == 0, proc.stderr
    with RecordingReader(tmp_path / "x.npz") as rec:
        assert rec.header.n_frames == 10 and not rec.header.has_rgb   # not registered: no rgb
        assert "left out" in rec.header.meta["colour"]
        check_dummy_depth(np.stack([f.depth_mm for f in rec.frames()]))
    # The recording plays back with `tracker --source`. The Dummy films a test pattern, not a
    # table: with a calibration every frame is processed (and finds no face); without one the
    # table fit says so in one line.
    calib = Path(__file__).resolve().parents[1] / "calib" / "example.toml"
    play = run_tracker(tmp_path, "--source", "x.npz", "--fast", "--no-zenoh", "--csv", "h.csv",
                       "--calib", str(calib))
    assert play.returncode == 0, play.stderr
    rows = (tmp_path / "h.csv").read_text().splitlines()
    assert rows[0] == "seq,t,height_mm,status,z_mm,region_height_mm" and len(rows) == 11
    assert [r.split(",")[3] for r in rows[1:]] == ["lost"] * 10
    nocal = run_tracker(tmp_path, "--source", "x.npz", "--fast", "--no-zenoh")
    assert nocal.returncode == 2 and "table" in one_error_line(nocal)
    bad = run_tracker(tmp_path, "record", "--source", "openni:bogus", "--out", "y.npz",
                      "--max-frames", "10")
    assert bad.returncode == 2 and "openni:bogus" in one_error_line(bad)
    assert not (tmp_path / "y.npz").exists()


# -- .oni playback ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dummy_oni(tmp_path_factory) -> Path:
    """A 30-frame recording of the DummyDevice made with OpenNI2's own recorder."""
    if MISSING is not None:
        pytest.skip(f"OpenNI2 runtime: {MISSING}")
    folder = tmp_path_factory.mktemp("oni")
    path = folder / "dummy.oni"
    proc = run_py(folder, RECORD_ONI, str(path), "30", name="record_oni.py")
    assert proc.returncode == 0, proc.stderr
    assert path.stat().st_size > 0
    return path


def test_dummy_recording_lacks_cropping_and_the_raw_player_drops_every_frame(dummy_oni, tmp_path):
    layout = openni_oni.scan(dummy_oni)
    kinds = sorted(openni_oni.NODE_TYPE_NAMES[n.node_type] for n in layout.nodes.values())
    assert kinds == ["depth", "image"]
    (n_depth,) = [n.n_frames for n in layout.nodes.values() if n.node_type == 2]
    # The recorder takes the frames its own callback sees: about the 30 the script read.
    assert 27 <= n_depth <= 32
    assert len(layout.streams_without_cropping()) == 2
    # The runtime's file driver as it is, with no repair: not one frame in 1.5 s.
    proc = run_py(tmp_path, """
        import sys
        from tracker.sources import openni_runtime
        openni2 = openni_runtime.acquire()
        dev = openni2.Device(sys.argv[1].encode())
        depth = dev.create_depth_stream()
        print(depth.get_number_of_frames())
        depth.start()
        print(openni2.wait_for_any_stream([depth], 1.5) is None)
        depth.stop(); depth.close(); dev.close(); openni_runtime.release()
    """, str(dummy_oni), name="raw.py")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(n_depth), "True"]


def test_oni_playback_of_a_dummy_recording(dummy_oni, tmp_path):
    digest = hashlib.sha256(dummy_oni.read_bytes()).hexdigest()
    (n_depth,) = [n.n_frames for n in openni_oni.scan(dummy_oni).nodes.values() if n.node_type == 2]
    proc = run_py(tmp_path, CAPTURE, str(dummy_oni), str(tmp_path / "p.npz"), "1000")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout.splitlines()[-1])
    data = np.load(tmp_path / "p.npz")
    depth, rgb, t = data["depth"], data["rgb"], data["t"]
    # Depth frames before the first colour frame are skipped (colour in all frames or none).
    assert n_depth - 5 <= len(t) <= n_depth
    check_dummy_depth(depth)
    check_dummy_rgb(rgb)
    # Lossless and in order: the recorder's clock steps 33 ms a frame, the disc 1 px a frame.
    np.testing.assert_allclose(np.diff(t), 0.033, atol=1e-9)
    np.testing.assert_array_equal(np.diff(disc_centres(depth), axis=0), 1)
    assert info["live"] is False
    assert "xnCropping" in info["meta"]["oni"]
    assert info["description"].endswith(f"{n_depth} depth frames")
    assert info["temp_dir"] != "None" and info["temp_dir_left"] is False
    assert hashlib.sha256(dummy_oni.read_bytes()).hexdigest() == digest   # the user's file untouched


def test_oni_that_cannot_be_repaired_is_refused(dummy_oni, tmp_path):
    data = dummy_oni.read_bytes()
    assert data.count(b"xnIsGenerating\0") == 2
    odd = tmp_path / "odd.oni"
    odd.write_bytes(data.replace(b"xnIsGenerating\0", b"xnIsGeneratinX\0"))
    with pytest.raises(InputError, match="drops every frame of such a stream"):
        openni_oni.repair_plan(openni_oni.scan(odd))
    proc = run_py(tmp_path, GUARDED_OPEN, str(odd))
    assert proc.returncode == 2 and "cannot be repaired" in one_error_line(proc)


def test_not_an_oni_file_is_one_line_exit_2(tmp_path):
    (tmp_path / "junk.oni").write_bytes(b"PK\x03\x04 not a recording")
    proc = run_py(tmp_path, GUARDED_OPEN, "junk.oni")
    assert proc.returncode == 2 and "not an OpenNI .oni recording" in one_error_line(proc)
    proc = run_py(tmp_path, GUARDED_OPEN, "absent.oni")
    assert proc.returncode == 2 and "absent.oni: no such file" in one_error_line(proc)


def test_oni_with_cropping_plays_without_a_copy(dummy_oni, tmp_path):
    # A recording that carries xnCropping, as a real device's does: played where it lies.
    layout = openni_oni.scan(dummy_oni)
    fixed = openni_oni.repaired_copy(layout, openni_oni.repair_plan(layout), tmp_path)
    assert openni_oni.repair_plan(openni_oni.scan(fixed)) == []
    proc = run_py(tmp_path, CAPTURE, str(fixed), str(tmp_path / "q.npz"), "10")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout.splitlines()[-1])
    assert info["meta"]["oni"] == "played as recorded" and info["temp_dir"] == "None"
    data = np.load(tmp_path / "q.npz")
    assert data["depth"].shape == (10, 240, 320)
    check_dummy_depth(data["depth"])


# -- the pure frame assembly the pump feeds ------------------------------------------------------
from tracker.sources.assembly import FrameAssembler, FrameQueue, StampClock  # noqa: E402


def test_timestamps_are_rebased_after_a_reset_and_duplicates_dropped():
    clock = StampClock(1e6, 1 / 30, rebase_after_s=1.0)
    a = FrameAssembler(2, 2, clock)
    d = np.zeros((2, 2), np.uint16)
    t = [a.depth(d, us, 0.0) for us in (5_000_000, 5_033_000)]
    assert [f.t_s for f in t] == [5.0, 5.033]
    assert a.depth(d, 5_033_000, 0.0) is None and a.stats.duplicates == 1      # repeated stamp
    assert a.depth(d, 5_000_000, 0.0) is None                                  # 33 ms back: a duplicate
    after_reset = a.depth(d, 0, 0.0)                                           # the clock restarted
    assert after_reset.t_s == pytest.approx(5.033 + 1 / 30, abs=1e-6)
    assert a.depth(d, 33_000, 0.0).t_s == pytest.approx(after_reset.t_s + 0.033)
    assert a.stats.notes["timestamp_rebases"] == 1


def test_mirrored_streams_are_flipped_and_colour_resized_onto_the_depth_grid():
    a = FrameAssembler(4, 2, StampClock(1e6, 1 / 30), colour=True, mirror_depth=True,
                       mirror_colour=True)
    rgb = np.zeros((4, 8, 3), np.uint8)
    rgb[:, :4] = 200                                   # left half bright, as the device sends it
    a.colour(rgb)
    depth = np.array([[1, 2, 3, 4], [5, 6, 7, 8]], np.uint16)
    f = a.depth(depth, 0, 0.0)
    np.testing.assert_array_equal(f.depth_mm, depth[:, ::-1])
    assert f.rgb.shape == (2, 4, 3)
    assert np.all(f.rgb[:, 2:] >= 150) and np.all(f.rgb[:, :2] <= 50)       # bright half now right


def test_colour_that_never_starts_is_given_up_live_but_waited_for_in_a_file():
    d = np.ones((2, 2), np.uint16)
    live = FrameAssembler(2, 2, StampClock(1e6, 1 / 30), colour=True, colour_grace_s=1.0)
    assert live.depth(d, 0, now_s=10.0) is None               # colour in every frame or none
    assert live.depth(d, 33_000, now_s=10.9) is None
    f = live.depth(d, 66_000, now_s=11.1)
    assert f is not None and f.rgb is None and live.colour_given_up
    assert "sent no frame" in live.stats.notes["colour"]
    file = FrameAssembler(2, 2, StampClock(1e6, 1 / 30), colour=True, is_file=True)
    assert file.depth(d, 0, now_s=0.0) is None and file.depth(d, 33_000, now_s=100.0) is None
    file.colour(np.zeros((2, 2, 3), np.uint8))
    assert file.depth(d, 66_000, now_s=100.1).rgb is not None


def test_a_slow_consumer_of_a_live_camera_loses_the_oldest_frames_a_file_none():
    import threading
    live = FrameQueue(2, lossless=False)
    for i in range(5):
        live.post(i)
    assert live.dropped == 3 and [live.get(0.1), live.get(0.1)] == [3, 4]
    file = FrameQueue(1, lossless=True)
    file.post("a")
    stop = threading.Event()
    threading.Timer(0.2, stop.set).start()
    assert file.post("b", stop=stop, poll_s=0.05) is False     # waited for room, never dropped "a"
    assert file.get(0.1) == "a" and file.dropped == 0


def test_the_unplug_listener_ends_only_its_own_device():
    err = oni_src.disconnect_error(b"usb://1/2", "usb://1/2", "kinect (openni:usb://1/2)")
    assert isinstance(err, DeviceError) and str(err) == "kinect (openni:usb://1/2) was unplugged"
    assert oni_src.disconnect_error(b"usb://9/9", "usb://1/2", "x") is None


def test_jpeg_and_uyvy_colour():
    import cv2
    img = np.zeros((16, 32, 3), np.uint8)
    img[:, :16] = (250, 10, 10)                        # RGB red left, blue right
    img[:, 16:] = (10, 10, 250)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    rgb = oni_src.colour_to_rgb(jpeg.reshape(-1), 32, 16, 32 * 3, oni_src.PF_JPEG)
    away_from_edge = np.r_[0:12, 20:32]                # JPEG's chroma blurs the colour edge
    assert np.abs(rgb.astype(int) - img)[:, away_from_edge].max() < 40
    with pytest.raises(DeviceError, match="does not decode"):
        oni_src.colour_to_rgb(np.frombuffer(b"\xff\xd8 not a jpeg", np.uint8), 32, 16, 96, oni_src.PF_JPEG)
    # UYVY (OpenNI2's YUV422): U Y0 V Y1; grey where U = V = 128, and the luma order kept.
    uyvy = np.array([[128, 60, 128, 200]], np.uint8)
    grey = oni_src.colour_to_rgb(uyvy.reshape(-1), 2, 1, 4, oni_src.PF_YUV422)
    assert grey.shape == (1, 2, 3)
    assert np.all(np.abs(grey[0, 0].astype(int) - 60) <= 12) and np.all(grey[0, 1] > 190)
    assert np.ptp(grey[0, 0].astype(int)) <= 2         # no colour cast: U and V were read right


def test_a_truncated_oni_says_why_it_cannot_be_opened(dummy_oni, tmp_path):
    """OpenNI2 gives no reason for a truncated file: the line ended in empty brackets."""
    cut = tmp_path / "cut.oni"
    cut.write_bytes(dummy_oni.read_bytes()[:dummy_oni.stat().st_size // 3])
    proc = run_py(tmp_path, GUARDED_OPEN, str(cut))
    line = one_error_line(proc)
    assert proc.returncode == 2 and "()" not in line and "truncated" in line, line
