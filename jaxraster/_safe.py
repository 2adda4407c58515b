"""Numerically safe building blocks: finite values and gradients everywhere ("double where"), and
products that round the same in every compiled program."""

import jax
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
    n2 = sum(v[..., i : i + 1] * v[..., i : i + 1] for i in range(v.shape[-1]))  # written out: fast on CPU
    ok = n2 > tiny(v.dtype)
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1)), 0)


def _split(x: Float[Array, "*S"]) -> tuple[Float[Array, "*S"], Float[Array, "*S"]]:
    """`x = hi + lo` exactly, each with at most half the significand bits (12 of 24, or 27/26 of 53)."""
    int_type, drop = (jnp.int64, 26) if x.dtype == jnp.float64 else (jnp.int32, 12)
    bits = jax.lax.bitcast_convert_type(x, int_type)
    hi = jax.lax.bitcast_convert_type(bits & ~((1 << drop) - 1), x.dtype)
    return hi, x - hi


def stable_mul(a: Float[Array, "*S"], b: Float[Array, "*S"]) -> Float[Array, "*S"]:
    """`a * b` (to a few ulps) as a sum of four exact partial products.

    XLA on CPU fuses multiplies and adds into FMAs where its fusion decisions allow, so `z + a * b`
    can round differently in two programs (under `vmap`, or in another rasterizer path). With exact
    partial products, an FMA and a separate multiply-add round the same: the result is bitwise
    reproducible wherever it is compiled.
    """
    ah, al = _split(a)
    bh, bl = _split(b)
    return ((ah * bh + ah * bl) + al * bh) + al * bl
