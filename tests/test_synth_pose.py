"""6-DoF synthetic head motion and its truth: camera_from_head in the rig, the file and the CLI."""

from __future__ import annotations

import os

import numpy as np
import pytest

from tracker.errors import RecordingError
from tracker.recording import Intrinsics, RecordingReader, RecordingWriter, recover_partial
from tracker.synth import HeadPose, KinectRig, synthesize
from tracker.synth.motion import SIX_PERIODS_S, six
from tracker.synth.rig import SKIN, rotation_rpy

from .util import run_cli

POSES = [HeadPose(), HeadPose(tx_mm=12.0, slide_mm=-12.0, lift_mm=12.0),
         HeadPose(roll_deg=5.0, pitch_deg=-5.0, yaw_deg=5.0),
         HeadPose(tx_mm=-9.0, slide_mm=7.0, lift_mm=-11.0, roll_deg=-4.0, pitch_deg=5.0, yaw_deg=-3.0),
         HeadPose(lift_mm=3.0, flexion_deg=4.0, pitch_deg=2.0)]


@pytest.fixture(scope="module")
def rig() -> KinectRig:
    return KinectRig(camera_height_mm=800.0, tilt_deg=4.0, tilt_axis_deg=20.0, seed=11)


def project(rig: KinectRig, p_c: np.ndarray) -> tuple[float, float]:
    k = rig.intrinsics
    return k.fx * p_c[0] / p_c[2] + k.cx, k.fy * p_c[1] / p_c[2] + k.cy


@pytest.mark.parametrize("pose", POSES)
def test_truth_maps_the_nose_tip_to_where_the_depth_shows_it(rig, pose):
    m = rig.camera_from_head(pose)
    assert m.shape == (4, 4) and m.dtype == np.float64
    np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)
    tip_c = m[:3, :3] @ rig.head.nose_tip_mm + m[:3, 3]
    u, v = project(rig, tip_c)
    assert (u, v, tip_c[2]) == pytest.approx(rig.nose_tip_pixel(pose), abs=1e-9)
    # The ideal render sees skin at that pixel, at the tip's depth (bilinear over 2x2 pixels).
    z, labels = rig.render_ideal(pose)
    iu, iv = int(np.floor(u)), int(np.floor(v))
    assert np.all(labels[iv:iv + 2, iu:iu + 2] == SKIN)
    assert float(np.min(z[iv:iv + 2, iu:iu + 2])) == pytest.approx(tip_c[2], abs=0.6)
    # The noisy Kinect depth agrees to its noise and the tip's rounding (~1.5 mm behind).
    depth, _, truth = rig.render(pose)
    patch = depth[iv - 2:iv + 3, iu - 2:iu + 3]
    assert np.count_nonzero(patch) >= 12
    assert float(np.median(patch[patch > 0])) == pytest.approx(tip_c[2], abs=2.5)
    # And truth_height_mm is the tip's distance above the table plane.
    plane = rig.table_plane
    assert plane[:3] @ tip_c + plane[3] == pytest.approx(truth, abs=1e-9)


def test_a_wrong_pose_would_be_seen():
    """The check above can fail: the tip of one pose is not where another pose's depth shows it."""
    rig = KinectRig(seed=12, width=320, height=240)
    a, b = HeadPose(), HeadPose(tx_mm=4.0, yaw_deg=3.0)
    tip_b = rig.camera_from_head(b) @ np.append(rig.head.nose_tip_mm, 1.0)
    u, v = project(rig, tip_b[:3])
    z, _ = rig.render_ideal(a)
    iu, iv = int(np.floor(u)), int(np.floor(v))
    assert abs(float(np.min(z[iv:iv + 2, iu:iu + 2])) - tip_b[2]) > 2.0 or \
        abs(u - rig.nose_tip_pixel(a)[0]) > 1.0


def test_the_pose_is_the_tips_displacement_and_a_rotation_about_the_rest_tip(rig):
    rest = rig.camera_from_head(HeadPose())
    pose = HeadPose(tx_mm=3.0, slide_mm=-5.0, lift_mm=7.0, roll_deg=2.0, pitch_deg=-4.0, yaw_deg=1.5)
    moved = rig.camera_from_head(pose)
    world_from_camera = np.linalg.inv(rig.camera_from_world)
    delta = world_from_camera @ moved @ np.linalg.inv(rest) @ rig.camera_from_world  # world frame
    np.testing.assert_allclose(delta[:3, :3], rotation_rpy(2.0, -4.0, 1.5), atol=1e-12)
    tip_rest_w = (world_from_camera @ rest @ np.append(rig.head.nose_tip_mm, 1.0))[:3]
    tip_moved_w = (world_from_camera @ moved @ np.append(rig.head.nose_tip_mm, 1.0))[:3]
    np.testing.assert_allclose(tip_moved_w - tip_rest_w, [3.0, -5.0, 7.0], atol=1e-9)
    assert rig.truth_height_mm(pose) == pytest.approx(rig.truth_height_mm(HeadPose()) + 7.0 *
                                                      rig.table_plane[:3] @ rig.camera_from_world[:3, 2],
                                                      abs=1e-9)


def test_rotation_rpy_follows_the_spec_order():
    r = rotation_rpy(0.0, 0.0, 90.0)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # yaw about z, right-handed
    r = rotation_rpy(90.0, 0.0, 0.0)
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)  # roll about x
    r = rotation_rpy(10.0, 20.0, 30.0)
    rz, ry, rx = rotation_rpy(0, 0, 30.0), rotation_rpy(0, 20.0, 0), rotation_rpy(10.0, 0, 0)
    np.testing.assert_allclose(r, rz @ ry @ rx, atol=1e-12)


def test_six_moves_every_axis_within_12_mm_and_5_deg_from_rest():
    assert six(0.0, 60.0) == HeadPose()
    poses = [six(t, 60.0) for t in np.arange(0.0, 60.0, 1 / 30)]
    for name in SIX_PERIODS_S:
        vals = np.array([getattr(p, name) for p in poses])
        amp = 12.0 if name.endswith("_mm") else 5.0
        assert np.abs(vals).max() <= amp + 1e-9 and np.abs(vals).max() > 0.99 * amp, name
        assert np.abs(np.diff(vals)).max() < amp * 2 * np.pi / 4.3 / 30 * 1.01, name  # smooth
    assert all(p.flexion_deg == 0.0 for p in poses)
    # Incommensurate: no two axes move in lock-step.
    series = np.array([[getattr(p, n) for n in SIX_PERIODS_S] for p in poses])
    corr = np.corrcoef(series.T)
    assert np.abs(corr[np.triu_indices(6, 1)]).max() < 0.5


def test_synthesize_writes_the_truth_and_it_round_trips(tmp_path):
    out = tmp_path / "six.npz"
    synthesize(out, 1.0, "six", width=160, height=120, rgb=False, drop_rate=0.1, zero_rate=0.0,
               seed=5, camera_height_mm=900.0, tilt_deg=3.0)
    rig = KinectRig(camera_height_mm=900.0, tilt_deg=3.0, seed=5, width=160, height=120)
    with RecordingReader(out) as rec:
        hd = rec.header
        assert hd.truth_camera_from_head.shape == (hd.n_frames, 4, 4)
        frames = list(rec.frames())
        tip = np.array(hd.meta["head_nose_tip_mm"])
    np.testing.assert_allclose(tip, rig.head.nose_tip_mm)
    for f in frames:
        want = rig.camera_from_head(six(f.t_s, 1.0))
        np.testing.assert_allclose(f.truth_camera_from_head, want, atol=1e-9)
        tip_c = f.truth_camera_from_head @ np.append(tip, 1.0)
        assert rig.table_plane[:3] @ tip_c[:3] + rig.table_plane[3] == pytest.approx(f.truth_height_mm, abs=1e-9)
    assert len({round(float(f.truth_camera_from_head[0, 3]), 6) for f in frames}) > 10  # it moves


@pytest.mark.timeout(120)
def test_cli_six_writes_truth_camera_from_head(tmp_path):
    res = run_cli("synth", "--out", "c.npz", "--seconds", "0.4", "--size", "160x120", "--motion",
                  "six", "--no-rgb", "--quiet", cwd=tmp_path, timeout=100)
    assert res.returncode == 0, res.stderr
    with np.load(tmp_path / "c.npz") as z:  # any numpy reader sees the spec member
        m = z["truth_camera_from_head"]
        assert m.dtype == np.float64 and m.shape == (len(z["timestamps"]), 4, 4)
    with RecordingReader(tmp_path / "c.npz") as rec:
        assert all(f.truth_camera_from_head is not None for f in rec.frames())


# -- the recording member ------------------------------------------------------------------------

K = Intrinsics(58.0, 58.0, 31.5, 23.5, 64, 48)


def _pose(angle_deg: float, t=(1.0, 2.0, 700.0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation_rpy(angle_deg, 2.0, -1.0)
    m[:3, 3] = t
    return m


def test_writer_round_trip_and_old_files_have_none(tmp_path):
    depth = np.full((48, 64), 700, np.uint16)
    with RecordingWriter(tmp_path / "p.npz", K) as w:
        for i in range(4):
            w.append(depth, i / 30, None, 245.0, _pose(i))
    with RecordingReader(tmp_path / "p.npz") as r:
        got = [f.truth_camera_from_head for f in r.frames()]
    np.testing.assert_array_equal(np.stack(got), np.stack([_pose(i) for i in range(4)]))
    with RecordingWriter(tmp_path / "old.npz", K) as w:
        w.append(depth, 0.0, None, 245.0)
    with RecordingReader(tmp_path / "old.npz") as r:
        assert r.header.truth_camera_from_head is None
        assert [f.truth_camera_from_head for f in r.frames()] == [None]


def test_writer_refuses_a_non_rigid_or_missing_pose(tmp_path):
    depth = np.zeros((48, 64), np.uint16)
    bad = _pose(0)
    bad[0, 0] = 1.1
    with RecordingWriter(tmp_path / "w.npz", K) as w:
        w.append(depth, 0.0, None, None, _pose(0))
        with pytest.raises(RecordingError, match="rigid"):
            w.append(depth, 0.1, None, None, bad)
        with pytest.raises(RecordingError, match="every frame"):
            w.append(depth, 0.2, None, None, None)
        nan = _pose(0)
        nan[1, 3] = np.nan
        with pytest.raises(RecordingError, match="NaN"):
            w.append(depth, 0.3, None, None, nan)
        with pytest.raises(RecordingError, match="4x4"):
            w.append(depth, 0.4, None, None, np.eye(3))
    with RecordingReader(tmp_path / "w.npz") as r:
        assert r.header.n_frames == 1


def _members(poses) -> dict:
    n = 3
    return {"format_version": np.array(1), "depth": np.full((n, 48, 64), 700, np.uint16),
            "timestamps": np.arange(n) / 30.0, "intrinsics": K.as_array(),
            "truth_camera_from_head": poses}


@pytest.mark.parametrize("poses, word", [
    (np.stack([_pose(i) for i in range(2)]), "shape"),
    (np.stack([_pose(i) for i in range(3)]).astype(np.float32), "dtype"),
    (np.stack([_pose(0), _pose(1), _pose(2) * 1.01]), "rigid"),
    (np.stack([_pose(0), _pose(1), np.full((4, 4), np.nan)]), "NaN"),
    (np.stack([_pose(0), _pose(1), np.diag([1.0, 1.0, -1.0, 1.0])]), "rigid"),  # a reflection
])
def test_reader_refuses_a_broken_member(tmp_path, poses, word):
    np.savez(tmp_path / "b.npz", **_members(poses))
    with pytest.raises(RecordingError, match=word) as info:
        RecordingReader(tmp_path / "b.npz")
    assert "truth_camera_from_head" in str(info.value)


def test_reader_reads_a_good_member_written_by_numpy(tmp_path):
    poses = np.stack([_pose(i) for i in range(3)])
    np.savez(tmp_path / "g.npz", **_members(poses))
    with RecordingReader(tmp_path / "g.npz") as r:
        np.testing.assert_array_equal(np.stack([f.truth_camera_from_head for f in r.frames()]), poses)


def test_a_recovered_partial_keeps_the_poses(tmp_path):
    w = RecordingWriter(tmp_path / "k.npz", K)
    for i in range(3):
        w.append(np.full((48, 64), 700, np.uint16), i / 30, None, 245.0, _pose(i))
    # A hard kill: the writer never closes; its partial folder stays behind, and the kernel
    # lets go of the writer's lock on it.
    for fp in (w._depth, w._pose, w._frames):
        fp.close()
    os.close(w._lock)
    folder = next(tmp_path.glob(".k.npz.*.partial"))
    assert recover_partial(folder, tmp_path / "r.npz") == 3
    with RecordingReader(tmp_path / "r.npz") as r:
        np.testing.assert_array_equal(r.header.truth_camera_from_head, np.stack([_pose(i) for i in range(3)]))


def test_snap_turns_the_head_30_deg_in_one_frame(tmp_path):
    out = tmp_path / "snap.npz"
    synthesize(out, 0.4, "snap", width=160, height=120, rgb=False, drop_rate=0.0, zero_rate=0.0)
    with RecordingReader(out) as rec:
        m = rec.header.truth_camera_from_head
        t = rec.header.timestamps_s
    rel = np.einsum("nij,nkj->nik", m[1:, :3, :3], m[:-1, :3, :3])  # R_{i+1} R_i^T
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    jumps = np.flatnonzero(angle > 1e-6)
    assert len(jumps) == 1 and angle[jumps[0]] == pytest.approx(30.0, abs=1e-6)
    assert t[jumps[0]] < 0.2 <= t[jumps[0] + 1]


def test_away_leaves_the_view_and_comes_back_elsewhere(tmp_path):
    rig = KinectRig(camera_height_mm=1000.0, width=160, height=120, seed=3)
    gone_depth, _, _ = rig.render(HeadPose(tx_mm=700.0))
    _, labels = rig.render_ideal(HeadPose(tx_mm=700.0))
    assert not np.any(labels == SKIN)  # no face in the view: only the body and the couch
    assert np.count_nonzero(gone_depth) > 0.5 * gone_depth.size
    from tracker.synth.motion import away
    back = away(0.7, 1.0)
    assert (back.slide_mm, back.lift_mm) == (30.0, 5.0) and away(0.1, 1.0) == HeadPose()
    depth, _, truth = rig.render(back)
    u, v, z = rig.nose_tip_pixel(back)
    # It came back 30 mm crown-ward: up the image by that many mm at the tip's depth.
    assert rig.nose_tip_pixel(HeadPose())[1] - v == pytest.approx(30.0 * rig.intrinsics.fy / z, rel=0.1)
    assert truth == pytest.approx(rig.truth_height_mm(HeadPose()) + 5.0)
