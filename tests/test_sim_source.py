"""`--source sim`: frames rendered from the twin process's head state, over real Zenoh."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tracker.recording import RecordingReader

from .test_publish import free_port
from .util import REPO, run_cli


@pytest.mark.timeout(180)
def test_sim_source_renders_the_twins_head(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    twin = subprocess.Popen(
        [sys.executable, "-m", "tracker", "twin", "--lift-mm", "5", "--seconds", "60",
         "--zenoh-listen", endpoint, "--zenoh-endpoint", f"tcp/127.0.0.1:{free_port()}"],
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}, stderr=subprocess.PIPE, text=True)
    try:
        proc = run_cli("record", "--source", f"sim:{endpoint}", "--out", "sim.npz",
                       "--max-frames", "8", cwd=tmp_path, timeout=90)
        assert proc.returncode == 0, proc.stderr
    finally:
        twin.terminate()
        twin.wait(10)
    with RecordingReader(tmp_path / "sim.npz") as r:
        truth = r.header.truth_height_mm
        # depth only, on the 320x240 grid that keeps 30 Hz here (a Kinect's focal length halved)
        assert r.header.n_frames == 8 and not r.header.has_rgb
        k = r.header.intrinsics
        assert (k.width, k.height) == (320, 240) and abs(k.fx - 2 * k.cx) < 0.2 * k.fx
        np.testing.assert_allclose(r.header.table_plane, [0, 0, -1, 710.0])
    # The twin rests the head 5 mm above the paper's 245.1 mm; the tracker sees it there.
    np.testing.assert_allclose(truth, 250.1, atol=0.01)
    proc = run_cli("evaluate", str(tmp_path / "sim.npz"), "--json", "e.json", "--no-plot",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert '"ok_share": 1.0' in (tmp_path / "e.json").read_text()


@pytest.mark.timeout(120)
def test_sim_source_mode_sets_the_grid_and_a_bad_one_exits_2(tmp_path):
    proc = run_cli("record", "--source", f"sim:tcp/127.0.0.1:{free_port()}", "--mode", "160x120@15",
                   "--out", "s.npz", "--max-frames", "3", cwd=tmp_path, timeout=90)
    assert proc.returncode == 0, proc.stderr
    with RecordingReader(tmp_path / "s.npz") as r:
        assert (r.header.intrinsics.width, r.header.intrinsics.height) == (160, 120)
    bad = run_cli("--source", "sim", "--mode", "huge", "--no-zenoh", "--max-frames", "1", cwd=tmp_path,
                  timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--mode" in bad.stderr
