"""Control over XLA:CPU's fusion, where it costs many times the work.

XLA:CPU fuses cheap producers into every consumer loop: a value computed once per triangle is then
recomputed once per pixel, and a value read by three scatters is computed three times.
`jax.lax.optimization_barrier` does not survive its pipeline; a `cond`'s branches are compiled apart.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, PyTree


def computed_once(fn, token: Bool[Array, ""], *args) -> PyTree[Array]:
    """`fn(*args)`, computed once into memory. `token` must be true at run time but unknown to the
    compiler (a comparison on data, say). For a linear `fn` it is linear, and its transpose holds the
    cotangent in memory too."""

    def zeros(*a):
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn, *a))

    return jax.lax.cond(token, fn, zeros, *args)
