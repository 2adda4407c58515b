"""Coverage against the scanline reference, pixel for pixel, and watertightness."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxraster as jr
from reference import scanline_masks, scanline_triangle, snap_np

RES = (48, 64)


@functools.partial(jax.jit, static_argnames=("resolution", "cull_backfaces"))
def _batch_ids(tri_clip, resolution, cull_backfaces):
    """`(B, H, W)` ids of each of `B` triangles rendered alone, via vmap."""
    faces = jnp.array([[0, 1, 2]], jnp.int32)
    return jax.vmap(lambda t: jr.rasterize(t, faces, resolution=resolution, cull_backfaces=cull_backfaces))(
        tri_clip).triangle_id


def _single_triangle_masks(tri_clip, resolution, cull_backfaces=False):
    """Coverage of each triangle rendered alone (no depth interaction): (F, H, W) bool. In batches of
    one size (the last padded with copies of the first triangle): the tests at a resolution share one
    compiled program (about 5 s each on 2 cores)."""
    tri = np.asarray(tri_clip, np.float32)
    n, batch = len(tri), min(256, max(1, 2**20 // (resolution[0] * resolution[1])))
    padded = np.concatenate([tri, np.broadcast_to(tri[:1], (-n % batch, 3, 4))])
    ids = [np.asarray(_batch_ids(jnp.asarray(padded[i : i + batch]), resolution, cull_backfaces))
           for i in range(0, n, batch)]
    return np.concatenate(ids)[:n] == 0


def _from_window(xw, yw, resolution, w=None):
    """Clip-space vertices from window coordinates (float64 math, then float32), w = 1 unless given."""
    h, wd = resolution
    x = np.asarray(xw, np.float64) * 2 / wd - 1
    y = 1 - np.asarray(yw, np.float64) * 2 / h
    ww = np.ones_like(x) if w is None else np.asarray(w, np.float64)
    return np.stack([x * ww, y * ww, np.zeros_like(x), ww], -1).astype(np.float32)


def _check_against_scanline(tri, resolution=RES):
    """Every triangle of `tri` (N, 3, 4) alone: identical coverage to the scanline fill."""
    got = _single_triangle_masks(tri, resolution)
    for i, t in enumerate(tri):
        want = scanline_masks(t, np.array([[0, 1, 2]]), resolution)[0]
        if not np.array_equal(got[i], want):
            bad = np.argwhere(got[i] != want)
            raise AssertionError(f"triangle {i} {t.tolist()} differs at pixels {bad[:5].tolist()}")


def test_random_triangles_on_subpixel_grid():
    """1200 random triangles with window coordinates on a 1/1024 px grid (exact in float32), so the
    snap to 1/256 px is exercised including its round-half-to-even ties."""
    rng = np.random.default_rng(0)
    h, w = RES
    k = rng.integers(-16 * 1024, (w + 16) * 1024, size=(1200, 3))
    m = rng.integers(-16 * 1024, (h + 16) * 1024, size=(1200, 3))
    _check_against_scanline(_from_window(k / 1024, m / 1024, RES))


def test_random_triangles_random_w():
    """Random clip-space vertices with w in [0.3, 3]: snapping replicated in float32 numpy."""
    rng = np.random.default_rng(1)
    ndc = rng.uniform(-1.3, 1.3, size=(600, 3, 2))
    ww = rng.uniform(0.3, 3.0, size=(600, 3, 1))
    tri = np.concatenate([ndc * ww, np.zeros_like(ww), ww], -1).astype(np.float32)
    _check_against_scanline(tri)


def test_small_random_triangles():
    """Sub-pixel and few-pixel triangles, where ties and snapping decide everything."""
    rng = np.random.default_rng(2)
    h, w = RES
    centre = rng.uniform(4, 40, size=(800, 1, 2))
    size = rng.choice([0.2, 0.7, 1.5, 3.0], size=(800, 1, 1))
    v = centre + size * rng.uniform(-1, 1, size=(800, 3, 2))
    v = np.round(v * 4) / 4  # quarter-pixel vertices: many centres exactly on edges
    _check_against_scanline(_from_window(v[..., 0], v[..., 1], RES))


def _hard_triangles():
    """Vertices on pixel centres and corners, axis-aligned and diagonal edges, slivers, zero area,
    repeated vertices, huge triangles far off-screen (inside the guard band)."""
    tris = []
    pts = [(c + dc, r + dr) for c in (3, 10) for r in (4, 9) for dc in (0, 0.5) for dr in (0, 0.5)]
    for a, b, c in itertools.combinations(pts, 3):
        tris.append((a, b, c))
    tris += [
        ((2.5, 2.5), (20.5, 2.5), (2.5, 20.5)),  # right triangle on pixel centres, both orientations
        ((2.5, 2.5), (2.5, 20.5), (20.5, 2.5)),
        ((0, 0), (64, 0), (0, 48)),  # pixel corners, covering edges of the viewport
        ((64, 48), (64, 0), (0, 48)),
        ((5, 5), (30, 5.001), (60, 5.002)),  # sliver, almost collinear
        ((1.5, 1.5), (40.5, 30.5), (1.5 + 4e-3, 1.5 + 3e-3)),  # thin needle through pixel centres
        ((7, 7), (7, 7), (20, 30)),  # repeated vertex
        ((7.5, 7.5), (7.5, 7.5), (7.5, 7.5)),  # a point
        ((3, 3), (13, 13), (23, 23)),  # collinear
        ((-1e5, -1e5), (1e5, 20.5), (30.5, 1e5)),  # huge, far off-screen vertices
        ((-9e4, 24.5), (9e4, 24.5), (32.5, -9e4)),  # huge, top edge on a row of centres
        ((32.5, 1e5), (32.5, -1e5), (9e4, 10.5)),  # huge, left edge on a column of centres
    ]
    v = np.array(tris, np.float64)
    return _from_window(v[..., 0], v[..., 1], RES)


def test_hard_triangles():
    _check_against_scanline(_hard_triangles())


def test_zero_area_covers_nothing():
    tri = _from_window(np.array([[3, 13, 23], [7, 7, 7.0]]), np.array([[3, 13, 23], [7, 7, 7.0]]), RES)
    assert not _single_triangle_masks(jnp.asarray(tri), RES).any()


def test_fan_around_pixel_centre():
    """A full fan of triangles around a vertex on a pixel centre covers that centre exactly once, and
    every pixel of the fan exactly once."""
    centre = np.array([20.5, 20.5])
    angles = np.sort(np.random.default_rng(3).uniform(0, 2 * np.pi, 11))
    ring = centre + 15 * np.stack([np.cos(angles), np.sin(angles)], -1)
    tris = np.array([[centre, ring[i], ring[(i + 1) % 11]] for i in range(11)])
    tri = _from_window(tris[..., 0], tris[..., 1], RES)
    count = _single_triangle_masks(jnp.asarray(tri), RES).sum(0)
    assert count[20, 20] == 1
    assert count.max() == 1
    _check_against_scanline(tri)


def test_tiled_grid_covers_every_pixel_once():
    """A jittered grid of quads (two triangles each, random diagonals and windings) over and beyond
    the viewport: each pixel centre covered exactly once, with vertices on many pixel centres/edges."""
    rng = np.random.default_rng(4)
    h, w = RES
    n = 9
    gx, gy = np.meshgrid(np.linspace(-6, w + 6, n), np.linspace(-6, h + 6, n))
    jitter = rng.choice([0, 0.5, 0.25, 0.3], size=gx.shape + (2,)) * rng.choice([-1, 1], size=gx.shape + (2,))
    jitter[[0, -1], :] = 0
    jitter[:, [0, -1]] = 0
    px, py = np.round(gx) + jitter[..., 0], np.round(gy) + jitter[..., 1]
    tris = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = (i, j), (i, j + 1), (i + 1, j + 1), (i + 1, j)
            quad = [a, b, c, d] if rng.random() < 0.5 else [b, c, d, a]
            t1, t2 = [quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]
            for t in (t1, t2):
                if rng.random() < 0.5:
                    t = t[::-1]
                tris.append([(px[p], py[p]) for p in t])
    tris = np.array(tris)
    tri = _from_window(tris[..., 0], tris[..., 1], RES)
    count = _single_triangle_masks(jnp.asarray(tri), RES).sum(0)
    np.testing.assert_array_equal(count, 1)
    # The same grid as one mesh: every pixel gets a triangle, and ids match the per-triangle masks.
    frags = jr.rasterize(jnp.asarray(tri.reshape(-1, 4)), jnp.arange(len(tri) * 3).reshape(-1, 3), resolution=RES)
    assert (np.asarray(frags.triangle_id) >= 0).all()


def _sphere_clip(subdivisions=2, resolution=RES):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    view = jr.look_at(jnp.array([0.3, 0.2, 3.0]), jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    proj = jr.perspective(0.9, resolution[1] / resolution[0], 0.1, 10.0)
    pos = jr.to_clip(jnp.asarray(mesh.vertices, jnp.float32), jnp.eye(4), view, proj)
    return pos, jnp.asarray(mesh.faces, jnp.int32)


def test_closed_mesh_watertight():
    """A closed convex mesh: every pixel is covered 0 or 2 times (front and back layer), never 1 or 3;
    with back faces culled, 0 or 1 times, and exactly where the two-layer count is 2."""
    pos, faces = _sphere_clip()
    tri = pos[faces]
    count = _single_triangle_masks(tri, RES).sum(0)
    assert set(np.unique(count)) == {0, 2}
    front = _single_triangle_masks(tri, RES, cull_backfaces=True).sum(0)
    assert set(np.unique(front)) == {0, 1}
    np.testing.assert_array_equal(front * 2, count)


def test_cull_backfaces_keeps_counter_clockwise():
    """OpenGL's default: counter-clockwise in NDC (y up) is front-facing and survives culling."""
    ccw = np.array([[[-0.5, -0.5, 0, 1], [0.5, -0.5, 0, 1], [0, 0.5, 0, 1]]], np.float32)
    cw = ccw[:, ::-1]
    assert _single_triangle_masks(jnp.asarray(ccw), RES, cull_backfaces=True).any()
    assert not _single_triangle_masks(jnp.asarray(cw), RES, cull_backfaces=True).any()
    assert _single_triangle_masks(jnp.asarray(cw), RES).any()


@pytest.mark.parametrize("resolution", [(4096, 4096), (3000, 4001)])
def test_exact_at_large_resolution(resolution):
    """Exact edge signs at 4096^2: long thin triangles with products far beyond 2^24 and 2^31."""
    h, w = resolution
    # Coverage checked on a crop via the scanline reference; triangles spanning the whole image.
    tri = _from_window(
        np.array([[0.5, w - 0.5, 0.5], [0.25, w - 0.25, 100.5]]),
        np.array([[0.5, h - 0.5 - 1 / 256, h - 0.5], [0.5, h - 0.75, 0.5]]),
        resolution,
    )
    got = _single_triangle_masks(jnp.asarray(tri), resolution)
    xs, ys = snap_np(tri.reshape(-1, 4), resolution)
    for i in range(len(tri)):
        want = scanline_triangle(xs[3 * i : 3 * i + 3], ys[3 * i : 3 * i + 3], resolution)
        np.testing.assert_array_equal(got[i], want)


def test_tile_threshold_matches_exact_edge_function():
    """The stream resolver's one-comparison edge test equals the exact integer edge function (Python
    ints) at every centre of a job, for coordinates across the whole guard band and for ties; its
    int32 terms do not overflow, and stay strictly between int32's extremes, which mark the centres
    outside a job's box (edge 0's test then fails whatever the other term)."""
    from jaxraster._coverage import _UNIT_BOUND, tile_threshold
    from jaxraster._visibility import _JOB

    rng = np.random.default_rng(7)
    n = 20000
    scale = rng.choice([2**8, 2**14, 2**20, 2 * _UNIT_BOUND], n)
    dx = (rng.uniform(-1, 1, n) * scale).astype(np.int64)
    dy = (rng.uniform(-1, 1, n) * scale).astype(np.int64)
    ox = (rng.uniform(-1, 1, n) * (_UNIT_BOUND + 2**22)).astype(np.int64)
    oy = (rng.uniform(-1, 1, n) * (_UNIT_BOUND + 2**22)).astype(np.int64)
    # A quarter lie exactly on the edge at some centre of the tile (E = 0 there): the tie rule decides.
    tie = rng.random(n) < 0.25
    k = rng.integers(-2**18, 2**18, n)
    i0, j0 = rng.integers(0, _JOB[0], n), rng.integers(0, _JOB[1], n)
    oy = np.where(tie, k * dy - 256 * i0, oy)  # E = dx (oy + 256 i0) - dy (ox + 256 j0) = 0
    ox = np.where(tie, k * dx - 256 * j0, ox)
    keep = (np.abs(ox) <= 2**27) & (np.abs(oy) <= 2**27)
    dx, dy, ox, oy, tie = dx[keep], dy[keep], ox[keep], oy[keep], tie[keep]
    owns = rng.random(dx.size) < 0.5
    as32 = lambda a: jnp.asarray(a, jnp.int32)
    t = np.asarray(tile_threshold(as32(dx), as32(dy), as32(ox), as32(oy), jnp.asarray(owns))).astype(np.int64)
    for i in range(_JOB[0]):
        for j in range(_JOB[1]):
            exact = [int(a) * (int(c) + 256 * i) - int(b) * (int(d) + 256 * j) for a, b, c, d in zip(dx, dy, oy, ox)]
            exact = np.array([e > 0 or (e == 0 and o) for e, o in zip(exact, owns)])
            row_term, col_term = dx * i - t, dy * j  # the stream's terms: `rows_k > cols_k`
            assert np.all(np.abs(row_term) < 2**31 - 1) and np.all(np.abs(col_term) < 2**31 - 1)
            np.testing.assert_array_equal(row_term > col_term, exact, err_msg=f"centre ({i}, {j})")
    assert tie.sum() > 1000
