"""Numerically safe building blocks: finite values and gradients everywhere ("double where"), and
products that round the same in every compiled program.

The guards, for user shaders as for the built-in ones (`tiny` is the dtype's smallest normal number,
about 1.2e-38 in float32 and 2.2e-308 in float64):

- `safe_div(num, den)`: 0, with zero gradient, where `|den| <= tiny`;
- `safe_normalize(v)`: 0, with zero gradient, where `|v|^2 <= tiny` (so `|v|` below about 1.1e-19 in
  float32, 1.5e-154 in float64); also 0 where `|v|^2` overflows (`|v|` above about 1.8e19 in float32);
- `safe_sqrt(x)`: 0, with zero gradient, where `x <= tiny` (negative `x` included);
- `safe_norm(v)`: exact for any finite `v` (scaled, so `|v|^2` neither overflows nor underflows), 0
  with zero gradient only for the zero vector;
- `clamped_pow(x, e)` (in `jaxraster`, from `_shading`): `x ** e` with `0 ** 0 = 1`, zero gradients
  where `x <= tiny`.

Away from the guards each is the plain formula, and its gradient is the exact derivative.
"""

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
    """`v / |v|` along the last axis; a zero vector maps to 0 with zero gradient.

    The test is on the squared length: where `|v|^2` is below the smallest normal number (`|v|` below
    about 1.1e-19 in float32) the result is 0 with zero gradient. Above it the gradient
    `(I - u u^T) / |v|` is finite. Where `|v|^2` overflows to inf (`|v|` above about 1.8e19 in float32)
    the result is 0 too, with finite (zero) gradient.
    """
    return _normalize(jnp.asarray(v))


def _sum_last(x: Float[Array, "... D"]) -> Float[Array, "... 1"]:
    """Sum over the last axis, written out: XLA on CPU reduces over a short last axis many times slower.
    Split, not sliced: in the gradient the parts are concatenated, where slices would be padded."""
    parts = jnp.split(x, x.shape[-1], axis=-1)
    return sum(parts[1:], parts[0])


def _inverse_norm(v: Float[Array, "... D"]) -> Float[Array, "... 1"]:
    """`1 / |v|` where `|v|^2` is a finite normal number, else 0."""
    n2 = _sum_last(v * v)
    ok = (n2 > tiny(v.dtype)) & (n2 < jnp.inf)
    return jnp.where(ok, 1 / jnp.sqrt(jnp.where(ok, n2, 1)), 0)


@jax.custom_jvp
def _normalize(v: Float[Array, "... D"]) -> Float[Array, "... D"]:
    return v * _inverse_norm(v)


@_normalize.defjvp
def _normalize_jvp(primals, tangents):
    """`du = (dv - u <u, dv>) / |v|`. The inner product is spread over the last axis by concatenation,
    not broadcast: the transpose of a broadcast (in the gradient) is a slow reduction over that axis."""
    (v,), (dv,) = primals, tangents
    inv = _inverse_norm(v)
    u = v * inv
    along = _sum_last(u * dv)
    return u, (dv - u * jnp.concatenate([along] * v.shape[-1], axis=-1)) * inv


def _split(x: Float[Array, "*S"]) -> tuple[Float[Array, "*S"], Float[Array, "*S"]]:
    """`x = hi + lo` exactly, each with at most half the significand bits, so that every product of
    two parts is exact: 12 and 12 of float32's 24 (`hi` truncated), 26 and 26 of float64's 53 (`hi`
    rounded to 26 bits, `lo` the signed remainder; truncated, one part would keep 27)."""
    if x.dtype == jnp.float64:
        bits = jax.lax.bitcast_convert_type(x, jnp.int64)
        hi = jax.lax.bitcast_convert_type((bits + (1 << 26)) & ~((1 << 27) - 1), x.dtype)
        # Within 2^-27 of the largest float64 rounding overflows: truncate there (its products overflow).
        hi = jnp.where(jnp.isinf(hi), jax.lax.bitcast_convert_type(bits & ~((1 << 27) - 1), x.dtype), hi)
    else:
        bits = jax.lax.bitcast_convert_type(x, jnp.int32)
        hi = jax.lax.bitcast_convert_type(bits & ~((1 << 12) - 1), x.dtype)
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


def safe_sqrt(x: Float[ArrayLike, "*S"]) -> Float[Array, "*S"]:
    """`sqrt(x)`, and 0 with zero gradient where `x` is below the smallest normal number (negative `x`
    included), so the gradient `1 / (2 sqrt(x))` stays finite (below about 4.6e18 in float32)."""
    x = jnp.asarray(x)
    ok = x > tiny(x.dtype)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1)), 0)


def safe_norm(v: Float[ArrayLike, "... D"], *, keepdims: bool = False) -> Float[Array, "..."]:
    """Euclidean length `|v|` along the last axis, with gradient `v / |v|` and 0 (zero gradient) at `v = 0`.

    Computed as `m |v / m|` with `m = max_i |v_i|`, so neither `|v|^2` overflows (huge coordinates)
    nor underflows (tiny vectors): the value is accurate and the gradient a unit vector for every
    nonzero finite `v` (subnormal entries count as zero where the hardware flushes them).
    `keepdims` keeps the last axis, with size 1. Keyword only.
    """
    v = jnp.asarray(v)
    # |v| = m |v / m| for any constant m > 0, so m carries no gradient (its derivative terms cancel
    # exactly, but m^2 would overflow or underflow in them).
    m = jax.lax.stop_gradient(jnp.max(jnp.abs(v), axis=-1, keepdims=True))
    ok = m > 0
    scaled = v / jnp.where(ok, m, 1)
    n2 = sum(scaled[..., i : i + 1] * scaled[..., i : i + 1] for i in range(v.shape[-1]))
    norm = jnp.where(ok, m * jnp.sqrt(jnp.where(ok, n2, 1)), 0)
    return norm if keepdims else norm[..., 0]
