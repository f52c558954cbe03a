"""The nose tip's height: the tip's cap fit, the face region's rigid motion, and their sum."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tracker.recording import RecordingReader
from tracker.vision.face import HeightField
from tracker.vision.nose import NoseConfig, TipHeight, TipHeightConfig, _cap_fit, locate_tip

from .util import REPO, run_cli


def _cone_tip(a_px: float = 7.0):
    """Depth (H, W) of a rounded cone (a pointed nose tip: it drops as sqrt(r^2 + 9) per
    pixel, faster below the apex than above it) with its apex at (40.3, 40.6), 500 mm."""
    yy, xx = np.mgrid[0:81, 0:81].astype(np.float64)
    dx, dy = xx - 40.3, yy - 40.6
    drop = np.sqrt(dx * dx + dy * dy + 9.0) - 3.0
    return 500.0 + drop * np.where(dy > 0, 1.4, 0.8)


def test_the_cap_fit_moves_smoothly_with_its_centre():
    """The tip's quadratic is weighted down to 0 at its disc's edge, so moving its centre by a
    tenth of a pixel changes the depth it reads at the apex by little: a hard-edged disc at the
    nearest pixel jumped by up to 0.5 mm between neighbouring pixels on real noses."""
    z = _cone_tip()
    readings = []
    for du in np.arange(0.0, 1.01, 0.1):
        got = _cap_fit(z, 0, 0, 39.8 + du, 40.6, 7.0)
        assert got is not None
        c = got[0]
        x = (40.3 - (39.8 + du)) / 7.0
        readings.append(c[0] + c[1] * x + c[3] * x * x)
    steps = np.abs(np.diff(readings))
    assert steps.max() < 0.03, np.round(readings, 3)


def test_the_cap_fit_refuses_what_is_not_a_cap():
    yy, xx = np.mgrid[0:41, 0:41].astype(np.float64)
    saddle = 500.0 + 0.05 * ((xx - 20) ** 2 - (yy - 20) ** 2)
    assert _cap_fit(saddle, 0, 0, 20.0, 20.0, 7.0) is None
    bowl = 500.0 - 0.05 * ((xx - 20) ** 2 + (yy - 20) ** 2)   # a dimple, not a nose
    assert _cap_fit(bowl, 0, 0, 20.0, 20.0, 7.0) is None
    holes = _cone_tip()[:41, :41].copy()
    holes[::2, :] = np.nan
    holes[:, ::2] = np.nan
    assert _cap_fit(holes, 0, 0, 20.0, 20.0, 2.5) is None   # too few readings


@pytest.fixture(scope="module")
def scan_rig():
    from tracker.synth import KinectRig
    return KinectRig(face="scan", camera_height_mm=800.0, disparity_noise_px=0.0,
                     dropout_rate=0.0, seed=3)


def _ideal(rig, pose):
    z, _ = rig.render_ideal(pose)
    return np.where(np.isfinite(z), z, 0.0)


def _region_d(rig, poses) -> list[float]:
    """The region's displacement D of a track over noise-free frames of `poses`."""
    field = HeightField(rig.intrinsics, rig.table_plane)
    th = TipHeight()
    out = []
    for pose in poses:
        u, v, z = rig.nose_tip_pixel(pose)
        assert th.update(_ideal(rig, pose), field, u, v, rig.intrinsics.fx / z, 0.0, z) is not None
        out.append(th._last_d)
    return out


@pytest.mark.parametrize("pose_kw", [{"lift_mm": 8.1}, {"roll_deg": 3.0}, {"pitch_deg": 3.0},
                                     {"slide_mm": 3.0}, {"tx_mm": 3.0}],
                         ids=["lift", "nod", "turn", "slide", "sideways"])
def test_the_region_fit_measures_the_tips_height_change(scan_rig, pose_kw):
    """From a still frame to a moved one, noise-free: a lift toward the camera also magnifies
    the face (read 2 % long without that), and a nod or a turn about the tip, seen 40 mm off
    the optical axis, changes the heights of the region but not the tip's."""
    from tracker.synth import HeadPose
    rest, moved = HeadPose(), HeadPose(**pose_kw)
    d = _region_d(scan_rig, [rest, moved])[-1]
    truth = scan_rig.truth_height_mm(moved) - scan_rig.truth_height_mm(rest)
    assert abs(d - truth) < 0.04, (pose_kw, d, truth)


@pytest.mark.timeout(120)
def test_a_turned_faces_region_is_the_face_alone_and_fitted_whole():
    """The parametric face turned 30 deg about every axis, noise-free, through the paper's
    8.1 mm lift at its 0.5 s pace: past the turned face's silhouette the region held the
    pillow (a third of it, still while the head rose), and only 50 of its 284 points had a
    mirror through the tip. With both in the fit it read the lift 2.2 mm short of 4.5."""
    from tracker.synth import HeadPose, KinectRig
    from tracker.synth.scenes import scene_kind
    kw = scene_kind("param-turned")
    rig = KinectRig(disparity_noise_px=0.0, dropout_rate=0.0, seed=3, **kw)
    lifts = [8.1 * (0.5 - 0.5 * math.cos(math.pi * i / 15)) for i in range(16)]
    poses = [HeadPose(lift_mm=x) for x in lifts]
    d = np.array(_region_d(rig, poses))
    truth = np.array([rig.truth_height_mm(p) for p in poses]) - rig.truth_height_mm(poses[0])
    assert np.max(np.abs(d - truth)) < 0.1, np.round(d - truth, 2)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", [0, 3])
def test_a_turned_face_keeps_its_reference_through_the_lift(seed):
    """The same turned face with the Kinect's noise and holes, still, lifted 8.1 mm, still:
    its nose hides one side, so few points have a mirror through the tip, and while only the
    mirrored ones counted as seen, a noisy frame saw too few of them and the reference
    started again within the lift (1-3 times on these seeds), its place learnt again from
    the frames of a moving face. Every point is fitted there, so every point counts."""
    from tracker.synth import HeadPose, KinectRig
    from tracker.synth.scenes import scene_kind
    rig = KinectRig(seed=seed, **scene_kind("param-turned"))
    field = HeightField(rig.intrinsics, rig.table_plane)
    lifts = [0.0] * 5 + [8.1 * (0.5 - 0.5 * math.cos(math.pi * i / 15)) for i in range(16)]
    lifts += [8.1] * 5
    th = TipHeight()
    d, truth = [], []
    for lift in lifts:
        pose = HeadPose(lift_mm=lift)
        depth, _, _ = rig.render(pose, colour=False)
        u, v, z = rig.nose_tip_pixel(pose)
        assert th.update(depth, field, u, v, rig.intrinsics.fx / z, 0.0, z) is not None
        d.append(th._last_d)
        truth.append(rig.truth_height_mm(pose))
    assert th.restarts == 0
    err = np.array(d) - (np.array(truth) - truth[0])
    assert np.abs(err).max() < 0.6, np.round(err, 2)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_region_does_not_drift_while_the_head_nods(scan_rig):
    """Two nods of +-5 deg about the tip, noise-free: the reference is kept in its own pose, so
    the errors of the frames do not add up (a reference that followed the face drifted by
    0.33 mm here)."""
    from tracker.synth import HeadPose
    poses = [HeadPose(roll_deg=5.0 * np.sin(2 * np.pi * i / 30)) for i in range(60)]
    d = np.array(_region_d(scan_rig, poses))
    assert np.max(np.abs(d)) < 0.15, np.round(d, 3)


@pytest.mark.timeout(120)
def test_the_tip_is_followed_where_the_faces_motion_carries_it():
    """The head sliding 6 mm along the pillow (7 px) and nodding 3 deg: the followed tip (where
    the region's fitted motion carries the track's tip) moves with the true tip's pixel."""
    from tracker.calibration import Calibration
    from tracker.recording import Frame
    from tracker.synth import HeadPose, KinectRig
    from tracker.vision.pipeline import HeightTracker
    rig = KinectRig(face="scan", camera_height_mm=750.0, seed=6)
    tr = HeightTracker(rig.intrinsics, Calibration(rig.table_plane, "test"))
    offsets = []
    for i in range(24):
        pose = HeadPose(slide_mm=6.0 * i / 23, roll_deg=3.0 * i / 23)
        depth, _, _ = rig.render(pose, colour=False)
        m = tr.process(Frame(i, i / 30, depth))
        assert m.status == "ok"
        u, v, _ = rig.nose_tip_pixel(pose)
        offsets.append((m.tip_uv[0] - u, m.tip_uv[1] - v))
    # The followed tip is the surface's extremum, within a pixel of the model's pronasale;
    # what must hold is that it moves with it, once its place (an average of the frames' tip
    # fits) has settled over the first frames.
    offsets = np.array(offsets)
    settled = offsets[6:] - offsets[6:].mean(0)
    assert np.abs(offsets.mean(0)).max() < 1.5, offsets.mean(0)
    assert np.abs(settled).max() < 0.5, np.round(offsets, 2)
    assert np.abs(offsets - offsets[6:].mean(0)).max() < 0.8, np.round(offsets, 2)


def _still_head(**rig_kw):
    """A still mannequin (seed 4) seen once: (height field, depth, tip u, v px, tip depth mm,
    px per mm at the tip), to feed `TipHeight.update` the same frame with chosen tip fits."""
    from tracker.synth import HeadPose, KinectRig
    rig = KinectRig(seed=4, **rig_kw)
    depth, _, _ = rig.render(HeadPose(), colour=False)
    u, v, z = rig.nose_tip_pixel(HeadPose())
    return HeightField(rig.intrinsics, rig.table_plane), depth, u, v, z, rig.intrinsics.fx / z


def test_the_tips_place_in_the_region_is_kept_after_its_first_frames():
    """(tip fit - D) is averaged over the first `tip_frames` frames of a track, then kept: a
    later frame's tip fit no longer moves the height. (With `offset_band_mm=0` the average
    is what is published, from the first frame on.)"""
    field, depth, u, v, z, ppm = _still_head()
    th = TipHeight(TipHeightConfig(tip_frames=4, offset_band_mm=0.0))
    heights = [th.update(depth, field, u, v, ppm, 245.0 + 0.4 * (i % 2), z)[0] for i in range(8)]
    assert th.n_tip == 4
    assert abs(heights[3] - 245.2) < 0.1
    # The same frame again with another tip fit: the height stays (D is 0 on the same frame).
    assert np.ptp(heights[4:]) < 1e-6 and abs(heights[-1] - heights[3]) < 1e-6


def test_the_published_place_is_the_first_frames_within_the_band_of_the_average():
    """A still head whose first tip fit reads 0.6 mm high, then 1.8 mm high, of the later
    frames' average: within the 1 mm band the height stays where the first frame put it (it
    does not move while the average settles); beyond, it moves by the excess only, to 1 mm
    from the average."""
    field, depth, u, v, z, ppm = _still_head()
    for first in (245.6, 246.8):
        average = 245.0 + (first - 245.0) / 30   # over the first 30 frames, the first included
        expect = min(first, average + 1.0)
        th = TipHeight(TipHeightConfig(tip_frames=30, offset_band_mm=1.0, smooth=False))
        heights = [th.update(depth, field, u, v, ppm, first if i == 0 else 245.0, z)[0]
                   for i in range(60)]
        assert abs(heights[0] - first) < 1e-6
        assert abs(th.tip_h + th._last_d - average) < 0.02
        assert abs(heights[-1] - expect) < 0.02, (first, np.round(heights[::10], 3))
        # ... and it never went beyond: no move of the height but what the band forces.
        assert max(heights) <= first + 1e-6 and min(heights) >= expect - 0.02


def test_following_the_tip_finds_what_the_search_finds():
    """The fast path (the cap fitted at the last tip, the ring test on nine box means) gives
    the search's tip, depth and ring test."""
    from tracker.synth import HeadPose, KinectRig
    rig = KinectRig(seed=8)
    depth, _, _ = rig.render(HeadPose(), colour=False)
    u, v, z = rig.nose_tip_pixel(HeadPose())
    ppm = rig.intrinsics.fx / z
    args = (depth, u + 0.4, v - 0.3, ppm, NoseConfig(), 25.0, rig.intrinsics)
    searched = locate_tip(*args)
    followed = locate_tip(*args, follow=True)
    assert searched is not None and followed is not None
    assert abs(followed.u - searched.u) + abs(followed.v - searched.v) < 0.3
    assert abs(followed.z_mm - searched.z_mm) < 0.05
    assert abs(followed.peak_mm - searched.peak_mm) < 0.05
    assert abs(followed.u - u) < 1.0 and abs(followed.v - v) < 1.0
    # Far from the tip, following gives up and the search finds it again.
    far = locate_tip(depth, u + 9.0, v + 4.0, ppm, NoseConfig(), 25.0, rig.intrinsics, follow=True)
    assert far is not None and abs(far.u - u) < 1.0 and abs(far.v - v) < 1.0


def test_the_supine_near_scene_keeps_the_raised_nose_readable():
    """A Kinect v1 reads nothing nearer than 400 mm: the near scene's camera keeps the tip
    beyond that through the whole 8.1 mm step (at 650 mm it came to 397 mm)."""
    from tracker.synth import HeadPose, KinectRig
    from tracker.synth.motion import STEP_LIFT_MM
    from tracker.synth.rig import MIN_RANGE_MM
    from tracker.synth.scenes import scene_kind
    rig = KinectRig(**scene_kind("supine-near"))
    _, _, z_raised = rig.nose_tip_pixel(HeadPose(lift_mm=STEP_LIFT_MM))
    assert MIN_RANGE_MM + 5.0 <= z_raised <= MIN_RANGE_MM + 10.0
    lower = KinectRig(camera_height_mm=650.0)
    assert lower.nose_tip_pixel(HeadPose(lift_mm=STEP_LIFT_MM))[2] < MIN_RANGE_MM


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("size", ["640x480", "320x240"])
def test_the_mannequins_tip_height_from_the_cli(tmp_path, size):
    """`tracker synth` + `tracker evaluate` on the default scene (the mannequin, camera 710 mm,
    the paper's step) at both of the Kinect's sizes: the height is the tip's within 0.5 mm,
    and quiet (the closed loop's set-point means this height: issue 11)."""
    proc = run_cli("synth", "--kind", "supine", "--seconds", "3", "--no-rgb", "--quiet",
                   "--size", size, "--seed", "5", "--out", "s.npz",
                   cwd=tmp_path, timeout=200)
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("evaluate", "s.npz", "--no-plot", "--json", "e.json", cwd=tmp_path, timeout=200)
    assert proc.returncode == 0, proc.stderr
    ev = json.loads((tmp_path / "e.json").read_text())
    assert ev["ok_share"] == 1.0 and ev["first_status"] == "ok"
    # (The first frame's tip place is kept within `offset_band_mm` of the track's average:
    # its noise at this distance, 0.2-0.4 mm, is an offset of the whole track.)
    assert abs(ev["bias_mm"]) < 0.5, ev
    assert ev["sigma_mm"] < 0.1 and ev["max_dev_mm"] < 0.3, ev


def test_a_drifted_region_is_corrected_by_the_frames_tip_fits():
    """Once the tip's place is kept, frames whose own tip fits all read 2 mm above the height
    (the region's motion has drifted: a 30 deg-turned face read its step 2.5 mm short) move it
    there after `drift_frames` frames; tip fits within `max_drift_mm` of it do not."""
    field, depth, u, v, z, ppm = _still_head()
    th = TipHeight(TipHeightConfig(tip_frames=4, drift_frames=5))
    kept = [th.update(depth, field, u, v, ppm, 245.0, z)[0] for _ in range(4)][-1]
    near = [th.update(depth, field, u, v, ppm, 245.0 + 0.8 * (-1) ** i, z)[0] for i in range(12)]
    assert np.ptp(near + [kept]) < 1e-6 and th.drift_corrections == 0
    far = [th.update(depth, field, u, v, ppm, 247.0, z)[0] for _ in range(15)]
    assert abs(far[0] - kept) < 1e-6 and th.drift_corrections >= 1
    assert abs(far[-1] - 247.0) < 0.05, np.round(far, 3)


def test_the_drift_limit_grows_with_the_depth_step():
    """At 0.85 m a Kinect's depth step is ~2 mm and the frames' own tip fits are off by up to
    ~1 mm with the pose: tip fits 1.5 mm off the height are no drift there (a flat 1 mm limit
    mis-corrected the seated kinds), 3 mm off still are."""
    field, depth, u, v, z, ppm = _still_head(camera_height_mm=1100.0)
    assert 820.0 < z < 880.0
    th = TipHeight(TipHeightConfig(tip_frames=4, drift_frames=5))
    kept = [th.update(depth, field, u, v, ppm, 245.0, z)[0] for _ in range(4)][-1]
    near = [th.update(depth, field, u, v, ppm, 246.5, z)[0] for _ in range(12)]
    assert np.ptp(near + [kept]) < 1e-6 and th.drift_corrections == 0
    far = [th.update(depth, field, u, v, ppm, 248.0, z)[0] for _ in range(15)]
    assert th.drift_corrections >= 1 and abs(far[-1] - 248.0) < 0.05, np.round(far, 3)


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_a_face_turned_30_deg_about_every_axis_is_followed_through_its_step(tmp_path):
    """The parametric face turned 30 deg about all three axes (41 deg from the camera), the
    paper's step: the re-check of the followed face tries the nearest point's neighbours
    (it failed there every 2 s), the region is anchored again as its shadowed band moves,
    and the tip fits correct the region's drift. Before: 82 % of frames ok; the height read
    2.4 mm short after the step without the drift correction.

    Not asserted, a known miss: this seed's first frame is lost (the face fit at the
    candidate, on the nose's side, scores 0.34; the next frame's scores 0.71)."""
    proc = run_cli("synth", "--kind", "param-turned", "--seconds", "5", "--no-rgb", "--quiet",
                   "--seed", "7", "--out", "t.npz", cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("evaluate", "t.npz", "--no-plot", "--json", "e.json", cwd=tmp_path, timeout=200)
    assert proc.returncode == 0, proc.stderr
    ev = json.loads((tmp_path / "e.json").read_text())
    assert ev["ok_share"] >= 0.98, ev
    assert abs(ev["bias_mm"]) < 1.5, ev
    proc = run_cli("--source", "t.npz", "--fast", "--no-zenoh", "--csv", "h.csv", "--quiet",
                   cwd=tmp_path, timeout=200)
    assert proc.returncode == 0, proc.stderr
    rows = (tmp_path / "h.csv").read_text().splitlines()[1:]
    with RecordingReader(tmp_path / "t.npz") as rec:
        truth = np.asarray(rec.header.truth_height_mm)
    # The last second, long after the step: on the tip, not 2.4 mm short of it.
    err = [float(r.split(",")[2]) - truth[int(r.split(",")[0])] for r in rows[-30:]
           if r.split(",")[3] == "ok"]
    assert len(err) >= 25 and abs(float(np.mean(err))) < 0.8, np.round(err, 2)


@pytest.mark.timeout(120)
def test_the_region_fit_takes_a_second_step_only_for_a_real_move():
    """A still head's noise moves the region's first Gauss-Newton step by well under 1 mm and
    0.03 rad, so the fit stops there (with a bound of 0.01 rad, 35-43 % of a still head's
    frames took a second step for nothing); a 4 deg turn within one frame takes more."""
    from tracker.calibration import Calibration
    from tracker.recording import Frame
    from tracker.synth import HeadPose, KinectRig
    from tracker.vision.pipeline import HeightTracker
    rig = KinectRig(face="scan", camera_height_mm=800.0, seed=5)
    tr = HeightTracker(rig.intrinsics, Calibration(rig.table_plane, "test"))
    th = tr._tip_height
    steps = []
    fit = th._residual

    def counted(*a):
        steps[-1] += 1
        return fit(*a)

    th._residual = counted
    poses = [HeadPose()] * 25 + [HeadPose(yaw_deg=4.0)]
    for i, pose in enumerate(poses):
        depth, _, _ = rig.render(pose, colour=False)
        steps.append(0)
        assert tr.process(Frame(i, i / 30, depth)).status == "ok"
    still = steps[2:25]   # frame 0 anchors the reference (no fit); frame 1 may settle
    assert np.mean(still) <= 1.2, steps   # 1.83 with the 0.01 rad bound
    assert steps[25] >= 2, steps


def test_no_height_before_a_finite_tip_fit_and_none_from_a_placeless_anchor():
    """A reference whose first tip fit is not finite gives no height (not D + 0), and the
    next frame's finite fit is the place, not 1 mm from wherever an empty anchor was."""
    field, depth, u, v, z, ppm = _still_head()
    th = TipHeight(TipHeightConfig(smooth=False))
    assert th.update(depth, field, u, v, ppm, float("nan"), z) is None
    got = th.update(depth, field, u, v, ppm, 245.0, z)
    assert got is not None and abs(got[0] - 245.0) < 1e-6


def test_a_restart_within_a_track_keeps_the_tracks_offset():
    """A first tip fit 0.6 mm high of the later ones is the track's offset (within the band);
    when the region's fit fails and the reference starts again, the new reference follows
    its own average at that offset: the height does not jump at the restart."""
    field, depth, u, v, z, ppm = _still_head()
    th = TipHeight(TipHeightConfig(smooth=False))
    before = [th.update(depth, field, u, v, ppm, 245.6 if i == 0 else 245.0, z)[0]
              for i in range(40)]
    assert np.ptp(before) < 1e-6 and abs(before[-1] - 245.6) < 1e-6
    # Nothing of the region seen: the fit fails, and the new reference cannot start here.
    assert th.update(np.zeros_like(depth), field, u, v, ppm, 245.0, z) is None
    after = [th.update(depth, field, u, v, ppm, 245.0, z)[0] for _ in range(40)]
    # (The old average held the first frame's 0.6 mm / 30: the offset is 0.58, not 0.6.
    # A band started again at the restart would have read 245.0.)
    assert np.ptp(after) < 1e-6 and abs(after[0] - before[-1]) < 0.05, (before[-1], after[:3])


def test_the_jump_s_median_is_numpy_s_and_playing_a_step_does_not_import_numpy_ma(step_recording):
    """A jump since the last frame (the paper's 8.1 mm step) is judged around the residuals'
    median; np.median's first call imports numpy.ma (38 ms of a process's run), which nothing
    else in a playback needs."""
    import os
    import subprocess
    import sys

    from tracker.vision.nose import _median

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 4, 7, 50, 51, 1200):
        x = rng.normal(0.0, 2.0, n)
        assert _median(x) == float(np.median(x)), n
    code = ("import sys\nfrom tracker.cli import main\n"
            f"rc = main(['--source', {str(step_recording)!r}, '--fast', '--no-zenoh', '--quiet'])\n"
            "print(rc, 'numpy.ma' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[-2:] == ["0", "False"], proc.stdout + proc.stderr
