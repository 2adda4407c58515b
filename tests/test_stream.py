"""The fast stream resolver against the all-pairs reference resolver: identical output, bit for bit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxraster as jr
from jaxraster._clip import clip_mask, clip_polygons
from jaxraster._rasterize import rasterize_reference
from jaxraster._visibility import _BLOCK, _divmod, _rank, _unrank, depth_key


def _assert_same(pos, faces, resolution, **kw):
    fast = jr.rasterize(pos, faces, resolution=resolution, **kw)
    ref = rasterize_reference(pos, faces, resolution=resolution, **kw)
    np.testing.assert_array_equal(fast.triangle_id, ref.triangle_id)
    np.testing.assert_array_equal(fast.depth, ref.depth)
    np.testing.assert_allclose(fast.bary, ref.bary, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.bary_screen, ref.bary_screen, rtol=0, atol=1e-6)
    return fast


def _random_soup(seed, n, spread, size):
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-spread, spread, size=(n, 1, 2))
    xy = centre + size * rng.normal(size=(n, 3, 2))
    z = rng.uniform(-1.1, 1.1, size=(n, 3, 1))  # some beyond the far plane
    w = rng.uniform(0.5, 2.0, size=(n, 3, 1))
    pos = np.concatenate([xy * w, z * w, w], -1).reshape(-1, 4).astype(np.float32)
    return pos, np.arange(3 * n).reshape(n, 3)


@pytest.mark.parametrize("tris, slots", [(1, 1), (7, 1), (5, 6), (1000, 6), (20480, 6)])
def test_rank_orders_by_triangle_then_slot(tris, slots):
    """`_rank` of sub-triangle `s = slot T + triangle` is `triangle slots + slot`, and `_unrank`
    inverts it: on every sub-triangle, against the definitions in plain Python."""
    s = np.arange(tris * slots)
    want = [(i % tris) * slots + i // tris for i in s.tolist()]
    rank = np.asarray(_rank(jnp.asarray(s, jnp.int32), tris, slots))
    np.testing.assert_array_equal(rank, want)
    np.testing.assert_array_equal(np.asarray(_unrank(jnp.asarray(rank, jnp.int32), tris, slots)), s)


@pytest.mark.parametrize("size", [0.01, 0.05, 0.3, 2.0])
def test_random_soups(size):
    """Overlapping random triangles from sub-pixel to far larger than the screen."""
    pos, faces = _random_soup(int(size * 100), 300, 1.2, size)
    _assert_same(pos, faces, (45, 61))


def test_a_face_count_off_a_multiple_of_8_renders_as_padded_by_hand():
    """`rasterize` pads the triangles to a multiple of 8 with degenerate ones: 13 random triangles (some
    clipped) render as the same 13 followed by 3 wholly behind the camera (16, no padding), bit for bit,
    and no pixel shows an id past the 13."""
    pos, faces = _random_soup(5, 13, 1.0, 0.6)
    behind = np.tile(np.array([[0.0, 0.0, -2.0, -1.0]], np.float32), (9, 1))  # z + w < 0: culled
    by_hand = np.concatenate([pos, behind]), np.concatenate([faces, len(pos) + np.arange(9).reshape(3, 3)])
    assert clip_mask(jnp.asarray(pos[faces]), (40, 40)).any()
    frags = jr.rasterize(pos, faces, resolution=(40, 40))
    padded = jr.rasterize(*by_hand, resolution=(40, 40))
    ids = np.asarray(frags.triangle_id)
    assert (ids >= 0).any() and ids.max() < 13
    for name in ("triangle_id", "depth", "bary", "bary_screen"):
        np.testing.assert_array_equal(getattr(frags, name), getattr(padded, name))


@pytest.mark.parametrize("resolution", [(1, 1), (3, 5), (2, 9), (9, 2), (6, 17)])
def test_tiny_and_odd_resolutions(resolution):
    """Rows shorter than a job's row window, and widths that no job divides: the windows of the last
    row run into the buffers' padding, and those of a short row into the next rows."""
    pos, faces = _random_soup(3, 60, 1.0, 0.6)
    frags = _assert_same(pos, faces, resolution)
    assert (np.asarray(frags.triangle_id) >= 0).any()


def test_duplicates_and_ties():
    """Duplicated triangles (exact depth ties) and constant-depth layers: lower id wins in both."""
    pos, faces = _random_soup(7, 80, 1.0, 0.4)
    pos = np.concatenate([pos, pos])
    pos[:, 2] = np.round(pos[:, 2] / pos[:, 3] * 4) / 4 * pos[:, 3]
    faces = np.concatenate([faces, faces + 240, faces[::-1]])
    _assert_same(pos, faces, (40, 40))


def test_blocks_full_of_one_job_triangles():
    """More one-job triangles than a block has jobs, then large ones whose jobs run across block ends:
    the first block's 4096 jobs belong to 4077 triangles (at most one per job)."""
    resolution = (128, 128)  # a block of 2^17 candidates: 4096 jobs of 4 x 8
    jobs = _BLOCK[0] // 32
    pos, faces = _random_soup(11, jobs + 1500, 1.0, 0.015)  # boxes of a few pixels: one job or two
    big, big_faces = _random_soup(12, 100, 0.6, 0.5)
    pos = np.concatenate([pos, big])
    # The big ones first: the stream runs in decreasing id, so it meets them last, across block ends.
    faces = np.concatenate([big_faces + len(faces) * 3, faces])
    frags = _assert_same(pos, faces, resolution)
    assert len(np.unique(np.asarray(frags.triangle_id))) > 500  # hundreds of the small ones are seen


def test_clipped_fans_in_rank_order_over_many_blocks():
    """The stream runs in decreasing rank (triangle, then fan slot). A far clipped triangle (id 0) whose
    two fan triangles are both on screen, a nearer screen-filling quad (ids 1, 2) that hides part of
    it, the triangle twice more (ids 3, 4: exact ties) and four screen-filling triangles far behind
    (ids 5 to 8), several blocks of candidates that the stream meets between fan slots of the same
    triangles: the lowest id wins the ties, the quad wins where it is nearer."""
    # Crosses the near plane; its far part, where the quad is nearer, is fan slot 1.
    wall = np.array([[0.1, 0.8, -3, 1], [-1, -0.5, 0.9, 1], [1, -0.6, 0.9, 1]], np.float32)
    quad = np.array([[-1, -1, 0.6, 1], [1, -1, 0.6, 1], [1, 1, 0.6, 1], [-1, 1, 0.6, 1]], np.float32)
    pos = np.concatenate([wall, quad, quad * np.array([1, 1, 1.5, 1], np.float32)])
    halves = [[3, 4, 5], [3, 5, 6]]
    faces = np.array([[0, 1, 2], *halves, [0, 1, 2], [0, 1, 2], *(np.array(halves * 2) + 4)])
    _, count, _ = clip_polygons(jnp.asarray(pos[faces]), (192, 256))
    assert int(count[0]) == 4  # a fan of two sub-triangles
    ids = np.asarray(_assert_same(pos, faces, (192, 256)).triangle_id)
    assert (ids == 0).sum() > 5000 and (ids == 1).sum() > 5000 and np.isin(ids, [0, 1, 2]).all()
    assert 192 * 256 * 4 > _BLOCK[0]  # the far triangles' boxes alone fill more than a block


def test_mesh_many_blocks_and_culling():
    """A 5k-face sphere: more candidates than one stream block."""
    mesh = trimesh.creation.icosphere(subdivisions=4)
    view = jr.look_at(jnp.array([0.3, 0.4, 2.6]), jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    proj = jr.perspective(0.9, 1.0, 0.1, 10.0)
    pos = jr.to_clip(jnp.asarray(mesh.vertices, jnp.float32), jnp.eye(4), view, proj)
    faces = jnp.asarray(mesh.faces, jnp.int32)
    frags = _assert_same(pos, faces, (192, 192))
    assert (np.asarray(frags.triangle_id) >= 0).mean() > 0.4
    _assert_same(pos, faces, (128, 128), cull_backfaces=True)


def test_full_screen_and_clipped():
    """Full-screen triangle pair, a huge clipped ground plane, and guard-band clipping."""
    pos = np.array(
        [[-1, -1, 0.5, 1], [1, -1, 0.5, 1], [1, 1, 0.5, 1], [-1, 1, 0.5, 1],  # full-screen quad
         [-50, -1, 50, -49], [50, -1, 50, -49], [0, -1, -30, 31],  # ground plane crossing near
         [-3e5, -0.5, 0.0, 1], [3e5, -0.4, 0.0, 1], [0, 3e5, 0.2, 1]],  # beyond the guard band
        np.float32,
    )
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [7, 8, 9]])
    _assert_same(pos, faces, (192, 256))
    n_candidates = 192 * 256 * 3
    assert n_candidates > _BLOCK[0]  # the stream runs several blocks (of 2^17 candidates at this size)


def test_unclipped_triangles_keep_their_bits_when_another_is_clipped():
    """Without clipping, fan slot 0 is set up from the triangles themselves and only its rows are
    streamed; one clipped triangle sends the whole frame through the clipping path. The other
    triangles' fragments are the same either way, bit for bit."""
    pos, faces = _random_soup(5, 300, 0.8, 0.08)
    pos[:, 2] = np.clip(pos[:, 2], -0.9 * pos[:, 3], 0.9 * pos[:, 3])  # in front of the near plane
    behind = np.array([[0, 0, -2, 1], [0.3, 0, -2, 1], [0, 0.3, -2, 1]], np.float32)  # clipped away
    more_pos, more_faces = np.concatenate([pos, behind]), np.concatenate([faces, [len(pos) + np.arange(3)]])
    assert not clip_mask(jnp.asarray(pos[faces]), (48, 64)).any()
    assert clip_mask(jnp.asarray(more_pos[more_faces]), (48, 64)).any()
    plain = _assert_same(pos, faces, (48, 64))
    clipped = _assert_same(more_pos, more_faces, (48, 64))
    assert (np.asarray(plain.triangle_id) >= 0).mean() > 0.3
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(clipped)):
        np.testing.assert_array_equal(a, b)


def test_vmap_stream():
    pos = jnp.stack([_random_soup(s, 50, 1.0, 0.3)[0] for s in range(3)])
    faces = _random_soup(0, 50, 1.0, 0.3)[1]
    batched = jax.vmap(lambda p: jr.rasterize(p, faces, resolution=(32, 32)))(pos)
    for i in range(3):
        ref = rasterize_reference(pos[i], faces, resolution=(32, 32))
        np.testing.assert_array_equal(batched.triangle_id[i], ref.triangle_id)
        np.testing.assert_array_equal(batched.depth[i], ref.depth)


def test_float64_stream(x64):
    pos, faces = _random_soup(3, 200, 1.2, 0.2)
    _assert_same(jnp.asarray(pos, jnp.float64), faces, (37, 50))


def test_divmod_matches_integer_division():
    """The stream's float division with correction equals floor division on its whole domain's edges
    (quotients next to integers, both bounds) and on random pairs."""
    rng = np.random.default_rng(3)
    n = np.concatenate([rng.integers(1, 4097, 20000), np.arange(1, 4097), np.full(64, 4096), [1, 3, 7]])
    q = np.concatenate([rng.integers(0, 2**24 + 1, 20000), np.arange(1, 4097) * 4095 - 1,
                        2**24 - np.arange(64), [2**24, 2**24, 2**24]])
    edges = rng.integers(0, 2**24 // 4096, n.size)  # exact multiples and their neighbours
    q = np.concatenate([q, np.clip(edges * n + rng.integers(-1, 2, n.size), 0, 2**24)])
    n = np.concatenate([n, n])
    d, r = jax.jit(_divmod)(jnp.asarray(q, jnp.int32), jnp.asarray(n, jnp.int32))
    np.testing.assert_array_equal(np.asarray(d), q // n)
    np.testing.assert_array_equal(np.asarray(r), q % n)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_depth_key_orders_like_depth(dtype, x64):
    """The stream's integer depth keys order depths as the float comparison does: random depths in
    [0, 1], denormals, both zeros, the cleared 1 and inf; equal keys exactly for equal depths."""
    rng = np.random.default_rng(5)
    tiny = np.finfo(dtype).smallest_subnormal
    z = np.concatenate([rng.uniform(0, 1, 4000), rng.uniform(0, 1e-30, 100), [0.0, -0.0, tiny, 2 * tiny, 1.0, np.inf],
                        np.nextafter(np.float32(1), 0) * np.ones(2)]).astype(dtype)
    key = np.asarray(jax.jit(depth_key)(jnp.asarray(z)))
    assert key.dtype == (np.int32 if dtype == "float32" else np.int64)
    np.testing.assert_array_equal(key[:, None] < key[None, :], z[:, None] < z[None, :])
    np.testing.assert_array_equal(key[:, None] == key[None, :], z[:, None] == z[None, :])
