"""interpolate(): per-vertex attributes carried to pixels through `Fragments`."""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Float, Int

from ._checks import check_faces, check_float_array
from ._rasterize import Fragments
from ._xla import computed_once


@eqx.filter_jit
def interpolate(
    attributes: Float[ArrayLike, "V C"] | Sequence[Float[ArrayLike, "V _"]],
    fragments: Fragments,
    faces: Int[ArrayLike, "F 3"],
    *,
    perspective: bool = True,
) -> Float[Array, "H W C"] | tuple[Float[Array, "H W _"], ...]:
    """Interpolate per-vertex `attributes` at every pixel centre.

    **Arguments:**

    - `attributes`: `(V, C)` float values per vertex (colour, depth, normal, uv, world position...), or
      a tuple or list of such arrays `(V, C_i)`, interpolated in one pass. Give what you differentiate
      and what you do not as separate arrays: the gradient moves every channel of a differentiated
      array through memory, and none of an array that is not differentiated.
    - `fragments`: the `Fragments` that `rasterize` returned for these `faces`.
    - `faces`: `(F, 3)` int32, the same array given to `rasterize`.
    - `perspective`: perspective-correct (default) or, if False, affine in screen space (OpenGL's
      `noperspective`; for a clipped triangle, affine over its visible clipped part). Keyword only.

    **Returns:** `(H, W, C)`, zeros on background; for a tuple or list, the tuple of `(H, W, C_i)`.
    Differentiable in `attributes` and, through the barycentrics, in the positions given to `rasterize`.
    """
    several = isinstance(attributes, (tuple, list))
    parts = tuple(attributes) if several else (attributes,)
    if not parts:
        raise ValueError("attributes must hold at least one (V, C) array")
    parts = [check_float_array(a, "attributes", (None, None)) for a in parts]
    if len({a.shape[0] for a in parts}) != 1:
        raise ValueError(f"attributes must have the same number of vertices V, got {[a.shape for a in parts]}")
    dtype = jnp.result_type(*parts)
    faces = check_faces(faces)
    bary = fragments.bary if perspective else fragments.bary_screen
    out = _blend(tuple(a.astype(dtype) for a in parts), faces, fragments.triangle_id, bary.astype(dtype))
    return out if several else out[0]


def _split_points(parts) -> list[int]:
    """Where the channels of `parts` end in their concatenation, but the last."""
    return [int(n) for n in np.cumsum([a.shape[1] for a in parts])[:-1]]


@jax.custom_jvp
def _blend(parts: tuple[Float[Array, "V _"], ...], faces, tid: Int[Array, "H W"], bary: Float[Array, "H W 3"]):
    """`sum_k bary[..., k] part[faces[tid, k]]` where `tid >= 0`, else 0, for each part: `(H, W, C_i)`.
    Computed once into memory (all parts in one pass): fused into each of its consumers (a shader's
    slices, say), it would be recomputed."""
    values = computed_once(_blend_values, tid, jnp.concatenate(parts, axis=1), faces, tid, bary)
    return tuple(jnp.split(values, _split_points(parts), axis=-1))


def _corners(faces, tid):
    """Whether `tid >= 0`, and the three `(H, W)` vertex indices of triangles `tid` (those of triangle 0
    where not), one column at a time: XLA:CPU gathers rows of 3 many times slower than scalars, and
    these fuse into their consumers (computed there, not passed in memory)."""
    hit = tid >= 0
    tid = jnp.where(hit, tid, 0)
    return hit, [faces[:, k][tid] for k in range(3)]


def _blend_values(attributes, faces, tid, bary):
    hit, corners = _corners(faces, tid)
    values = [attributes[c] for c in corners]  # (H, W, C) each
    # Written out: XLA on CPU reduces over a size-3 axis far slower than it adds three products.
    out = bary[..., 0:1] * values[0] + bary[..., 1:2] * values[1] + bary[..., 2:3] * values[2]
    return jnp.where(hit[..., None], out, 0)


def _blend_jvp(primals, tangents):
    """The same derivative, but the attribute tangents gathered one channel and corner at a time: their
    transpose (the gradient) is then one scalar scatter-add per channel and corner, many times faster on
    CPU than the scatter of `(H, W, 3, C)` rows that the gather's own transpose is. Parts without a
    tangent cost nothing."""
    parts, faces, tid, bary = primals
    d_parts, _, _, d_bary = tangents
    outs = _blend(parts, faces, tid, bary)
    hit, corners = _corners(faces, tid)
    d_outs = [jnp.zeros_like(out) for out in outs]
    if not isinstance(d_bary, SymbolicZero):
        attributes = jnp.concatenate(parts, axis=1)
        d_values = sum(d * attributes[corners[k]] for k, d in enumerate(jnp.split(d_bary, 3, axis=-1)))
        d_outs = [a + b for a, b in zip(d_outs, jnp.split(d_values, _split_points(parts), axis=-1))]
    # Background pixels gather from, and in the gradient scatter to, no vertex: scattered to the vertices
    # of triangle 0, their zeros would queue up on the same few memory words.
    num = parts[0].shape[0]
    vertex = [jnp.where(hit, c, num) for c in corners]
    gather = lambda column, k: column.at[vertex[k]].get(mode="fill", fill_value=0)
    for i, d_part in enumerate(d_parts):
        if isinstance(d_part, SymbolicZero) or d_part.shape[1] == 0:
            continue
        # Split, not sliced: the gradient then concatenates the channels' scatters, and XLA drops those of
        # channels nobody differentiates (sliced, it sums padded columns and computes them all).
        channels = jnp.split(d_part, d_part.shape[1], axis=1)
        columns = [sum(bary[..., k] * gather(channel[:, 0], k) for k in range(3)) for channel in channels]
        # Channels first and in memory: the gradient's columns are contiguous and computed once.
        d_outs[i] = d_outs[i] + jnp.moveaxis(computed_once(jnp.stack, tid, columns), 0, -1)
    return outs, tuple(jnp.where(hit[..., None], d, 0) for d in d_outs)


_blend.defjvp(_blend_jvp, symbolic_zeros=True)
