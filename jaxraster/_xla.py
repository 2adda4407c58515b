"""Control over XLA:CPU's fusion, where it costs many times the work.

XLA:CPU fuses cheap producers into every consumer loop: a value computed once per triangle is then
recomputed once per pixel, and a value read by three scatters is computed three times.
`jax.lax.optimization_barrier` does not survive its pipeline; a `cond`'s branches are compiled apart.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, PyTree


def computed_once(fn, key: Array, *args) -> PyTree[Array]:
    """`fn(*args)`, computed once into memory. For a linear `fn` it is linear, and its transpose holds
    the cotangent in memory too.

    A `cond` on `b | ~b` (always true; XLA does not fold it), `b` from one element of `key`, an array
    that is neither a compile-time constant nor a tangent: the result never depends on `key`, and XLA
    cannot merge the branch into the surrounding code.
    """
    b = jnp.ravel(key)[0] != 0

    def zeros(*a):
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn, *a))

    return jax.lax.cond(b | ~b, fn, zeros, *args)
