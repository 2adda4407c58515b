"""Clipping in homogeneous clip space: the near plane and a guard band around the viewport.

A triangle becomes a convex polygon of at most 8 vertices (3 + one per plane), split into a fan of at
most 6 sub-triangles. Every polygon vertex carries its barycentric coordinates with respect to the input
triangle (linear in clip space, hence perspective-correct), so attributes and ids always refer to the
original triangle. The far plane is not clipped here: fragments at window depth >= 1 fail the depth
test against the cleared buffer instead.

The guard band keeps snapped window coordinates within `GUARD_PX` pixels of the viewport, which bounds
the integers of the exact edge functions (see `_coverage.py`).

`clip_mask` marks the triangles that clipping changes, `cull_mask` those it clips to nothing (every
vertex outside one plane): the rasterizer drops these without clipping them.

Each polygon vertex also carries the two constraints it lies on (`constraints`), which fix it as a
function of the triangle: bits 0-2 for the triangle's edges `b_m = 0`, bits 3-7 for the clip planes.
A crossing of the edge from `a` to `b` with plane `k` lies on their common constraint and on `k`.
`constrained_vertices` solves them for the vertices as functions of the triangle: the rasterizer
differentiates that, not the clipper.
"""

import functools
import operator

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._safe import safe_div, stable_mul
from ._xla import any_true

GUARD_PX = 2**17  # pixels of guard band on every side of the viewport
MAX_SUB = 6  # sub-triangles per input triangle after clipping against 5 planes


def _clip_planes(resolution: tuple[int, int]) -> Float[Array, "5 4"]:
    """Coefficients `p` of the clip planes `p . (x, y, z, w) >= 0`: near, then the guard band."""
    h, w = resolution
    gx = 1 + 2 * GUARD_PX / w  # |x/w| <= gx keeps x_w within GUARD_PX pixels of [0, W]
    gy = 1 + 2 * GUARD_PX / h
    return jnp.array([[0, 0, 1, 1], [-1, 0, 0, gx], [1, 0, 0, gx], [0, -1, 0, gy], [0, 1, 0, gy]])


def _distance(verts: Float[Array, "*S 7"], plane: Float[Array, "4"]) -> Float[Array, "*S"]:
    """Signed distance `plane . (x, y, z, w)` of each vertex, the same bits in every program."""
    coef = jnp.broadcast_to(plane.astype(verts.dtype), verts[..., :4].shape)
    products = stable_mul(coef, verts[..., :4])  # exact where the coefficient is 0 or +-1
    return ((products[..., 0] + products[..., 1]) + products[..., 2]) + products[..., 3]


def _clip_against(
    verts: Float[Array, "F K 7"], marks: Int[Array, "F K"], count: Int[Array, " F"], d: Float[Array, "F K"],
    plane: Int[Array, ""],
) -> tuple:
    """One Sutherland-Hodgman step: clip each polygon `verts[f, :count[f]]`, its vertices'
    constraints `marks`, by clip plane number `plane`, `p . v >= 0`, given the vertices' distances `d`
    to it (`_distance`)."""
    num, k, _ = verts.shape
    idx = jnp.arange(k, dtype=jnp.int32)[None, :]
    valid = idx < count[:, None]
    wrap = (idx + 1 >= count[:, None])[..., None]  # the last vertex's successor is the first
    v_next = jnp.where(wrap, verts[:, :1], jnp.roll(verts, -1, axis=1))
    d_next = jnp.where(wrap[..., 0], d[:, :1], jnp.roll(d, -1, axis=1))
    marks_next = jnp.where(wrap[..., 0], marks[:, :1], jnp.roll(marks, -1, axis=1))
    inside, inside_next = d >= 0, d_next >= 0
    keep = valid & inside
    cross = valid & (inside != inside_next)
    # Intersect from the inside vertex towards the outside one, so that the two triangles sharing an
    # edge compute the very same point whatever their traversal direction (watertight clipping).
    v_in = jnp.where(inside[..., None], verts, v_next)
    v_out = jnp.where(inside[..., None], v_next, verts)
    d_in = jnp.where(inside, d, d_next)
    d_out = jnp.where(inside, d_next, d)
    t = safe_div(d_in, jnp.where(cross, d_in - d_out, 0))
    crossing = v_in + stable_mul(jnp.broadcast_to(t[..., None], v_in.shape), v_out - v_in)
    n_emit = keep.astype(jnp.int32) + cross.astype(jnp.int32)
    start = jnp.cumsum(n_emit, axis=1) - n_emit
    rows = jnp.arange(num)[:, None]
    # The edge's line (the constraint common to its two ends) and the plane.
    crossing_marks = (marks & marks_next) | jnp.left_shift(jnp.int32(8), plane)
    at_keep, at_cross = jnp.where(keep, start, k), jnp.where(cross, start + keep, k)
    out = jnp.zeros_like(verts).at[rows, at_keep].set(verts, mode="drop").at[rows, at_cross].set(crossing, mode="drop")
    out_marks = jnp.zeros_like(marks).at[rows, at_keep].set(marks, mode="drop")
    out_marks = out_marks.at[rows, at_cross].set(crossing_marks, mode="drop")
    return out, out_marks, jnp.sum(n_emit, axis=1, dtype=jnp.int32)


def _outside(tri_clip: Float[Array, "F N 4"], resolution: tuple[int, int]) -> list[Bool[Array, "F N"]]:
    """Per clip plane, which vertices are outside it, `_distance(v, plane) < 0`, decided on the same bits.

    Written out per plane: with coefficients 0 and +-1 every product but `g w` is exact (`stable_mul`),
    and adding the exact zeros changes at most the sign of a zero, which `< 0` does not see.
    """
    x, y, z, w = (tri_clip[..., i] for i in range(4))
    planes = _clip_planes(resolution).astype(tri_clip.dtype)
    gx_w = stable_mul(jnp.broadcast_to(planes[1, 3], w.shape), w)
    gy_w = stable_mul(jnp.broadcast_to(planes[3, 3], w.shape), w)
    return [z + w < 0, gx_w - x < 0, x + gx_w < 0, gy_w - y < 0, y + gy_w < 0]


def clip_mask(tri_clip: Float[Array, "F N 4"], resolution: tuple[int, int]) -> Bool[Array, " F"]:
    """Which triangles have a vertex outside a clip plane: those that `clip_polygons` changes."""
    # Each vertex compared: a reduction over the 3 vertices would be a slow kernel of its own.
    outside = functools.reduce(operator.or_, _outside(tri_clip, resolution))
    return functools.reduce(operator.or_, [outside[:, i] for i in range(outside.shape[1])])


def cull_mask(tri_clip: Float[Array, "F N 4"], resolution: tuple[int, int]) -> Bool[Array, " F"]:
    """Which triangles have every vertex outside one clip plane: those that `clip_polygons` clips away
    (to no vertex at all). A triangle wholly behind the camera is one."""
    planes = _outside(tri_clip, resolution)
    every = lambda outside: functools.reduce(operator.and_, [outside[:, i] for i in range(outside.shape[1])])
    return functools.reduce(operator.or_, [every(outside) for outside in planes])


def clip_polygons(tri_clip: Float[Array, "F 3 4"], resolution: tuple[int, int]) -> tuple[
        Float[Array, "F 8 7"], Int[Array, " F"], Int[Array, "F 8"]]:
    """Clip triangles to the near plane and the guard band.

    **Arguments:**

    - `tri_clip`: `(F, 3, 4)` clip-space vertices of each triangle.
    - `resolution`: `(H, W)`, which sets the guard band in NDC.

    **Returns:** `(polygons, count, constraints)`: `(F, 8, 7)` vertices of the clipped convex
    polygons, each the clip-space position (4) and the barycentrics with respect to the input triangle
    (3); `(F,)` int32 the number of vertices of each (0, or 3 to 8); `(F, 8)` int32 the constraints
    of each vertex (module docstring). A triangle that needs no clipping comes back unchanged, bit for
    bit: `unclipped_polygons`.
    """
    polygons, count, marks = unclipped_polygons(tri_clip)
    k = polygons.shape[1]

    def step(carry, plane):  # one loop body for the five planes (a polygon never exceeds 3 + 5 = 8 vertices)
        coefficients, number = plane
        verts, marks, count = carry
        d = _distance(verts, coefficients)
        # A plane with every vertex inside (as the clipper decides it, NaN outside) changes nothing:
        # the polygons come back as they are, bit for bit (their unused vertices are zeros either
        # way). Skipped: most frames clip against the near plane only.
        outside = (jnp.arange(k)[None, :] < count[:, None]) & ~(d >= 0)
        clipped = lambda: _clip_against(verts, marks, count, d, number)
        return jax.lax.cond(any_true(outside), clipped, lambda: carry), None

    planes = (_clip_planes(resolution), jnp.arange(5, dtype=jnp.int32))
    (polygons, marks, count), _ = jax.lax.scan(step, (polygons, marks, count), planes)
    return polygons, count, marks


def unclipped_polygons(tri_clip: Float[Array, "F 3 4"]) -> tuple[
        Float[Array, "F 8 7"], Int[Array, " F"], Int[Array, "F 8"]]:
    """The triangles themselves as `clip_polygons`' polygons, counts and constraints (vertex `m` lies
    on the two edges `b_n = 0`, `n != m`)."""
    num = tri_clip.shape[0]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=tri_clip.dtype), (num, 3, 3))
    tri = jnp.concatenate([tri_clip, eye], axis=-1)  # (F, 3, 7): position and barycentrics
    polygons = jnp.concatenate([tri, jnp.zeros((num, 8 - 3, 7), tri.dtype)], axis=1)
    marks = jnp.broadcast_to(jnp.array([0b110, 0b101, 0b011, 0, 0, 0, 0, 0], jnp.int32), (num, 8))
    return polygons, jnp.full((num,), 3, jnp.int32), marks


def fan_corners(polygons: Float[Array, "F 8 C"], k: Int[Array, ""]) -> Float[Array, "F 3 C"]:
    """The corners `0, k + 1, k + 2` of fan triangle `k` (`0 <= k < MAX_SUB`) of each polygon (which
    exists where `k + 2 < count`), for any per-vertex values of `clip_polygons`' polygons."""
    return jnp.concatenate([polygons[:, :1], jax.lax.dynamic_slice_in_dim(polygons, k + 1, 2, axis=1)], axis=1)


def constrained_vertices(
    tri_clip: Float[Array, "F 3 4"], marks: Int[Array, "F K"], resolution: tuple[int, int]
) -> Float[Array, "F K 7"]:
    """The polygon vertices as functions of the triangles, for their derivatives: position and
    barycentrics `b` of each vertex, from its two constraints and `sum(b) = 1`. A constraint is a row
    `r . b = 0`: `e_m` for edge `b_m = 0`, the plane's distances of the three corners for a plane; `b`
    is then `r1 x r2` normalized. Equal to the clipper's vertices in exact arithmetic (not bit for bit);
    vertices without two constraints (unused) come out as zeros. `resolution` sets the guard band."""
    planes = _clip_planes(resolution).astype(tri_clip.dtype)
    distances = jnp.einsum("fmc,pc->fmp", tri_clip, planes)  # (F, 3 corners, 5 planes)
    rows = jnp.concatenate([jnp.broadcast_to(jnp.eye(3, dtype=tri_clip.dtype), distances.shape[:1] + (3, 3)),
                            jnp.swapaxes(distances, 1, 2)], axis=1)  # (F, 8 constraints, 3 corners)
    first = _lowest_bit(marks)
    second = _lowest_bit(marks & (marks - 1))  # the lowest bit cleared
    pick = lambda c: jnp.take_along_axis(rows, jnp.clip(c, 0, 7)[..., None], axis=1)  # (F, K, 3)
    n = jnp.cross(pick(first), pick(second))
    b = safe_div(n, jnp.sum(n, axis=-1, keepdims=True))
    b = jnp.where((second >= 0)[..., None], b, 0)
    return jnp.concatenate([jnp.einsum("fkm,fmc->fkc", b, tri_clip), b], axis=-1)


def _lowest_bit(x: Int[Array, "*S"]) -> Int[Array, "*S"]:
    """Index of the lowest set bit of each `x` in `[0, 256)`, `-1` where none."""
    low = jnp.full(x.shape, -1, jnp.int32)
    for bit in reversed(range(8)):
        low = jnp.where(jnp.right_shift(x, bit) & 1 == 1, bit, low)
    return low
