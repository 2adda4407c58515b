"""interpolate(): per-vertex attributes carried to pixels through `Fragments`."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Float, Int

from ._checks import check_faces, check_float_array
from ._rasterize import Fragments
from ._xla import computed_once


@eqx.filter_jit
def interpolate(
    attributes: Float[ArrayLike, "V C"],
    fragments: Fragments,
    faces: Int[ArrayLike, "F 3"],
    *,
    perspective: bool = True,
) -> Float[Array, "H W C"]:
    """Interpolate per-vertex `attributes` at every pixel centre.

    **Arguments:**

    - `attributes`: `(V, C)` float values per vertex (colour, depth, normal, uv, world position...).
    - `fragments`: the `Fragments` that `rasterize` returned for these `faces`.
    - `faces`: `(F, 3)` int32, the same array given to `rasterize`.
    - `perspective`: perspective-correct (default) or, if False, affine in screen space (OpenGL's
      `noperspective`; for a clipped triangle, affine over its visible clipped part). Keyword only.

    **Returns:** `(H, W, C)`, zeros on background. Differentiable in `attributes` and, through the
    barycentrics, in the positions given to `rasterize`.
    """
    attributes = check_float_array(attributes, "attributes", (None, None))
    faces = check_faces(faces)
    tid = fragments.triangle_id
    hit = tid >= 0
    corners = faces[jnp.where(hit, tid, 0)]  # (H, W, 3) vertex indices
    bary = fragments.bary if perspective else fragments.bary_screen
    return _blend(attributes, corners, bary.astype(attributes.dtype), hit)


@jax.custom_jvp
def _blend(attributes: Float[Array, "V C"], corners: Int[Array, "H W 3"], bary: Float[Array, "H W 3"], hit):
    """`sum_k bary[..., k] attributes[corners[..., k]]` where `hit`, else 0: `(H, W, C)`. Computed once
    into memory: fused into each of its consumers (a shader's slices, say), it would be recomputed."""
    return computed_once(_blend_values, corners, attributes, corners, bary, hit)


def _blend_values(attributes, corners, bary, hit):
    values = attributes[corners]  # (H, W, 3, C)
    # Written out: XLA on CPU reduces over a size-3 axis far slower than it adds three products.
    out = bary[..., 0:1] * values[..., 0, :] + bary[..., 1:2] * values[..., 1, :] + bary[..., 2:3] * values[..., 2, :]
    return jnp.where(hit[..., None], out, 0)


def _blend_jvp(primals, tangents):
    """The same derivative, but the attribute tangents gathered one channel and corner at a time: their
    transpose (the gradient) is then one scalar scatter-add per channel and corner, many times faster on
    CPU than the scatter of `(H, W, 3, C)` rows that the gather's own transpose is."""
    attributes, corners, bary, hit = primals
    d_attributes, _, d_bary, _ = tangents
    out = _blend(attributes, corners, bary, hit)
    d_out = jnp.zeros_like(out)
    if not isinstance(d_bary, SymbolicZero):
        values = attributes[corners]
        d_out += sum(d * values[..., k, :] for k, d in enumerate(jnp.split(d_bary, 3, axis=-1)))
    if not isinstance(d_attributes, SymbolicZero) and out.shape[-1] > 0:
        # Split, not sliced: the gradient then concatenates the channels' scatters, and XLA drops those of
        # channels nobody differentiates (sliced, it sums padded columns and computes them all).
        channels = jnp.split(d_attributes, out.shape[-1], axis=1)
        # Background pixels gather from, and in the gradient scatter to, no vertex: scattered to the
        # vertices of triangle 0, their zeros would queue up on the same few memory words.
        vertex = [jnp.where(hit, corners[..., k], attributes.shape[0]) for k in range(3)]
        gather = lambda column, k: column.at[vertex[k]].get(mode="fill", fill_value=0)
        columns = [sum(bary[..., k] * gather(channel[:, 0], k) for k in range(3)) for channel in channels]
        # Channels first and in memory: the gradient's columns are contiguous and computed once.
        d_out += jnp.moveaxis(computed_once(jnp.stack, corners, columns), 0, -1)
    return out, jnp.where(hit[..., None], d_out, 0)


_blend.defjvp(_blend_jvp, symbolic_zeros=True)
