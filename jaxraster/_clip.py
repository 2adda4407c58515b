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


def _clip_against(verts: Float[Array, "F K 7"], count: Int[Array, " F"], d: Float[Array, "F K"]) -> tuple:
    """One Sutherland-Hodgman step: clip each polygon `verts[f, :count[f]]` by `plane . v >= 0`, given
    the vertices' distances `d` to the plane (`_distance`)."""
    num, k, _ = verts.shape
    idx = jnp.arange(k, dtype=jnp.int32)[None, :]
    valid = idx < count[:, None]
    wrap = (idx + 1 >= count[:, None])[..., None]  # the last vertex's successor is the first
    v_next = jnp.where(wrap, verts[:, :1], jnp.roll(verts, -1, axis=1))
    d_next = jnp.where(wrap[..., 0], d[:, :1], jnp.roll(d, -1, axis=1))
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
    out = jnp.zeros_like(verts)
    out = out.at[rows, jnp.where(keep, start, k)].set(verts, mode="drop")
    out = out.at[rows, jnp.where(cross, start + keep, k)].set(crossing, mode="drop")
    return out, jnp.sum(n_emit, axis=1, dtype=jnp.int32)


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


def clip_polygons(tri_clip: Float[Array, "F 3 4"], resolution: tuple[int, int]) -> tuple[Float[Array, "F 8 7"], Int[Array, " F"]]:
    """Clip triangles to the near plane and the guard band.

    **Arguments:**

    - `tri_clip`: `(F, 3, 4)` clip-space vertices of each triangle.
    - `resolution`: `(H, W)`, which sets the guard band in NDC.

    **Returns:** `(polygons, count)`: `(F, 8, 7)` vertices of the clipped convex polygons, each the
    clip-space position (4) and the barycentrics with respect to the input triangle (3), and `(F,)`
    int32 the number of vertices of each (0, or 3 to 8). A triangle that needs no clipping comes back
    unchanged, bit for bit: `unclipped_polygons`.
    """
    polygons, count = unclipped_polygons(tri_clip)
    k = polygons.shape[1]

    def step(carry, plane):  # one loop body for the five planes (a polygon never exceeds 3 + 5 = 8 vertices)
        verts, count = carry
        d = _distance(verts, plane)
        # A plane with every vertex inside (as the clipper decides it, NaN outside) changes nothing:
        # the polygons come back as they are, bit for bit (their unused vertices are zeros either
        # way). Skipped: most frames clip against the near plane only.
        outside = (jnp.arange(k)[None, :] < count[:, None]) & ~(d >= 0)
        return jax.lax.cond(any_true(outside), lambda: _clip_against(verts, count, d), lambda: carry), None

    (polygons, count), _ = jax.lax.scan(step, (polygons, count), _clip_planes(resolution))
    return polygons, count


def unclipped_polygons(tri_clip: Float[Array, "F 3 4"]) -> tuple[Float[Array, "F 8 7"], Int[Array, " F"]]:
    """The triangles themselves as `clip_polygons`' polygons."""
    num = tri_clip.shape[0]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=tri_clip.dtype), (num, 3, 3))
    tri = jnp.concatenate([tri_clip, eye], axis=-1)  # (F, 3, 7): position and barycentrics
    return jnp.concatenate([tri, jnp.zeros((num, 8 - 3, 7), tri.dtype)], axis=1), jnp.full((num,), 3, jnp.int32)


def fan_corners(polygons: Float[Array, "F 8 C"], k: Int[Array, ""]) -> Float[Array, "F 3 C"]:
    """The corners `0, k + 1, k + 2` of fan triangle `k` (`0 <= k < MAX_SUB`) of each polygon (which
    exists where `k + 2 < count`), for any per-vertex values of `clip_polygons`' polygons."""
    return jnp.concatenate([polygons[:, :1], jax.lax.dynamic_slice_in_dim(polygons, k + 1, 2, axis=1)], axis=1)
