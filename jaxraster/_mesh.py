"""Meshes: loading through trimesh into a pytree of arrays."""

from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import trimesh
from jaxtyping import Array, Float, Int

from ._safe import safe_normalize


class Mesh(eqx.Module):
    """A triangle mesh: `positions` `(V, 3)` float, `faces` `(F, 3)` int32, `normals` `(V, 3)` unit
    vertex normals (zero where undefined, never NaN)."""

    positions: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    normals: Float[Array, "V 3"]


def vertex_normals(positions: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "V 3"]:
    """Area-weighted vertex normals; degenerate faces contribute nothing, isolated vertices get 0."""
    tri = positions[faces]
    face_n = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = twice the area
    summed = jnp.zeros_like(positions).at[faces.reshape(-1)].add(jnp.repeat(face_n, 3, axis=0))
    return safe_normalize(summed)


def load_mesh(path: str | Path, *, dtype=jnp.float32) -> Mesh:
    """Load an OBJ, PLY, OFF, STL or GLB file through trimesh (scenes are merged into one mesh)."""
    mesh = trimesh.load(path, force="mesh", process=False)
    positions = jnp.asarray(np.asarray(mesh.vertices), dtype)
    faces = jnp.asarray(np.asarray(mesh.faces), jnp.int32)
    return Mesh(positions, faces, vertex_normals(positions, faces))
