"""NaN-safe building blocks ("double where"): finite values and finite gradients everywhere."""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def tiny(dtype) -> float:
    """Smallest normal number of the floating `dtype`: the threshold below which a value counts as zero."""
    return float(jnp.finfo(dtype).tiny)


def safe_div(num: ArrayLike, den: ArrayLike) -> Array:
    """`num / den`, and 0 (with zero gradient) where `|den|` is below the dtype's smallest normal."""
    num, den = jnp.asarray(num), jnp.asarray(den)
    ok = jnp.abs(den) > tiny(jnp.result_type(num, den))
    return jnp.where(ok, num / jnp.where(ok, den, 1), 0)


def safe_normalize(v: Float[ArrayLike, "... D"]) -> Float[Array, "... D"]:
    """`v / |v|` along the last axis; a zero (or subnormal-length) vector maps to 0 with zero gradient."""
    v = jnp.asarray(v)
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = n2 > tiny(v.dtype)
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1)), 0)
