"""Head pose by registration: the table-frame pose, the fit on Kinect frames, poor fits refused."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from tracker.calibration import Calibration
from tracker.recording import Frame, Intrinsics, RecordingReader
from tracker.synth import HeadPose, KinectRig
from tracker.vision import pose as P
from tracker.vision.pipeline import HeightTracker

from .pose_recordings import capture_reference, write_pose_recording
from .util import run_cli


def test_rpy_and_table_frame_round_trip():
    r = P.rotation_rpy_deg(3.0, -4.0, 5.0)
    np.testing.assert_allclose(P.rpy_deg(r), (3.0, -4.0, 5.0), atol=1e-9)
    plane = np.array([0.05, -0.1, -0.99373, 700.0])
    plane[:3] /= np.linalg.norm(plane[:3])
    c = P.table_from_camera(plane)
    np.testing.assert_allclose(c @ c.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(c[2], plane[:3], atol=1e-12)        # z: the table normal
    # x: the camera's X projected on the table (in the plane of X and the normal, toward X).
    assert abs(c[0] @ np.cross(plane[:3], [1.0, 0.0, 0.0])) < 1e-12 and c[0, 0] > 0
    tip = np.array([10.0, -30.0, 480.0])
    v = P.PoseValues(1.5, -2.0, 8.0, 2.0, -3.0, 4.5)
    m = P.table_to_motion(v, tip, plane)
    np.testing.assert_allclose(P.motion_to_table(m, tip, plane).as_array(), v.as_array(), atol=1e-9)
    # The translation is the tip's displacement in the table frame: tz is the change in height.
    moved_tip = m[:3, :3] @ tip + m[:3, 3]
    height = lambda p: plane[:3] @ p + plane[3]  # noqa: E731
    assert abs(height(moved_tip) - height(tip) - 8.0) < 1e-9


@pytest.fixture(scope="module")
def rig_and_reference():
    rig = KinectRig(seed=4)
    k = rig.intrinsics
    ht = HeightTracker(k, Calibration(rig.table_plane, "rig"))
    depths, tips = [], []
    for i in range(8):
        d, _, _ = rig.render(HeadPose(), colour=False)
        m = ht.process(Frame(i, i / 30, d))
        depths.append(d)
        tips.append(m.tip_uv)
    ref = P.average_surface(depths, k, tips, rig.table_plane)
    return rig, ref


@pytest.mark.timeout(120)
def test_registration_follows_six_degrees_of_freedom(rig_and_reference):
    rig, ref = rig_and_reference
    rest = rig.camera_from_head(HeadPose())
    tracker = P.PoseTracker(ref)
    target = HeadPose(lift_mm=6.0, slide_mm=-8.0, tx_mm=5.0, roll_deg=3.0, pitch_deg=-4.0, yaw_deg=4.0)
    ht = HeightTracker(rig.intrinsics, Calibration(rig.table_plane, "rig"))
    for i, a in enumerate(np.linspace(0.0, 1.0, 12)):
        pose = HeadPose(**{f: a * getattr(target, f) for f in ("lift_mm", "slide_mm", "tx_mm",
                                                                "roll_deg", "pitch_deg", "yaw_deg")})
        d, _, _ = rig.render(pose, colour=False)
        m = ht.process(Frame(i, i / 30, d))
        res = tracker.process(d, i / 30, m.tip_uv)
        assert res.status == "ok", res.reason
        truth = P.motion_to_table(rig.camera_from_head(pose) @ P.inverse(rest), ref.tip_camera_mm,
                                  ref.table_plane).as_array()
        err = res.values.as_array() - truth
        assert np.all(np.abs(err[:3]) < 0.5) and np.all(np.abs(err[3:]) < 0.4), (i, err)
    # The rig's world frame is the table frame here (no tilt): the pose reads as set.
    np.testing.assert_allclose(res.values.as_array(), [5.0, -8.0, 6.0, 3.0, -4.0, 4.0], atol=0.5)


def _pose_rows(path):
    with open(path, newline="") as fp:
        return list(csv.DictReader(fp))


@pytest.fixture(scope="module")
def still_reference(tmp_path_factory):
    """A reference file taken by `tracker reference` from a still head (another noise seed)."""
    return capture_reference(tmp_path_factory.mktemp("poseref"), 12, 0.35)[1]


def _errors(rec, rows, ref):
    """Per row: measured - true (6,) against reference `ref` (taken at rest), NaN when not ok."""
    with RecordingReader(rec) as r:
        truth = r.header.truth_camera_from_head
    out = []
    for row in rows:
        if row["status"] != "ok":
            out.append(np.full(6, np.nan))
            continue
        motion = truth[int(row["seq"])] @ P.inverse(truth[0])
        t = P.motion_to_table(motion, ref.surface.tip_camera_mm, ref.table_plane).as_array()
        out.append(np.array([float(row[f]) for f in ("tx_mm", "ty_mm", "tz_mm", "roll_deg",
                                                        "pitch_deg", "yaw_deg")]) - t)
    return np.array(out)


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("axis", ["roll_deg", "pitch_deg"])
def test_a_30_degree_turn_in_one_frame_is_never_an_ok_wrong_pose(tmp_path, still_reference, axis):
    from tracker import reference
    ref = reference.load(still_reference)
    poses = [HeadPose()] * 8 + [HeadPose(**{axis: 30.0})] * 40
    rec = write_pose_recording(tmp_path / "jump.npz", poses)
    proc = run_cli("--source", str(rec), "--reference", str(still_reference), "--pose-csv", "p.csv",
                   "--fast", "--no-zenoh", "--quiet", "--lost-after-s", "0.5", cwd=tmp_path,
                   timeout=240)
    assert proc.returncode == 0, proc.stderr
    rows = _pose_rows(tmp_path / "p.csv")
    assert len(rows) == len(poses)
    status = [r["status"] for r in rows]
    assert status[:8] == ["ok"] * 8
    # Right after the turn: the last pose is held (the jump is not the head's), then lost.
    assert status[8] == "held"
    first_lost = status.index("lost")
    assert set(status[8:first_lost]) == {"held"} and 0.45 <= (first_lost - 7) / 30 <= 0.6
    # Whatever is `ok` after the turn is the true pose, never a wrong local minimum.
    err = _errors(rec, rows, ref)
    ok = np.array(status) == "ok"
    assert np.all(np.abs(err[ok][:, :3]) < 1.0) and np.all(np.abs(err[ok][:, 3:]) < 1.0), err[ok]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_hand_over_the_face_is_held_then_lost_and_the_face_comes_back(tmp_path, still_reference):
    # The hand (the synthetic Kinect's) covers the face at rest; then it goes and the head lifts.
    poses = [HeadPose()] * 28 + [HeadPose(lift_mm=2.0)] * 12
    rec = write_pose_recording(tmp_path / "hand.npz", poses, covered=range(6, 28))
    proc = run_cli("--source", str(rec), "--reference", str(still_reference), "--pose-csv", "p.csv",
                   "--fast", "--no-zenoh", "--quiet", "--lost-after-s", "0.4", cwd=tmp_path,
                   timeout=240)
    assert proc.returncode == 0, proc.stderr
    status = [r["status"] for r in _pose_rows(tmp_path / "p.csv")]
    assert status[:6] == ["ok"] * 6
    during = status[6:28]
    assert "ok" not in during, during
    n_held = during.index("lost")
    assert set(during[:n_held]) == {"held"} and 11 <= n_held <= 13, during   # 0.4 s at 30 Hz
    assert set(during[n_held:]) == {"lost"}
    # The hand gone, the face is found again and the lift reads as the change in height.
    after = _pose_rows(tmp_path / "p.csv")[32:]
    assert all(r["status"] == "ok" for r in after)
    assert all(abs(float(r["tz_mm"]) - 2.0) < 0.4 for r in after)


@pytest.mark.timeout(120)
def test_without_a_tip_from_the_detector_the_fit_starts_where_the_reference_was(rig_and_reference):
    rig, ref = rig_and_reference
    pose = HeadPose(lift_mm=3.0, tx_mm=-4.0, pitch_deg=2.0)
    d, _, _ = rig.render(pose, colour=False)
    res = P.PoseTracker(ref).process(d, 0.0, None)
    assert res.status == "ok", res.reason
    truth = P.motion_to_table(rig.camera_from_head(pose) @ P.inverse(rig.camera_from_head(HeadPose())),
                              ref.tip_camera_mm, ref.table_plane).as_array()
    np.testing.assert_allclose(res.values.as_array(), truth, atol=0.4)


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("scene", [{"camera_height_mm": 750.0},
                                   {"scene": "seated", "camera_distance_mm": 850.0, "clip_mm": 1100.0}])
def test_two_poses_of_the_scanned_head_12_deg_apart_from_a_fresh_start(scene):
    """The relative rotation between two single frames of a real head scan, no track."""
    rig = KinectRig(face="scan", seed=9, **scene)
    k = rig.intrinsics
    calib = Calibration(rig.table_plane, "rig")
    rng = np.random.default_rng(2)
    for _ in range(2):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        a = HeadPose(roll_deg=float(rng.uniform(-3, 3)))
        rb = P.exp_so3(np.radians(12.0) * axis) @ P.rotation_rpy_deg(a.roll_deg, 0.0, 0.0)
        roll, pitch, yaw = P.rpy_deg(rb)
        b = HeadPose(roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw, tx_mm=3.0, slide_mm=-4.0)
        da, _, _ = rig.render(a, colour=False)
        db, _, _ = rig.render(b, colour=False)
        ma = HeightTracker(k, calib).process(Frame(0, 0.0, da))
        mb = HeightTracker(k, calib).process(Frame(0, 0.0, db))
        assert ma.tip_uv is not None
        ref = P.average_surface([da], k, [ma.tip_uv], rig.table_plane)
        res = P.PoseTracker(ref).process(db, 0.0, mb.tip_uv)
        assert res.status == "ok", res.reason
        true = rig.camera_from_head(b) @ np.linalg.inv(rig.camera_from_head(a))
        assert P.rotation_angle_deg(res.camera_from_ref_motion[:3, :3].T @ true[:3, :3]) < 1.5
        assert abs(P.rotation_angle_deg(res.camera_from_ref_motion[:3, :3]) - 12.0) < 1.5


def test_the_pose_filter_quiets_noise_but_passes_a_real_move_at_once():
    rng = np.random.default_rng(0)
    f = P.PoseFilter(30.0)
    noise = np.array([0.2, 0.2, 0.05, 0.1, 0.1, 0.1])
    out = [f.update(rng.normal(0.0, noise), i / 30) for i in range(120)]
    quiet = np.array(out[60:]).std(axis=0)
    ratio = quiet / noise
    # Smoothed by each axis's own noise: the noisiest most, the well-measured height least.
    assert np.all(ratio[:2] < 0.6) and np.all(ratio[3:] < 0.9), ratio
    assert ratio[2] > 0.6 and ratio[2] > ratio[:2].max(), ratio
    # A sudden 3 mm lift and 2 deg turn: through in the same frame, not after a lag.
    step = np.array([0.0, 0.0, 3.0, 0.0, 2.0, 0.0])
    jumped = f.update(step + rng.normal(0.0, noise), 120 / 30)
    assert abs(jumped[2] - 3.0) < 0.3 and abs(jumped[4] - 2.0) < 0.4, jumped
    # A gap in the frames starts it afresh: the first value after it is the measurement.
    z = np.arange(6.0)
    np.testing.assert_array_equal(f.update(z, 130 / 30), z)


def test_the_pose_filter_follows_a_steadily_accelerating_head_without_lag():
    """A constant-acceleration model: a head speeding up steadily is followed with no lag,
    however much the noise is smoothed (a constant-velocity filter trails it by a T^2 / beta)."""
    rng = np.random.default_rng(1)
    f = P.PoseFilter(30.0)
    accel = np.array([20.0, 0.0, 10.0, 0.0, 20.0, 0.0])      # mm/s^2 and deg/s^2
    noise = np.array([0.2, 0.2, 0.05, 0.1, 0.1, 0.1])
    t = np.arange(120) / 30.0
    truth = 0.5 * accel[None, :] * t[:, None] ** 2
    out = np.array([f.update(truth[i] + rng.normal(0.0, noise), t[i]) for i in range(len(t))])
    err = (out - truth)[60:]                                    # the last 2 s, 40 mm/s by then
    assert np.all(np.abs(err.mean(axis=0)) < 0.3 * noise), err.mean(axis=0)
    assert np.all(err.std(axis=0)[[0, 1, 4]] < 0.7 * noise[[0, 1, 4]]), err.std(axis=0)


def test_a_still_head_s_pose_is_averaged_long_and_a_moving_one_is_not_held_back():
    """The still model beside the moving one (`PoseConfig.filter_still_index`): a head lying
    still is averaged over many frames, a head in the six-degree-of-freedom motion is followed
    as by the moving model alone, and a still head that starts to move is not held back."""
    from tracker.synth.motion import six

    cfg = P.PoseConfig()
    def both():
        return P.PoseFilter(cfg.filter_jerk), P.PoseFilter(cfg.filter_jerk, cfg.filter_still_index)
    noise = np.array([0.25, 0.17, 0.06, 0.1, 0.18, 0.14])   # the raw fits at 1000 mm
    t = np.arange(300) / 30.0
    rng = np.random.default_rng(4)
    still = rng.normal(0.0, noise, (t.size, 6))
    moving_alone, mixed = both()
    a = np.array([moving_alone.update(z, s) for z, s in zip(still, t)])[60:].std(axis=0) / noise
    b = np.array([mixed.update(z, s) for z, s in zip(still, t)])[60:].std(axis=0) / noise
    assert np.all(a > 0.45), a
    assert np.all(b < 0.35) and np.all(b < 0.6 * a), (a, b)
    # The benchmark's motion: +-12 mm and +-5 deg on every axis.
    truth = np.array([[p.tx_mm, p.slide_mm, p.lift_mm, p.roll_deg, p.pitch_deg, p.yaw_deg]
                      for p in (six(s, 10.0) for s in t)])
    z = truth + rng.normal(0.0, noise, truth.shape)
    moving_alone, mixed = both()
    ra = np.sqrt(np.mean((np.array([moving_alone.update(v, s) for v, s in zip(z, t)]) - truth)[30:] ** 2, axis=0))
    rb = np.sqrt(np.mean((np.array([mixed.update(v, s) for v, s in zip(z, t)]) - truth)[30:] ** 2, axis=0))
    assert np.all(rb < 1.05 * ra), (ra, rb)
    # Still for 4 s, then 3 mm/s on every axis (3 deg/s): a 2 mm (2 deg) beam tolerance is
    # crossed when the moving model alone crosses it (over the six axes, within a frame on
    # average); over the first 2 s of the move the still model's lag costs some (rms up to
    # 1.5 times the moving model's alone).
    ramp = 3.0 * np.clip(t - 4.0, 0.0, None)[:, None] * np.ones(6)
    z = ramp + still
    moving_alone, mixed = both()
    oa = np.array([moving_alone.update(v, s) for v, s in zip(z, t)])
    ob = np.array([mixed.update(v, s) for v, s in zip(z, t)])
    crossed = lambda o: np.argmax(o >= 2.0, axis=0)   # noqa: E731 - the first frame past 2
    assert np.all(ob[t < 4.0] < 2.0) and np.all(ob[-1] > 2.0)
    assert np.mean(crossed(ob) - crossed(oa)) <= 1.0, (crossed(oa), crossed(ob))
    onset = (t >= 4.0) & (t < 6.0)
    ea = np.sqrt(np.mean((oa - ramp)[onset] ** 2, axis=0))
    eb = np.sqrt(np.mean((ob - ramp)[onset] ** 2, axis=0))
    assert np.all(eb < 1.6 * ea), (ea, eb)


@pytest.mark.timeout(300)
def test_a_still_head_s_published_pose_is_quieter_than_the_moving_model_alone_gives(
        tmp_path, still_reference):
    """Through the CLI: a head lying still for 3 s (other noise than the reference's) is
    published with the still model's quiet, a few times below what the moving model alone
    gives (`PoseConfig.filter_still_index`)."""
    from tracker import reference
    ref = reference.load(still_reference)
    rec = write_pose_recording(tmp_path / "still.npz", [HeadPose()] * 90, seed=21)
    proc = run_cli("--source", str(rec), "--reference", str(still_reference), "--pose-csv", "p.csv",
                   "--fast", "--no-zenoh", "--quiet", cwd=tmp_path, timeout=240)
    assert proc.returncode == 0, proc.stderr
    err = _errors(rec, _pose_rows(tmp_path / "p.csv"), ref)[30:]    # from 1 s on
    assert not np.isnan(err).any()
    sigma = err.std(axis=0)
    # Measured: tx 0.005 mm, pitch 0.002 deg; with the moving model alone 0.035 and 0.023.
    assert sigma[0] < 0.015 and sigma[4] < 0.010, sigma


def test_the_reference_lookup_is_exact_on_a_plane():
    """Depth along each ray (bilinear) and the normal there, on a tilted plane's depth map."""
    k = Intrinsics(580.0, 580.0, 319.5, 239.5, 640, 480)
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    d0 = 700.0                                                  # plane n . p = -d0
    u = (np.arange(640) - k.cx) / k.fx
    v = (np.arange(480) - k.cy) / k.fy
    ray_n = n[0] * u[None, :] + n[1] * v[:, None] + n[2]
    depth = (-d0 / ray_n).astype(np.float32)
    ref = P.ReferenceSurface(depth, k, np.array([0.0, 0.0, 700.0]), np.array([0.0, 0.0, -1.0, 1000.0]))
    rng = np.random.default_rng(0)
    uu, vv = rng.uniform(100, 540, 500), rng.uniform(100, 380, 500)
    z = -d0 / (n[0] * (uu - k.cx) / k.fx + n[1] * (vv - k.cy) / k.fy + n[2])
    q = np.stack([(uu - k.cx) / k.fx * z, (vv - k.cy) / k.fy * z, z], axis=1).astype(np.float32)
    q *= rng.uniform(0.95, 1.05, (500, 1)).astype(np.float32)   # off the surface along the ray
    zr, nrm = ref.lookup(q)
    # Bilinear on a plane's depth map is exact up to its curvature in depth (1/Z is linear).
    np.testing.assert_allclose(zr, z, rtol=2e-5)
    np.testing.assert_allclose(nrm, np.broadcast_to(n, nrm.shape), atol=2e-3)


@pytest.mark.timeout(120)
def test_at_the_kinect_near_limit_a_moved_head_is_a_good_fit():
    """Nose at 405 mm: the depth's rounding to whole millimetres, which a still capture's
    frames share, is part of a correct fit's residual; a moved head's fit is not refused."""
    rig = KinectRig(seed=6, camera_height_mm=650.0)
    k = rig.intrinsics
    calib = Calibration(rig.table_plane, "rig")
    ht = HeightTracker(k, calib)
    depths, tips = [], []
    for i in range(10):
        d, _, _ = rig.render(HeadPose(), colour=False)
        depths.append(d)
        tips.append(ht.process(Frame(i, i / 30, d)).tip_uv)
    ref = P.average_surface(depths, k, tips, rig.table_plane)
    rest = rig.camera_from_head(HeadPose())
    for pose in (HeadPose(lift_mm=-12.0, pitch_deg=5.0, roll_deg=-5.0),
                 HeadPose(tx_mm=10.0, slide_mm=-10.0, lift_mm=-10.0, yaw_deg=5.0, pitch_deg=-5.0)):
        tracker = P.PoseTracker(ref)
        d, _, _ = rig.render(pose, colour=False)
        res = tracker.process(d, 0.0, HeightTracker(k, calib).process(Frame(0, 0.0, d)).tip_uv)
        assert res.status == "ok", res.reason
        assert res.fit.sigma_mm < 0.85 * tracker._sigma_limit(), (res.fit.sigma_mm, tracker._sigma_limit())
        truth = P.motion_to_table(rig.camera_from_head(pose) @ P.inverse(rest), ref.tip_camera_mm,
                                  ref.table_plane).as_array()
        err = res.values.as_array() - truth
        assert np.all(np.abs(err[:3]) < 0.4) and np.all(np.abs(err[3:]) < 0.3), err


def test_the_reference_keeps_normals_out_to_the_faces_rim():
    """A sphere of 80 mm radius seen from 700 mm, cut at 85 mm from its front: every pixel of
    the cut face has a normal, the rim's steep ones too (one-sided differences there), each
    near the sphere's own. Central differences alone lose a 2 px ring at the rim, the pixels
    seen most edge-on, which say most about a sideways shift or a turn."""
    k = Intrinsics(580.0, 580.0, 319.5, 239.5, 640, 480)
    centre, radius = np.array([0.0, 0.0, 780.0]), 80.0
    u = (np.arange(640) - k.cx) / k.fx
    v = (np.arange(480) - k.cy) / k.fy
    ray = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), axis=-1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    b = ray @ centre
    disc = b * b - (centre @ centre - radius ** 2)
    with np.errstate(invalid="ignore"):
        t = b - np.sqrt(disc)
    pts = ray * t[..., None]
    depth = np.where(disc > 0, pts[..., 2], 0.0)
    front = np.array([0.0, 0.0, 700.0])
    cut = (disc > 0) & (np.linalg.norm(np.nan_to_num(pts) - front, axis=-1) <= 85.0)
    depth = np.where(cut, depth, 0.0).astype(np.float32)
    ref = P.ReferenceSurface(depth, k, front, np.array([0.0, 0.0, -1.0, 1000.0]))
    have = np.isfinite(ref.normals[..., 0])
    assert have[cut].all(), f"{int((cut & ~have).sum())} of {int(cut.sum())} face pixels have no normal"
    assert ref.n_face_px == int(cut.sum())
    true_n = (pts - centre) / radius
    cos = np.sum(ref.normals[cut] * true_n[cut], axis=-1)
    # The rim is seen nearly edge-on here (some 65 deg from its normal).
    rim_view = np.abs(np.sum(ray[cut] * true_n[cut], axis=-1))
    assert rim_view.min() < 0.5
    err_deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    # Rough at the rim (the smoothing leans on the inner side), close inside it.
    assert err_deg.max() < 20.0 and np.median(err_deg) < 2.0, (err_deg.max(), np.median(err_deg))
