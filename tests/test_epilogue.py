"""The setup's fast path for triangles that need no clipping: the same decision and the same output as
the clipping path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxraster as jr
from jaxraster import _rasterize
from jaxraster._clip import (
    MAX_SUB,
    _clip_against,
    _clip_planes,
    _distance,
    clip_mask,
    clip_polygons,
    cull_mask,
    unclipped_polygons,
    constrained_vertices,
)

from reference import stable_mul_np

RES = (37, 53)


def _soup(seed, n=60, dtype=np.float32):
    """Triangles inside the viewport and in front of the near plane: nothing to clip."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.8, 0.8, size=(n, 1, 2)) + 0.3 * rng.normal(size=(n, 3, 2))
    z = rng.uniform(-0.9, 1.1, size=(n, 3, 1))
    w = rng.uniform(0.5, 2.0, size=(n, 3, 1))
    return np.concatenate([xy * w, z * w, w], -1).reshape(-1, 4).astype(dtype), np.arange(3 * n).reshape(n, 3)


def _about_the_planes(rng, dtype):
    """Vertices exactly on each clip plane and one ulp to either side of it, and the origin."""
    w = jnp.asarray(rng.uniform(0.1, 3.0, 400), dtype)
    g = _clip_planes(RES).astype(dtype)[1:, 3]  # gx, gx, gy, gy
    on_plane = [
        jnp.stack([rng.normal(size=400), rng.normal(size=400), -w, w], -1),  # z = -w
        jnp.stack([g[0] * w, rng.normal(size=400), 0 * w, w], -1),  # x = gx w
        jnp.stack([-g[0] * w, rng.normal(size=400), 0 * w, w], -1),
        jnp.stack([rng.normal(size=400), g[2] * w, 0 * w, w], -1),  # y = gy w
        jnp.stack([rng.normal(size=400), -g[2] * w, 0 * w, w], -1),
    ]
    verts = jnp.concatenate([jnp.asarray(v, dtype) for v in on_plane])
    verts = jnp.concatenate([verts, jnp.nextafter(verts, jnp.inf), jnp.nextafter(verts, -jnp.inf)])
    return jnp.concatenate([verts, jnp.zeros((1, 4), dtype)])  # 0 * w keeps signed zeros in play


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_clip_mask_is_distance_below_zero(request, dtype):
    """The written-out test agrees with `_distance < 0` on every vertex, including vertices exactly on
    a plane and one ulp to either side of it."""
    if dtype == jnp.float64:
        request.getfixturevalue("x64")
    verts = _about_the_planes(np.random.default_rng(0), dtype)
    got = jax.vmap(lambda v: clip_mask(v[None, None], RES)[0])(verts)
    want = jnp.any(jnp.stack([_distance(verts, p) < 0 for p in _clip_planes(RES)]), axis=0)
    assert 0 < int(want.sum()) < verts.shape[0]
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_culled_triangles_clip_to_nothing(request, dtype):
    """`cull_mask` (every vertex outside one clip plane) holds only where `clip_polygons` leaves no
    vertex, on triangles of vertices on the planes and one ulp to either side: dropping them unclipped
    is clipping them. And it holds on most of those that clip to nothing."""
    if dtype == jnp.float64:
        request.getfixturevalue("x64")
    rng = np.random.default_rng(1)
    verts = _about_the_planes(rng, dtype)
    same_plane = rng.integers(0, 400, (4000, 3)) + 400 * rng.integers(0, 5, (4000, 1))  # one plane's vertices
    same_plane += 2000 * rng.integers(0, 3, (4000, 3))  # each on it, or one ulp to either side
    tri = verts[np.concatenate([same_plane, rng.integers(0, verts.shape[0], (4000, 3))])]
    culled = np.asarray(cull_mask(tri, RES))
    empty = np.asarray(clip_polygons(tri, RES)[1]) == 0
    assert culled.sum() > 0.9 * empty.sum() > 100
    assert not (culled & ~empty).any()


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_skipping_planes_that_nothing_crosses_is_clipping_against_them(request, dtype):
    """`clip_polygons` skips a plane with no vertex outside it; clipping against every plane regardless
    gives the same polygons, bit for bit: on triangles of vertices on the planes and one ulp to either
    side, on triangles that only the near plane clips, and on triangles that none does."""
    if dtype == jnp.float64:
        request.getfixturevalue("x64")
    rng = np.random.default_rng(2)
    verts = _about_the_planes(rng, dtype)
    hard = verts[rng.integers(0, verts.shape[0], (3000, 3))]
    inside = jnp.asarray(_soup(2, n=200, dtype=dtype)[0].reshape(200, 3, 4))
    near = inside.at[:100, 0, 3].set(-0.3)  # a vertex behind the camera
    planes = _clip_planes(RES)

    @jax.jit
    def every_plane(tri):
        polygons, count, marks = unclipped_polygons(tri)
        for number, plane in enumerate(planes):
            polygons, marks, count = _clip_against(polygons, marks, count, _distance(polygons, plane), number)
        return polygons, count, marks

    # One triangle at a time (`lax.map`: the skip is decided per call, and under `vmap` a `cond` runs
    # both branches), then whole sets.
    alone = lambda t: jax.tree.map(lambda a: a[0], clip_polygons(t[None], RES))
    one_by_one = jax.jit(lambda tri: jax.lax.map(alone, tri))
    at_once = jax.jit(clip_polygons, static_argnums=1)
    runs = [(hard, one_by_one(hard))] + [(tri, at_once(tri, RES)) for tri in (hard, near, inside)]
    for tri, (polygons, count, marks) in runs:
        want_polygons, want_count, want_marks = every_plane(tri)
        np.testing.assert_array_equal(count, want_count)
        np.testing.assert_array_equal(np.asarray(polygons).view(np.uint8), np.asarray(want_polygons).view(np.uint8))
        np.testing.assert_array_equal(marks, want_marks)
    assert (np.asarray(every_plane(inside)[1]) == 3).all() and not np.asarray(clip_mask(inside, RES)).any()
    assert np.asarray(clip_mask(near, RES))[:100].all()


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_constraints_give_the_clipped_vertices(request, dtype):
    """Every used vertex of `clip_polygons`' polygons is the solution of its two constraints
    (`constrained_vertices`), position and barycentrics, to rounding: on random triangles across the
    near plane and the guard band, where most polygons gain vertices on one or two planes."""
    if dtype == jnp.float64:
        request.getfixturevalue("x64")
    rng = np.random.default_rng(6)
    tri = rng.normal(size=(3000, 3, 4)) * np.array([1, 1, 1, 0.5])
    tri[..., 3] += 0.3  # w around 0.3: about half the vertices behind the near plane
    tri[:1000, :, 0] *= np.where(rng.random((1000, 3)) < 0.5, 3e4, 1)  # some far past the guard band
    tri = jnp.asarray(tri, dtype)
    polygons, count, marks = clip_polygons(tri, RES)
    used = np.arange(8)[None, :] < np.asarray(count)[:, None]
    got = np.asarray(constrained_vertices(tri, marks, RES))
    want = np.asarray(polygons)
    bits = np.asarray(marks)[used]
    two = np.array([bin(m).count("1") for m in bits])
    assert (two == 2).all()  # every used vertex lies on exactly two constraints
    assert (bits >= 8).mean() > 0.3 and ((bits & 0b11110000) > 0).any()  # crossings of both kinds
    assert (np.asarray(count) > 4).any()
    # Positions relative to their triangle's largest coordinate, barycentrics as they are: both ways
    # round with the conditioning of the crossings (1e4 guard band coordinates against distances of 1).
    scale = np.concatenate([np.broadcast_to(np.abs(np.asarray(tri)).max(axis=(1, 2))[:, None, None], (3000, 8, 4)),
                            np.ones((3000, 8, 3))], axis=-1)
    tol = 2e-2 if dtype == jnp.float32 else 1e-10
    np.testing.assert_allclose((got / scale)[used], (want / scale)[used], rtol=0, atol=tol)
    assert not got[~used].any()


def _clip_step_np(verts, marks, count, d, plane):
    """One Sutherland-Hodgman step, polygon by polygon and vertex by vertex, in numpy of the polygons'
    dtype: each vertex inside the plane (`d >= 0`), then the crossing of its edge to the next vertex
    where that edge crosses, interpolated from its inside end as `v_in + t (v_out - v_in)` with
    `t = d_in / (d_in - d_out)` (0 where the difference is below the smallest normal). A vertex keeps
    its constraint bits; a crossing has those its edge's ends share, and the plane's, `8 << plane`."""
    out, out_marks, n = np.zeros_like(verts), np.zeros_like(marks), np.zeros(len(count), np.int32)
    for f, c in enumerate(count):
        emitted = []
        for i in range(c):
            a, b, da, db = verts[f, i], verts[f, (i + 1) % c], d[f, i], d[f, (i + 1) % c]
            if da >= 0:
                emitted.append((a, marks[f, i]))
            if (da >= 0) != (db >= 0):
                v_in, v_out, d_in, d_out = (a, b, da, db) if da >= 0 else (b, a, db, da)
                den = d_in - d_out
                t = d_in / den if abs(den) > np.finfo(verts.dtype).tiny else verts.dtype.type(0)
                shared = marks[f, i] & marks[f, (i + 1) % c]
                emitted.append((v_in + stable_mul_np(np.full_like(v_in, t), v_out - v_in), shared | 8 << plane))
        for j, (v, m) in enumerate(emitted):
            out[f, j], out_marks[f, j] = v, m
        n[f] = len(emitted)
    return out, out_marks, n


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_clip_step_is_sutherland_hodgman(request, dtype):
    """`_clip_against` gives the incremental algorithm's polygons and counts, bit for bit: through the
    five planes in turn, on triangles of vertices on the planes and one ulp to either side (counts 0
    to 6), and on random polygons of 0 to 7 vertices with distances of +-0, exact ties and both signs."""
    if dtype == jnp.float64:
        request.getfixturevalue("x64")
    rng = np.random.default_rng(5)
    verts = np.asarray(_about_the_planes(rng, dtype))
    # Subnormal coordinates (the ulps next to 0) as zeros of their sign: XLA:CPU flushes them.
    verts = np.where(np.abs(verts) < np.finfo(verts.dtype).tiny, np.copysign(0, verts), verts)
    polygons, count, marks = unclipped_polygons(jnp.asarray(verts[rng.integers(0, verts.shape[0], (1500, 3))]))
    step = jax.jit(_clip_against)
    seen = set()
    for number, plane in enumerate(_clip_planes(RES)):
        d = _distance(polygons, plane)
        want = _clip_step_np(*(np.asarray(a) for a in (polygons, marks, count, d)), number)
        polygons, marks, count = step(polygons, marks, count, d, number)
        np.testing.assert_array_equal(count, want[2])
        np.testing.assert_array_equal(np.asarray(polygons).view(np.uint8), want[0].view(np.uint8))
        np.testing.assert_array_equal(marks, want[1])
        seen |= set(np.asarray(count).tolist())
    assert {0, 3, 4, 5}.issubset(seen), seen
    # Random polygons of every count that can gain a vertex (up to 7: a clipped triangle has at most 8),
    # with the distances of a convex polygon (the sign changes at most twice around it) on a coarse
    # grid: exact ties, and zeros of both signs.
    n = 800
    polygons = jnp.asarray(rng.normal(size=(n, 8, 7)), dtype)
    count = rng.choice([0, 3, 4, 5, 6, 7], n)
    angle = 2 * np.pi * np.arange(8) / np.maximum(count, 1)[:, None] + rng.uniform(0, 2 * np.pi, (n, 1))
    d = np.round(4 * (np.cos(angle) + rng.uniform(-1.2, 1.2, (n, 1)))) / 4
    d = np.where((d == 0) & (rng.random((n, 8)) < 0.5), -0.0, d)
    count, d = jnp.asarray(count, jnp.int32), jnp.asarray(d, dtype)
    marks = jnp.asarray(rng.integers(0, 256, (n, 8)), jnp.int32)
    got = step(polygons, marks, count, d, 2)
    want = _clip_step_np(*(np.asarray(a) for a in (polygons, marks, count, d)), 2)
    assert int(want[2].max()) == 8
    for a, b in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a).view(np.uint8), b.view(np.uint8))


def test_triangles_wholly_outside_a_plane_change_nothing():
    """Triangles wholly behind the camera or wholly past the guard band, after a scene's: the frame is
    the scene's, bit for bit, and its gradient the scene's to float32 rounding, with and without
    `clip` (they are dropped, not clipped)."""
    pos, faces = _soup(7)
    extra = _soup(8, n=30)[0].reshape(30, 3, 4).copy()
    w = extra[..., 3].copy()
    extra[:15, :, 2], extra[:15, :, 3] = -0.5 * w[:15], -w[:15]  # behind the camera: z + w < 0
    extra[15:, :, 0] = 3e5 * w[15:]  # x / w far past the guard band
    assert np.asarray(cull_mask(jnp.asarray(extra), RES)).all()
    more_pos = np.concatenate([pos, extra.reshape(-1, 4)])
    more_faces = np.arange(len(more_pos)).reshape(-1, 3)
    ct = jax.random.normal(jax.random.key(7), RES + (7,))

    def render(p, f, clip):
        frags = jr.rasterize(p, f, resolution=RES, clip=clip)
        return jnp.sum(jnp.concatenate([frags.bary, frags.bary_screen, frags.depth[..., None]], -1) * ct), frags

    (_, want), g_want = jax.value_and_grad(render, has_aux=True)(jnp.asarray(pos), faces, True)
    assert (np.asarray(want.triangle_id) >= 0).mean() > 0.5
    for clip in (True, False):
        (_, got), g_got = jax.value_and_grad(render, has_aux=True)(jnp.asarray(more_pos), more_faces, clip)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(g_got[: len(pos)], g_want, rtol=1e-5, atol=1e-6 * np.abs(g_want).max())
        assert not np.asarray(g_got[len(pos) :]).any()


@pytest.mark.parametrize("seed", [0, 1])
def test_unclipped_path_equals_clipping_path(seed):
    """A frame that needs no clipping renders as through the clipping path: adding one triangle behind
    the camera (clipped away entirely) forces that path and changes nothing, gradients included."""
    pos, faces = _soup(seed)
    assert not clip_mask(jnp.asarray(pos)[faces], RES).any()
    behind = np.array([[0, 0, 0, -1], [1, 0, 0, -1], [0, 1, 0, -1]], np.float32)
    pos2, faces2 = np.concatenate([pos, behind]), np.concatenate([faces, len(pos) + np.arange(3)[None]])
    assert clip_mask(jnp.asarray(pos2)[faces2], RES).any()
    ct = jax.random.normal(jax.random.key(seed), RES + (7,))

    def render(p, f):
        frags = jr.rasterize(p, f, resolution=RES)
        loss = jnp.sum(jnp.concatenate([frags.bary, frags.bary_screen, frags.depth[..., None]], -1) * ct)
        return loss, frags

    (_, fast), g_fast = jax.value_and_grad(render, has_aux=True)(jnp.asarray(pos), faces)
    (_, clip), g_clip = jax.value_and_grad(render, has_aux=True)(jnp.asarray(pos2), faces2)
    assert (np.asarray(fast.triangle_id) >= 0).mean() > 0.5
    np.testing.assert_array_equal(fast.triangle_id, clip.triangle_id)
    np.testing.assert_array_equal(fast.depth, clip.depth)
    np.testing.assert_allclose(fast.bary, clip.bary, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.bary_screen, clip.bary_screen, rtol=0, atol=1e-6)
    np.testing.assert_allclose(g_fast, g_clip[: len(pos)], rtol=1e-5, atol=1e-5 * np.abs(g_fast).max())


def test_clipping_in_chunks_is_clipping_every_triangle(monkeypatch):
    """Only the triangles that need clipping are clipped, a chunk at a time: with chunks of 4, 13 of 40
    triangles scattered among them, the polygons are those of `clip_polygons` on every triangle, the
    live fan triangles are those of the clipped polygons, and the frame and its gradient are those of a
    single chunk, bit for bit."""
    pos, faces = _soup(3, n=40)
    tri = pos[faces]
    cut = np.random.default_rng(3).permutation(40)[:13]
    tri[cut[:7], 0, 3] = -0.4  # a vertex behind the camera
    tri[cut[7:], 1, :] *= np.array([3e5, 1, 1, 1], np.float32)  # far outside the guard band in x
    pos, faces = tri.reshape(-1, 4), np.arange(120).reshape(40, 3)
    tri = jnp.asarray(tri)
    np.testing.assert_array_equal(np.flatnonzero(clip_mask(tri, RES)), np.sort(cut))
    want_polygons, want_count, _ = clip_polygons(tri, RES)
    ct = jax.random.normal(jax.random.key(3), RES + (7,))

    def render(p):  # not `jr.rasterize`: its compiled program would be reused across chunk sizes
        frags = _rasterize._rasterize(p, faces, RES, False, True, _rasterize.resolve_stream)
        return jnp.sum(jnp.concatenate([frags.bary, frags.bary_screen, frags.depth[..., None]], -1) * ct), frags

    got = {}
    for chunk in (4, 64):
        monkeypatch.setattr(_rasterize, "_CLIP_CHUNK", chunk)
        sub = _rasterize._sub_triangles(tri, RES, False, True)
        polygons = sub.vertices.reshape(40, 8, 7)
        np.testing.assert_array_equal(polygons, want_polygons)
        fan = np.arange(MAX_SUB)[:, None] + 2 < np.asarray(want_count)[None, :]  # (slot, triangle)
        live = np.asarray(sub.live).reshape(MAX_SUB, 40)
        assert not (live & ~fan).any() and live[:, cut].any()
        got[chunk] = jax.jit(jax.value_and_grad(render, has_aux=True))(jnp.asarray(pos))  # traced afresh
    (_, a), ga = got[4]
    (_, b), gb = got[64]
    assert (np.asarray(a.triangle_id)[..., None] == cut).any()
    for x, y in zip(jax.tree.leaves((a, ga)), jax.tree.leaves((b, gb))):
        np.testing.assert_array_equal(x, y)


def _needs_clipping(where):
    """`_soup(5)` with one triangle that needs clipping: a vertex behind the near plane, or one far past
    the guard band in x."""
    pos, faces = _soup(5)
    pos = pos.copy()
    if where == "near":
        pos[3 * 7, 2:] = [-1.0, 0.5]  # z + w < 0
    else:
        pos[3 * 7 + 1, 0] *= 3e5
    assert int(clip_mask(jnp.asarray(pos)[faces], RES).sum()) == 1
    return pos, faces


def test_without_clipping_the_frames_and_gradients_are_the_default_ones():
    """`clip=False` on a scene that needs no clipping: the frame, the reference resolver's frame and
    the soft layers are those of the default, bit for bit; the gradient too, to float32 rounding (the
    default sets the triangles up inside its clipping loop, and sums the gradient in another order)."""
    pos, faces = _soup(4)
    ct = jax.random.normal(jax.random.key(4), RES + (7,))

    def render(p, clip):
        frags = jr.rasterize(p, faces, resolution=RES, clip=clip)
        return jnp.sum(jnp.concatenate([frags.bary, frags.bary_screen, frags.depth[..., None]], -1) * ct), frags

    (_, clipped), g_clipped = jax.value_and_grad(render, has_aux=True)(jnp.asarray(pos), True)
    (_, unclipped), g_unclipped = jax.value_and_grad(render, has_aux=True)(jnp.asarray(pos), False)
    assert (np.asarray(clipped.triangle_id) >= 0).mean() > 0.5
    reference = _rasterize.rasterize_reference(pos, faces, resolution=RES, clip=False)
    for a, b, c in zip(jax.tree.leaves(clipped), jax.tree.leaves(unclipped), jax.tree.leaves(reference)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(b, c)
    np.testing.assert_allclose(g_clipped, g_unclipped, rtol=1e-5, atol=1e-6 * np.abs(g_unclipped).max())
    layers = [jr.rasterize_layers(pos, faces, resolution=RES, layers=2, sigma=0.5, clip=clip) for clip in (True, False)]
    for a, b in zip(*(jax.tree.leaves(layer) for layer in layers)):
        np.testing.assert_array_equal(a, b)


def test_without_clipping_the_clipper_is_not_traced(monkeypatch):
    """`clip=False` traces no clipping code: with `clip_polygons` broken, it still renders."""

    def broken(*args):
        raise AssertionError("clip_polygons traced")

    monkeypatch.setattr(_rasterize, "clip_polygons", broken)
    pos, faces = _soup(6)
    frags = _rasterize._rasterize(pos, faces, RES, False, False, _rasterize.resolve_stream)  # traced afresh
    assert (np.asarray(frags.triangle_id) >= 0).any()
    with pytest.raises(AssertionError, match="clip_polygons traced"):
        _rasterize._rasterize(pos, faces, RES, False, True, _rasterize.resolve_stream)


@pytest.mark.parametrize("where", ["near", "guard"])
def test_without_clipping_a_triangle_that_needs_it_raises(where):
    """A frame with a triangle that needs clipping raises under `clip=False`, under `jit` too, never a
    wrong image; by default it is clipped."""
    pos, faces = _needs_clipping(where)
    frame = jax.jit(lambda p, clip: jr.rasterize(p, faces, resolution=RES, clip=clip).depth, static_argnums=1)
    assert np.isfinite(np.asarray(frame(pos, True))).all()
    with pytest.raises(Exception, match="a triangle needs clipping"):
        frame(pos, False).block_until_ready()


def test_without_clipping_layers_render_and_renderer_raise_too():
    """`clip` reaches the rasterizer from `rasterize_layers`, `render` and `renderer`."""
    pos, faces = _needs_clipping("near")
    colors = jnp.ones((len(pos), 3))
    shaders = (lambda a, u: (a["p"], a["c"]), lambda v, u: v)
    attributes = {"p": jnp.asarray(pos), "c": colors}
    calls = [
        lambda: jr.rasterize_layers(pos, faces, resolution=RES, layers=2, clip=False).fragments.depth,
        lambda: jr.render(*shaders, attributes, faces, None, resolution=RES, clip=False),
        lambda: jr.renderer(*shaders, attributes, faces, None, where=lambda a, u: a["c"], resolution=RES, clip=False)(colors),
    ]
    for call in calls:
        with pytest.raises(Exception, match="a triangle needs clipping"):
            call().block_until_ready()
    with pytest.raises(TypeError, match="clip must be a bool"):
        jr.rasterize(pos, faces, resolution=RES, clip=None)
