"""Procedural built-in assets, made from code (no downloads): a creature, a textured plane, a cube and
a sphere. `assets/make_assets.py` writes them to files; the functions here build them in memory.

The creature stands in for the seed's dinosaur: a smooth union of ellipsoids, meshed with marching
cubes (`skimage.measure.marching_cubes`), with uvs projected from the side and a procedural skin
texture. It faces +x, stands on y = -0.91 and is about 3 long. The plane is the seed's two-triangle
textured square, the astronaut image that ships with scikit-image on it.
"""

import functools

import jax.numpy as jnp
import numpy as np
import trimesh
from skimage import data, measure, transform

from ._mesh import Mesh

# (centre, radii, rotation about z in radians) of the creature's ellipsoids, x forward, y up.
_PARTS = (
    ((0.0, 0.0, 0.0), (0.72, 0.42, 0.36), 0.0),  # body
    ((0.55, 0.28, 0.0), (0.4, 0.2, 0.17), 0.9),  # neck
    ((0.88, 0.62, 0.0), (0.27, 0.15, 0.14), 0.2),  # head
    ((1.12, 0.56, 0.0), (0.16, 0.08, 0.09), 0.0),  # snout
    ((-0.75, 0.0, 0.0), (0.45, 0.2, 0.19), 0.25),  # tail
    ((-1.18, -0.14, 0.0), (0.35, 0.1, 0.1), 0.35),  # tail tip
    ((-1.46, -0.3, 0.0), (0.2, 0.05, 0.05), 0.55),  # tail end
    ((0.35, -0.45, 0.22), (0.13, 0.33, 0.12), -0.15),  # front left leg
    ((0.35, -0.45, -0.22), (0.13, 0.33, 0.12), -0.15),  # front right leg
    ((-0.35, -0.45, 0.22), (0.16, 0.34, 0.14), 0.15),  # hind left leg
    ((-0.35, -0.45, -0.22), (0.16, 0.34, 0.14), 0.15),  # hind right leg
    ((-0.33, -0.12, 0.2), (0.3, 0.28, 0.15), 0.3),  # left thigh
    ((-0.33, -0.12, -0.2), (0.3, 0.28, 0.15), 0.3),  # right thigh
    ((0.44, -0.8, 0.22), (0.15, 0.06, 0.09), 0.0),  # front left foot
    ((0.44, -0.8, -0.22), (0.15, 0.06, 0.09), 0.0),  # front right foot
    ((-0.24, -0.81, 0.22), (0.18, 0.06, 0.1), 0.0),  # hind left foot
    ((-0.24, -0.81, -0.22), (0.18, 0.06, 0.1), 0.0),  # hind right foot
)
_SMOOTHNESS = 0.06  # blending radius of the smooth union
_BOUNDS = ((-1.75, 1.4), (-0.95, 0.9), (-0.5, 0.5))


def _field(points: np.ndarray) -> np.ndarray:
    """Approximate signed distance to the creature (negative inside): a soft minimum of ellipsoids."""
    distances = []
    for centre, radii, angle in _PARTS:
        c, s = np.cos(angle), np.sin(angle)
        q = points - np.asarray(centre)
        local = np.stack([c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1], q[..., 2]], -1)
        distances.append((np.linalg.norm(local / np.asarray(radii), axis=-1) - 1) * min(radii))
    d = np.stack(distances)
    low = d.min(axis=0)
    return low - _SMOOTHNESS * np.log(np.exp(-(d - low) / _SMOOTHNESS).sum(axis=0))


def _field_normals(points: np.ndarray, step: float = 1e-4) -> np.ndarray:
    """Unit outward normals of the creature's surface: the gradient of the field, central differences."""
    grad = np.stack(
        [_field(points + step * e) - _field(points - step * e) for e in np.eye(3)], axis=-1
    )
    return grad / np.linalg.norm(grad, axis=-1, keepdims=True)


def _skin(size: int, uv_head: np.ndarray) -> np.ndarray:
    """Procedural reptile skin `(size, size, 3)` in [0, 1]: dark back, pale belly, blotches, an eye.

    Computed at texel centres `((i + 0.5) / size)`, v up (row 0 is v = 1).
    """
    rng = np.random.default_rng(7)
    u = (np.arange(size) + 0.5) / size
    v = 1 - (np.arange(size) + 0.5) / size
    u, v = np.meshgrid(u, v)
    back = np.array([0.18, 0.42, 0.16])
    belly = np.array([0.85, 0.78, 0.45])
    blend = np.clip((v - 0.25) / 0.4, 0, 1)[..., None]
    skin = belly * (1 - blend) + back * blend
    # Blotches: distance to the nearest of random sites (Worley noise), darker near each site.
    sites = rng.uniform(0, 1, (90, 2))
    dist = np.min(np.hypot(u[..., None] - sites[:, 0], (v[..., None] - sites[:, 1]) * 0.6), axis=-1)
    blotch = np.clip(1.5 - dist / 0.03, 0, 1)[..., None] * np.clip((v - 0.3) / 0.25, 0, 1)[..., None]
    skin = skin * (1 - 0.8 * blotch) + np.array([0.3, 0.18, 0.05]) * 0.8 * blotch
    skin *= 0.9 + 0.1 * rng.uniform(0, 1, (size, size, 1))  # fine grain
    # Eye: a yellow iris with a black pupil, at the head's uv (both sides share the projection).
    r = np.hypot(u - uv_head[0], (v - uv_head[1]) * 0.6)
    skin = np.where((r < 0.022)[..., None], np.array([0.95, 0.8, 0.1]), skin)
    skin = np.where((r < 0.011)[..., None], 0.02, skin)
    return np.clip(skin, 0, 1)


@functools.cache
def _creature_arrays(cells: int, texture_size: int):
    lo = np.array([b[0] for b in _BOUNDS])
    hi = np.array([b[1] for b in _BOUNDS])
    spacing = (hi - lo).max() / cells
    axes = [np.arange(a, b + spacing, spacing) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    volume = np.pad(_field(grid), 1, constant_values=1.0)  # closed surface at the box
    verts, faces, _, _ = measure.marching_cubes(volume, level=0.0, spacing=(spacing,) * 3)
    verts = verts + lo - spacing
    normals = _field_normals(verts)
    tri = verts[faces]
    outward = np.einsum("fi,fi->f", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), normals[faces].mean(1))
    if np.sum(outward) < 0:  # counter-clockwise seen from outside
        faces = faces[:, ::-1]
    # Side projection: u along the length, v up; the box keeps the aspect of the silhouette.
    extent = hi[:2] - lo[:2]
    uvs = (verts[:, :2] - lo[:2]) / extent
    uv_head = (np.array([0.99, 0.68]) - lo[:2]) / extent
    return verts, np.ascontiguousarray(faces), normals, uvs, _skin(texture_size, uv_head)


def creature(*, cells: int = 48, texture_size: int = 128, dtype=jnp.float32) -> Mesh:
    """The seed's dinosaur stand-in: blended ellipsoids meshed by marching cubes, with uvs and a skin.

    **Arguments:** (keyword only)

    - `cells`: grid cells along the longest side of the bounding box (the default gives about 4,900
      faces).
    - `texture_size`: side of the square procedural skin texture in texels.
    - `dtype`: float dtype of the arrays.

    **Returns:** a `Mesh` with normals (the gradient of the implicit surface), uvs projected from the
    side (`u` along x, `v` along y; the two flanks mirror each other) and an RGB texture.
    """
    verts, faces, normals, uvs, skin = _creature_arrays(cells, texture_size)
    return Mesh(
        jnp.asarray(verts, dtype),
        jnp.asarray(faces, jnp.int32),
        jnp.asarray(normals, dtype),
        uvs=jnp.asarray(uvs, dtype),
        texture=jnp.asarray(skin, dtype),
    )


@functools.cache
def _astronaut(size: int) -> np.ndarray:
    return transform.resize(data.astronaut(), (size, size), anti_aliasing=True)


def textured_plane(*, texture_size: int = 128, dtype=jnp.float32) -> Mesh:
    """The seed's textured plane: the square `[-1, 1]^2` at z = 0, facing +z, as two triangles.

    uv `(0, 0)` is the corner `(-1, -1)` and `(1, 1)` the corner `(1, 1)`, so the image appears upright
    seen from +z with y up. The texture is scikit-image's astronaut, `texture_size` texels square.
    Keyword-only arguments.
    """
    corners = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    return Mesh(
        jnp.asarray(corners, dtype),
        jnp.array([[0, 1, 2], [0, 2, 3]], jnp.int32),
        jnp.tile(jnp.array([[0.0, 0.0, 1.0]], dtype), (4, 1)),
        uvs=jnp.asarray((corners[:, :2] + 1) / 2, dtype),
        texture=jnp.asarray(_astronaut(texture_size), dtype),
    )


def cube(*, dtype=jnp.float32) -> Mesh:
    """The unit cube centred at the origin (as `assets/cube.obj`), with flat faces: each triangle has
    its own three vertices and its face's normal. Each face shows the texture square `[0, 1]^2`
    upright and unmirrored from outside (v up the sides; on top, v points to -z). Keyword only."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    tri = np.asarray(box.vertices)[np.asarray(box.faces)]  # (12, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal = np.round(normal / np.linalg.norm(normal, axis=-1, keepdims=True))
    up = np.where(np.abs(normal[:, 1:2]) > 0, [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]) * np.where(
        normal[:, 1:2] < 0, -1.0, 1.0
    )
    right = np.cross(up, normal)  # right x up = normal: the face seen from outside is not mirrored
    uv = np.stack([np.einsum("fvi,fi->fv", tri, right), np.einsum("fvi,fi->fv", tri, up)], -1) + 0.5
    return Mesh(
        jnp.asarray(tri.reshape(-1, 3), dtype),
        jnp.arange(36, dtype=jnp.int32).reshape(12, 3),
        jnp.asarray(np.repeat(normal, 3, axis=0), dtype),
        uvs=jnp.asarray(uv.reshape(-1, 2), dtype),
    )


def sphere(*, subdivisions: int = 3, dtype=jnp.float32) -> Mesh:
    """The unit icosphere (as `assets/sphere.obj`), with its exact normals (the positions).
    Keyword-only arguments."""
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    positions = jnp.asarray(np.asarray(ico.vertices), dtype)
    return Mesh(positions, jnp.asarray(np.asarray(ico.faces), jnp.int32), positions)
