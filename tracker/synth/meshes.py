"""Procedural meshes for the synthetic scene: a mannequin head with a face, and rounded boxes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


def _grid_sphere(n_alpha: int, n_beta: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (V, 3) and triangles (T, 3) of a UV sphere whose poles lie on +-X.

    Poles on the ear axis keep the face, which looks along +Z, far from the crowded poles.
    """
    alpha = np.linspace(0.0, np.pi, n_alpha)
    beta = np.linspace(0.0, 2.0 * np.pi, n_beta, endpoint=False)
    a, b = np.meshgrid(alpha, beta, indexing="ij")
    dirs = np.stack([np.cos(a), np.sin(a) * np.cos(b), np.sin(a) * np.sin(b)], axis=-1)
    dirs = dirs.reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_alpha - 1), np.arange(n_beta), indexing="ij")
    i, j = i.ravel(), j.ravel()
    j1 = (j + 1) % n_beta
    v00, v01 = i * n_beta + j, i * n_beta + j1
    v10, v11 = (i + 1) * n_beta + j, (i + 1) * n_beta + j1
    # Winding chosen so that normals point outward (checked in tests through the ray normals).
    tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return dirs, tris.astype(np.int32)


def _signed_pow(x: np.ndarray, e: float) -> np.ndarray:
    return np.sign(x) * np.abs(x) ** e


def rounded_box(center_mm, semi_axes_mm, exponent: float = 0.5, exponent_z: float | None = None,
                n_alpha: int = 48, n_beta: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """A superellipsoid: vertices (V, 3) mm and triangles (T, 3).

    `exponent` < 1 makes the X-Y outline boxy (1 = ellipsoid); `exponent_z` shapes the
    vertical profile (default: the same).
    """
    dirs, tris = _grid_sphere(n_alpha, n_beta)
    ez = exponent if exponent_z is None else exponent_z
    # Superellipsoid from the sphere direction: signed powers of the direction cosines.
    v = np.stack([_signed_pow(dirs[:, 0], exponent), _signed_pow(dirs[:, 1], exponent),
                  _signed_pow(dirs[:, 2], ez)], axis=1)
    v = v * np.asarray(semi_axes_mm, dtype=np.float64) + np.asarray(center_mm, dtype=np.float64)
    return v, tris


def _gauss(x, y, x0, y0, sx, sy, amp):
    return amp * np.exp(-0.5 * (((x - x0) / sx) ** 2 + ((y - y0) / sy) ** 2))


def nose_relief_mm(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The nose part of the face relief along +Z, mm: dorsum, rounded tip and alae (~22 mm high)."""
    d = np.zeros_like(x)
    # Nose dorsum from the bridge (y = 28) to the tip (y = -12), rising toward the tip.
    y_bridge, y_tip = 28.0, -12.0
    yc = np.clip(y, y_tip, y_bridge)
    frac = (y_bridge - yc) / (y_bridge - y_tip)
    h = 3.0 + 15.0 * frac ** 1.3
    sx = 5.5 + 3.5 * frac
    fall = np.where(y < y_tip, np.exp(-0.5 * ((y - y_tip) / 4.5) ** 2), 1.0)
    fall = fall * np.where(y > y_bridge, np.exp(-0.5 * ((y - y_bridge) / 6.0) ** 2), 1.0)
    d += h * np.exp(-0.5 * (x / sx) ** 2) * fall
    d += _gauss(x, y, 0.0, -10.0, 6.5, 5.5, 4.0)              # rounded tip
    for s in (-1.0, 1.0):
        d += _gauss(x, y, s * 13.0, -15.0, 5.5, 5.0, 6.0)      # alae (nostril wings)
    return d


def face_relief_mm(x: np.ndarray, y: np.ndarray, nose_scale: float = 1.0,
                   width_scale: float = 1.0) -> np.ndarray:
    """Relief added along +Z (anterior) to the skull's front, mm, at head-frame (x, y) mm.

    Head frame: x lateral, y toward the crown, z anterior (the face looks along +z).
    Features: nose ridge and tip, alae, brows, eye sockets, cheekbones, lips, chin.
    `nose_scale` scales the nose's height; `width_scale` spreads the other features sideways.
    """
    d = nose_scale * nose_relief_mm(x, y)
    xs = x / width_scale
    for s in (-1.0, 1.0):
        d += _gauss(xs, y, s * 28.0, 38.0, 15.0, 5.5, 5.0)      # brow ridges
        d += _gauss(xs, y, s * 31.0, 21.0, 12.0, 8.0, -11.0)    # eye sockets
        d += _gauss(xs, y, s * 31.0, 20.0, 7.0, 5.0, 5.0)       # closed eyelids over the eyeball
        d += _gauss(xs, y, s * 43.0, 5.0, 12.0, 10.0, 4.0)      # cheekbones
    d += _gauss(xs, y, 0.0, 33.0, 10.0, 7.0, 2.5)               # glabella
    d += _gauss(xs, y, 0.0, -58.0, 32.0, 22.0, 7.0)             # jaw / lower face forward
    d += _gauss(xs, y, 0.0, -31.0, 14.0, 5.0, 4.0)              # upper lip
    d += _gauss(xs, y, 0.0, -40.0, 17.0, 1.6, -2.5)             # mouth line
    d += _gauss(xs, y, 0.0, -46.0, 13.0, 4.0, 3.5)              # lower lip
    d += _gauss(xs, y, 0.0, -56.0, 14.0, 3.5, -3.0)             # mentolabial fold
    d += _gauss(xs, y, 0.0, -70.0, 17.0, 8.0, 6.0)              # chin
    return d


MANNEQUIN_NOSE_MM = 22.0    # the mannequin's nose relief at its tip, about
MANNEQUIN_BREADTH_MM = 148.0


@dataclass
class HeadMesh:
    """The mannequin head in its own frame (mm): x lateral, y toward the crown, z anterior.

    `hair` (T,) bool marks triangles that return no depth, `hair_sparse` (T,) those that
    return depth with many dropouts. `nose_tip_mm` (3,) is the
    anatomical nose-tip point (a vertex of the mesh), `neck_axis_mm` (3,) a point on the
    lateral flexion axis.
    """

    vertices_mm: np.ndarray
    triangles: np.ndarray
    hair: np.ndarray
    nose_tip_mm: np.ndarray
    neck_axis_mm: np.ndarray
    bounds_mm: np.ndarray  # (2, 3) min and max corners
    # (T,) bool: sparse hair, which returns depth with many dropouts (None: none).
    hair_sparse: np.ndarray | None = None
    # The rest of the body under the head (vertices (V, 3) mm, triangles), same frame, or None.
    body: tuple[np.ndarray, np.ndarray] | None = None
    name: str = "mannequin"


def make_head(semi_axes_mm=(74.0, 102.0, 97.0), n_alpha: int = 221, n_beta: int = 400,
              hair: bool = True, nose_scale: float = 1.0, width_scale: float = 1.0,
              patchy_hair: bool = False, seed: int = 0, name: str = "mannequin") -> HeadMesh:
    """Build the head mesh: an ellipsoidal skull, a narrower jaw, and the face relief in front.

    `patchy_hair` makes real-looking hair (a ragged hairline, patches that return depth with
    dropouts) instead of a clean cap that returns nothing.
    """
    dirs, tris = _grid_sphere(n_alpha, n_beta)
    ax, ay, az = semi_axes_mm
    v = dirs * np.array([ax, ay, az])
    x, y, z = v[:, 0].copy(), v[:, 1].copy(), v[:, 2].copy()
    # A face is flatter than an ellipsoid: the front follows a superellipse (exponent 2.6),
    # which keeps the cheeks 25-30 mm behind the nose tip rather than 35.
    rho = np.sqrt(np.clip(dirs[:, 0] ** 2 + dirs[:, 1] ** 2, 0.0, 1.0))
    z = np.where(z > 0, az * (1.0 - rho ** 2.6) ** (1.0 / 2.6), z * 0.95)
    # The jaw narrows toward the chin.
    x *= 1.0 - 0.28 * _smoothstep(-25.0, -100.0, y)
    # Ears: 60 mm tall, standing ~16 mm off the sides of the skull, a little behind the middle.
    side = _smoothstep(0.55, 0.85, np.abs(dirs[:, 0]))
    x += np.sign(x) * side * 16.0 * np.exp(-0.5 * (((y - 8.0) / 17.0) ** 2 + ((z + 8.0) / 13.0) ** 2))
    # Relief only on the front, faded out toward the sides so the silhouette stays smooth.
    front = _smoothstep(0.25, 0.65, dirs[:, 2])
    z = z + front * face_relief_mm(x, y, nose_scale, width_scale)
    verts = np.stack([x, y, z], axis=1)

    nose = (np.abs(x) < 12) & (y > -25) & (y < 5) & (dirs[:, 2] > 0.5)
    idx = np.flatnonzero(nose)[np.argmax(z[nose])]
    tip = verts[idx].copy()
    # Hair: the crown and, above the ears, the sides and back; the face keeps its skin.
    n = dirs
    sparse = None
    if not hair:
        hair_t = np.zeros(len(tris), dtype=bool)
    elif patchy_hair:
        hair_t, sparse = hair_labels(verts, tris, np.zeros(3), tip, seed=seed)
    else:
        hair_v = (n[:, 1] > 0.62) | ((n[:, 1] > 0.12) & (n[:, 2] < 0.30))
        hair_t = hair_v[tris].all(axis=1)
    neck = np.array([0.0, -55.0, -45.0])
    return HeadMesh(verts, tris, hair_t, tip, neck, np.stack([verts.min(0), verts.max(0)]),
                    hair_sparse=sparse, name=name)


def make_param_head(nose_mm: float = MANNEQUIN_NOSE_MM, face_width_mm: float = MANNEQUIN_BREADTH_MM,
                    hair: bool = True, seed: int = 0) -> HeadMesh:
    """An anthropometric parametric head: nose protrusion `nose_mm` (12-30 mm: how far the tip
    stands out of the face without its nose), face width `face_width_mm` (120-170 mm: the
    head's breadth at the cheekbones, ears excluded; the head's length and height scale with
    it), patchy real-looking hair."""
    if not 12.0 <= nose_mm <= 30.0:
        raise InputError(f"nose protrusion {nose_mm} mm is outside 12-30 mm")
    if not 120.0 <= face_width_mm <= 170.0:
        raise InputError(f"face width {face_width_mm} mm is outside 120-170 mm")
    k = face_width_mm / MANNEQUIN_BREADTH_MM
    # Head length and height vary about half as much as breadth across adults.
    ky = 1.0 + 0.5 * (k - 1.0)
    y = np.linspace(-25.0, 5.0, 301)
    scale = nose_mm / float(nose_relief_mm(np.zeros_like(y), y).max())
    return make_head((74.0 * k, 102.0 * ky, 97.0 * ky), hair=hair, nose_scale=scale,
                     width_scale=k, patchy_hair=True, seed=seed, name="param")


def _smooth_field(p: np.ndarray, seed: int, scale_mm: float = 22.0, n: int = 24) -> np.ndarray:
    """A smooth random field (V,) of about unit variance over points p (V, 3) mm: a sum of
    `n` plane waves of wavelength ~2 pi `scale_mm` in random directions."""
    rng = np.random.default_rng(seed)
    k = rng.standard_normal((n, 3))
    k /= np.linalg.norm(k, axis=1, keepdims=True) * scale_mm * rng.uniform(0.7, 1.4, (n, 1))
    phase = rng.uniform(0, 2 * np.pi, n)
    return np.sqrt(2.0 / n) * np.cos(p @ k.T + phase).sum(axis=1)


def hair_labels(verts: np.ndarray, tris: np.ndarray, origin: np.ndarray, tip: np.ndarray,
                seed: int = 0, dark_share: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """Which triangles are hair: (dark (T,), sparse (T,)) bool.

    Dark hair returns no depth; sparse hair returns depth with many dropouts. Hair covers the
    crown, the sides above the ears and the back down to the nape, with a ragged hairline, and
    is patchy (patches ~20-40 mm), as a Kinect sees real hair. Head frame: x lateral, y toward
    the crown, z anterior; `origin` is the head's centre, `tip` the nose tip.
    """
    d = verts - origin
    n = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    ragged = 0.08 * _smooth_field(verts, seed + 1, scale_mm=9.0)
    above_brow = verts[:, 1] - tip[1]  # mm above the nose tip
    front_line = 100.0 + 10.0 * _smooth_field(verts, seed + 2, scale_mm=12.0)
    front = n[:, 2] > 0.45
    hair_v = np.where(front, above_brow > front_line,
                      ((n[:, 1] + ragged > 0.15) | ((n[:, 2] + ragged < -0.25) & (n[:, 1] > -0.45)))
                      & ~((np.abs(n[:, 0]) > 0.75) & (n[:, 1] < 0.35)))  # ears keep their skin
    hair_t = hair_v[tris].sum(axis=1) >= 2
    patch = _smooth_field(verts, seed + 3)[tris].mean(axis=1)
    cut = np.quantile(patch[hair_t], dark_share) if hair_t.any() else 0.0
    dark = hair_t & (patch <= cut)
    return dark, hair_t & ~dark


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)
