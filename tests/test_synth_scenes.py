"""Synthetic scenes that look like real ones: the scanned head, the parametric face, turned heads,
the seated view, background clipping, hair holes, hands, blanket, and every named scene kind."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.errors import InputError
from tracker.recording import RecordingReader
from tracker.synth import HeadPose, KinectRig, synthesize
from tracker.synth.meshes import make_head, make_param_head
from tracker.synth.rig import BLANKET, HAIR, HAIR_SPARSE, HAND, SKIN, TORSO, _scene_of
from tracker.synth.scan import SCAN_PATH, make_scan_head
from tracker.synth.scenes import COVERED_KINDS, FACE_KINDS, NO_FACE_KINDS, SCENES, scene_kind

from .util import run_cli


@pytest.fixture(scope="module")
def scan():
    return make_scan_head()


def edge_counts(tris: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return counts


def tip_patch_check(rig: KinectRig, depth: np.ndarray, pose: HeadPose = HeadPose(), tol_mm: float = 4.0,
                    camera_from_head: np.ndarray | None = None):
    """The truth tip projects inside the image onto valid depth at the tip's distance."""
    m = rig.camera_from_head(pose) if camera_from_head is None else camera_from_head
    tip_c = m[:3, :3] @ rig.head.nose_tip_mm + m[:3, 3]
    k = rig.intrinsics
    u, v = k.fx * tip_c[0] / tip_c[2] + k.cx, k.fy * tip_c[1] / tip_c[2] + k.cy
    iu, iv = int(round(u)), int(round(v))
    assert 2 <= iu < rig.width - 2 and 2 <= iv < rig.height - 2, (u, v)
    patch = depth[iv - 1:iv + 2, iu - 1:iu + 2]
    assert np.count_nonzero(patch) >= 3, patch
    assert abs(float(patch[patch > 0].min()) - tip_c[2]) < tol_mm, (patch, tip_c[2])
    return iu, iv


# -- the scanned head ---------------------------------------------------------------------------

def test_the_scan_ships_inside_the_package_with_its_licence():
    assert SCAN_PATH.exists() and SCAN_PATH.stat().st_size > 100_000
    text = (SCAN_PATH.parent / "LICENSE.txt").read_text()
    assert "Lee Perry-Smith" in text and "Attribution 3.0" in text


def test_the_scan_is_closed_so_no_ray_sees_into_the_skull(scan):
    # Every edge is shared by exactly two triangles: the seams are welded, the neck capped.
    assert np.all(edge_counts(scan.triangles) == 2)
    assert np.all(edge_counts(scan.body[1]) == 2)
    # Rays from every side first meet the outside of the surface (normal facing the ray).
    scene, _ = _scene_of([(scan.vertices_mm, scan.triangles)])
    rng = np.random.default_rng(0)
    d = rng.standard_normal((4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origins = -d * 600.0 + rng.uniform(-60, 60, (4000, 3))
    rays = np.concatenate([origins, d], axis=1).astype(np.float32)
    import open3d as o3d
    res = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(res["t_hit"].numpy())
    n = res["primitive_normals"].numpy()[hit]
    assert hit.sum() > 2000
    assert np.mean(np.einsum("ij,ij->i", n, d[hit]) < 0) > 0.999


def test_the_scan_is_a_real_head_size_in_the_rig_frame(scan):
    v, tip = scan.vertices_mm, scan.nose_tip_mm
    # Head breadth above the ears 150 mm; head length (glabella to back) 180-215 mm.
    above = v[(v[:, 1] > tip[1] + 40) & (v[:, 1] < tip[1] + 100)]
    assert np.ptp(above[:, 0]) == pytest.approx(150.0, abs=1.0)
    assert 180.0 < np.ptp(v[np.abs(v[:, 1] - tip[1] - 30) < 10][:, 2]) < 215.0
    # Oriented: the crown up (+y) 110-150 mm above the tip, the face along +z, the tip on the
    # midline and the most anterior point of the head.
    assert 110.0 < v[:, 1].max() - tip[1] < 150.0
    assert tip[2] == pytest.approx(v[:, 2].max()) and abs(tip[0]) < 1e-9
    chin = v[(np.abs(v[:, 0]) < 10) & (v[:, 1] < tip[1] - 60)]
    assert chin[:, 2].max() < tip[2] - 10.0  # the chin stands behind the nose tip


def test_the_scan_renders_with_its_nose_tip_where_the_truth_says(scan):
    rig = KinectRig(face="scan", camera_height_mm=750.0, seed=3)
    depth, _, truth = rig.render(HeadPose())
    assert truth == pytest.approx(245.1)
    iu, iv = tip_patch_check(rig, depth, tol_mm=3.0)
    z, labels = rig.render_ideal(HeadPose())
    # The pronasale is the face's point nearest the camera (within a pixel's depth step).
    face = (labels == SKIN)
    near = np.zeros_like(face)
    near[iv - 60:iv + 60, iu - 60:iu + 60] = True
    vv, uu = np.nonzero(face & near)
    i = np.argmin(z[vv, uu])
    assert abs(uu[i] - iu) <= 2 and abs(vv[i] - iv) <= 2
    # The nose stands out: the cheeks 35 mm to each side are 15-40 mm farther.
    px = int(round(35.0 * rig.intrinsics.fx / z[iv, iu]))
    for du in (-px, px):
        assert 15.0 < z[iv, iu + du] - z[iv, iu] < 40.0


def test_the_scan_has_patchy_hair_not_a_clean_cap(scan):
    assert scan.hair.any() and scan.hair_sparse.any()
    rig = KinectRig(face="scan", scene="seated", camera_distance_mm=850.0, seed=4)
    depth, _, _ = rig.render(HeadPose())
    _, labels = rig.render_ideal(HeadPose())
    dark, sparse = labels == HAIR, labels == HAIR_SPARSE
    assert dark.sum() > 200 and sparse.sum() > 200
    assert not depth[dark].any()
    read = np.count_nonzero(depth[sparse]) / sparse.sum()
    assert 0.2 < read < 0.7  # some readings, many holes
    # Holes come in patches: the hair region has both dark and sparse parts in it.
    rows = np.nonzero(dark.any(axis=1) & sparse.any(axis=1))[0]
    assert len(rows) > 5


# -- the parametric face ----------------------------------------------------------------------------

@pytest.mark.parametrize("nose_mm", [12.0, 18.0, 30.0])
def test_param_nose_protrusion_is_as_asked(nose_mm):
    head = make_param_head(nose_mm=nose_mm, face_width_mm=140.0)
    flat = make_head((74.0 * 140 / 148, 102.0 * (1 + 0.5 * (140 / 148 - 1)), 97.0 * (1 + 0.5 * (140 / 148 - 1))),
                     nose_scale=0.0, width_scale=140 / 148, hair=False)
    # Same grid, same vertex: how far the tip stands out of the face without its nose.
    i = int(np.argmin(np.linalg.norm(head.vertices_mm - head.nose_tip_mm, axis=1)))
    protrusion = head.nose_tip_mm[2] - flat.vertices_mm[i, 2]
    assert protrusion == pytest.approx(nose_mm, abs=0.6)


def test_param_face_width_and_bounds():
    narrow, wide = make_param_head(face_width_mm=125.0), make_param_head(face_width_mm=165.0)

    def breadth(h):
        v = h.vertices_mm
        return np.ptp(v[(np.abs(v[:, 1]) < 4) & (v[:, 2] > 35.0)][:, 0])  # across the cheeks

    assert breadth(wide) / breadth(narrow) == pytest.approx(165.0 / 125.0, rel=0.03)
    for bad in ({"nose_mm": 11.0}, {"nose_mm": 31.0}, {"face_width_mm": 100.0}):
        with pytest.raises(InputError):
            make_param_head(**bad)


@pytest.mark.parametrize("turn", [{"head_pitch_deg": 30.0}, {"head_yaw_deg": -30.0},
                                  {"head_roll_deg": 30.0},
                                  {"head_pitch_deg": -20.0, "head_yaw_deg": 25.0, "head_roll_deg": -10.0}])
def test_a_turned_head_keeps_its_truth(turn):
    rig = KinectRig(face="param", nose_mm=20.0, width=320, height=240, seed=5, **turn)
    straight = KinectRig(face="param", nose_mm=20.0, width=320, height=240, seed=5)
    depth, _, truth = rig.render(HeadPose())
    tip_patch_check(rig, depth, tol_mm=5.0)
    rel = rig.camera_from_head(HeadPose()) @ np.linalg.inv(straight.camera_from_head(HeadPose()))
    angle = np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1)))
    want = np.degrees(np.arccos(np.clip((np.trace(rig._head_rest_r) - 1) / 2, -1, 1)))
    assert angle == pytest.approx(want, abs=1e-6) and angle > 9.9
    # Pitch up lifts the chin: the tip moves toward the crown (+y world, up the image).
    if set(turn) == {"head_pitch_deg"}:
        assert rig.nose_tip_pixel(HeadPose())[1] < straight.nose_tip_pixel(HeadPose())[1] - 5
    if set(turn) == {"head_yaw_deg"}:  # yaw < 0 turns the face toward image left
        assert rig.nose_tip_pixel(HeadPose())[0] < straight.nose_tip_pixel(HeadPose())[0] - 5


def test_bad_face_and_scene_options_are_input_errors():
    for bad in ({"face": "alien"}, {"scene": "standing"}, {"head_pitch_deg": 31.0},
                {"clip_mm": 100.0}, {"face": "mannequin", "nose_mm": 20.0},
                {"scene": "seated", "blanket": True}, {"camera_distance_mm": 100.0}):
        with pytest.raises(InputError):
            KinectRig(width=64, height=48, **bad)


# -- the seated view --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def seated():
    return KinectRig(face="scan", scene="seated", camera_distance_mm=850.0, clip_mm=1100.0,
                     width=320, height=240, seed=6)


def test_seated_reference_plane_is_behind_the_head_facing_the_camera(seated):
    m = seated.camera_from_head(HeadPose())
    pts_c = seated.head.vertices_mm @ m[:3, :3].T + m[:3, 3]
    heights = pts_c @ seated.table_plane[:3] + seated.table_plane[3]
    assert heights.min() == pytest.approx(0.0, abs=1e-6)  # it touches the back of the skull
    tip_c = m[:3, :3] @ seated.head.nose_tip_mm + m[:3, 3]
    assert tip_c[2] == pytest.approx(850.0)  # the camera 850 mm from the nose tip
    _, _, truth = seated.render(HeadPose())
    assert truth == pytest.approx(seated.table_plane[:3] @ tip_c + seated.table_plane[3])
    assert 190.0 < truth < 240.0  # a head's depth from the back of the skull to the nose tip
    # Lifting toward the camera raises the height by as much.
    assert seated.truth_height_mm(HeadPose(lift_mm=5.0)) == pytest.approx(truth + 5.0)


def test_seated_background_is_clipped_and_the_border_cuts_the_torso(seated):
    depth, _, _ = seated.render(HeadPose())
    z, labels = seated.render_ideal(HeadPose())
    far = np.isfinite(z) & (z > 1100.0)
    assert far.sum() > 0.3 * z.size  # the room behind is there ...
    assert not depth[far].any() and depth.max() <= 1100  # ... and removed to 0
    unclipped = KinectRig(face="scan", scene="seated", camera_distance_mm=850.0, width=320,
                          height=240, seed=6)
    d2, _, _ = unclipped.render(HeadPose())
    assert np.count_nonzero(d2 > 1100) > 0.2 * d2.size  # without --clip-mm it would show
    bottom = labels[-1]
    assert np.count_nonzero(bottom == TORSO) > 0.25 * seated.width  # torso runs out of the image
    assert np.count_nonzero(depth[-1][bottom == TORSO]) > 0.2 * seated.width
    tip_patch_check(seated, depth)


def test_seated_hand_near_the_face():
    rig = KinectRig(face="scan", scene="seated", camera_distance_mm=800.0, clip_mm=1100.0,
                    hand_near_face=True, width=320, height=240, seed=7)
    depth, _, _ = rig.render(HeadPose())
    _, labels = rig.render_ideal(HeadPose())
    u, v, z_tip = rig.nose_tip_pixel(HeadPose())
    hv, hu = np.nonzero((labels == HAND) & (depth > 0))
    assert len(hv) > 300
    dist_mm = np.hypot(hu - u, hv - v).min() * z_tip / rig.intrinsics.fx
    assert dist_mm < 100.0  # beside the face, not across the room
    tip_patch_check(rig, depth)  # and the nose is not covered


def test_supine_blanket_to_the_chin_and_hand_at_the_cheek():
    rig = KinectRig(face="scan", blanket=True, hand_near_face=True, width=320, height=240, seed=8)
    depth, _, _ = rig.render(HeadPose())
    _, labels = rig.render_ideal(HeadPose())
    blanket = labels == BLANKET
    assert blanket.sum() > 0.15 * blanket.size and np.count_nonzero(depth[blanket]) > 0.1 * blanket.size
    skin_rows = np.nonzero((labels == SKIN).any(axis=1))[0]
    blanket_top = np.nonzero(blanket.any(axis=1))[0].min()
    assert blanket_top - skin_rows.max() < 3  # the blanket meets the face at the chin
    u, v, z_tip = rig.nose_tip_pixel(HeadPose())
    hv, hu = np.nonzero(labels == HAND)
    assert len(hv) > 200 and np.hypot(hu - u, hv - v).min() * z_tip / rig.intrinsics.fx < 90.0
    tip_patch_check(rig, depth)


# -- the registry of scene kinds ---------------------------------------------------------------------

def test_the_registry_covers_the_scene_kinds_asked_for():
    kinds = SCENES.values()
    supine = [k for k in kinds if k.get("scene", "supine") == "supine"]
    # Camera 600-1000 mm: from the nose (600 above the table would put the nose inside the
    # Kinect's 400 mm dead zone), and above the table.
    assert min(k.get("camera_distance_mm", 1e9) for k in supine) <= 600.0
    assert max(k.get("camera_height_mm", 710.0) for k in supine) >= 1000.0
    assert min(k.get("camera_height_mm", 710.0) for k in supine) <= 660.0
    assert max(k.get("tilt_deg", 0.0) for k in kinds) == 5.0
    for motion in ("flexion", "slide", "six"):
        assert any(k.get("motion") == motion for k in kinds), motion
    assert any(k.get("pillow") is False for k in kinds)
    assert any(k.get("distractor") for k in kinds) and any(k.get("calib") == "none" for k in kinds)
    assert {k.get("face", "mannequin") for k in kinds} == {"mannequin", "scan", "param", "none"}
    noses = [k["nose_mm"] for k in kinds if "nose_mm" in k]
    assert min(noses) == 12.0 and max(noses) == 30.0
    assert len({k.get("face_width_mm") for k in kinds if k.get("face") == "param"}) >= 3
    assert max(abs(k.get(a, 0.0)) for k in kinds for a in ("head_pitch_deg", "head_yaw_deg")) == 30.0
    seated_d = [k["camera_distance_mm"] for k in kinds if k.get("scene") == "seated"]
    assert min(seated_d) == 800.0 and max(seated_d) >= 880.0
    assert all(k.get("clip_mm") for k in kinds if k.get("scene") == "seated")
    assert any(k.get("hand_near_face") and k.get("scene") == "seated" for k in kinds)
    assert any(k.get("blanket") for k in kinds)
    with pytest.raises(InputError):
        scene_kind("moon")


@pytest.mark.parametrize("name", FACE_KINDS)
def test_every_scene_kind_renders_with_its_truth(tmp_path, name):
    opts = scene_kind(name)
    motion = opts.pop("motion", "still")
    out = tmp_path / f"{name}.npz"
    synthesize(out, 0.1, motion, width=320, height=240, rgb=False, drop_rate=0.0, zero_rate=0.0,
               seed=1, kind=name, **opts)
    rig = KinectRig(width=320, height=240, seed=1,
                    **{k: v for k, v in opts.items() if k != "calib"})
    with RecordingReader(out) as rec:
        hd = rec.header
        assert hd.meta["kind"] == name and hd.n_frames == 3
        assert (hd.table_plane is None) == (opts.get("calib") == "none")
        for f in rec.frames():
            m = f.truth_camera_from_head
            tip_c = m[:3, :3] @ rig.head.nose_tip_mm + m[:3, 3]
            plane = rig.table_plane
            assert plane[:3] @ tip_c + plane[3] == pytest.approx(f.truth_height_mm, abs=1e-9)
            tip_patch_check(rig, f.depth_mm, tol_mm=5.0, camera_from_head=m)
            if opts.get("clip_mm"):
                assert f.depth_mm.max() <= opts["clip_mm"]
            # Kinect v1 artefacts stay: blank right columns, 1/8 px disparity steps.
            assert not f.depth_mm[:, -4:].any()
            vals = np.unique(f.depth_mm[f.depth_mm > 0]).astype(float)
            levels = 580.0 * 75.0 * 8.0 / vals
            assert np.all(np.abs(levels - np.round(levels)) * vals ** 2 / (580.0 * 75.0 * 8.0) < 0.51)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("args", [
    ["--kind", "seated", "--hand-near-face"],
    ["--kind", "scan-blanket-hand", "--camera-height-mm", "800"],
    ["--face", "param", "--nose-mm", "26", "--face-width-mm", "135", "--head-pitch-deg", "-15",
     "--head-yaw-deg", "20", "--head-roll-deg", "5", "--motion", "six"],
    ["--scene", "seated", "--face", "mannequin", "--camera-distance-mm", "820", "--clip-mm", "1050"],
])
def test_cli_makes_the_scene_kinds(tmp_path, args):
    res = run_cli("synth", "--out", "k.npz", "--seconds", "0.1", "--size", "160x120", "--no-rgb",
                  "--quiet", *args, cwd=tmp_path, timeout=150)
    assert res.returncode == 0, res.stderr
    with RecordingReader(tmp_path / "k.npz") as rec:
        meta = rec.header.meta
        frames = list(rec.frames())
    assert frames and all(f.truth_camera_from_head is not None for f in frames)
    opts = dict(zip(args[::2], args[1::2]))
    if "--kind" in opts:
        assert meta["kind"] == opts["--kind"]
        want = scene_kind(opts["--kind"])
        assert meta["face"] == want.get("face", "mannequin") and meta["scene"] == want.get("scene", "supine")
    if "--face" in opts:
        assert meta["face"] == opts["--face"]
    if "--clip-mm" in opts:
        assert max(f.depth_mm.max() for f in frames) <= float(opts["--clip-mm"])
    if "--hand-near-face" in args:
        assert meta["rig_options"]["hand_near_face"] is True
    if "--camera-height-mm" in opts:
        assert meta["camera_height_mm"] == 800.0


@pytest.mark.parametrize("args, word", [
    (["--face", "param", "--nose-mm", "40"], "nose"),
    (["--face", "scan", "--nose-mm", "20"], "param"),
    (["--head-yaw-deg", "45"], "yaw"),
    (["--kind", "moon"], "kind"),
    (["--scene", "seated", "--blanket"], "blanket"),
    (["--clip-mm", "nan"], "clip"),
])
def test_cli_refuses_bad_scene_options(tmp_path, args, word):
    res = run_cli("synth", "--out", "x.npz", "--seconds", "0.1", "--size", "64x48", *args,
                  cwd=tmp_path, timeout=100)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and word in lines[-1] and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_cli_makes_every_scene_kind(tmp_path):
    for name in SCENES:
        res = run_cli("synth", "--kind", name, "--out", f"{name}.npz", "--seconds", "0.1",
                      "--size", "64x48", "--no-rgb", "--quiet", cwd=tmp_path, timeout=120)
        assert res.returncode == 0, (name, res.stderr)
        with RecordingReader(tmp_path / f"{name}.npz") as rec:
            assert rec.header.meta["kind"] == name
            assert (rec.header.truth_camera_from_head is None) == (name in NO_FACE_KINDS)


def test_the_kind_helper_writes_a_kind(tmp_path):
    from .util import write_kind_recording

    path = write_kind_recording(tmp_path / "k.npz", "seated", 0.1, width=64, height=48, rgb=False,
                                motion="six")
    with RecordingReader(path) as rec:
        assert rec.header.meta["kind"] == "seated" and rec.header.meta["motion"] == "six"
        assert rec.header.meta["scene"] == "seated" and not rec.header.has_rgb


@pytest.mark.parametrize("name", NO_FACE_KINDS)
def test_the_no_face_kinds_have_no_face_and_no_truth(tmp_path, name):
    opts = scene_kind(name)
    out = tmp_path / f"{name}.npz"
    synthesize(out, 0.1, opts.pop("motion"), width=160, height=120, rgb=False, drop_rate=0.0,
               zero_rate=0.0, kind=name, **opts)
    with RecordingReader(out) as rec:
        assert rec.header.truth_height_mm is None and rec.header.truth_camera_from_head is None
        frames = list(rec.frames())
    assert all(f.depth_mm.any() for f in frames)
    rig = KinectRig(width=160, height=120, **opts)
    _, labels = rig.render_ideal(HeadPose())
    assert not np.any((labels == SKIN) | (labels == HAIR) | (labels == HAIR_SPARSE))
    if opts.get("ball_mm") or opts.get("fist") or opts.get("hand_near_face"):
        assert np.count_nonzero(labels == HAND) > 20


def test_the_ball_is_the_size_of_a_nose_and_stands_out_of_the_pillow():
    rig = KinectRig(face="none", ball_mm=35.0, seed=2)
    z, labels = rig.render_ideal(HeadPose())
    ball = labels == HAND
    heights = rig.camera_height_mm - z  # untilted: height above the table
    pillow_top = np.median(heights[labels == 3])  # PILLOW
    assert heights[ball].max() - pillow_top == pytest.approx(35.0, abs=4.0)
    v, u = np.nonzero(ball)
    width_mm = np.ptp(u) * z[ball].mean() / rig.intrinsics.fx
    assert width_mm == pytest.approx(35.0, abs=5.0)


@pytest.mark.timeout(120)
def test_cli_makes_a_scene_without_a_face(tmp_path):
    res = run_cli("synth", "--out", "n.npz", "--seconds", "0.1", "--size", "160x120", "--no-rgb",
                  "--quiet", "--face", "none", "--ball-mm", "35", "--fist", "--no-body",
                  "--motion", "still", cwd=tmp_path, timeout=100)
    assert res.returncode == 0, res.stderr
    with RecordingReader(tmp_path / "n.npz") as rec:
        hd = rec.header
        assert hd.truth_height_mm is None and hd.truth_camera_from_head is None
        assert hd.meta["face"] == "none" and hd.meta["rig_options"]["body"] is False
        assert hd.meta["rig_options"]["ball_mm"] == 35.0 and hd.meta["rig_options"]["fist"] is True


@pytest.mark.parametrize("name", COVERED_KINDS)
def test_a_hand_over_the_face_covers_the_nose_and_keeps_the_truth(tmp_path, name):
    opts = scene_kind(name)
    out = tmp_path / f"{name}.npz"
    synthesize(out, 0.1, opts.pop("motion"), width=320, height=240, rgb=False, drop_rate=0.0,
               zero_rate=0.0, kind=name, **opts)
    rig = KinectRig(width=320, height=240, **opts)
    with RecordingReader(out) as rec:
        assert np.all(np.isfinite(rec.header.truth_height_mm))
        assert rec.header.truth_camera_from_head is not None
        depth = next(rec.frames()).depth_mm
    z, labels = rig.render_ideal(HeadPose())
    u, v, z_tip = rig.nose_tip_pixel(HeadPose())
    iu, iv = int(round(u)), int(round(v))
    assert np.all(labels[iv - 3:iv + 4, iu - 3:iu + 4] == HAND)
    patch = depth[iv - 1:iv + 2, iu - 1:iu + 2]
    assert np.median(patch[patch > 0]) < z_tip - 25.0  # the camera sees the hand, not the nose
