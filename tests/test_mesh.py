"""Mesh loading through trimesh (OBJ, PLY, OFF, STL, GLB), normals, uvs and textures; built-in assets."""

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from PIL import Image

import jaxraster as jr
from jaxraster._assets import creature, cube, sphere, textured_plane
from jaxraster._mesh import Mesh, image_to_float, load_mesh, vertex_normals
from jaxraster._texture import sample_texture

ASSETS = Path(__file__).resolve().parent.parent / "assets"
FORMATS = ["obj", "ply", "off", "stl", "glb"]


def _shape():
    """A small closed mesh plus one degenerate face (repeated vertex) and one isolated vertex."""
    mesh = trimesh.creation.icosphere(subdivisions=1)
    vertices = np.concatenate([mesh.vertices, [[5.0, 5.0, 5.0]]])
    faces = np.concatenate([mesh.faces, [[0, 0, 1]]])
    return vertices, faces


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_round_trips(fmt, tmp_path):
    vertices, faces = _shape()
    path = tmp_path / f"shape.{fmt}"
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    mesh = load_mesh(path)
    assert mesh.positions.dtype == jnp.float32 and mesh.faces.dtype == jnp.int32
    got = np.asarray(mesh.positions)[np.asarray(mesh.faces)]
    np.testing.assert_allclose(got, vertices[faces], atol=1e-6)  # the same triangles, in order
    assert np.isfinite(np.asarray(mesh.normals)).all()
    lengths = np.linalg.norm(np.asarray(mesh.normals), axis=-1)
    used = np.isin(np.arange(len(lengths)), np.asarray(mesh.faces)[:-1])
    np.testing.assert_allclose(lengths[used], 1, atol=1e-5)
    assert mesh.uvs is None and mesh.texture is None


@pytest.mark.parametrize("fmt", ["off", "stl"])
def test_normals_computed_when_missing(fmt, tmp_path):
    vertices, faces = _shape()
    path = tmp_path / f"shape.{fmt}"
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    mesh = load_mesh(path)
    np.testing.assert_allclose(mesh.normals, vertex_normals(mesh.positions, mesh.faces), atol=1e-6)
    if fmt == "off":  # vertices as in the file: the isolated one has no normal
        np.testing.assert_array_equal(mesh.normals[-1], 0)


@pytest.mark.parametrize("fmt", ["obj", "ply", "glb"])
def test_normals_from_file_are_used(fmt, tmp_path):
    vertices, faces = _shape()
    vertices = vertices[:-1]  # OBJ readers drop unused vertices
    normals = np.random.default_rng(0).normal(size=vertices.shape)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    normals[3] = 0  # a zero normal in the file: computed instead
    path = tmp_path / f"shape.{fmt}"
    trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False).export(path)
    mesh = load_mesh(path)
    keep = np.arange(len(vertices)) != 3
    np.testing.assert_allclose(np.asarray(mesh.normals)[keep], normals[keep], atol=1e-5)
    np.testing.assert_allclose(mesh.normals[3], vertex_normals(mesh.positions, mesh.faces)[3], atol=1e-6)


def test_vertex_normals_never_nan_on_degenerate_faces():
    positions = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 2, 2], [3, 3, 3]])
    faces = jnp.array([[0, 1, 2], [3, 3, 4], [3, 4, 3], [0, 0, 0]], jnp.int32)
    normals = np.asarray(vertex_normals(positions, faces))
    assert np.isfinite(normals).all()
    np.testing.assert_allclose(normals[:3], np.tile([0.0, 0, 1], (3, 1)))
    np.testing.assert_array_equal(normals[3:], 0)


def _quadrants() -> np.ndarray:
    """An 8 x 8 RGB image whose four quadrants are red (top left), green (top right), blue (bottom
    left) and white (bottom right): it shows which way v points."""
    image = np.zeros((8, 8, 3), np.uint8)
    image[:4, :4] = [255, 0, 0]
    image[:4, 4:] = [0, 255, 0]
    image[4:, :4] = [0, 0, 255]
    image[4:, 4:] = [255, 255, 255]
    return image


@pytest.mark.parametrize("fmt", ["obj", "glb"])
def test_uvs_and_texture_load_with_opengl_v(fmt, tmp_path):
    square = trimesh.Trimesh(
        [[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False,
        visual=trimesh.visual.TextureVisuals(uv=[[0, 0], [1, 0], [1, 1], [0, 1]], image=Image.fromarray(_quadrants())),
    )
    path = tmp_path / f"square.{fmt}"
    square.export(path)
    mesh = load_mesh(path)
    assert mesh.texture.shape == (8, 8, 3) and mesh.texture.dtype == jnp.float32
    np.testing.assert_allclose(mesh.texture, _quadrants() / 255)
    # The vertex at the origin has uv (0, 0): the bottom-left texel, blue, on trimesh's reading too.
    origin = int(np.argmin(np.linalg.norm(np.asarray(mesh.positions), axis=-1)))
    np.testing.assert_allclose(mesh.uvs[origin], [0, 0], atol=1e-6)
    np.testing.assert_allclose(sample_texture(mesh.texture, mesh.uvs[origin] + 0.01, filter="nearest"), [0, 0, 1])


def test_uvs_without_texture_file(tmp_path):
    square = trimesh.Trimesh([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False,
                             visual=trimesh.visual.TextureVisuals(uv=[[0, 0], [1, 0], [0, 1]]))
    square.export(tmp_path / "tri.ply")
    mesh = load_mesh(tmp_path / "tri.ply")
    np.testing.assert_allclose(mesh.uvs, [[0, 0], [1, 0], [0, 1]])
    assert mesh.texture is None  # trimesh's grey placeholder is not a texture


def test_scene_parts_are_merged_in_the_scene_frame(tmp_path):
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="a")
    scene.add_geometry(b, node_name="b", transform=trimesh.transformations.translation_matrix([3.0, 0, 0]))
    scene.export(tmp_path / "two.glb")
    mesh = load_mesh(tmp_path / "two.glb")
    assert mesh.faces.shape == (24, 3)
    np.testing.assert_allclose(np.asarray(mesh.positions)[:, 0].max(), 3.5, atol=1e-6)
    assert np.isfinite(np.asarray(mesh.normals)).all()


def test_float64_and_no_mesh_errors(tmp_path, x64):
    mesh = load_mesh(ASSETS / "cube.obj", dtype=jnp.float64)
    assert mesh.positions.dtype == jnp.float64 and mesh.normals.dtype == jnp.float64
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(10, 3))).export(tmp_path / "points.ply")
    with pytest.raises(ValueError, match="path"):
        load_mesh(tmp_path / "points.ply")


def test_image_to_float_modes():
    assert image_to_float(Image.new("L", (3, 2))).shape == (2, 3, 1)
    assert image_to_float(Image.new("P", (3, 2))).shape == (2, 3, 3)
    rgba = image_to_float(Image.new("RGBA", (3, 2), (255, 0, 0, 255)))
    np.testing.assert_allclose(rgba[0, 0], [1, 0, 0, 1])
    np.testing.assert_allclose(image_to_float(np.full((2, 2), 65535, np.uint16)), 1)


def test_assets_are_small_and_files_match_the_code():
    assert sum(p.stat().st_size for p in ASSETS.iterdir()) < 1_000_000
    for name, made in [("creature.glb", creature()), ("plane.obj", textured_plane())]:
        loaded = load_mesh(ASSETS / name)
        assert loaded.faces.shape == made.faces.shape
        np.testing.assert_allclose(loaded.positions, made.positions, atol=1e-5)
        np.testing.assert_allclose(loaded.normals, made.normals, atol=1e-5)
        np.testing.assert_allclose(loaded.uvs, made.uvs, atol=1e-6)
        np.testing.assert_allclose(loaded.texture, made.texture, atol=1 / 255)  # 8-bit image in the file
    for name, made in [("cube.obj", cube()), ("sphere.obj", sphere())]:
        loaded = load_mesh(ASSETS / name)
        np.testing.assert_allclose(np.asarray(loaded.positions)[np.asarray(loaded.faces)],
                                   np.asarray(made.positions)[np.asarray(made.faces)], atol=1e-6)


def test_creature_is_closed_outward_and_textured():
    mesh = creature()
    tri = trimesh.Trimesh(np.asarray(mesh.positions), np.asarray(mesh.faces), process=False)
    assert tri.is_watertight and tri.is_winding_consistent and tri.volume > 0
    # Given normals agree with the winding: outward.
    face_n = np.asarray(tri.face_normals)
    given = np.asarray(mesh.normals)[np.asarray(mesh.faces)].mean(1)
    assert (np.sum(face_n * given, -1) > 0).mean() > 0.99
    assert mesh.uvs.shape == (mesh.positions.shape[0], 2) and mesh.texture.shape == (128, 128, 3)
    uvs = np.asarray(mesh.uvs)
    assert uvs.min() >= 0 and uvs.max() <= 1
    assert 2000 < mesh.faces.shape[0] < 8000


def test_cube_uvs_are_unmirrored_from_outside():
    mesh = cube()
    tri = np.asarray(mesh.positions)[np.asarray(mesh.faces)]
    uv = np.asarray(mesh.uvs)[np.asarray(mesh.faces)]
    normal = np.asarray(mesh.normals)[np.asarray(mesh.faces)][:, 0]
    for p, t, n in zip(tri, uv, normal):
        # p = p0 + J (t - t0): the images of the u and v axes span the face with u x v = n.
        jac = np.linalg.solve(t[1:] - t[0], p[1:] - p[0])
        np.testing.assert_allclose(np.cross(jac[0], jac[1]), n, atol=1e-6)


def test_mesh_defaults_keep_three_field_construction():
    mesh = Mesh(jnp.zeros((3, 3)), jnp.zeros((1, 3), jnp.int32), jnp.zeros((3, 3)))
    assert mesh.uvs is None and mesh.texture is None
    assert jr.Mesh is Mesh and jr.load_mesh is load_mesh
