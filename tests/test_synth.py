"""The synthetic Kinect v1: geometry, truth, Kinect physics, recordings and the `tracker synth` CLI."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tracker.errors import InputError
from tracker.recording import RecordingReader
from tracker.synth import REST_NOSE_HEIGHT_MM, HeadPose, KinectRig, synthesize
from tracker.synth.motion import MOTIONS, PAPER_MOTIONS
from tracker.synth.rig import DISPARITY_STEP_PX, HAIR, PILLOW, SKIN, TABLE

REPO = Path(__file__).resolve().parents[1]
FB = 580.0 * 75.0  # Kinect v1 focal length (px) times baseline (mm)


@pytest.fixture(scope="module")
def rig() -> KinectRig:
    return KinectRig(camera_height_mm=710.0, seed=1)


@pytest.fixture(scope="module")
def tilted() -> KinectRig:
    return KinectRig(camera_height_mm=850.0, tilt_deg=5.0, tilt_axis_deg=30.0, seed=2)


def nose_patch(rig: KinectRig, depth: np.ndarray, pose: HeadPose, half: int = 2) -> np.ndarray:
    u, v, _ = rig.nose_tip_pixel(pose)
    u, v = int(round(u)), int(round(v))
    return depth[v - half:v + half + 1, u - half:u + half + 1]


def back_project(rig: KinectRig, depth: np.ndarray) -> np.ndarray:
    """Camera-frame points (H, W, 3) mm of a depth image."""
    k = rig.intrinsics
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    z = depth.astype(np.float64)
    return np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=-1)


# -- geometry and truth -------------------------------------------------------------------------

def test_truth_at_rest_is_the_papers_245_1_mm(rig):
    depth, rgb, truth = rig.render(HeadPose())
    assert truth == pytest.approx(REST_NOSE_HEIGHT_MM, abs=1e-9)
    assert truth == pytest.approx(245.1, abs=1e-9)
    assert depth.dtype == np.uint16 and depth.shape == (480, 640)
    assert rgb.dtype == np.uint8 and rgb.shape == (480, 640, 3)
    _, none, _ = rig.render(HeadPose(), colour=False)
    assert none is None


def test_truth_follows_lift_and_flexion_but_not_sliding(rig):
    assert rig.truth_height_mm(HeadPose(lift_mm=8.1)) == pytest.approx(253.2, abs=1e-9)
    assert rig.truth_height_mm(HeadPose(slide_mm=12.0)) == pytest.approx(245.1, abs=1e-9)
    up, down = rig.truth_height_mm(HeadPose(flexion_deg=4.0)), rig.truth_height_mm(HeadPose(flexion_deg=-4.0))
    assert abs(up - 245.1) > 0.5 and abs(down - 245.1) > 0.5 and (up - 245.1) * (down - 245.1) < 0


@pytest.mark.parametrize("pose", [HeadPose(), HeadPose(lift_mm=8.1), HeadPose(flexion_deg=4.0),
                                  HeadPose(flexion_deg=-4.0, slide_mm=-12.0)])
def test_nose_patch_depth_is_camera_height_minus_truth(rig, pose):
    depth, _, truth = rig.render(pose)
    patch = nose_patch(rig, depth, pose)
    assert np.count_nonzero(patch) >= 15
    z_nose = float(np.median(patch[patch > 0]))
    # The 5x5 patch (about 4 mm across) sits on the rounded tip: at most ~1.5 mm behind it.
    assert rig.camera_height_mm - z_nose == pytest.approx(truth, abs=2.5)


def test_nose_height_is_the_plane_distance_under_tilt(tilted):
    pose = HeadPose(lift_mm=4.0)
    depth, _, truth = tilted.render(pose)
    u, v, _ = tilted.nose_tip_pixel(pose)
    pts = back_project(tilted, depth)
    patch = nose_patch(tilted, depth, pose)
    sel = pts[int(round(v)) - 2:int(round(v)) + 3, int(round(u)) - 2:int(round(u)) + 3][patch > 0]
    heights = sel @ tilted.table_plane[:3] + tilted.table_plane[3]
    assert float(np.median(heights)) == pytest.approx(truth, abs=2.5)


def test_table_is_at_camera_height_and_on_the_table_plane(rig, tilted):
    depth, _, _ = rig.render(HeadPose())
    _, labels = rig.render_ideal(HeadPose())
    table = (labels == TABLE) & (depth > 0)
    assert table.sum() > 10000
    assert float(np.median(depth[table])) == pytest.approx(710.0, abs=1.5)
    # The centre of the image holds the face and neck, between table and camera.
    centre = depth[200:280, 280:360]
    assert 400 < np.median(centre[centre > 0]) < 700
    d2, _, _ = tilted.render(HeadPose())
    _, l2 = tilted.render_ideal(HeadPose())
    sel = (l2 == TABLE) & (d2 > 0)
    heights = back_project(tilted, d2)[sel] @ tilted.table_plane[:3] + tilted.table_plane[3]
    assert abs(float(np.median(heights))) < 1.5
    # Tilted, the table's depth is no longer one value: it spans tens of mm across the image.
    assert np.percentile(d2[sel], 95) - np.percentile(d2[sel], 5) > 30.0
    assert np.linalg.norm(tilted.table_plane[:3]) == pytest.approx(1.0)
    assert tilted.table_plane[3] == pytest.approx(850.0)


def test_nose_is_the_local_depth_minimum_of_the_face(rig):
    pose = HeadPose()
    z, labels = rig.render_ideal(pose)
    u, v, z_tip = rig.nose_tip_pixel(pose)
    face = labels == SKIN
    vv, uu = np.nonzero(face)
    near = (np.abs(vv - v) < 90) & (np.abs(uu - u) < 90)
    i = np.argmin(np.where(near, z[vv, uu], np.inf))
    assert abs(uu[i] - u) <= 2 and abs(vv[i] - v) <= 2
    assert z[vv[i], uu[i]] == pytest.approx(z_tip, abs=0.5)
    # The nose stands 20-30 mm above the cheeks (35 mm to each side, in the noisy depth too).
    depth, _, _ = rig.render(pose)
    px = int(round(35.0 * rig.intrinsics.fx / z_tip))
    tip = np.median(nose_patch(rig, depth, pose)[nose_patch(rig, depth, pose) > 0])
    for du in (-px, px):
        cheek = depth[int(v) - 2:int(v) + 3, int(u) + du - 2:int(u) + du + 3]
        assert 18.0 < np.median(cheek[cheek > 0]) - tip < 32.0


# -- Kinect physics ---------------------------------------------------------------------------------

@pytest.mark.parametrize("offset_mm", [75.0, -75.0])
def test_projector_shadow_lies_beside_the_head_away_from_the_projector(offset_mm):
    rig = KinectRig(projector_offset_mm=offset_mm, seed=6)
    pose = HeadPose()
    depth, _, _ = rig.render(pose)
    _, labels = rig.render_ideal(pose)
    _, v, _ = rig.nose_tip_pixel(pose)
    rows = range(int(v) - 20, int(v) + 21)
    shadow_runs, lit_zeros = [], 0
    for r in rows:
        head = np.flatnonzero((labels[r] == SKIN) | (labels[r] == HAIR))
        far = np.arange(head.min() - 39, head.min()) if offset_mm > 0 else np.arange(head.max() + 1, head.max() + 40)
        near = np.arange(head.max() + 3, head.max() + 15) if offset_mm > 0 else np.arange(head.min() - 14, head.min() - 2)
        # Pixels the IR camera sees on the pillow but the projector does not light.
        shadow_runs.append(np.count_nonzero((labels[r, far] == PILLOW) & (depth[r, far] == 0)))
        lit_zeros += np.count_nonzero(depth[r, near] == 0)
    assert min(shadow_runs) >= 4 and np.mean(shadow_runs) >= 5, shadow_runs
    assert lit_zeros < 0.1 * 12 * len(rows)


def test_depth_is_quantised_in_eighth_pixel_disparity_steps(rig):
    depth, _, _ = rig.render(HeadPose())
    vals = np.unique(depth[depth > 0]).astype(np.float64)
    k = FB / (DISPARITY_STEP_PX * vals)  # the disparity level of each value, in 1/8 px
    assert np.all(np.abs(k - np.round(k)) * DISPARITY_STEP_PX * vals ** 2 / FB < 0.51)
    _, labels = rig.render_ideal(HeadPose())
    table = depth[(labels == TABLE) & (np.abs(depth.astype(float) - 710.0) < 6)]
    vals = np.unique(table).astype(np.float64)
    levels = np.round(FB / (DISPARITY_STEP_PX * vals))
    # Neighbouring readings are neighbouring levels, about Z^2 / (8 f b) = 1.45 mm apart at 710 mm.
    assert len(vals) >= 6 and np.all(np.diff(levels) == -1)
    assert np.mean(np.diff(vals)) == pytest.approx(710.0 ** 2 / (8 * FB), abs=0.2)


def test_noise_changes_frames_and_scales_with_depth(rig):
    a, _, _ = rig.render(HeadPose())
    b, _, _ = rig.render(HeadPose())
    both = (a > 0) & (b > 0)
    diff = a[both].astype(int) - b[both].astype(int)
    assert np.count_nonzero(diff) > 0.1 * both.sum()
    _, labels = rig.render_ideal(HeadPose())
    table = both & (labels == TABLE)
    skin = both & (labels == SKIN)
    assert np.std(diff[table[both]]) > np.std(diff[skin[both]])


def test_hair_and_out_of_range_return_nothing():
    rig = KinectRig(camera_height_mm=2500.0, seed=3)  # the floor is now 3.45 m away
    depth, _, _ = rig.render(HeadPose())
    z, labels = rig.render_ideal(HeadPose())
    assert np.count_nonzero(labels == HAIR) > 100
    assert not np.any(depth[labels == HAIR])
    assert np.count_nonzero(z > 3000.0) > 1000
    assert not np.any(depth[z > 3000.0])
    assert depth.max() <= 3000
    near = KinectRig(camera_height_mm=600.0, seed=3)  # a hand at ~330 mm is too near to read
    d2, _, _ = near.render(HeadPose(lift_mm=60.0))
    assert d2[d2 > 0].min() >= 400


def test_320x240_scales_the_intrinsics_and_keeps_the_geometry():
    small = KinectRig(width=320, height=240, seed=4)
    k = small.intrinsics
    assert (k.width, k.height) == (320, 240) and k.fx == pytest.approx(290.0)
    depth, rgb, truth = small.render(HeadPose())
    assert depth.shape == (240, 320) and rgb.shape == (240, 320, 3)
    patch = nose_patch(small, depth, HeadPose(), half=1)
    assert small.camera_height_mm - np.median(patch[patch > 0]) == pytest.approx(truth, abs=3.0)


def test_distractor_hand_is_nearer_than_the_nose():
    rig = KinectRig(distractor=True, seed=5)
    depth, _, truth = rig.render(HeadPose())
    z_nose = rig.camera_height_mm - truth
    assert np.count_nonzero((depth > 0) & (depth < z_nose - 15)) > 2000


def test_bad_rig_options_are_input_errors():
    with pytest.raises(InputError):
        KinectRig(camera_height_mm=100.0)
    with pytest.raises(InputError):
        KinectRig(tilt_deg=45.0)
    with pytest.raises(InputError):
        KinectRig(width=4, height=3)


# -- recordings ---------------------------------------------------------------------------------------

def test_synthesized_recording_passes_the_reader(tmp_path):
    out = tmp_path / "s.npz"
    synthesize(out, 2.0, "step", width=160, height=120, drop_rate=0.15, zero_rate=0.15, seed=7,
               compress=True)
    with RecordingReader(out) as rec:
        hd = rec.header
        assert hd.width == 160 and hd.height == 120 and hd.has_rgb
        assert hd.table_plane is not None and hd.camera_height_mm == pytest.approx(710.0)
        assert np.allclose(hd.table_plane, [0, 0, -1, 710.0])
        assert hd.n_frames < 60  # some of the 60 slots were dropped
        gaps = np.diff(hd.timestamps_s)
        assert gaps.max() > 1.5 / 30 and gaps.min() > 0
        assert np.median(gaps) == pytest.approx(1 / 30, abs=0.004)
        truth = hd.truth_height_mm
        assert truth[0] == pytest.approx(245.1) and truth[-1] == pytest.approx(253.2)
        assert np.all(np.diff(truth) >= -1e-9)
        frames = list(rec.frames())
    empty = [f.index for f in frames if not f.depth_mm.any()]
    assert 0 < len(empty) < len(frames) and 0 not in empty
    assert hd.meta["motion"] == "step"


@pytest.mark.parametrize("calib, plane, height", [("height", False, True), ("none", False, False)])
def test_calib_modes_choose_what_the_file_carries(tmp_path, calib, plane, height):
    out = tmp_path / f"{calib}.npz"
    synthesize(out, 0.3, "still", width=160, height=120, calib=calib, rgb=False, tilt_deg=3.0)
    with RecordingReader(out) as rec:
        assert (rec.header.table_plane is not None) == plane
        assert (rec.header.camera_height_mm is not None) == height
        assert not rec.header.has_rgb


def test_every_motion_stays_in_the_papers_ranges():
    for name in PAPER_MOTIONS:  # six, snap and away: tests/test_synth_pose.py
        motion = MOTIONS[name]
        poses = [motion(t, 20.0) for t in np.arange(0.0, 20.0, 0.1)]
        lift = np.array([p.lift_mm for p in poses])
        assert lift.min() >= 0.0 and lift.max() <= 8.1 + 1e-9, name
        assert max(abs(p.flexion_deg) for p in poses) <= 4.0 + 1e-9, name
        assert max(abs(p.slide_mm) for p in poses) <= 12.0 + 1e-9, name
    assert MOTIONS["still"](5.0, 20.0) == HeadPose()
    assert max(abs(MOTIONS["flexion"](t, 20.0).flexion_deg) for t in np.arange(0, 20, 0.1)) > 3.9
    assert max(abs(MOTIONS["slide"](t, 20.0).slide_mm) for t in np.arange(0, 20, 0.1)) > 11.9


def test_synthesize_refuses_bad_arguments(tmp_path):
    with pytest.raises(InputError):
        synthesize(tmp_path / "a.npz", 1.0, "wobble")
    with pytest.raises(InputError):
        synthesize(tmp_path / "a.npz", 1.0, "step", calib="both")
    with pytest.raises(InputError):
        synthesize(tmp_path / "a.npz", -1.0, "step")
    with pytest.raises(InputError):
        synthesize(tmp_path / "a.npz", 1.0, "step", drop_rate=1.0)
    assert not list(tmp_path.iterdir())


# -- the CLI --------------------------------------------------------------------------------------------

def _cli(tmp_path, *args):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "tracker", "synth", *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)


def test_cli_writes_a_recording(tmp_path):
    res = _cli(tmp_path, "--out", "c.npz", "--seconds", "0.5", "--size", "160x120", "--motion",
               "flexion", "--calib", "none", "--tilt-deg", "4", "--no-rgb", "--compress", "--seed", "3")
    assert res.returncode == 0, res.stderr
    assert "wrote" in res.stderr and "Traceback" not in res.stderr
    with RecordingReader(tmp_path / "c.npz") as rec:
        hd = rec.header
        assert hd.n_frames > 5 and hd.table_plane is None and hd.camera_height_mm is None
        assert hd.intrinsics.fx == pytest.approx(145.0)
        assert hd.meta["motion"] == "flexion" and hd.meta["tilt_deg"] == 4.0
        assert np.all(np.isfinite(hd.truth_height_mm))


@pytest.mark.parametrize("args", [
    ["--out", "x.npz", "--motion", "wobble"],
    ["--out", "x.npz", "--size", "640by480"],
    ["--out", "x.npz", "--tilt-deg", "50"],
    ["--out", "x.npz", "--drop-rate", "1.5"],
    ["--out", "x.npz", "--seconds", "nan"],
    ["--out", "x.txt"],
    ["--out", "no/such/dir/x.npz"],
    ["--seconds", "1"],
])
def test_cli_refuses_bad_options_with_exit_2(tmp_path, args):
    res = _cli(tmp_path, *args)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in res.stderr
    assert not any(p.suffix == ".npz" for p in tmp_path.iterdir())


def test_a_non_finite_pose_is_refused(rig):
    with pytest.raises(InputError):
        rig.render(HeadPose(lift_mm=float("nan")))


def test_colour_is_registered_to_the_depth_grid(rig):
    pose = HeadPose()
    _, rgb, _ = rig.render(pose)
    _, labels = rig.render_ideal(pose)
    u, v, _ = rig.nose_tip_pixel(pose)
    r, g, b = (int(c) for c in rgb[int(round(v)), int(round(u))])
    assert r > g > b and r > 150  # skin on the nose tip
    assert rgb[labels == HAIR].mean() < 60
    assert rgb[labels == PILLOW].mean() > 150


def test_same_seed_same_frames():
    a = KinectRig(seed=9, width=160, height=120)
    b = KinectRig(seed=9, width=160, height=120)
    c = KinectRig(seed=10, width=160, height=120)
    pose = HeadPose(lift_mm=3.0, flexion_deg=1.0)
    da, db, dc = a.render(pose)[0], b.render(pose)[0], c.render(pose)[0]
    assert np.array_equal(da, db) and not np.array_equal(da, dc)


def test_cli_ctrl_c_keeps_the_frames_so_far(tmp_path):
    import signal
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "tracker", "synth", "--out", "long.npz",
                             "--seconds", "600", "--size", "160x120", "--no-rgb"], cwd=tmp_path,
                            env=env, stderr=subprocess.PIPE)
    try:
        seen = b""
        while b"frames" not in seen:  # the first progress report comes after the first frame
            chunk = os.read(proc.stderr.fileno(), 256)
            assert chunk, "tracker synth ended before reporting progress"
            seen += chunk
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    with RecordingReader(tmp_path / "long.npz") as rec:
        assert 1 <= rec.header.n_frames < 600 * 30
