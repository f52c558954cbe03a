"""Ctrl-C and SIGTERM stop cleanly: exit 0, every output closed, readable and complete."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from tracker.recording import RecordingReader

from .test_publish import free_port
from .util import REPO

ENV = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}


def start_live(args, cwd, ready, timeout_s=60):
    """Start a live run (sim source, no twin: the head at rest); return once `ready()`."""
    proc = subprocess.Popen([sys.executable, "-m", "tracker", *args], cwd=cwd, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + timeout_s
    while proc.poll() is None and not ready():
        if time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"not ready within {timeout_s} s: {proc.communicate()[1]}")
        time.sleep(0.1)
    return proc


def frames_on_disk(folder) -> int:
    """Frames whose pixels a live `tracker record` has written to its partial folder so far."""
    import json

    from tracker.recording import PARTIAL_HEADER
    for part in folder.glob(".live.npz.*.partial"):
        try:
            head = json.loads((part / PARTIAL_HEADER).read_text())
            return (part / "depth.raw").stat().st_size // (2 * head["width"] * head["height"])
        except (OSError, ValueError, KeyError):
            return 0
    return 0


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_record_keeps_every_frame_on_a_signal(tmp_path, sig):
    sim = f"sim:tcp/127.0.0.1:{free_port()}"
    # Ready once six frames' pixels are on disk: five of them have their records too.
    proc = start_live(["record", "--source", sim, "--out", "live.npz"], tmp_path,
                      lambda: frames_on_disk(tmp_path) >= 6)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    with RecordingReader(tmp_path / "live.npz") as r:
        n = r.header.n_frames
        frames = list(r.frames())
    assert n >= 5 and len(frames) == n, err
    assert f"{n} frames -> live.npz" in err
    # No partial folder is left behind.
    assert [p.name for p in tmp_path.iterdir()] == ["live.npz"]


@pytest.mark.timeout(120)
def test_service_closes_its_csv_on_sigterm(tmp_path):
    sim = f"sim:tcp/127.0.0.1:{free_port()}"
    csv = tmp_path / "h.csv"
    proc = start_live(["--source", sim, "--no-zenoh", "--csv", "h.csv"], tmp_path,
                      lambda: csv.exists() and len(csv.read_text().splitlines()) > 9)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    text = (tmp_path / "h.csv").read_text()
    assert text.endswith("\n")
    rows = text.splitlines()[1:]
    assert len(rows) > 8 and all(r.count(",") == 5 for r in rows)
    assert [int(r.split(",")[0]) for r in rows] == list(range(len(rows)))


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_hard_kill_leaves_a_folder_that_recover_turns_into_the_recording(tmp_path):
    from .util import run_cli
    sim = f"sim:tcp/127.0.0.1:{free_port()}"
    proc = start_live(["record", "--source", sim, "--out", "live.npz"], tmp_path,
                      lambda: frames_on_disk(tmp_path) >= 6)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    assert not (tmp_path / "live.npz").exists()
    (partial,) = [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    proc = run_cli("recover", str(partial), "--out", "live.npz", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    with RecordingReader(tmp_path / "live.npz") as r:
        n = r.header.n_frames
        frames = list(r.frames())
        assert r.header.table_plane is not None  # the sim source renders depth only
    assert n >= 5 and len(frames) == n
    assert all(abs(f.truth_height_mm - 245.1) < 0.01 for f in frames)  # the head at rest
    assert f"{n} frames" in proc.stderr
    assert not partial.exists()
    # Recovering again, or into an existing file, is refused in one line.
    again = run_cli("recover", str(partial), "--out", "other.npz", cwd=tmp_path)
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1


@pytest.mark.timeout(120)
def test_signals_while_the_recording_is_written_lose_nothing(tmp_path):
    """A second Ctrl-C (or SIGTERM) while `tracker record` writes its file used to throw every
    frame away, with exit 0 and no word. Now the file is finished first, and that is said."""
    import numpy as np

    from tracker.recording import Intrinsics, RecordingWriter

    n = 150
    rng = np.random.default_rng(0)
    with RecordingWriter(tmp_path / "src.npz", Intrinsics(580.0, 580.0, 319.5, 239.5, 640, 480)) as w:
        for i in range(n):
            w.append(rng.integers(400, 900, (480, 640)).astype(np.uint16), i / 30.0)
    proc = subprocess.Popen([sys.executable, "-m", "tracker", "record", "--source", "src.npz",
                             "--out", "out.npz", "--compress"], cwd=tmp_path, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stderr:   # ready: the frames are all taken and the file is being written
        lines.append(line)
        if "; writing out.npz" in line:
            break
    sent = 0
    while proc.poll() is None:
        proc.send_signal(signal.SIGINT if sent % 2 == 0 else signal.SIGTERM)
        sent += 1
        time.sleep(0.01)
    err = "".join(lines) + proc.stderr.read()
    assert sent > 0, err
    assert proc.returncode == 0, (sent, proc.returncode, err)   # signals after it: ignored
    assert "still writing the recording; it is finished first" in err, (sent, proc.returncode, err)
    assert (tmp_path / "out.npz").exists(), (sent, proc.returncode, err, list(tmp_path.iterdir()))
    with RecordingReader(tmp_path / "out.npz") as r:
        assert r.header.n_frames == n and len(list(r.frames())) == n
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz", "src.npz"]


@pytest.mark.timeout(120)
def test_a_signal_mid_frame_leaves_every_output_with_the_same_frames(tmp_path):
    """A signal while a frame is published takes effect once it is done: the height, debug and
    pose CSVs have the same frames, and the summary counts them (they were a row apart)."""
    sim = f"sim:tcp/127.0.0.1:{free_port()}"
    csv = tmp_path / "h.csv"
    proc = start_live(["--source", sim, "--no-zenoh", "--csv", "h.csv", "--debug-csv", "d.csv",
                       "--pose-csv", "p.csv"], tmp_path,
                      lambda: csv.exists() and len(csv.read_text().splitlines()) > 9)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    rows = {name: (tmp_path / name).read_text().splitlines()[1:] for name in ("h.csv", "d.csv", "p.csv")}
    assert all(text.endswith("\n") for text in ((tmp_path / n).read_text() for n in rows))
    n = len(rows["h.csv"])
    assert n > 8 and len(rows["d.csv"]) == n and len(rows["p.csv"]) == n, err
    assert [r.split(",")[0] for r in rows["p.csv"]] == [r.split(",")[0] for r in rows["h.csv"]]
    (line,) = [x for x in err.splitlines() if " frames: " in x]
    counts = [int(w) for w in line.replace(",", " ").split() if w.isdigit()]
    assert counts[0] == n and sum(counts[1:]) == n, line


@pytest.mark.timeout(120)
def test_a_second_ctrl_c_while_the_outputs_close_is_said_and_waits(tmp_path):
    """Two Ctrl-C 50 ms apart with a Rerun file open crashed the process (a KeyboardInterrupt
    inside the Rerun SDK's flush: exit -11); the second now waits for the outputs to close."""
    sim = f"sim:tcp/127.0.0.1:{free_port()}"
    csv = tmp_path / "h.csv"
    proc = start_live(["--source", sim, "--no-zenoh", "--csv", "h.csv", "--rerun-save", "r.rrd"],
                      tmp_path, lambda: csv.exists() and len(csv.read_text().splitlines()) > 9)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.05)   # the scenario itself: an impatient second press
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "Traceback" not in err, err
    assert (tmp_path / "r.rrd").stat().st_size > 0
    rows = csv.read_text().splitlines()[1:]
    assert len(rows) > 8 and all(r.count(",") == 5 for r in rows)
