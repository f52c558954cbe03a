"""Every scene kind of `tracker synth --kind`, rendered and tracked from the command line.

For each kind: a short recording is rendered by `tracker synth`, played by `tracker --fast`.
With a face, every `ok` height is compared with the nose tip's true height in the file: no
kind may give a height from anything but the nose tip, and all but one give one on every
non-empty frame, the first included. Without a face (an empty couch, a bare pillow, a hand,
a ball or a fist the size of a nose, shoulders alone) no frame may be `ok`; with a hand held
over the face, no `ok` height may be the hand's.
"""

from __future__ import annotations

import numpy as np
import pytest

from tracker.recording import RecordingReader
from tracker.synth.scenes import COVERED_KINDS, NO_FACE_KINDS, SCENES

from .util import run_cli

QUICK = {"supine", "seated"}
# Kinds the tracker does not yet follow on every frame (see the README): a head turned
# 30 deg about all three axes at once, beyond the face templates' poses, loses a frame here
# and there (98.6-100 % ok on the benchmark's renderings). It must still never give a wrong
# height.
PARTIAL = {"param-turned": 0.9}


def _kinds():
    for name in SCENES:
        marks = [pytest.mark.timeout(240)]
        if name not in QUICK:
            marks.append(pytest.mark.slow)
        yield pytest.param(name, marks=marks, id=name)


def _render_and_track(tmp_path, kind: str, *synth_args: str) -> tuple[str, list[list[str]]]:
    """`tracker synth --kind KIND` rendered and played by `tracker --fast` from the command
    line: the CSV's header and rows (split)."""
    proc = run_cli("synth", "--kind", kind, *synth_args, "--no-rgb", "--quiet", "--out", "k.npz",
                   cwd=tmp_path, timeout=200)
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("--source", "k.npz", "--fast", "--no-zenoh", "--quiet", "--csv", "h.csv",
                   cwd=tmp_path, timeout=200)
    assert proc.returncode == 0, proc.stderr
    lines = (tmp_path / "h.csv").read_text().splitlines()
    return lines[0], [line.split(",") for line in lines[1:]]


@pytest.mark.parametrize("kind", list(_kinds()))
def test_scene_kind_from_the_cli(tmp_path, kind):
    header, rows = _render_and_track(tmp_path, kind, "--seconds", "0.6")
    with RecordingReader(tmp_path / "k.npz") as r:
        truth = r.header.truth_height_mm
        empty = np.array([not f.depth_mm.any() for f in r.frames()])
    assert header == "seq,t,height_mm,status,z_mm,region_height_mm"
    assert len(rows) == len(empty)
    status = np.array([row[3] for row in rows])
    if kind in NO_FACE_KINDS:
        assert truth is None and set(status) == {"lost"}, (kind, status)
        return
    ok = status == "ok"
    h = np.array([float(row[2]) if row[2] else np.nan for row in rows])
    err = h[ok] - truth[ok]
    # Never a height from something else: every ok reading is the tip's, within 2.5 mm (4 mm
    # on the head turned about all three axes, whose tip is seen almost edge-on).
    assert np.all(np.abs(err) < (4.0 if kind in PARTIAL else 2.5)), (kind, np.round(err, 2))
    share = ok[~empty].mean()
    if kind in COVERED_KINDS:
        return   # the nose is under the hand: no reading is right, but none may be wrong
    if kind in PARTIAL:
        assert share >= PARTIAL[kind], (kind, share)
    else:
        assert status[np.flatnonzero(~empty)[0]] == "ok", (kind, status[:5])
        assert share == 1.0, (kind, status)
        assert abs(np.mean(err)) < 1.5, (kind, np.mean(err))


@pytest.mark.timeout(240)
@pytest.mark.parametrize("seed", [1, 14, 15])
def test_a_headless_torso_is_never_a_face(tmp_path, seed):
    """A seated torso with no head: its rounded front at the lower image edge passed the face
    fit's limits on these seeds (scale 0.51-0.81, score 0.59-0.72) and was then followed as
    a face. A new face must explain the surface better than a smooth blob does, and its
    relief be at least 0.7 of the templates'."""
    _, rows = _render_and_track(tmp_path, "shoulders-alone", "--seed", str(seed),
                                "--seconds", "0.5")
    status = [row[3] for row in rows]
    assert status and set(status) == {"lost"}, status


@pytest.mark.timeout(240)
def test_a_face_turned_30_deg_about_every_axis_is_found_at_once(tmp_path):
    """On this rendering the strongest point near the turned face's nose is a brow or the
    nose's side, which fits no face there, and the tip a few mm away was suppressed by it:
    the first 4 frames were lost to searches. Its suppressed neighbours are fitted in its
    place when no face is found."""
    _, rows = _render_and_track(tmp_path, "param-turned", "--seed", "4", "--seconds", "0.6")
    with RecordingReader(tmp_path / "k.npz") as r:
        truth = r.header.truth_height_mm
    status = [row[3] for row in rows]
    assert set(status) == {"ok"}, status
    err = np.array([float(row[2]) for row in rows]) - truth
    assert np.all(np.abs(err) < 4.0), np.round(err, 2)
