"""The perception service's exit loses no output and keeps the exit statuses."""

from __future__ import annotations

import pytest

from .util import run_cli


@pytest.mark.timeout(120)
def test_every_row_reaches_files_and_a_pipe(step_recording, tmp_path):
    csv, dbg = tmp_path / "h.csv", tmp_path / "d.csv"
    proc = run_cli("--source", str(step_recording), "--fast", "--no-zenoh", "--csv", str(csv),
                   "--debug-csv", str(dbg), check=True)
    assert len(csv.read_text().splitlines()) == 41 and len(dbg.read_text().splitlines()) == 41
    assert proc.stderr.rstrip().splitlines()[-1].startswith("tracker: 40 frames:")
    # Block-buffered stdout (a pipe) is flushed before the process ends.
    piped = run_cli("--source", str(step_recording), "--fast", "--no-zenoh", "--quiet",
                    "--csv", "/dev/stdout", check=True)
    assert piped.stdout.splitlines() == csv.read_text().splitlines()


@pytest.mark.timeout(60)
def test_exit_statuses_are_kept(step_recording, tmp_path):
    bad = run_cli("--source", str(tmp_path / "missing.npz"), "--fast", "--no-zenoh")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no such file" in bad.stderr
    usage = run_cli("--source", str(step_recording), "--max-frames", "0", "--no-zenoh")
    assert usage.returncode == 2
    assert run_cli("--source", str(step_recording), "--help").returncode == 0
