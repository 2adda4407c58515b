"""Peer for bench_raster.py: the same frame through jaxrenderer (PyPI `jaxrenderer`, O(pixels x faces)).

Run with the Python of a virtual environment that has jaxrenderer and its old jax (about 0.4.13):

    /opt/jr-venv/bin/python experiments/peers/jaxrenderer_peer.py SCENE.npz

`SCENE.npz` holds `pos (V, 3)`, `faces (F, 3)`, `colors (V, 3)`, `view (4, 4)`, `proj (4, 4)` (float32,
int32), `size` and `repeats`. The frame is jaxrenderer's Gouraud shader (per-vertex colour times a
directional light, back faces discarded) at `size x size`, jit-compiled once. Prints one JSON line:
`compile_s`, `forward_ms` (median of `repeats`, or of
as many runs as fit in 30 s, at least 3), `coverage` and the jax version.
"""

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from renderer import Buffers, Camera, LightSource, render
from renderer.shaders.gouraud import GouraudExtraInput, GouraudShader


def main(path: str):
    data = np.load(path)
    size, repeats = int(data["size"]), int(data["repeats"])
    pos, faces, colors = jnp.asarray(data["pos"]), jnp.asarray(data["faces"]), jnp.asarray(data["colors"])
    camera = Camera.create(
        view=jnp.asarray(data["view"]),
        projection=jnp.asarray(data["proj"]),
        viewport=Camera.viewport_matrix(lowerbound=jnp.zeros(2), dimension=jnp.array([size, size]), depth=1),
    )
    normals = pos / jnp.maximum(jnp.linalg.norm(pos, axis=1, keepdims=True), 1e-12)
    if float(jnp.abs(pos[:, 2]).max()) == 0:  # the flat quad: normals towards the camera
        normals = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), pos.shape)
    light = LightSource(direction=jnp.array([0.3, 0.4, 1.0]), colour=jnp.ones(3))

    @jax.jit
    def frame(pos, colors):
        buffers = Buffers(zbuffer=jnp.ones((size, size)), targets=(jnp.zeros((size, size, 3)),))
        extra = GouraudExtraInput(position=pos, colour=colors, normal=normals, light=light)
        return render(camera, GouraudShader, buffers, faces, extra)

    t0 = time.perf_counter()
    out = jax.block_until_ready(frame(pos, colors))
    compile_s = time.perf_counter() - t0
    times = []
    while len(times) < repeats and (len(times) < 3 or sum(times) < 30):  # at least 3 runs, ~30 s at most
        t0 = time.perf_counter()
        jax.block_until_ready(frame(pos, colors))
        times.append(time.perf_counter() - t0)
    canvas = np.asarray(out.targets[0])
    print(json.dumps({
        "compile_s": compile_s, "forward_ms": 1e3 * float(np.median(times)),
        "coverage": float((canvas.sum(-1) > 0).mean()), "jax": jax.__version__,
    }))


if __name__ == "__main__":
    main(sys.argv[1])
