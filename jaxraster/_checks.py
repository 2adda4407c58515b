"""Input validation: shapes and dtypes at trace time, values at run time (`set_input_checks`).

Run-time checks go through `error_if`. In `"raise"` mode (the default) a failed check raises, also
under `jit`, through `equinox.error_if`: a host callback, which JAX cannot keep in its persistent
compilation cache. In `"nan"` mode a check calls nothing on the host: its flag marks every output of the
entry point being traced (`checked_jit`) instead, floats as NaN and integers as their dtype's maximum.
"""

import functools
import operator

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, PyTree

from ._coverage import MAX_RESOLUTION
from ._xla import any_true


_MODES = ("raise", "nan")
_mode = ["raise"]  # `set_input_checks`
_failed: list[list[Array]] = []  # "nan" mode: the failed-check flags of each entry point being traced


def set_input_checks(mode: str) -> str:
    """How jaxraster's run-time checks report bad input (NaN or inf positions, face indices out of
    range, a triangle that needs clipping under `clip=False`, a non-positive `sigma`, segment
    coordinates out of range, more than 2^31 jobs in a frame). Returns the previous mode.

    - `"raise"` (default): a runtime error naming the argument, also under `jit`. The check is a host
      callback, so JAX never writes the program to its persistent compilation cache.
    - `"nan"`: no host callback, so the compiled programs can go into JAX's persistent compilation
      cache (`jax.config.update("jax_compilation_cache_dir", path)`), and a later process loads them
      instead of compiling. A frame with bad input comes back with every output marked: floats NaN
      (every pixel), integers their dtype's maximum (never a valid `triangle_id`).

    Read when a program is traced. jaxraster's own functions trace once per mode; a function of yours
    jitted before the switch keeps the mode it was traced with.

    On CPU, JAX runs a program without host callbacks on a worker thread (asynchronous dispatch), whose
    heap `reuse_freed_memory` does not cover: with both, also turn that off,
    `jax.config.update("jax_cpu_enable_async_dispatch", False)`. (At 80k faces and 512^2 the forward
    pass otherwise took 52 ms instead of 29.)
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    previous, _mode[0] = _mode[0], mode
    return previous


def _marked(out: PyTree, failed: list[Array]) -> PyTree:
    """`out` with every array replaced by NaN (floats), its dtype's maximum (integers) or True where a
    flag of `failed` is true."""
    bad = functools.reduce(operator.or_, failed)

    def mark(a):
        if not eqx.is_array(a):
            return a
        if jnp.issubdtype(a.dtype, jnp.inexact):
            value = np.nan
        else:
            value = True if a.dtype == jnp.bool_ else jnp.iinfo(a.dtype).max
        return jnp.where(bad, jnp.asarray(value, a.dtype), a)

    return jax.tree.map(mark, out)


def checked_jit(fn):
    """`equinox.filter_jit(fn)` for an entry point with run-time checks, traced once per
    `set_input_checks` mode. In `"nan"` mode the checks run while tracing `fn` mark its outputs; an
    entry point called while another one is traced runs inline, its checks marking the outer one's."""

    def traced(mode, args, kwargs):
        if mode == "raise":
            return fn(*args, **kwargs)
        _failed.append([])
        try:
            out = fn(*args, **kwargs)
            failed = _failed[-1]
        finally:
            _failed.pop()
        return _marked(out, failed) if failed else out

    traced.__name__, traced.__qualname__ = fn.__name__, fn.__qualname__
    jitted = eqx.filter_jit(traced)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if _mode[0] == "nan" and _failed:
            return fn(*args, **kwargs)
        return jitted(_mode[0], args, kwargs)

    return call


def error_if(x: PyTree, pred: Array, message: str) -> PyTree:
    """`x`, and if `pred`: in `"raise"` mode a runtime error with `message` (`equinox.error_if`), in
    `"nan"` mode the outputs of the entry point being traced marked (`checked_jit`; outside one, `x`
    marked, as `equinox.error_if(..., on_error="nan")`)."""
    if _mode[0] == "raise":
        return eqx.error_if(x, pred, message)
    if not _failed:
        return eqx.error_if(x, pred, message, on_error="nan")
    _failed[-1].append(pred)
    return x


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
    """`(positions, faces)`, with a run-time check (`error_if`) that `positions` holds no NaN or inf and
    every face index lies in `[0, len(positions))`: one check, one host callback. The positions are
    opaque to constant folding, as in `check_faces` (closed over by a gradient with respect to colours,
    say)."""
    positions = jax.lax.optimization_barrier(positions)
    not_finite = any_true(~jnp.isfinite(positions))
    out_of_range = any_true((faces < 0) | (faces >= positions.shape[0]))
    messages = [f"{name} contains NaN or inf", f"faces has vertex indices outside [0, {positions.shape[0]})"]
    if _mode[0] == "nan":
        return error_if((positions, faces), not_finite | out_of_range, messages[0])
    index = jnp.where(not_finite, 0, 1)
    return eqx.branched_error_if((positions, faces), not_finite | out_of_range, index, messages)
