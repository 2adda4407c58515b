"""`reuse_freed_memory`: XLA:CPU's per-call buffers stop page-faulting on every call."""

import json
import subprocess
import sys

import pytest

import jaxraster as jr

# A gradient at 512^2 whose buffers (35 MiB) are above glibc's largest mmap threshold (32 MiB): with
# glibc's defaults they are mapped afresh, and fault page by page, on every call. `faults`: the median
# over 8 calls after 3 (one call that grows the heap, as one did once in CI, is not the repeated case).
_SCRIPT = """
import json, resource, sys
import jax, jax.numpy as jnp
import jaxraster as jr
applied = jr.reuse_freed_memory() if sys.argv[1] == "reuse" else None
pos = jnp.array([[-1, -1, 0, 1], [1, -1, 0, 1], [1, 1, 0, 1], [-1, 1, 0, 1.0]])
faces = jnp.array([[0, 1, 2], [0, 2, 3]])
loss = lambda c: jnp.sum(jr.interpolate(c, jr.rasterize(pos, faces, resolution=(512, 512)), faces) ** 2)
grad = jax.jit(jax.grad(loss)).lower(jnp.ones((4, 8))).compile()
pages = grad.memory_analysis().temp_size_in_bytes / resource.getpagesize()
for _ in range(3):
    jax.block_until_ready(grad(jnp.ones((4, 8))))
faults = []
for _ in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    jax.block_until_ready(grad(jnp.ones((4, 8))))
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({"applied": applied, "pages": pages, "faults": sorted(faults)[len(faults) // 2]}))
"""


def _faults(mode: str) -> dict:
    done = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.splitlines()[-1])


def test_reuse_freed_memory_stops_the_page_faults_of_repeated_calls():
    default, reused = _faults("default"), _faults("reuse")
    assert default["pages"] > 8192  # over 32 MiB of buffers
    assert default["faults"] > default["pages"] / 2  # the premise: they fault again on every call
    assert reused["applied"] is True
    assert reused["faults"] < reused["pages"] / 50


def test_reuse_freed_memory_rejects_a_limit_out_of_range():
    for limit in (0, 2**31):
        with pytest.raises(ValueError, match="limit"):
            jr.reuse_freed_memory(limit)
