"""interpolate(): per-vertex attributes carried to pixels through `Fragments`."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._checks import check_faces, check_float_array
from ._rasterize import Fragments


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
    corner_values = attributes[faces[jnp.where(hit, tid, 0)]]  # (H, W, 3, C)
    bary = fragments.bary if perspective else fragments.bary_screen
    b = bary.astype(attributes.dtype)
    # Written out: XLA on CPU reduces over a size-3 axis far slower than it adds three products.
    out = b[..., 0:1] * corner_values[..., 0, :] + b[..., 1:2] * corner_values[..., 1, :] + b[..., 2:3] * corner_values[..., 2, :]
    return jnp.where(hit[..., None], out, 0)
