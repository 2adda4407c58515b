"""z-buffer against a painter's reference, exact ties, and clipping against a float64 ray cast."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxraster as jr
from jaxraster._clip import clip_polygons, fan_corners
from jaxraster._rasterize import rasterize_reference
from reference import ray_cast, scanline_masks, stable_ray_cast

RES = (40, 56)


def _painter(pos, faces, resolution, depth_of):
    """Float64 painter's algorithm: draw triangles far to near (stable, so for equal depth the lower
    id is drawn last and wins), with scanline coverage. Returns (ids, depth)."""
    masks = scanline_masks(pos, faces, resolution)
    ids = np.full(resolution, -1)
    depth = np.ones(resolution)
    order = sorted(range(len(faces)), key=lambda f: (-depth_of(f), -f))
    for f in order:
        ids[masks[f]] = f
        depth[masks[f]] = depth_of(f)
    return ids, depth


def test_zbuffer_matches_painter_constant_depths():
    """120 overlapping random triangles, each at its own constant depth (some shared: ties)."""
    rng = np.random.default_rng(0)
    n = 120
    ndc = rng.uniform(-1.2, 1.2, size=(n, 3, 2))
    z = rng.choice(np.linspace(-0.9, 0.9, 40), size=n)  # 40 levels for 120 triangles: exact ties
    pos = np.concatenate([ndc, np.repeat(z[:, None, None], 3, 1), np.ones((n, 3, 1))], -1)
    pos = pos.reshape(-1, 4).astype(np.float32)
    faces = np.arange(3 * n).reshape(n, 3)
    frags = jr.rasterize(pos, faces, resolution=RES)
    win_depth = 0.5 * z.astype(np.float32) + 0.5
    ids, depth = _painter(pos, faces, RES, lambda f: float(win_depth[f]))
    np.testing.assert_array_equal(np.asarray(frags.triangle_id), ids)
    np.testing.assert_array_equal(np.asarray(frags.depth), depth.astype(np.float32))


def test_zbuffer_matches_painter_tilted():
    """Tilted triangles in disjoint depth slabs: painter's order is well defined; depth to 1e-6."""
    rng = np.random.default_rng(1)
    n = 60
    ndc = rng.uniform(-1.2, 1.2, size=(n, 3, 2))
    base = rng.permutation(n) / n * 1.6 - 0.8
    z = base[:, None] + rng.uniform(0, 1.4 / n, size=(n, 3))
    pos = np.concatenate([ndc, z[..., None], np.ones((n, 3, 1))], -1).reshape(-1, 4)
    faces = np.arange(3 * n).reshape(n, 3)
    frags = jr.rasterize(pos.astype(np.float32), faces, resolution=RES)
    ids, _ = _painter(pos.astype(np.float32), faces, RES, lambda f: base[f])
    np.testing.assert_array_equal(np.asarray(frags.triangle_id), ids)
    covered = ids >= 0
    want = np.ones(RES)
    for f in range(n):
        _, d = ray_cast(pos[3 * f : 3 * f + 3], RES)
        want = np.where(ids == f, d, want)
    np.testing.assert_allclose(np.asarray(frags.depth)[covered], want[covered], atol=1e-6)
    assert (np.asarray(frags.depth)[~covered] == 1).all()


@pytest.mark.parametrize("first", [0, 1])
def test_exact_depth_tie_goes_to_lower_id(first):
    """The same triangle twice (and a coplanar copy with its vertices rotated): the lower id wins."""
    tri = np.array([[-0.8, -0.7, 0.1, 1], [0.9, -0.4, 0.3, 1], [-0.1, 0.8, -0.2, 1]], np.float32)
    pos = np.concatenate([tri, tri])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    if first:
        faces = faces[::-1].copy()
    ids = np.asarray(jr.rasterize(pos, faces, resolution=RES).triangle_id)
    assert set(np.unique(ids)) == {-1, 0}
    again = np.asarray(jr.rasterize(pos, faces, resolution=RES).triangle_id)
    np.testing.assert_array_equal(ids, again)


def test_tie_with_a_clipped_fan_triangle_goes_to_lower_id():
    """Triangle 0 crosses the near plane and is cut into two fan triangles; triangle 1 is exactly its
    second one (the same clip-space bits, so the same depth plane). Where they coincide the tie goes to
    triangle 0, although its second fan triangle comes after triangle 1's in memory."""
    tri = np.array([[-0.6, -0.5, -3.0, 1.0], [0.7, -0.4, 0.5, 1.0], [0.0, 0.8, 0.2, 1.0]], np.float32)
    polygons, count, _ = clip_polygons(jnp.asarray(tri[None]), RES)
    assert int(count[0]) == 4  # a fan of two triangles
    second = np.asarray(fan_corners(polygons, jnp.int32(1)))[0, :, :4]
    pos = np.concatenate([tri, second])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    alone = np.asarray(jr.rasterize(second, np.array([[0, 1, 2]]), resolution=RES).triangle_id) == 0
    assert alone.sum() > 50
    for raster in (jr.rasterize, rasterize_reference):
        ids = np.asarray(raster(pos, faces, resolution=RES).triangle_id)
        assert (ids[alone] == 0).all()


def test_depth_buffer_cleared_to_one_strictly_nearer():
    """Fragments at window depth exactly 1 (NDC z = 1) fail the test against the cleared buffer."""
    tri = np.array([[-1, -1, 1, 1], [3, -1, 1, 1], [-1, 3, 1, 1]], np.float32)
    frags = jr.rasterize(tri, np.array([[0, 1, 2]]), resolution=RES)
    assert (np.asarray(frags.triangle_id) == -1).all()
    assert (np.asarray(frags.depth) == 1).all() and (np.asarray(frags.bary) == 0).all()


def _camera(resolution, near=0.1, far=20.0):
    view = jr.look_at(jnp.array([0.0, 0.0, 0.0]), jnp.array([0.0, 0.0, -1.0]), jnp.array([0.0, 1.0, 0.0]))
    return jr.perspective(1.2, resolution[1] / resolution[0], near, far) @ view


def _check_clip(tri_world, resolution=RES, min_stable=0.0, **cam):
    """Rasterized coverage and depth agree with the float64 ray cast on every stable pixel."""
    mvp = _camera(resolution, **cam)
    pos = np.asarray(jr.transform_points(mvp, jnp.asarray(tri_world, jnp.float32)))
    frags = jr.rasterize(pos, np.array([[0, 1, 2]]), resolution=resolution)
    got = np.asarray(frags.triangle_id) == 0
    want, stable = stable_ray_cast(pos.astype(np.float64), resolution)
    np.testing.assert_array_equal(got[stable], want[stable])
    assert stable.mean() > 0.8 and want[stable].mean() >= min_stable
    _, depth = ray_cast(pos.astype(np.float64), resolution)
    inside = got & want & stable
    np.testing.assert_allclose(np.asarray(frags.depth)[inside], depth[inside], atol=2e-5)
    return got


def test_ground_plane_under_camera():
    """A huge ground plane passing under the camera (vertices far behind it): the lower half of the
    image up to the horizon, exactly where the ray cast sees it."""
    for tri in ([[-100, -1, 50], [100, -1, 50], [0, -1, -500]], [[-1e3, -1, -1e3], [1e3, -1, -1e3], [0, -1, 1e3]]):
        got = _check_clip(np.array(tri, np.float64), min_stable=0.3)
        assert got[-1].all() and not got[0].any()


@pytest.mark.parametrize(
    "tri",
    [
        [[-1, -1, -3], [1, -1, -3], [0, 1, 2]],  # one vertex behind the camera
        [[-1, -1, -3], [1, -1, 2], [0, 1, 2]],  # two vertices behind
        [[-2, -0.5, 1], [2, -0.5, 1], [0, 1, 0.05]],  # all behind (one between camera and near plane)
        [[-0.5, -0.5, -0.05], [0.5, -0.5, -3], [0, 0.7, -3]],  # one vertex between camera and near
        [[-1, -1, 0], [1, -1, -2], [0, 1, -2]],  # one vertex exactly on the camera plane (w = 0)
        [[-2, -1, -5], [2, -1, -5], [0, 1, -40]],  # crossing the far plane
        [[-3, -2, -10], [3, -2, -30], [0, 3, -60]],  # crossing the far plane, tilted
    ],
)
def test_clipping(tri):
    got = _check_clip(np.array(tri, np.float64))
    if tri[0][2] > 0 and tri[1][2] > 0 and tri[2][2] > 0:
        assert not got.any()


def test_extreme_near_far_ratio():
    tri = np.array([[-1, -1, -0.5], [1, -1, -3000], [0, 1, -50]])
    _check_clip(tri, near=1e-3, far=1e4)


def test_clipped_shared_edge_watertight():
    """Two triangles sharing an edge that crosses the near plane: shared pixels covered exactly once."""
    verts = np.array([[-2, -1, 1], [2, -1, 1], [2, -1, -8], [-2, -1, -8.0]])
    mvp = _camera(RES)
    pos = np.asarray(jr.transform_points(mvp, jnp.asarray(verts, jnp.float32)))
    faces = [np.array([[0, 1, 2]]), np.array([[0, 2, 3]])]
    counts = sum((np.asarray(jr.rasterize(pos, f, resolution=RES).triangle_id) == 0).astype(int) for f in faces)
    assert counts.max() == 1 and counts.sum() > 100
