"""Build `face_templates.npz`: depth behind the nose tip of real and parametric faces, posed.

    python -m tracker.vision.make_templates [--scan PATH.glb]

Faces: the photo-scanned head "Infinite, 3D Head Scan" by Lee Perry-Smith (CC BY 3.0,
www.triplegangers.com), scaled to a 150 mm head breadth, the synthetic mannequin's face and
the synthetic Kinect's anthropometric parametric face (middle-sized). Each is posed at pitch and yaw of -30 to +30 deg in 15 deg steps about its nose tip and ray-cast
orthographically toward the camera on a 4 mm grid around its nearest point.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .template import TEMPLATE_FILE

SCAN = Path("/work/shared/assets/lee-perry-smith-head/LeePerrySmith.glb")
SPACING_MM = 4.0
X_RANGE_MM = (-64.0, 64.0)
Y_RANGE_MM = (-76.0, 52.0)        # chin below the tip to the brows above it
ANGLES_DEG = (-30.0, -15.0, 0.0, 15.0, 30.0)


def scan_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The scan's vertices (V, 3) mm (x left-right, y crown, z anterior) and triangles."""
    import open3d as o3d
    m = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(m.vertices, dtype=np.float64)
    # The scan holds the shoulders too: the head's breadth is the widest cross-section of the
    # cranium, 30-65 % of the way from the nose tip up to the crown (as tracker.synth does).
    tip = v[np.argmax(v[:, 2])]
    crown = v[:, 1].max()
    edges = np.linspace(tip[1] + 0.30 * (crown - tip[1]), tip[1] + 0.65 * (crown - tip[1]), 21)
    widths = [np.ptp(v[(v[:, 1] >= a) & (v[:, 1] < b), 0]) for a, b in zip(edges[:-1], edges[1:])]
    v = (v - tip) * (150.0 / max(widths))
    return v, np.asarray(m.triangles, dtype=np.int32)


def mannequin_mesh() -> tuple[np.ndarray, np.ndarray]:
    from ..synth.meshes import make_head
    h = make_head(hair=False)
    return h.vertices_mm, h.triangles


def _rot(pitch_deg: float, yaw_deg: float) -> np.ndarray:
    p, y = np.radians(pitch_deg), np.radians(yaw_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    return ry @ rx


def render(verts: np.ndarray, tris: np.ndarray, pitch_deg: float, yaw_deg: float,
           xy_mm: np.ndarray) -> np.ndarray:
    """Depth (N,) mm behind the posed face's nearest nose point at grid offsets xy_mm."""
    import open3d as o3d
    tip = verts[np.argmax(verts[:, 2])]
    v = (verts - tip) @ _rot(pitch_deg, yaw_deg).T
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(tris.astype(np.int32))
    scene.add_triangles(mesh)

    def cast(xy):
        rays = np.zeros((len(xy), 6), np.float32)
        rays[:, :2] = xy
        rays[:, 2] = 500.0
        rays[:, 5] = -1.0
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return np.where(np.isfinite(t), 500.0 - t, np.nan)   # surface z (toward the camera)

    # The candidate a detector finds is the face's nearest point near the nose, not the
    # anatomical tip: centre the grid there.
    g = np.mgrid[-15:15.5:0.5, -15:15.5:0.5].reshape(2, -1).T
    zg = cast(g)
    i = int(np.nanargmax(zg))
    origin, z0 = g[i], zg[i]
    return (z0 - cast(xy_mm + origin)).astype(np.float32)


def param_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The synthetic Kinect's anthropometric parametric face, middle-sized (18 mm nose, 145 mm)."""
    from ..synth.rig import make_face
    h = make_face("param", hair=False, nose_mm=18.0, face_width_mm=145.0)
    return h.vertices_mm, h.triangles


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", type=Path, default=SCAN)
    ap.add_argument("--out", type=Path, default=TEMPLATE_FILE)
    a = ap.parse_args()
    xs = np.arange(X_RANGE_MM[0], X_RANGE_MM[1] + 1e-6, SPACING_MM)
    ys = np.arange(Y_RANGE_MM[0], Y_RANGE_MM[1] + 1e-6, SPACING_MM)
    xy = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    faces = {"scan": scan_mesh(a.scan), "mannequin": mannequin_mesh(), "param": param_mesh()}
    depth, names = [], []
    for name, (v, t) in faces.items():
        for p in ANGLES_DEG:
            for y in ANGLES_DEG:
                depth.append(render(v, t, p, y, xy))
                names.append(f"{name} pitch {p:+.0f} yaw {y:+.0f}")
    np.savez_compressed(a.out, depth_mm=np.array(depth, np.float16), xy_mm=xy.astype(np.float32),
                        names=np.array(names), spacing_mm=SPACING_MM)
    print(f"{a.out}: {len(names)} templates of {len(xy)} samples")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
