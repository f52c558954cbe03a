"""The face ROI, the nose region and the height: pure functions on real rendered frames."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.calibration import Calibration
from tracker.recording import Frame, Intrinsics
from tracker.vision.face import FaceConfig, HeightField, Roi, detect_nose
from tracker.vision.nose import NoseConfig, region_mean
from tracker.vision.pipeline import HeightTracker, TrackerConfig

K = Intrinsics(580.0, 580.0, 319.5, 239.5, 640, 480)


@pytest.fixture(scope="module")
def rig():
    from tracker.synth import KinectRig
    return KinectRig(seed=11)


def test_height_field_is_camera_height_minus_z_looking_straight_down():
    field = HeightField(K, np.array([0.0, 0.0, -1.0, 710.0]))
    depth = np.full((480, 640), 465, np.uint16)
    depth[0, 0] = 0
    h = field.heights(depth, slice(0, 480), slice(0, 640))
    assert np.isnan(h[0, 0])
    np.testing.assert_allclose(h[1:, 1:], 710.0 - 465.0)


def test_height_under_tilt_is_the_plane_distance():
    """A flat board 200 mm above a table seen by a camera tilted 5 deg reads 200 mm everywhere."""
    tilt = np.radians(5.0)
    n = np.array([0.0, -np.sin(tilt), -np.cos(tilt)])   # table normal toward the camera
    table_d = 800.0
    field = HeightField(K, np.append(n, table_d))
    # Depth of the plane n.p + d = 200 along each pixel's ray p = Z (x, y, 1).
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    ray = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], -1)
    z = (200.0 - table_d) / (ray @ n)
    h = field.heights(np.round(z).astype(np.uint16), slice(0, 480), slice(0, 640))
    # Within the rounding of Z to whole millimetres.
    assert np.nanmax(np.abs(h - 200.0)) < 0.6
    region = region_mean(np.round(z).astype(np.uint16), field, 320.0, 240.0, 1.0, NoseConfig())
    assert region is not None and abs(region.height_mm - 200.0) < 0.1


def test_region_mean_refuses_a_region_with_too_few_readings():
    field = HeightField(K, np.array([0.0, 0.0, -1.0, 710.0]))
    depth = np.full((480, 640), 465, np.uint16)
    depth[230:250, 300:340] = 0            # a hole over the nose
    assert region_mean(depth, field, 320.0, 240.0, 1.2, NoseConfig()) is None
    depth[230:250, 300:340] = 465
    r = region_mean(depth, field, 320.0, 240.0, 1.2, NoseConfig())
    assert r is not None and r.z_mm == 465.0 and r.n_valid == r.n_total


def test_detection_finds_the_nose_not_the_nearest_point(rig):
    """With a hand on the chest nearer the camera than the nose, the nose is still found."""
    from tracker.synth import HeadPose, KinectRig
    rig_d = KinectRig(distractor=True, seed=5)
    depth, _, _ = rig_d.render(HeadPose())
    u_true, v_true, z_tip = rig_d.nose_tip_pixel(HeadPose())
    valid = depth[depth > 0]
    field = HeightField(rig_d.intrinsics, rig_d.table_plane)
    cand = detect_nose(depth, field, FaceConfig())
    assert cand is not None
    assert abs(cand.u - u_true) < 10 and abs(cand.v - v_true) < 10, (cand, u_true, v_true)
    # The nearest thing to the camera is somewhere else (that is what makes this test bite).
    iy, ix = np.unravel_index(np.argmin(np.where(depth > 0, depth, 65535)), depth.shape)
    assert valid.min() < z_tip - 5
    assert abs(ix - u_true) + abs(iy - v_true) > 20


def test_no_face_no_detection():
    field = HeightField(K, np.array([0.0, 0.0, -1.0, 710.0]))
    flat = np.full((480, 640), 710, np.uint16)
    assert detect_nose(flat, field, FaceConfig()) is None
    # A smooth dome (a chest) rises, but has no nose on it.
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    dome = 710 - 200 * np.exp(-((u - 320) ** 2 + (v - 240) ** 2) / (2 * 150.0 ** 2))
    assert detect_nose(dome.astype(np.uint16), field, FaceConfig()) is None


def test_hand_set_roi_limits_the_search(rig):
    from tracker.synth import HeadPose
    depth, _, _ = rig.render(HeadPose())
    u, v, _ = rig.nose_tip_pixel(HeadPose())
    field = HeightField(rig.intrinsics, rig.table_plane)
    inside = Roi(int(u) - 100, int(v) - 100, 200, 200)
    cand = detect_nose(depth, field, FaceConfig(), inside)
    assert cand is not None and abs(cand.u - u) < 10
    away = Roi(0, 0, 120, 120)   # a corner of table: no face there
    assert detect_nose(depth, field, FaceConfig(), away) is None


def test_tracker_follows_the_step_holds_and_then_loses(rig):
    from tracker.synth import HeadPose
    calib = Calibration(rig.table_plane, "test")
    tr = HeightTracker(rig.intrinsics, calib, TrackerConfig(lost_after_s=0.1))
    out, truth = [], []
    for i in range(12):
        depth, _, t = rig.render(HeadPose(lift_mm=8.1 if i >= 6 else 0.0))
        out.append(tr.process(Frame(i, i / 30, depth)))
        truth.append(t)
    assert [r.seq for r in out] == list(range(12))
    assert all(r.status == "ok" for r in out)
    err = np.array([r.height_mm for r in out]) - np.array(truth)
    assert np.std(err) < 0.2                       # the step is followed, not just the level
    assert abs(np.mean(err)) < 1.5                 # and it is the tip's height, not the region's
    # z_mm is the tip's depth: against the rendered tip's own depth, not derived from height.
    _, _, z_tip = rig.nose_tip_pixel(HeadPose())
    assert abs(out[0].z_mm - z_tip) < 1.5, (out[0].z_mm, z_tip)
    # The paper's region mean lies behind the tip.
    assert all(r.height_mm - r.region_height_mm > 3.0 for r in out)
    zero = np.zeros((480, 640), np.uint16)
    held = tr.process(Frame(12, 12 / 30, zero))
    assert held.status == "held" and held.height_mm == out[-1].height_mm
    held2 = tr.process(Frame(13, 13 / 30, zero))
    assert held2.status == "held"
    lost = tr.process(Frame(14, 14 / 30 + 0.1, zero))
    assert lost.status == "lost" and lost.height_mm is None and lost.z_mm is None
    # Re-acquired when the face returns.
    depth, _, t = rig.render(HeadPose(lift_mm=8.1))
    for i in range(15, 15 + TrackerConfig().reacquire_after + 1):
        r = tr.process(Frame(i, i / 30 + 0.1, depth))
    assert r.status == "ok" and abs(r.height_mm - t - np.mean(err)) < 0.8


def test_before_any_face_the_reading_is_lost():
    tr = HeightTracker(K, Calibration(np.array([0.0, 0.0, -1.0, 710.0]), "t"))
    r = tr.process(Frame(0, 0.0, np.full((480, 640), 710, np.uint16)))
    assert (r.status, r.height_mm) == ("lost", None)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_tip_height_follows_a_nod_of_a_real_head():
    """The scanned head nodding +-5 deg about its nose tip: the face is not symmetric above
    and below the nose, so the wide region's plain mean moves with the nod (0.2 mm over the
    60 mm region, ~1 mm over 25 mm); the rigid fit of its reference shape keeps the tip's
    height within 0.15 mm (0.06 here; 0.12 over 25 mm)."""
    from tracker.synth import HeadPose, KinectRig
    from tracker.vision.nose import TipHeightConfig
    rig = KinectRig(seed=5, face="scan", camera_height_mm=800.0, disparity_noise_px=0.0)
    frames = [rig.render(HeadPose(roll_deg=5.0 * np.sin(i / 15 * 2 * np.pi)), colour=False)
              for i in range(16)]
    worst = {}
    for rigid in (True, False):
        cfg = TrackerConfig(tip=TipHeightConfig(rigid=rigid))
        tr = HeightTracker(rig.intrinsics, Calibration(rig.table_plane, "test"), cfg)
        out = [tr.process(Frame(i, i / 30, d)) for i, (d, _, _) in enumerate(frames)]
        assert all(r.status == "ok" for r in out)
        err = np.array([r.height_mm - t for r, (_, _, t) in zip(out, frames)])
        worst[rigid] = float(np.max(np.abs(err - err[0])))
    assert worst[True] < 0.15, worst
    assert worst[False] > 2.0 * worst[True], worst   # the scene does show what the fit is for


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_the_wide_region_reads_a_head_moving_on_every_axis_closer():
    """The scanned head under the six-degree-of-freedom motion (real rendered Kinect frames,
    camera 0.8 m above the table): the rigid motion fitted to 60 mm of the face around the
    tip carries the tip's height with half the error of one fitted to 25 mm (the
    region's width before, at this depth): sigma 0.048 against 0.103 mm, the filter off."""
    from tracker.synth import KinectRig
    from tracker.synth.motion import six
    from tracker.vision.nose import TipHeightConfig
    rig = KinectRig(seed=5, face="scan", camera_height_mm=800.0)
    frames = [rig.render(six(i / 30, 2.0), colour=False) for i in range(60)]
    sigma = {}
    for radius_mm in (25.0, 60.0):
        cfg = TrackerConfig(tip=TipHeightConfig(radius_mm=radius_mm, smooth=False))
        tr = HeightTracker(rig.intrinsics, Calibration(rig.table_plane, "test"), cfg)
        out = [tr.process(Frame(i, i / 30, d)) for i, (d, _, _) in enumerate(frames)]
        assert all(r.status == "ok" for r in out)
        err = np.array([r.height_mm - t for r, (_, _, t) in zip(out, frames)])
        sigma[radius_mm] = float(err[15:].std())
    assert sigma[60.0] < 0.7 * sigma[25.0], sigma


@pytest.mark.timeout(240)
@pytest.mark.parametrize("seed", [4, 8])
def test_a_face_found_again_while_held_goes_on_at_the_same_height(tmp_path, seed):
    """A still seated head (0.85 m), 5 empty frames (the track is dropped after 3), then the
    head again, played from the command line: the search finds it where it was, and its
    region's reference and the tip's place, averaged over the first second, are taken up
    again. A new track's place would be its first frame's own tip fit: 1.4-1.8 mm off on
    these seeds."""
    from .util import run_cli, write_rig_recording
    write_rig_recording(tmp_path / "k.npz", 40, zero_frames=range(30, 35), rgb=False,
                        face="scan", scene="seated", camera_distance_mm=850.0, clip_mm=1100.0,
                        seed=seed)
    proc = run_cli("--source", "k.npz", "--fast", "--no-zenoh", "--quiet", "--csv", "h.csv",
                   cwd=tmp_path, timeout=200)
    assert proc.returncode == 0, proc.stderr
    rows = [line.split(",") for line in (tmp_path / "h.csv").read_text().splitlines()[1:]]
    status = [row[3] for row in rows]
    heights = [float(row[2]) for row in rows]
    assert status[:30] == ["ok"] * 30 and status[30:35] == ["held"] * 5, status
    assert status[35:] == ["ok"] * 5, status
    before = np.mean(heights[20:30])
    step = np.array(heights[35:]) - before
    assert np.abs(step).max() < 0.25, np.round(step, 3)
