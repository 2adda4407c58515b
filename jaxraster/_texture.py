"""sample_texture(): nearest and bilinear texture lookups with OpenGL's texel convention.

Convention (OpenGL's, stated once): a texture is an image array `(Ht, Wt, C)` with row 0 at the
*top*, as images are stored everywhere else in jaxraster. `u` runs left to right and `v` runs bottom
to top, so `v = 0` is the bottom edge of the image (OpenGL's first row in memory, which it draws at the
bottom). Texel centres sit at `((i + 0.5) / Wt, (j + 0.5) / Ht)`: column `i`, and row `j` counted from
the bottom, so image row `r` has its centre at `v = 1 - (r + 0.5) / Ht`. The uvs that trimesh reads
from OBJ, PLY and glTF files follow this convention.
"""

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._checks import check_float_array

FILTERS = ("nearest", "bilinear")
WRAPS = ("repeat", "clamp", "mirror")


def _wrap(index: Float[Array, "*S"], size: int, wrap: str) -> Array:
    """Integer-valued float texel indices folded into `[0, size)` and cast to int32."""
    if wrap == "repeat":
        index = jnp.mod(index, size)
    elif wrap == "clamp":
        index = jnp.clip(index, 0, size - 1)
    else:  # mirror: period 2 size, the second half reversed (OpenGL's MIRRORED_REPEAT)
        index = jnp.mod(index, 2 * size)
        index = jnp.where(index >= size, 2 * size - 1 - index, index)
    return index.astype(jnp.int32)


@eqx.filter_jit
def sample_texture(
    texture: Float[ArrayLike, "Ht Wt C"],
    uv: Float[ArrayLike, "*S 2"],
    *,
    filter: Literal["nearest", "bilinear"] = "bilinear",
    wrap: Literal["repeat", "clamp", "mirror"] = "repeat",
) -> Float[Array, "*S C"]:
    """Look up `texture` at texture coordinates `uv`.

    **Arguments:**

    - `texture`: `(Ht, Wt, C)` float image of any size (1 x 1 included) and channel count, row 0 at
      the top. `v = 0` is its bottom edge and texel centres are at `(i + 0.5) / N` (module docstring).
    - `uv`: `(..., 2)` float texture coordinates `(u, v)`, any leading shape.
    - `filter`: `"nearest"` (the texel containing the point) or `"bilinear"` (the four nearest texel
      centres, weighted). Keyword only.
    - `wrap`: what lies outside `[0, 1]`: `"repeat"` the texture, `"clamp"` to the edge texels, or
      `"mirror"` it every other period (OpenGL's `REPEAT`, `CLAMP_TO_EDGE`, `MIRRORED_REPEAT`); applied
      to each texel index, so bilinear filtering blends across a repeat seam. Keyword only.

    **Returns:** `(..., C)` in the result dtype of `texture` and `uv`. Differentiable in `texture`
    (both filters) and in `uv` (bilinear; nearest is piecewise constant). Bilinear taps are `floor`
    and `floor + 1` of the texel coordinate, so the uv gradient does not vanish at texel centres (it
    is the one-sided difference towards the next texel there).
    """
    if filter not in FILTERS:
        raise ValueError(f"filter must be one of {FILTERS}, got {filter!r}")
    if wrap not in WRAPS:
        raise ValueError(f"wrap must be one of {WRAPS}, got {wrap!r}")
    texture = check_float_array(texture, "texture", (None, None, None))
    uv = jnp.asarray(uv)
    if not jnp.issubdtype(uv.dtype, jnp.floating):
        raise TypeError(f"uv must be a floating array, got dtype {uv.dtype}")
    if uv.ndim == 0 or uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape (..., 2), got {uv.shape}")
    dtype = jnp.result_type(texture, uv)
    texture, uv = texture.astype(dtype), uv.astype(dtype)
    h, w = texture.shape[0], texture.shape[1]
    # Continuous texel coordinates: texel centres at integers, x along columns, y down the rows.
    x = uv[..., 0] * w - 0.5
    y = (1 - uv[..., 1]) * h - 0.5
    if filter == "nearest":
        return texture[_wrap(jnp.floor(y + 0.5), h, wrap), _wrap(jnp.floor(x + 0.5), w, wrap)]
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    c0, c1 = _wrap(x0, w, wrap), _wrap(x0 + 1, w, wrap)
    r0, r1 = _wrap(y0, h, wrap), _wrap(y0 + 1, h, wrap)
    top = texture[r0, c0] * (1 - fx) + texture[r0, c1] * fx
    bottom = texture[r1, c0] * (1 - fx) + texture[r1, c1] * fx
    return top * (1 - fy) + bottom * fy
