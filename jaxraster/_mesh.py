"""Meshes: loading through trimesh into a pytree of arrays."""

from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import trimesh
from jaxtyping import Array, Float, Int

from ._safe import safe_normalize


class Mesh(eqx.Module):
    """A triangle mesh.

    - `positions`: `(V, 3)` float.
    - `faces`: `(F, 3)` int32 vertex indices (the built-in assets wind them counter-clockwise seen
      from outside).
    - `normals`: `(V, 3)` unit vertex normals (zero where undefined, never NaN).
    - `uvs`: `(V, 2)` float texture coordinates (`v = 0` at the bottom of the texture, as OpenGL and
      `sample_texture`), or `None`.
    - `texture`: `(Ht, Wt, C)` float image in `[0, 1]`, row 0 at the top, or `None`.
    """

    positions: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    normals: Float[Array, "V 3"]
    uvs: Float[Array, "V 2"] | None = None
    texture: Float[Array, "Ht Wt C"] | None = None


def vertex_normals(positions: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "V 3"]:
    """Area-weighted vertex normals; degenerate faces contribute nothing, isolated vertices get 0."""
    tri = positions[faces]
    face_n = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = twice the area
    summed = jnp.zeros_like(positions).at[faces.reshape(-1)].add(jnp.repeat(face_n, 3, axis=0))
    return safe_normalize(summed)


def image_to_float(image) -> np.ndarray:
    """A PIL image or integer/float array as an `(H, W, C)` float64 array in `[0, 1]`, row 0 at the top.

    Palette images become RGB(A); grey images keep one channel (two with alpha).
    """
    if hasattr(image, "mode"):  # PIL
        if image.mode not in ("L", "LA", "RGB", "RGBA"):
            image = image.convert("RGBA" if "transparency" in image.info or "A" in image.mode else "RGB")
        image = np.asarray(image)
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[..., None]
    if np.issubdtype(image.dtype, np.integer):
        return image / np.iinfo(image.dtype).max
    return image.astype(np.float64)


def _texture_image(visual):
    """The base colour image of a trimesh texture visual, or None (trimesh's grey placeholder is None)."""
    material = getattr(visual, "material", None)
    image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
    if image is None:
        return None
    placeholder = trimesh.visual.material.empty_material().image
    if image.size == placeholder.size and np.array_equal(np.asarray(image), np.asarray(placeholder)):
        return None  # trimesh fills a material without a texture file with this 2 x 2 grey image
    return image


def _file_normals(geometry: trimesh.Trimesh) -> np.ndarray | None:
    """Vertex normals stored in the file, or None. trimesh keeps them in its cache, which it fills
    only from the file here (`process=False`), so presence in the cache means presence in the file."""
    if "vertex_normals" not in geometry._cache:
        return None
    return np.asarray(geometry.vertex_normals)


def _parts(path: str | Path) -> list[tuple[trimesh.Trimesh, np.ndarray | None]]:
    """Every triangle mesh of the file's scene, moved into the scene's frame, with its file normals."""
    scene = trimesh.load_scene(path, process=False)
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geometry = scene.geometry[name]
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        normals = _file_normals(geometry)
        if normals is not None:
            normals = normals @ np.linalg.inv(transform[:3, :3])  # rows times the inverse transpose
        moved = geometry.copy()
        moved.apply_transform(transform)  # also reverses the winding of a mirroring transform
        parts.append((moved, normals))
    if not parts:
        raise ValueError(f"path {str(path)!r} holds no triangle mesh")
    return parts


def load_mesh(path: str | Path, *, dtype=jnp.float32) -> Mesh:
    """Load an OBJ, PLY, OFF, STL or GLB (glTF) file through trimesh.

    **Arguments:**

    - `path`: the file. A scene of several meshes is merged into one, in the scene's frame.
    - `dtype`: float dtype of the arrays. Keyword only.

    **Returns:** a `Mesh`. Vertices are kept as the file has them (no merging), except that trimesh
    splits an OBJ vertex used with several uvs or normals. Normals are the file's where it has them
    (normalised) and area-weighted face normals otherwise (`vertex_normals`). `uvs` and `texture` are
    set when the file (with its OBJ material or glTF base colour texture) has them; with several
    textured parts, trimesh packs their images into one atlas.
    """
    parts = _parts(path)
    merged = parts[0][0] if len(parts) == 1 else trimesh.util.concatenate([p for p, _ in parts])
    positions = jnp.asarray(np.asarray(merged.vertices), dtype)
    faces = jnp.asarray(np.asarray(merged.faces), jnp.int32)
    normals = []
    for part, from_file in parts:
        p = jnp.asarray(np.asarray(part.vertices), dtype)
        computed = vertex_normals(p, jnp.asarray(np.asarray(part.faces), jnp.int32))
        if from_file is None:
            normals.append(computed)
            continue
        given = safe_normalize(jnp.asarray(np.nan_to_num(from_file, nan=0.0, posinf=0.0, neginf=0.0), dtype))
        usable = jnp.sum(given * given, axis=-1, keepdims=True) > 0
        normals.append(jnp.where(usable, given, computed))  # computed where the file's are zero or NaN
    uvs = getattr(merged.visual, "uv", None) if merged.visual.kind == "texture" else None
    image = _texture_image(merged.visual) if uvs is not None else None
    return Mesh(
        positions,
        faces,
        jnp.concatenate(normals),
        uvs=None if uvs is None else jnp.asarray(np.asarray(uvs), dtype),
        texture=None if image is None else jnp.asarray(image_to_float(image), dtype),
    )
