"""Control over XLA:CPU's fusion, where it costs many times the work.

XLA:CPU fuses cheap producers into every consumer loop: a value computed once per triangle is then
recomputed once per pixel, and a value read by three scatters is computed three times.
`jax.lax.optimization_barrier` does not survive its pipeline; the operands of a `cond` do.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, PyTree


def materialized(tree: PyTree[Array], token: Bool[Array, ""]) -> PyTree[Array]:
    """`tree`, computed once into memory. `token` must be true at run time, but unknown to the compiler
    (a comparison on data, say). Linear, so it also holds the cotangent in memory in reverse mode."""
    return jax.lax.cond(token, lambda t: t, lambda t: jax.tree.map(jnp.zeros_like, t), tree)
