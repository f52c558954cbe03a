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
    return _track(tmp_path)


def _track(tmp_path) -> tuple[str, list[list[str]]]:
    """`k.npz` in tmp_path played by `tracker --fast` from the command line: the CSV's header
    and rows (split)."""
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


# Random faces on which the templates at one size and 30 deg roll steps found no face in any
# frame (a fresh-start sweep of 100 scenes lost 27 of 200 frames): smaller heads than the
# templates', pitched up 19-23 deg and rolled 7-15 deg, seated; a small head under a blanket.
OTHER_SIZES = {
    "seated-134mm-pitch23-roll-7-tilt4": ["--scene", "seated", "--face", "scan", "--face-width-mm", "134.8",
                                          "--camera-distance-mm", "833", "--clip-mm", "1143",
                                          "--head-pitch-deg", "23.5", "--head-yaw-deg", "3",
                                          "--head-roll-deg", "-6.8", "--tilt-deg", "4.1"],
    "seated-141mm-pitch19-roll-15": ["--scene", "seated", "--face", "scan", "--face-width-mm", "141.4",
                                     "--camera-distance-mm", "804", "--clip-mm", "1106",
                                     "--head-pitch-deg", "19.2", "--head-yaw-deg", "2.1",
                                     "--head-roll-deg", "-14.6", "--tilt-deg", "0.8"],
    "supine-132mm-blanket-roll-8": ["--face", "scan", "--face-width-mm", "131.7", "--blanket",
                                    "--camera-distance-mm", "674", "--head-roll-deg", "-7.9",
                                    "--tilt-deg", "1.8"],
}


@pytest.mark.timeout(240)
@pytest.mark.parametrize("name", list(OTHER_SIZES))
def test_faces_of_other_sizes_pitched_and_rolled_are_found_at_once(tmp_path, name):
    """The templates are fitted at three sizes and in 15 deg roll steps: each of these
    faces is found on its first frame and followed on every frame, at the tip's height."""
    _, rows = _render_and_track(tmp_path, "supine", *OTHER_SIZES[name], "--motion", "still",
                                "--seconds", "0.6")
    with RecordingReader(tmp_path / "k.npz") as r:
        truth = r.header.truth_height_mm
        empty = np.array([not f.depth_mm.any() for f in r.frames()])
    status = np.array([row[3] for row in rows])
    assert np.all(status[~empty] == "ok"), status
    ok = status == "ok"
    err = np.array([float(row[2]) for row in np.array(rows, dtype=object)[ok]]) - truth[ok]
    assert np.all(np.abs(err) < 2.5), np.round(err, 2)


def _assert_followed_from_the_first_frame(tmp_path, skip: int = 0, **scene) -> None:
    """A rig recording of 3 frames of `scene` (KinectRig keywords; after `skip` frames left
    out), played from the command line: every frame `ok`, at the tip's true height within
    2.5 mm."""
    from .util import write_rig_recording
    write_rig_recording(tmp_path / "k.npz", 3, rgb=False, skip=skip, **scene)
    _, rows = _track(tmp_path)
    with RecordingReader(tmp_path / "k.npz") as r:
        truth = r.header.truth_height_mm
    assert [row[3] for row in rows] == ["ok"] * 3, rows
    err = np.array([float(row[2]) for row in rows]) - truth
    assert np.all(np.abs(err) < 2.5), np.round(err, 2)


@pytest.mark.timeout(240)
def test_a_torso_fitted_weakly_as_a_face_does_not_win_over_the_head(tmp_path):
    """On this seated scene's first frame the torso's front, 225 mm below the nose, fitted a
    sideways face at a score of 0.60, and the head's own tip only 0.50 at the templates' size:
    the first height was 236 mm off. With no clear face the wide pass fits the face-shaped
    candidates again (the tip at 0.76), and the best fit of both passes wins."""
    # (The scene of benchmarks/bench_acquisition.py's random_scene(404), exactly.)
    _assert_followed_from_the_first_frame(
        tmp_path, seed=404, scene="seated", face="scan", face_width_mm=133.23249662947399,
        camera_distance_mm=798.7770582148504, clip_mm=1074.558166127422,
        head_pitch_deg=17.93997668530075, head_yaw_deg=-12.754322545561514,
        head_roll_deg=14.559610519172931, tilt_deg=2.1289064696844404)


@pytest.mark.timeout(240)
def test_a_face_whose_upside_down_twin_fits_better_is_found_by_the_wide_pass(tmp_path):
    """A small head (130 mm) pitched 28 deg up and rolled 10 deg: at the templates' size its
    best coarse fits are upside down (rolls 180 and 210 deg: a head pitched up fits one pitched
    down, turned over), its own roll's neighbours (0 and 30 deg) come 3rd and 4th, and no fit
    is accepted. The wide pass looks again near the first pass's 2 best rolls and their
    upside-down twins, at three sizes, and finds the face (at 0.9 of the templates' size,
    rolled 7-15 deg) on the first frame."""
    # (The scene of benchmarks/bench_acquisition.py's random_scene(418), exactly.)
    _assert_followed_from_the_first_frame(
        tmp_path, seed=418, scene="seated", face="scan", face_width_mm=130.24819404229632,
        camera_distance_mm=914.872903515492, clip_mm=1111.4005191254942,
        head_pitch_deg=28.498067510765843, head_yaw_deg=-0.6048554277655,
        head_roll_deg=9.81338178707109, tilt_deg=0.21273914068840716)


@pytest.mark.timeout(240)
def test_a_face_rolled_between_the_coarse_rolls_is_found_by_the_last_wide_pass(tmp_path):
    """A scanned head under the camera, pitched 25 deg, yawed 16 and rolled 10: at its tip the
    first pass's fit (rolls in 30 deg steps) explains only 0.17 of the surface beyond a
    plane, under the wide pass's 0.5, and no candidate fits a face. With no face found, the
    wide pass fits the candidates explained from 0.1 too, and finds it (0.83, rolled 15 deg)."""
    # (The scene of benchmarks/bench_acquisition.py's random_scene(258), exactly.)
    _assert_followed_from_the_first_frame(
        tmp_path, seed=258, face="scan", face_width_mm=149.8174822385397,
        camera_distance_mm=847.1038714514266, tilt_deg=3.614435491360761,
        head_pitch_deg=-24.751969134852324, head_yaw_deg=-16.124229638657287,
        head_roll_deg=-10.082318720667084)


@pytest.mark.timeout(240)
def test_a_face_turned_up_and_aside_keeps_its_tip_against_a_point_ahead_by_the_templates_error(
        tmp_path):
    """A seated head pitched up 23 deg and yawed 22 fits a template 7-8 deg off on each axis,
    and along that template's forward direction a point 78 mm up the face stood 8.4 mm ahead
    of the tip: the tip was refused as a chin is, with its own nose ahead. The allowance
    grows with the distance between the two (`FaceConfig.ahead_per_mm`)."""
    # (The second frame of benchmarks/bench_acquisition.py's random_scene(314), exactly.)
    _assert_followed_from_the_first_frame(
        tmp_path, skip=1, seed=314, scene="seated", face="scan", face_width_mm=160.07639484489363,
        camera_distance_mm=829.7979148969076, clip_mm=1158.823914350954,
        head_pitch_deg=23.176663479339695, head_yaw_deg=21.81364795666724,
        head_roll_deg=6.510196683015611, tilt_deg=1.3929093215196136, hand_near_face=True)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_seated_head_with_a_hand_over_its_face_gives_no_height(tmp_path):
    """The benchmark's rendering of a seated head with a hand over its face (seed 985): on
    frame 45 a search took the chest, 942 mm away with the face at ~850, for a face turned
    sideways (score 0.64, quadric share 0.43), and the tracker followed it for 17 frames,
    93 mm off. That face lies in a surface as wide as a torso (`FaceConfig.max_embedded`)."""
    header, rows = _render_and_track(tmp_path, "seated-hand-over-face", "--seconds", "1.7",
                                     "--seed", "985")
    status = [row[3] for row in rows]
    assert "ok" not in status, status
