"""What the detector saw, for a user checking it on their own data: --debug-csv and the Rerun view."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.synth import HeadPose, KinectRig

from .test_rerun import rrd_rows
from .util import run_cli


def read(path):
    lines = path.read_text().splitlines()
    return lines[0].split(","), [line.split(",") for line in lines[1:]]


@pytest.mark.timeout(180)
def test_debug_csv_shows_tip_score_and_searches_and_rerun_the_same_score(tmp_path, step_recording):
    proc = run_cli("--source", str(step_recording), "--fast", "--no-zenoh", "--csv", "h.csv",
                   "--debug-csv", "d.csv", "--rerun-save", "v.rrd", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    head, rows = read(tmp_path / "d.csv")
    assert head == ["seq", "t", "status", "tip_u_px", "tip_v_px", "tip_z_mm", "face_score",
                    "acquired", "candidates", "region_height_mm"]
    col = {name: i for i, name in enumerate(head)}
    _, hrows = read(tmp_path / "h.csv")
    assert [r[col["seq"]] for r in rows] == [r[0] for r in hrows]
    assert [r[col["status"]] for r in rows] == [r[3] for r in hrows]
    # The fixture's rig (tests/util.py: KinectRig with its defaults), head at rest in frame 0.
    u0, v0, z0 = KinectRig().nose_tip_pixel(HeadPose())
    # Frame 0 ran the whole-frame search, found the face, and the tip is the nose's.
    first = rows[0]
    assert first[col["acquired"]] == "1" and int(first[col["candidates"]]) >= 1
    assert abs(float(first[col["tip_u_px"]]) - u0) < 3 and abs(float(first[col["tip_v_px"]]) - v0) < 3
    assert abs(float(first[col["tip_z_mm"]]) - z0) < 2.0
    ok = [r for r in rows if r[col["status"]] == "ok"]
    assert all(float(r[col["face_score"]]) > 0.6 for r in ok)
    # Tracked afterwards; searched again only after the three empty frames lost it.
    assert [i for i, r in enumerate(rows) if r[col["acquired"]] == "1"] == [0, 28]
    # The empty frames 25-27 show no tip.
    assert all(rows[i][col["tip_u_px"]] == "" for i in (25, 26, 27))
    # The Rerun view carries the same face score, the tip and the first search's candidates.
    view = rrd_rows(tmp_path / "v.rrd")
    for entity in ("/face/score", "/world/camera/tip", "/world/camera/candidates"):
        assert entity in view, entity
    logged = {f: v[0] for f, v in view["/face/score"]}
    for r in ok:
        assert logged[int(r[col["seq"]])] == pytest.approx(float(r[col["face_score"]]), abs=1e-3)


def test_debug_csv_in_a_missing_folder_is_refused(tmp_path, step_recording):
    proc = run_cli("--source", str(step_recording), "--fast", "--no-zenoh",
                   "--debug-csv", "no/such/d.csv", cwd=tmp_path)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
