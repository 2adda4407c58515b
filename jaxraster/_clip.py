"""Clipping in homogeneous clip space: the near plane and a guard band around the viewport.

A triangle becomes a convex polygon of at most 8 vertices (3 + one per plane), split into a fan of at
most 6 sub-triangles. Every polygon vertex carries its barycentric coordinates with respect to the input
triangle (linear in clip space, hence perspective-correct), so attributes and ids always refer to the
original triangle. The far plane is not clipped here: fragments at window depth >= 1 fail the depth
test against the cleared buffer instead.

The guard band keeps snapped window coordinates within `GUARD_PX` pixels of the viewport, which bounds
the integers of the exact edge functions (see `_coverage.py`).
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._safe import safe_div, stable_mul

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


def _clip_against(verts: Float[Array, "F K 7"], count: Int[Array, " F"], plane: Float[Array, "4"]) -> tuple:
    """One Sutherland-Hodgman step: clip each polygon `verts[f, :count[f]]` by `plane . v >= 0`."""
    num, k, _ = verts.shape
    d = _distance(verts, plane)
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


def needs_clipping(tri_clip: Float[Array, "F 3 4"], resolution: tuple[int, int]) -> Bool[Array, ""]:
    """Whether any vertex is outside a clip plane, `_distance(v, plane) < 0`, decided on the same bits.

    Written out per plane: with coefficients 0 and +-1 every product but `g w` is exact (`stable_mul`),
    and adding the exact zeros changes at most the sign of a zero, which `< 0` does not see.
    """
    x, y, z, w = (tri_clip[..., i] for i in range(4))
    planes = _clip_planes(resolution).astype(tri_clip.dtype)
    gx_w = stable_mul(jnp.broadcast_to(planes[1, 3], w.shape), w)
    gy_w = stable_mul(jnp.broadcast_to(planes[3, 3], w.shape), w)
    outside = (z + w < 0) | (gx_w - x < 0) | (x + gx_w < 0) | (gy_w - y < 0) | (y + gy_w < 0)
    return jnp.any(outside)


def clip_triangles(
    tri_clip: Float[Array, "F 3 4"], resolution: tuple[int, int]
) -> tuple[Float[Array, "F 6 3 4"], Float[Array, "F 6 3 3"], Bool[Array, "F 6"]]:
    """Clip triangles to the near plane and the guard band and split the polygons into fans.

    **Arguments:**

    - `tri_clip`: `(F, 3, 4)` clip-space vertices of each triangle.
    - `resolution`: `(H, W)`, which sets the guard band in NDC.

    **Returns:** `(sub_clip, sub_bary, sub_valid)`: `(F, 6, 3, 4)` clip-space vertices of the fan
    triangles, `(F, 6, 3, 3)` barycentrics of those vertices with respect to the input triangle, and
    `(F, 6)` whether each fan triangle exists. A triangle that needs no clipping comes back unchanged,
    bit for bit, as its first fan triangle.
    """
    num = tri_clip.shape[0]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=tri_clip.dtype), (num, 3, 3))
    tri = jnp.concatenate([tri_clip, eye], axis=-1)  # (F, 3, 7): position and barycentrics
    verts = jnp.concatenate([tri, jnp.zeros((num, 8 - 3, 7), tri.dtype)], axis=1)
    count = jnp.full((num,), 3, jnp.int32)
    # One loop body for the five planes (a polygon never exceeds 3 + 5 = 8 vertices).
    step = lambda carry, plane: (_clip_against(*carry, plane), None)
    (verts, count), _ = jax.lax.scan(step, (verts, count), _clip_planes(resolution))
    j = jnp.arange(MAX_SUB)
    fan = jnp.stack([jnp.zeros_like(j), j + 1, j + 2], axis=-1)  # (6, 3) polygon corners
    sub = verts[:, fan]
    return sub[..., :4], sub[..., 4:], j[None, :] + 2 < count[:, None]
