"""Face verification on depth frames: real faces are found, nose-sized look-alikes are not.

Frames are ray-cast with open3d from simple shapes (a ball, a fist, a shoulder, a torso cut
by the image border, a hand) and given Kinect v1 disparity quantisation and noise; the faces
come from the synthetic Kinect's scanned and parametric heads.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from tracker.calibration import Calibration
from tracker.recording import Frame, Intrinsics
from tracker.synth import HeadPose, KinectRig
from tracker.synth.meshes import rounded_box
from tracker.synth.rig import make_hand
from tracker.vision.face import FaceConfig, detect_faces, detect_nose
from tracker.vision.pipeline import HeightTracker, TrackerConfig

K = Intrinsics(580.0, 580.0, 319.5, 239.5, 640, 480)
FB = 580.0 * 75.0   # Kinect v1 focal length (px) x baseline (mm)


def kinect_depth(meshes, *, clip_mm: float | None = None, seed: int = 0) -> np.ndarray:
    """Depth (480, 640) uint16 mm of meshes (camera frame, mm) seen from the origin along +Z,
    with 1/8 px disparity steps, 0.07 px disparity noise and 0.5 % dropouts."""
    scene = o3d.t.geometry.RaycastingScene()
    for v, t in meshes:
        m = o3d.t.geometry.TriangleMesh()
        m.vertex.positions = o3d.core.Tensor(np.asarray(v, np.float32))
        m.triangle.indices = o3d.core.Tensor(np.asarray(t, np.int32))
        scene.add_triangles(m)
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(d), d], 1).astype(np.float32)
    z = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(480, 640)
    rng = np.random.default_rng(seed)
    hit = np.isfinite(z) & (z > 400)
    disp = FB / np.where(hit, z, 1e9) + rng.normal(0, 0.07, z.shape)
    zq = FB / np.maximum(np.round(disp * 8) / 8, 1e-3)
    if clip_mm is not None:
        hit &= z < clip_mm
    out = np.where(hit, np.rint(zq), 0)
    out[rng.random(z.shape) < 0.005] = 0
    return out.astype(np.uint16)


def flat(z_mm: float):
    """A table (or wall) facing the camera at depth z_mm, wider than the view."""
    return rounded_box((0, 0, z_mm + 10), (2000, 2000, 10), 0.1, 0.1)


def ball(centre, r_mm):
    return rounded_box(centre, (r_mm, r_mm, r_mm), 1.0, 1.0)


def fist(centre):
    """A fist seen from above: a rounded block with four knuckles standing out."""
    cx, cy, cz = centre
    parts = [rounded_box(centre, (45, 38, 30), 0.6, 0.8)]
    for i in range(4):
        parts.append(ball((cx - 30 + 20 * i, cy - 30, cz - 24), 11.0))
    return parts


def test_nothing_in_an_empty_or_flat_frame():
    assert detect_nose(np.zeros((480, 640), np.uint16), K, FaceConfig()) is None
    assert detect_nose(kinect_depth([flat(710)]), K, FaceConfig()) is None
    # A bare pillow on the table.
    pillow = rounded_box((0, 20, 640), (240, 150, 60), 0.35, 0.6)
    assert detect_nose(kinect_depth([flat(710), pillow]), K, FaceConfig()) is None


@pytest.mark.parametrize("what", ["ball-15", "ball-25", "fist", "shoulder", "hand"])
def test_nose_sized_look_alikes_are_rejected(what):
    """Each stands out of its ring like a nose (it is a candidate), but no face fits around it."""
    parts = [flat(710)]
    if what.startswith("ball"):
        parts.append(ball((0, 0, 600), float(what.split("-")[1])))
        parts.append(rounded_box((0, 0, 650), (150, 150, 40), 0.5, 0.5))   # on a chest
    elif what == "fist":
        parts += fist((20, 10, 560))
    elif what == "shoulder":
        # The rounded end of a shoulder, seen from above, with the upper arm beside it.
        parts.append(rounded_box((0, 0, 620), (65, 55, 70), 1.0, 1.0))
        parts.append(rounded_box((0, 100, 650), (50, 90, 45), 0.9, 0.9))
    else:
        parts += make_hand((0, 0, 600), (0, -1, 0), (0, 0, -1))
    depth = kinect_depth(parts, seed=3)
    # Candidates as weak as 6 mm, so that the face fit itself is what rejects the look-alike.
    cands = detect_faces(depth, K, FaceConfig(min_peak_mm=6.0))
    assert cands, "the look-alike should at least be a candidate (the test would not bite)"
    assert not any(c.fit.accepted for c in cands), [(c.u, c.v, c.fit) for c in cands]
    assert detect_nose(depth, K, FaceConfig()) is None


def test_a_torso_cut_by_the_image_border_is_no_face():
    """Seated, background beyond 1.1 m removed: the torso's ring reaches outside the image
    and beyond the clip. Unknown ring samples are no evidence of a nose: nothing is found."""
    torso = rounded_box((0, 260, 900), (190, 150, 120), 0.5, 0.7)   # cut by the bottom border
    depth = kinect_depth([torso], clip_mm=1100.0)
    assert depth[-1].any() and not depth[0].any()
    cands = detect_faces(depth, K, FaceConfig())
    assert all(c.v < 470 for c in cands)          # no candidate on the border itself
    assert detect_nose(depth, K, FaceConfig()) is None


@pytest.fixture(scope="module")
def seated():
    return KinectRig(scene="seated", face="scan", camera_distance_mm=850.0, clip_mm=1100.0, seed=4)


def test_seated_person_facing_the_camera_gives_the_nose_not_the_border(seated):
    depth, _, _ = seated.render(HeadPose(), colour=False)
    u, v, z = seated.nose_tip_pixel(HeadPose())
    assert depth[-1].any(), "the torso should be cut by the bottom border"
    best = detect_nose(depth, K, FaceConfig())
    assert best is not None and abs(best.u - u) < 6 and abs(best.v - v) < 6, (best, u, v)
    assert best.face_score > 0.6


@pytest.mark.parametrize("pitch", [13.0, 26.0])
def test_a_head_pitched_up_is_found_from_a_fresh_start(pitch):
    rig = KinectRig(scene="seated", face="scan", camera_distance_mm=850.0, clip_mm=1100.0,
                    head_pitch_deg=pitch, seed=5)
    depth, _, _ = rig.render(HeadPose(), colour=False)
    u, v, z = rig.nose_tip_pixel(HeadPose())
    best = detect_nose(depth, K, FaceConfig())
    assert best is not None and np.hypot(best.u - u, best.v - v) < 10 * 580 / z, (best, u, v)


@pytest.mark.parametrize("face", [dict(face="scan"), dict(face="param", nose_mm=12.0),
                                  dict(face="param", nose_mm=30.0, face_width_mm=160.0),
                                  dict(face="mannequin")])
def test_supine_faces_of_several_shapes_are_found(face):
    rig = KinectRig(camera_height_mm=750.0, seed=6, **face)
    depth, _, _ = rig.render(HeadPose(), colour=False)
    u, v, z = rig.nose_tip_pixel(HeadPose())
    best = detect_nose(depth, K, FaceConfig())
    assert best is not None and np.hypot(best.u - u, best.v - v) < 8, (best, u, v)


def test_a_small_nose_standing_less_than_8_mm_out_of_its_ring_is_found():
    """The issue's smallest nose (12 mm), seated at 860 mm, pitched -9 deg and rolled -12:
    on this frame (a fresh start of `bench_acquisition`'s scene 464) its tip stands only
    7.8 mm out of its 25 mm ring, and a candidate floor of 8 mm found no face at all."""
    rig = KinectRig(seed=464, face="param", face_width_mm=161.58, nose_mm=12.09, scene="seated",
                    camera_distance_mm=860.49, clip_mm=1089.37, head_pitch_deg=-8.54,
                    head_yaw_deg=9.72, head_roll_deg=-11.71, tilt_deg=0.80)
    depth, _, _ = rig.render(HeadPose(), colour=False)
    u, v, z = rig.nose_tip_pixel(HeadPose())
    near = [c for c in detect_faces(depth, K, FaceConfig(min_peak_mm=6.0))
            if np.hypot(c.u - u, c.v - v) < 6]
    assert near and 7.0 <= near[0].peak_mm < 8.0, [(c.u, c.v, c.peak_mm) for c in near]
    assert detect_nose(depth, K, FaceConfig(min_peak_mm=8.0)) is None
    m = HeightTracker(rig.intrinsics, Calibration(rig.table_plane, "test")).process(Frame(0, 0.0, depth))
    assert m.status == "ok" and np.hypot(m.tip_uv[0] - u, m.tip_uv[1] - v) < 10 * 580 / z, (m, u, v)


def test_a_head_repositioned_30_mm_while_lost_is_followed_again():
    """The jump check compares heights within one track only: after `lost`, a head found
    again 30 mm higher and 30 mm along the couch is followed at once."""
    rig = KinectRig(camera_height_mm=760.0, seed=7)
    tr = HeightTracker(rig.intrinsics, Calibration(rig.table_plane, "test"),
                       TrackerConfig(lost_after_s=0.2))
    t = 0.0
    for i in range(5):
        depth, _, truth = rig.render(HeadPose(), colour=False)
        m = tr.process(Frame(i, t, depth))
        t += 1 / 30
        assert m.status == "ok" and abs(m.height_mm - truth) < 1.5
    statuses = []
    for i in range(5, 20):
        statuses.append(tr.process(Frame(i, t, np.zeros_like(depth))).status)
        t += 1 / 30
    assert statuses[0] == "held" and statuses[-1] == "lost"
    moved = HeadPose(lift_mm=30.0, slide_mm=30.0)
    depth, _, truth = rig.render(moved, colour=False)
    m = tr.process(Frame(20, t, depth))
    assert m.status == "ok" and m.acquired and abs(m.height_mm - truth) < 1.5, m


def test_a_face_that_leaves_gives_held_then_lost_never_another_height():
    """The head is taken away, leaving the bare pillow and a hand on the chest: no reading
    may come from them."""
    rig = KinectRig(camera_height_mm=710.0, seed=8)
    tr = HeightTracker(rig.intrinsics, Calibration(rig.table_plane, "test"),
                       TrackerConfig(lost_after_s=0.3))
    depth, _, _ = rig.render(HeadPose(), colour=False)
    assert tr.process(Frame(0, 0.0, depth)).status == "ok"
    pillow = rounded_box((0, -40, 710 - 140), (240, 150, 60), 0.35, 0.6)
    hand = make_hand((60, 150, 600), (0, -1, 0), (0, 0, -1))
    empty = kinect_depth([flat(710), pillow] + hand, seed=9)
    out = [tr.process(Frame(i, i / 30, empty)) for i in range(1, 40)]
    assert {m.status for m in out} <= {"held", "lost"} and out[-1].status == "lost"
    assert all(m.height_mm == out[0].height_mm for m in out if m.status == "held")
