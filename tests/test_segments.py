"""`draw_segments` and `wireframe` against a pure-Python incremental Bresenham reference."""

import functools
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxraster._segments import _segment_pixels, _unique_edges, draw_segments, wireframe


# ----------------------------------------------------------------------------------------
# Reference: the literal incremental algorithm.


def bresenham_first_octant(dx, dy):
    """Yields the offsets `(i, k)` of the incremental integer Bresenham for `0 <= dy <= dx`."""
    d = 2 * dy - dx
    k = 0
    for i in range(dx + 1):
        yield i, k
        if d > 0:
            k += 1
            d -= 2 * dx
        d += 2 * dy


def bresenham(p0, p1):
    """All pixels `(x, y)` of the segment, in drawing order from `p0`.

    The octant is reduced to the first one by swapping x/y for steep segments and
    mirroring negative directions, then the offsets are mapped back.
    """
    (x0, y0), (x1, y1) = p0, p1
    dx, dy = x1 - x0, y1 - y0
    steep = abs(dy) > abs(dx)
    major, minor = (dy, dx) if steep else (dx, dy)
    s_major = -1 if major < 0 else 1
    s_minor = -1 if minor < 0 else 1
    pixels = []
    for i, k in bresenham_first_octant(abs(major), abs(minor)):
        if steep:
            pixels.append((x0 + s_minor * k, y0 + s_major * i))
        else:
            pixels.append((x0 + s_major * i, y0 + s_minor * k))
    return pixels


def on_screen(pixels, resolution):
    height, width = resolution
    return [(x, y) for x, y in pixels if 0 <= x < width and 0 <= y < height]


def reference_color(pixel, p0, p1, c0, c1):
    d = np.subtract(p1, p0, dtype=np.float64)
    u = np.subtract(pixel, p0, dtype=np.float64)
    length2 = d @ d
    alpha = 0.0 if length2 == 0 else min(max((u @ d) / length2, 0.0), 1.0)
    return (1 - alpha) * np.asarray(c0, np.float64) + alpha * np.asarray(c1, np.float64)


def reference_image(p0, p1, c0, c1, resolution, image=None):
    """Paints the segments one after the other (later overwrites earlier)."""
    height, width = resolution
    out = np.zeros((height, width, c0.shape[1])) if image is None else np.array(image, np.float64)
    for n in range(len(p0)):
        for x, y in on_screen(bresenham(tuple(p0[n]), tuple(p1[n])), resolution):
            out[y, x] = reference_color((x, y), p0[n], p1[n], c0[n], c1[n])
    return out


# ----------------------------------------------------------------------------------------
# Helpers.


def int32(a):
    return jnp.asarray(np.asarray(a, np.int32))


def f32(a):
    return jnp.asarray(np.asarray(a, np.float32))


CHUNK = 128  # segments per compiled batch in `check_segments`


@functools.partial(jax.jit, static_argnums=4)
def _pixels_and_images(p0, p1, c0, c1, resolution):
    """`_segment_pixels` of all segments, and each segment drawn alone (vmapped)."""

    def draw_one(p0, p1, c0, c1):
        return draw_segments(p0[None], p1[None], c0[None], c1[None], resolution=resolution)

    return _segment_pixels(p0, p1, resolution=resolution), jax.vmap(draw_one)(p0, p1, c0, c1)


def check_segments(p0, p1, resolution=(32, 32), seed=0):
    """Each segment on its own: ordered pixel list and drawn colors match the reference."""
    p0, p1 = np.asarray(p0, np.int32), np.asarray(p1, np.int32)
    rng = np.random.default_rng(seed)
    c0, c1 = rng.uniform(size=(2, len(p0), 3)).astype(np.float32)
    for start in range(0, len(p0), CHUNK):
        chunk = slice(start, start + CHUNK)
        pad = CHUNK - len(p0[chunk])  # pad with copies so that every call has one shape
        args = [np.concatenate([a[chunk], np.repeat(a[:1], pad, axis=0)]) for a in (p0, p1, c0, c1)]
        (x, y, on), images = _pixels_and_images(*map(jnp.asarray, args), resolution)
        x, y, on, images = map(np.asarray, (x, y, on, images))
        for n in range(CHUNK - pad):
            a, b = p0[start + n], p1[start + n]
            expected = on_screen(bresenham(tuple(a), tuple(b)), resolution)
            assert list(zip(x[n][on[n]].tolist(), y[n][on[n]].tolist())) == expected, (a, b)
            want = reference_image(*(arg[n : n + 1] for arg in args), resolution)
            np.testing.assert_allclose(images[n], want, rtol=0, atol=1e-6, err_msg=f"{a} {b}")


def assert_same_drawing(actual, desired):
    """Identical drawn pixels, colors within float32 rounding (XLA may fuse differently)."""
    actual, desired = np.asarray(actual), np.asarray(desired)
    np.testing.assert_array_equal(actual != 0, desired != 0)
    np.testing.assert_allclose(actual, desired, rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------------------
# Pixels of single segments.

# Inside every octant, on every octant boundary (axes, diagonals) and with ties D == 0.
DELTAS = [
    (9, 4), (4, 9), (-4, 9), (-9, 4), (-9, -4), (-4, -9), (4, -9), (9, -4),
    (10, 0), (0, 10), (-10, 0), (0, -10), (7, 7), (-7, 7), (-7, -7), (7, -7),
    (4, 2), (2, 4), (-4, 2), (-2, 4), (-4, -2), (-2, -4), (4, -2), (2, -4),
    (12, 3), (3, -12), (11, 10), (-10, 11), (13, 1), (1, 13), (-13, -1), (-1, -13),
]  # fmt: skip


def test_octants_and_boundaries():
    start = np.array([[16, 15], [3, 28], [0, 0]])
    p0 = np.repeat(start, len(DELTAS), axis=0)
    p1 = p0 + np.tile(np.array(DELTAS), (len(start), 1))
    check_segments(p0, p1)


def test_start_point_matters_on_ties():
    # D == 0 does not step, so a segment and its reverse differ; both match the reference.
    a, b = (2, 1), (6, 3)
    assert set(bresenham(a, b)) != set(bresenham(b, a))
    check_segments([a, b], [b, a])


def test_points_and_axis_aligned():
    p0 = [(5, 5), (0, 0), (31, 31), (-1, 3), (40, 40), (3, 0), (3, 31), (0, 7), (-5, 7), (3, -9), (31, 0)]
    p1 = [(5, 5), (0, 0), (31, 31), (-1, 3), (40, 40), (3, 31), (3, 0), (31, 7), (40, 7), (3, 40), (0, 31)]
    check_segments(p0, p1)


def test_off_screen_endpoints():
    p0 = [(-20, -7), (-30, 10), (10, -40), (-5, -5), (50, 50), (-10, 20), (40, -3), (-3, -3), (17, 5), (-9, 40)]
    p1 = [(50, 40), (40, 12), (14, 60), (-1, 40), (60, -10), (20, -10), (-9, 20), (36, -1), (-40, 9), (40, 20)]
    check_segments(p0, p1)


def test_very_long_segments():
    big = 10**5
    # 2 * dy * i reaches 8e10 here, far beyond int32.
    p0 = [(-big, 3), (-big, -big + 7), (5, big), (big, -big + 20), (big + 3, 10), (-big, big)]
    p1 = [(big, 29), (big, big - 2), (21, -big), (-big + 11, big), (-big, 12), (big, -big + 1)]
    check_segments(p0, p1)


def test_coordinate_limit():
    # The loop reference would take 2**29 steps; the exact big-integer closed form of the
    # same rule (validated against the loop by the tests above) gives the on-screen pixels.
    lim = 2**28
    p0, p1 = (-lim, -lim + 10), (lim - 1, lim - 1)
    da, db = p1[0] - p0[0], p1[1] - p0[1]
    expected = []
    for i in range(lim - 8, lim + 40):
        x, y = p0[0] + i, p0[1] + (2 * db * i + da - 1) // (2 * da)
        if 0 <= x < 32 and 0 <= y < 32:
            expected.append((x, y))
    x, y, on = map(np.asarray, _segment_pixels(int32([p0]), int32([p1]), resolution=(32, 32)))
    assert expected and list(zip(x[0][on[0]].tolist(), y[0][on[0]].tolist())) == expected
    with pytest.raises(eqx.EquinoxRuntimeError, match="2\\*\\*28"):
        draw_segments(int32([(lim, 0)]), int32([(0, 0)]), f32([[1.0]]), f32([[1.0]]), resolution=(8, 8))


def test_random_segments():
    rng = np.random.default_rng(1)
    resolution = (24, 40)
    p0 = rng.integers(-30, 70, size=(1500, 2))
    p1 = rng.integers(-30, 70, size=(1500, 2))
    # Some short ones near the screen, some long ones far away.
    p1[:300] = p0[:300] + rng.integers(-4, 5, size=(300, 2))
    p0[-100:] = rng.integers(-5000, 5000, size=(100, 2))
    check_segments(p0, p1, resolution, seed=1)


# ----------------------------------------------------------------------------------------
# Images: overlap, background, mask, dtypes, jit, gradients.


def test_overlap_later_overwrites():
    rng = np.random.default_rng(2)
    resolution = (20, 28)
    p0, p1 = rng.integers(-10, 38, size=(2, 300, 2))
    c0, c1 = rng.uniform(size=(2, 300, 4)).astype(np.float32)
    background = rng.uniform(size=(20, 28, 4)).astype(np.float32)
    out = draw_segments(int32(p0), int32(p1), f32(c0), f32(c1), resolution=resolution, image=f32(background))
    want = reference_image(p0, p1, c0, c1, resolution, image=background)
    np.testing.assert_allclose(np.asarray(out), want, rtol=0, atol=1e-6)
    keep = rng.uniform(size=300) < 0.5
    out = draw_segments(int32(p0), int32(p1), f32(c0), f32(c1), resolution=resolution, mask=jnp.asarray(keep))
    want = reference_image(p0[keep], p1[keep], c0[keep], c1[keep], resolution)
    np.testing.assert_allclose(np.asarray(out), want, rtol=0, atol=1e-6)


def test_no_segments():
    image = f32(np.full((4, 5, 2), 0.25))
    out = draw_segments(int32(np.zeros((0, 2))), int32(np.zeros((0, 2))), f32(np.zeros((0, 2))),
                        f32(np.zeros((0, 2))), resolution=(4, 5), image=image)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(out), np.asarray(image))


def test_float64_colors():
    p0, p1 = np.array([(1, 2), (30, 1), (-9, 40)]), np.array([(29, 20), (2, 27), (40, -3)])
    c0, c1 = np.random.default_rng(3).uniform(size=(2, 3, 2))
    with jax.enable_x64(True):
        out = draw_segments(int32(p0), int32(p1), jnp.asarray(c0), jnp.asarray(c1), resolution=(31, 32))
        assert out.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(out), reference_image(p0, p1, c0, c1, (31, 32)), rtol=0, atol=1e-12)
    out32 = draw_segments(int32(p0), int32(p1), f32(c0), f32(c1), resolution=(31, 32))
    assert out32.dtype == jnp.float32


def scene_with_clipping():
    """Two faces (6 edges) with a vertex behind the camera and one with w = 0."""
    eye = np.array([[-2, -2, -4, 1], [2, -2, -4, 1], [0, 2, 0.5, 1], [1, 1, -1, 1]])
    pos = f32(eye @ perspective().T).at[3, 3].set(0.0)
    colors = f32(np.random.default_rng(7).uniform(size=(4, 3)))
    return pos, int32([[0, 1, 2], [0, 1, 3]]), colors


def test_jit_matches_eager():
    # Same shapes (6 segments, 16 x 16) for both ops, so eager dispatch compiles less.
    rng = np.random.default_rng(4)
    args = [int32(a) for a in rng.integers(-8, 24, size=(2, 6, 2))] + [f32(c) for c in rng.uniform(size=(2, 6, 3))]
    pos, faces, colors = scene_with_clipping()
    jitted = draw_segments(*args, resolution=(16, 16))
    jitted_wire = wireframe(pos, faces, resolution=(16, 16), colors=colors)
    with jax.disable_jit():
        eager = draw_segments(*args, resolution=(16, 16))
        eager_wire = wireframe(pos, faces, resolution=(16, 16), colors=colors)
    assert_same_drawing(jitted, eager)
    assert_same_drawing(jitted_wire, eager_wire)
    assert np.asarray(jitted).any() and np.asarray(jitted_wire).any()


def test_traces_once():
    rng = np.random.default_rng(8)
    c = f32(rng.uniform(size=(6, 3)))
    counted = eqx.filter_jit(eqx.debug.assert_max_traces(draw_segments, max_traces=1))
    for _ in range(3):
        p0, p1 = (int32(a) for a in rng.integers(-8, 24, size=(2, 6, 2)))
        counted(p0, p1, c, c, resolution=(16, 16), depth_bias=jnp.float32(rng.uniform()))


def test_linear_and_finite_gradient_in_colors():
    rng = np.random.default_rng(5)
    p0 = int32(np.concatenate([rng.integers(-10, 40, size=(40, 2)), [(4, 4), (-3, -3)]]))
    p1 = int32(np.concatenate([rng.integers(-10, 40, size=(40, 2)), [(4, 4), (-3, -3)]]))  # zero-length last
    c0, c1, t0, t1 = (f32(c) for c in rng.uniform(size=(4, 42, 3)))
    weights = f32(rng.normal(size=(32, 32, 3)))

    def draw(c0, c1):
        return draw_segments(p0, p1, c0, c1, resolution=(32, 32))

    grads = jax.grad(lambda c0, c1: jnp.sum(weights * draw(c0, c1)), argnums=(0, 1))(c0, c1)
    assert all(bool(jnp.isfinite(g).all()) for g in grads)
    assert float(jnp.abs(grads[0]).sum()) > 0
    # The image is linear in the colors: its JVP is the image drawn with the tangents.
    _, tangent = jax.jvp(draw, (c0, c1), (t0, t1))
    np.testing.assert_allclose(np.asarray(tangent), np.asarray(draw(t0, t1)), rtol=0, atol=1e-6)


def test_validation_errors():
    p, c = int32([(0, 0)]), f32([[1.0, 1.0, 1.0]])
    res = (4, 4)
    with pytest.raises(ValueError, match="p0"):
        draw_segments(int32([0, 0]), p, c, c, resolution=res)
    with pytest.raises(ValueError, match="p1"):
        draw_segments(p, int32([(0, 0), (1, 1)]), c, c, resolution=res)
    with pytest.raises(TypeError, match="p0"):
        draw_segments(f32([(0, 0)]), p, c, c, resolution=res)
    with pytest.raises(TypeError, match="c0"):
        draw_segments(p, p, int32([[1, 1, 1]]), c, resolution=res)
    with pytest.raises(ValueError, match="c1"):
        draw_segments(p, p, c, f32([[1.0, 1.0]]), resolution=res)
    for bad in [4, (0, 4), (4.0, 4), (4,)]:
        with pytest.raises(ValueError, match="resolution"):
            draw_segments(p, p, c, c, resolution=bad)
    with pytest.raises(ValueError, match="image"):
        draw_segments(p, p, c, c, resolution=res, image=f32(np.zeros((4, 4, 2))))
    with pytest.raises(TypeError, match="mask"):
        draw_segments(p, p, c, c, resolution=res, mask=int32([1]))
    with pytest.raises(ValueError, match="z0"):
        draw_segments(p, p, c, c, resolution=res, depth=f32(np.ones((4, 4))))
    with pytest.raises(ValueError, match="z0"):
        draw_segments(p, p, c, c, resolution=res, z0=f32([0.0]), z1=f32([0.0]))
    with pytest.raises(ValueError, match="depth"):
        draw_segments(p, p, c, c, resolution=res, depth=f32(np.ones((4, 5))), z0=f32([0.0]), z1=f32([0.0]))
    with jax.enable_x64(True):
        c64, d64 = jnp.ones((1, 3), jnp.float64), jnp.ones((4, 4), jnp.float64)
        with pytest.raises(TypeError, match="c1"):
            draw_segments(p, p, c, c64, resolution=res)
        with pytest.raises(TypeError, match="image"):
            draw_segments(p, p, c, c, resolution=res, image=jnp.zeros((4, 4, 3), jnp.float64))
        with pytest.raises(TypeError, match="z0"):
            draw_segments(p, p, c, c, resolution=res, depth=d64, z0=f32([0.0]), z1=f32([0.0]))
        with pytest.raises(TypeError, match="depth"):
            wireframe(f32(np.ones((3, 4))), int32([[0, 1, 2]]), resolution=res, depth=d64)
    with pytest.raises(ValueError, match="depth_bias"):
        draw_segments(p, p, c, c, resolution=res, depth_bias=f32([0.0, 1.0]))
    with pytest.raises(ValueError, match="faces"):
        wireframe(f32(np.ones((3, 4))), int32([0, 1, 2]), resolution=res)
    with pytest.raises(TypeError, match="faces"):
        wireframe(f32(np.ones((3, 4))), f32([[0, 1, 2]]), resolution=res)
    with pytest.raises(eqx.EquinoxRuntimeError, match="faces"):
        wireframe(f32(np.ones((3, 4))), int32([[0, 1, 3]]), resolution=res)
    with pytest.raises(eqx.EquinoxRuntimeError, match="pos_clip"):
        wireframe(f32(np.ones((3, 4))).at[1, 0].set(np.nan), int32([[0, 1, 2]]), resolution=res)
    with pytest.raises(ValueError, match="pos_clip"):
        wireframe(f32(np.ones((3, 3))), int32([[0, 1, 2]]), resolution=res)
    with pytest.raises(ValueError, match="colors"):
        wireframe(f32(np.ones((3, 4))), int32([[0, 1, 2]]), resolution=res, colors=f32(np.ones((2, 3))))


# ----------------------------------------------------------------------------------------
# Depth test.


def test_depth_test():
    resolution = (8, 16)
    depth = np.full(resolution, 1.0, np.float32)
    depth[:, 8:] = 0.5
    ones = f32(np.ones((1, 1)))

    def draw(z0, z1, row, bias=0.0):
        return draw_segments(int32([(0, row)]), int32([(15, row)]), ones, ones, resolution=resolution,
                             depth=f32(depth), z0=f32([z0]), z1=f32([z1]), depth_bias=bias)  # fmt: skip

    image, new_depth = draw(0.5, 0.5, 3)  # equal depth is not nearer
    np.testing.assert_array_equal(np.asarray(image)[3, :, 0], [1.0] * 8 + [0.0] * 8)
    np.testing.assert_array_equal(np.asarray(new_depth)[3], [0.5] * 16)
    np.testing.assert_array_equal(np.asarray(new_depth)[4], depth[4])
    image, _ = draw(0.5 + 1e-5, 0.5 + 1e-5, 3, bias=1e-4)  # bias lets it through
    assert np.asarray(image)[3, :, 0].all()
    # Interpolated depth 0..1 along the row against 1.0 | 0.5.
    image, new_depth = draw(0.0, 1.0, 5)
    z = np.arange(16) / 15
    drawn = z < depth[5]
    np.testing.assert_array_equal(np.asarray(image)[5, :, 0] > 0, drawn)
    np.testing.assert_allclose(np.asarray(new_depth)[5], np.where(drawn, z, depth[5]), atol=1e-6)


def test_depth_nearest_wins_and_ties_go_later():
    resolution = (8, 8)
    p0, p1 = int32([(0, 4), (4, 0), (0, 2), (0, 2)]), int32([(7, 4), (4, 7), (7, 2), (7, 2)])
    c = f32(np.eye(4))
    z = f32([0.2, 0.6, 0.3, 0.3])
    depth = f32(np.ones(resolution))
    image, new_depth = draw_segments(p0, p1, c, c, resolution=resolution, depth=depth, z0=z, z1=z)
    image = np.asarray(image)
    np.testing.assert_array_equal(image[4, 4], [1, 0, 0, 0])  # nearer segment 0 beats later segment 1
    np.testing.assert_array_equal(image[6, 4], [0, 1, 0, 0])
    np.testing.assert_array_equal(image[2, 3], [0, 0, 0, 1])  # exact tie: later segment 3
    assert float(new_depth[4, 4]) == pytest.approx(0.2)
    # Reversing the order keeps the nearest.
    image, _ = draw_segments(p0[::-1], p1[::-1], c[::-1], c[::-1], resolution=resolution, depth=depth,
                             z0=z[::-1], z1=z[::-1])  # fmt: skip
    np.testing.assert_array_equal(np.asarray(image)[4, 4], [1, 0, 0, 0])


# ----------------------------------------------------------------------------------------
# Wireframe.


def perspective(near=1.0, far=10.0):
    """OpenGL projection with a 90 degree field of view."""
    a, b = -(far + near) / (far - near), -2 * far * near / (far - near)
    return np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, a, b], [0, 0, -1, 0]], np.float64)


def reference_wireframe(pos_clip, faces, colors, resolution):
    """Dedupe, near-clip, project and paint the edges with the loop reference (float64)."""
    height, width = resolution
    pairs = [(a, b) for f in faces.tolist() for a, b in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])]]
    edges = sorted({(min(a, b), max(a, b)) for a, b in pairs})
    p0s, p1s, c0s, c1s = [], [], [], []
    for a, b in edges:
        p, q = pos_clip[a].astype(np.float64), pos_clip[b].astype(np.float64)
        cp, cq = colors[a].astype(np.float64), colors[b].astype(np.float64)
        dp, dq = p[2] + p[3], q[2] + q[3]
        if dp < 0 and dq < 0:
            continue
        if (dp < 0) != (dq < 0):
            t = dp / (dp - dq)
            cut, c_cut = p + t * (q - p), cp + t * (cq - cp)
            if dp < 0:
                p, cp = cut, c_cut
            else:
                q, cq = cut, c_cut
        for v, c, ps, cs in [(p, cp, p0s, c0s), (q, cq, p1s, c1s)]:
            ps.append((int(np.floor((v[0] / v[3] + 1) * width / 2)), int(np.floor((1 - v[1] / v[3]) * height / 2))))
            cs.append(c)
    if not p0s:
        return np.zeros((height, width, colors.shape[1]))
    return reference_image(np.array(p0s), np.array(p1s), np.array(c0s), np.array(c1s), resolution)


def test_unique_edges():
    tetrahedron = int32([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    edges, first = _unique_edges(tetrahedron)
    assert int(first.sum()) == 6
    unique = sorted(map(tuple, np.asarray(edges)[np.asarray(first)].tolist()))
    assert unique == list(itertools.combinations(range(4), 2))
    _, first = _unique_edges(int32([[0, 1, 2], [2, 1, 0], [0, 1, 2]]))  # repeated faces
    assert int(first.sum()) == 3


def test_shared_edge_drawn_once():
    # Quad of two triangles; the diagonal (2,1)-(6,3) is a tie case, so drawing it in both
    # directions would add pixels.
    resolution = (8, 8)
    pixels = np.array([(2, 1), (6, 1), (6, 3), (2, 5)])
    xy = np.stack([(pixels[:, 0] + 0.5) / 4 - 1, 1 - (pixels[:, 1] + 0.5) / 4], axis=-1)
    pos = f32(np.concatenate([xy, np.zeros((4, 1)), np.ones((4, 1))], axis=-1))
    faces = int32([[0, 2, 1], [0, 3, 2]])
    out = np.asarray(wireframe(pos, faces, resolution=resolution))
    edges = [(0, 1), (0, 2), (0, 3), (1, 2), (2, 3)]
    lo, hi = np.array(edges).T
    want = reference_image(pixels[lo], pixels[hi], np.ones((5, 3)), np.ones((5, 3)), resolution)
    np.testing.assert_array_equal(out, want)
    assert set(bresenham((2, 1), (6, 3))) != set(bresenham((6, 3), (2, 1)))
    drawn = {p for a, b in edges for p in bresenham(tuple(pixels[a]), tuple(pixels[b]))}
    assert int(out[..., 0].sum()) == len(drawn)


def test_wireframe_random_scenes():
    rng = np.random.default_rng(6)
    resolution = (24, 32)
    with jax.enable_x64(True):
        for _ in range(4):
            eye = rng.uniform([-3, -3, -6], [3, 3, 1.5], size=(12, 3))  # some behind the camera (z > 0)
            pos = np.concatenate([eye, np.ones((12, 1))], axis=-1) @ perspective().T
            faces = rng.integers(0, 12, size=(10, 3))
            colors = rng.uniform(size=(12, 2))
            out = wireframe(jnp.asarray(pos), int32(faces), resolution=resolution, colors=jnp.asarray(colors))
            assert out.dtype == jnp.float64
            want = reference_wireframe(pos, faces, colors, resolution)
            np.testing.assert_allclose(np.asarray(out), want, rtol=0, atol=1e-10)


def test_triangle_behind_camera_draws_nothing():
    for z_eye in [1.0, -0.5]:  # behind the camera, and between camera and near plane
        eye = np.array([[-1, -1, z_eye, 1], [1, -1, z_eye, 1], [0, 1, z_eye, 1]])
        pos = f32(eye @ perspective().T)
        out = wireframe(pos, int32([[0, 1, 2]]), resolution=(16, 16))
        assert not np.asarray(out).any()


def test_near_plane_crossing_edge():
    resolution = (32, 32)
    # From 3 units in front to 2 units behind the camera; the near plane is at 1.
    eye = np.array([[0.3, -0.35, -3.0, 1.0], [-0.7, 0.55, 2.0, 1.0]])
    pos = eye @ perspective().T
    colors = np.array([[1.0, 0.0], [0.0, 1.0]])
    out = np.asarray(wireframe(f32(pos), int32([[0, 1, 1]]), resolution=resolution, colors=f32(colors)))
    want = reference_wireframe(pos, np.array([[0, 1, 1]]), colors, resolution)
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-6)
    # Visible part: front vertex at column 17 to the near-plane point (x/w = -0.1) at column
    # 14. Dividing the back vertex by its w < 0 would instead land right of the front vertex.
    cols = np.nonzero(out.any(axis=(0, 2)))[0]
    front = int(np.floor((pos[0, 0] / pos[0, 3] + 1) * 16))
    assert cols.max() == front and cols.min() < front
    naive = int(np.floor((pos[1, 0] / pos[1, 3] + 1) * 16))
    assert naive > front
    assert 0.0 < out[..., 1].max() < 1.0  # clipped endpoint color is interpolated


def test_wireframe_depth_and_dtypes():
    resolution = (16, 16)
    eye = np.array([[-2, -2, -4, 1], [2, -2, -4, 1], [0, 2, -4, 1]])
    pos = eye @ perspective().T
    z_window = 0.5 * pos[0, 2] / pos[0, 3] + 0.5
    for dtype, enable in [(np.float32, False), (np.float64, True)]:
        with jax.enable_x64(enable):
            p = jnp.asarray(pos.astype(dtype))
            plain = wireframe(p, int32([[0, 1, 2]]), resolution=resolution)
            assert plain.dtype == dtype and plain.shape == (16, 16, 3)
            drawn = np.asarray(plain).any(axis=-1)

            def tested(offset, bias):
                depth = np.full(resolution, z_window + offset, dtype)
                bias = jnp.asarray(bias, dtype)
                image, new_depth = wireframe(p, int32([[0, 1, 2]]), resolution=resolution, depth=jnp.asarray(depth),
                                             depth_bias=bias)  # fmt: skip
                return image, np.asarray(new_depth), depth

            image, new_depth, depth = tested(0.01, 0.0)  # depth buffer behind the triangle
            np.testing.assert_array_equal(np.asarray(image), np.asarray(plain))
            np.testing.assert_allclose(new_depth[drawn], z_window, rtol=1e-5)
            np.testing.assert_array_equal(new_depth[~drawn], depth[~drawn])
            image, _, _ = tested(-0.01, 0.0)  # depth buffer in front
            assert not np.asarray(image).any()
            image, _, _ = tested(-0.01, 0.02)
            np.testing.assert_array_equal(np.asarray(image), np.asarray(plain))


def test_wireframe_finite_gradients():
    pos, faces, colors = scene_with_clipping()

    def loss(pos, colors):
        return jnp.sum(wireframe(pos, faces, resolution=(16, 16), colors=colors) ** 2)

    g_pos, g_colors = jax.grad(loss, argnums=(0, 1))(pos, colors)
    assert bool(jnp.isfinite(g_pos).all()) and bool(jnp.isfinite(g_colors).all())
    assert float(jnp.abs(g_colors).sum()) > 0
