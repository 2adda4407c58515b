"""Peer for bench_raster.py: the same frame through jaxrenderer (PyPI `jaxrenderer`, O(pixels x faces)).

Run with the Python of a virtual environment that has jaxrenderer and its old jax (about 0.4.13):

    /opt/jr-venv/bin/python experiments/peers/jaxrenderer_peer.py SCENE.npz [gouraud]

`SCENE.npz` holds `pos (V, 3)`, `faces (F, 3)`, `colors (V, 3)`, `view (4, 4)`, `proj (4, 4)` (float32,
int32), `light (3,)`, `size` and `repeats`. The frame, at `size x size`, jit-compiled once, is by default
jaxraster's: normal, world position and colour interpolated perspective-correct, and the diffuse
shading of `bench_raster.py` per fragment with the point light at `light`, both windings drawn
(`DiffuseShader` below, written on jaxrenderer's `Shader` API). With `gouraud`, it is jaxrenderer's own
Gouraud shader (lighting per vertex by a directional light, back faces discarded), the cheaper frame of
earlier runs. Prints one JSON line: `compile_s`, `forward_ms` (median of `repeats`, or of as many runs
as fit in 30 s, at least 3), `coverage` and the jax version; with `--image OUT.npy` also saves the
image (H, W, 3), row 0 at the top.
"""

import json
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from renderer import Buffers, Camera, LightSource, render
from renderer.geometry import normalise, to_homogeneous
from renderer.shader import PerFragment, PerVertex, Shader
from renderer.shaders.gouraud import GouraudExtraInput, GouraudShader


class DiffuseInput(NamedTuple):
    position: jax.Array  # (V, 3) world space
    normal: jax.Array  # (V, 3)
    colour: jax.Array  # (V, 3)
    light: jax.Array  # (3,) point light, world space


class DiffuseVarying(NamedTuple):
    colour: jax.Array
    normal: jax.Array
    position: jax.Array


class DiffuseOutput(NamedTuple):
    canvas: jax.Array


class DiffuseShader(Shader[DiffuseInput, DiffuseVarying, DiffuseOutput]):
    """bench_raster.py's frame: `colour (0.1 + 0.9 clip(n . l, 0, 1))` per fragment, with `n` the
    normalized interpolated normal and `l` the normalized direction to the light."""

    @staticmethod
    def vertex(gl_VertexID, gl_InstanceID, camera, extra):
        gl_Position = camera.to_clip(to_homogeneous(extra.position[gl_VertexID]))
        varying = DiffuseVarying(extra.colour[gl_VertexID], extra.normal[gl_VertexID], extra.position[gl_VertexID])
        return PerVertex(gl_Position=gl_Position), varying

    @staticmethod
    def fragment(gl_FragCoord, gl_FrontFacing, gl_PointCoord, varying, extra):
        built_in = Shader.fragment(gl_FragCoord, gl_FrontFacing, gl_PointCoord, varying, extra)[0]
        n, to_light = normalise(varying.normal), normalise(extra.light - varying.position)
        diffuse = 0.1 + 0.9 * jnp.clip(jnp.dot(n, to_light), 0.0, 1.0)
        shaded = DiffuseVarying(varying.colour * diffuse, varying.normal, varying.position)
        return PerFragment(keeps=built_in.keeps, use_default_depth=built_in.use_default_depth), shaded

    @staticmethod
    def mix(gl_FragDepth, keeps, extra):
        mixer_output, mixed = Shader.mix(gl_FragDepth, keeps, extra)
        return mixer_output, DiffuseOutput(canvas=mixed.colour)


def main(path: str, gouraud: bool = False, image: str | None = None):
    data = np.load(path)
    size, repeats = int(data["size"]), int(data["repeats"])
    pos, faces, colors = jnp.asarray(data["pos"]), jnp.asarray(data["faces"]), jnp.asarray(data["colors"])
    camera = Camera.create(
        view=jnp.asarray(data["view"]),
        projection=jnp.asarray(data["proj"]),
        viewport=Camera.viewport_matrix(lowerbound=jnp.zeros(2), dimension=jnp.array([size, size]), depth=1),
    )
    normals = pos / jnp.maximum(jnp.linalg.norm(pos, axis=1, keepdims=True), 1e-12)
    if gouraud:
        if float(jnp.abs(pos[:, 2]).max()) == 0:  # the flat quad: normals towards the camera
            normals = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), pos.shape)
        light = LightSource(direction=jnp.array([0.3, 0.4, 1.0]), colour=jnp.ones(3))
        shader, extra = GouraudShader, lambda p, c: GouraudExtraInput(position=p, colour=c, normal=normals, light=light)
    else:
        light = jnp.asarray(data["light"])
        shader, extra = DiffuseShader, lambda p, c: DiffuseInput(position=p, normal=normals, colour=c, light=light)

    @jax.jit
    def frame(pos, colors):
        buffers = Buffers(zbuffer=jnp.ones((size, size)), targets=(jnp.zeros((size, size, 3)),))
        return render(camera, shader, buffers, faces, extra(pos, colors))

    t0 = time.perf_counter()
    out = jax.block_until_ready(frame(pos, colors))
    compile_s = time.perf_counter() - t0
    times = []
    while len(times) < repeats and (len(times) < 3 or sum(times) < 30):  # at least 3 runs, ~30 s at most
        t0 = time.perf_counter()
        jax.block_until_ready(frame(pos, colors))
        times.append(time.perf_counter() - t0)
    canvas = np.asarray(out.targets[0])
    if image is not None:
        np.save(image, canvas.transpose(1, 0, 2)[::-1])  # jaxrenderer's canvas: (x, y), y up
    print(json.dumps({
        "compile_s": compile_s, "forward_ms": 1e3 * float(np.median(times)),
        "coverage": float((canvas.sum(-1) > 0).mean()), "jax": jax.__version__,
    }))


if __name__ == "__main__":
    args = sys.argv[1:]
    image = args[args.index("--image") + 1] if "--image" in args else None
    main(args[0], gouraud="gouraud" in args, image=image)
