"""Input validation: shapes and dtypes at trace time, values through `equinox.error_if`."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from ._coverage import MAX_RESOLUTION
from ._xla import any_true


def check_resolution(resolution) -> tuple[int, int]:
    """`resolution` as `(H, W)` of positive Python ints no larger than `MAX_RESOLUTION`."""
    ok = (
        isinstance(resolution, (tuple, list))
        and len(resolution) == 2
        and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in resolution)
    )
    if not ok:
        raise ValueError(f"resolution must be two positive ints (H, W), got {resolution!r}")
    if max(resolution) > MAX_RESOLUTION:
        raise ValueError(f"resolution must be at most {MAX_RESOLUTION} per side, got {tuple(resolution)}")
    return int(resolution[0]), int(resolution[1])


def check_float_array(x: ArrayLike, name: str, shape: tuple) -> Array:
    """`x` as a floating array whose shape matches `shape` (ints, or None for any size)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise TypeError(f"{name} must be a floating array, got dtype {x.dtype}")
    if x.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, x.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {x.shape}")
    return x


def check_faces(faces: ArrayLike, name: str = "faces") -> Array:
    """`faces` as an `(F, 3)` int32 array (any integer dtype is accepted)."""
    faces = jnp.asarray(faces)
    if not jnp.issubdtype(faces.dtype, jnp.integer):
        raise TypeError(f"{name} must be an integer array, got dtype {faces.dtype}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{name} must have shape (F, 3), got {faces.shape}")
    # Opaque to XLA's constant folding: faces closed over by a jitted function are a compile-time
    # constant, and XLA would evaluate their checks and index arithmetic at compile time, slowly.
    return jax.lax.optimization_barrier(faces.astype(jnp.int32))


def mesh_or_error(positions: Array, faces: Array, name: str = "pos_clip") -> tuple[Array, Array]:
    """`(positions, faces)`, with a runtime error (also under jit) if `positions` holds NaN or inf or a
    face index lies outside `[0, len(positions))`: one check, one host callback. The positions are
    opaque to constant folding, as in `check_faces` (closed over by a gradient with respect to colours,
    say)."""
    positions = jax.lax.optimization_barrier(positions)
    not_finite = any_true(~jnp.isfinite(positions))
    out_of_range = any_true((faces < 0) | (faces >= positions.shape[0]))
    messages = [f"{name} contains NaN or inf", f"faces has vertex indices outside [0, {positions.shape[0]})"]
    index = jnp.where(not_finite, 0, 1)
    return eqx.branched_error_if((positions, faces), not_finite | out_of_range, index, messages)
