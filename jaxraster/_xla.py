"""Control over XLA:CPU's fusion and memory, where they cost many times the work.

XLA:CPU fuses cheap producers into every consumer loop: a value computed once per triangle is then
recomputed once per pixel, and a value read by three scatters is computed three times.
`jax.lax.optimization_barrier` does not survive its pipeline; a `cond`'s branches are compiled apart.

Differentiating costs too: `with_derivative_of` keeps a value from a computation without derivatives
(a loop that JAX would otherwise differentiate step by step) and gives it another function's.

It also allocates a compiled function's buffers afresh on every call, and glibc's `malloc` maps blocks
above 32 MiB from the OS and unmaps them on free: every page of them faults again on the next call.
"""

import ctypes
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int, PyTree


def computed_once(fn, key: Array, *args) -> PyTree[Array]:
    """`fn(*args)`, computed once into memory. For a linear `fn` it is linear, and its transpose holds
    the cotangent in memory too.

    A `cond` on `b | ~b` (always true; XLA does not fold it), `b` from one element of `key`, an array
    that is neither a compile-time constant nor a tangent: the result never depends on `key`, and XLA
    cannot merge the branch into the surrounding code.
    """
    b = jnp.ravel(key)[0] != 0
    shapes = []

    def once(*a):
        out = fn(*a)
        shapes.append(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), out))
        return out

    def zeros(*a):
        # `cond` traces the true branch first: its shapes, without tracing `fn` a second time.
        out = shapes[0] if shapes else jax.eval_shape(fn, *a)
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out)

    return jax.lax.cond(b | ~b, once, zeros, *args)


def any_true(x: Array) -> Array:
    """`jnp.any(x)` as a float32 sum of `x` (a sum of zeros and ones is positive exactly when one is
    true). XLA:CPU compiles a large reduction of booleans or integers (a mesh's 20,000 faces, say) into a
    chain of window reductions, 3 to 5 kernels, and a float one into a single XNNPACK kernel."""
    return jnp.sum(x.astype(jnp.float32)) > 0


def count_true(x: Array) -> Array:
    """`jnp.sum(x)` as int32, summed in float32 (one kernel, as `any_true`): exact while `x` has fewer
    than 2^24 entries, by integer sums otherwise."""
    if x.size >= 2**24:
        return jnp.sum(x, dtype=jnp.int32)
    return jnp.sum(x.astype(jnp.float32)).astype(jnp.int32)


def running_sum(x: Int[Array, "*B N"], bound: int) -> Int[Array, "*B N"]:
    """`jnp.cumsum(x, axis=-1)` of int32 `x` with entries in `[0, bound]` (`bound` static), exact
    while the sums fit in int32, by float32 matrix products. XLA:CPU computes `cumsum` as a tree of
    window reductions: 12 kernels at 16k entries, and 1.2-3x slower than this (16k to 80k entries).

    The entries in rows of `b <= 128` (zero-padded), `b bound < 2^24`, times an upper triangle of ones:
    the sums within each row, exact. The rows' running totals: where the rows are at most 256 (the
    triangle a constant of at most 256 KB), by a triangle of ones too, of the totals themselves where
    every sum is below 2^24 (`N bound < 2^24`), else of their high and low 12 bits (each running sum
    then below 2^20); beyond 256 rows, by a `running_sum` of the halves. O(128 N) work. `bound` at most
    2^24 (float32 holds every integer up to it).
    """
    assert 0 <= bound <= 2**24, bound
    *batch, n = x.shape
    b = max(1, min(128, int(np.ceil(np.sqrt(n))), (2**24 - 1) // max(bound, 1)))
    rows = -(-n // b)
    m = jnp.pad(x, [(0, 0)] * len(batch) + [(0, rows * b - n)]).reshape(*batch, rows, b).astype(jnp.float32)
    exact = jax.lax.Precision.HIGHEST  # whatever the default matmul precision
    within = jnp.matmul(m, np.triu(np.ones((b, b), np.float32)), precision=exact)
    totals = within[..., -1]
    before = lambda t: jnp.matmul(t, np.triu(np.ones((rows, rows), np.float32), 1), precision=exact)
    if rows <= 256 and n * bound < 2**24:
        above = before(totals).astype(jnp.int32)
    else:
        totals = totals.astype(jnp.int32)
        parts = jnp.stack([totals >> 12, totals & 4095])  # totals at most 2^24: 13 and 12 bits
        if rows <= 256:
            hi, lo = before(parts.astype(jnp.float32)).astype(jnp.int32)
        else:
            hi, lo = running_sum(parts, 2**12) - parts
        above = hi * 4096 + lo
    sums = within.astype(jnp.int32) + above[..., None]
    return sums.reshape(*batch, rows * b)[..., :n]


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters


def reuse_freed_memory(limit: int = 2**30) -> bool:
    """Let glibc's `malloc` keep freed blocks of up to `limit` bytes for reuse, instead of returning
    them to the OS: XLA:CPU's per-call buffers then stop page-faulting on every call.

    Measured on a 2-core VM (`experiments/bench_raster.py`): the VJP at 512^2 took 10,800 page faults
    per call (42 MiB of buffers), about a third of its time; the forward pass at 1024^2, 28,000.

    Process-wide, for the blocks of the main heap (a thread's own heap still returns a block to the OS
    once it is free; a single heap for all threads would avoid that, but doubled compile times here).
    JAX runs a CPU program with host callbacks (jaxraster's by default) on the calling thread; one
    without (`set_input_checks("nan")`) on a worker thread, unless `jax_cpu_enable_async_dispatch` is
    off.
    Freed memory then stays with the process, up to `limit` bytes at the top of the heap. Returns
    False, changing nothing, where the C library is not glibc. `limit` at most `2^31 - 1`.
    """
    if not 0 < limit < 2**31:
        raise ValueError(f"limit must be in [1, 2^31 - 1] bytes, got {limit}")
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # Blocks below `limit` come from the heap, and the heap is not trimmed back below it.
    return all([bool(mallopt(key, limit)) for key in (_M_MMAP_THRESHOLD, _M_TRIM_THRESHOLD)])


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def with_derivative_of(fn, value: PyTree[Array], *args) -> PyTree[Array]:
    """`value`, differentiated as `fn(*args)`, a function equal to it in exact arithmetic (a value
    computed where derivatives would cost more, or without them). Only the derivative's program
    evaluates `fn`; `value`'s own derivative is dropped."""
    return value


@with_derivative_of.defjvp
def _with_derivative_of_jvp(fn, primals, tangents):
    value, *args = primals
    _, tangent = jax.jvp(fn, tuple(args), tuple(tangents[1:]))
    return value, tangent
