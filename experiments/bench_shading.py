"""Q: does `render` cost only what the scene uses? Flat colour < Gouraud < per-fragment Phong < textured Phong.

The built-in shaders are specialised when `render` is traced: a flat-coloured scene interpolates no
varyings, Gouraud shading interpolates one colour, per-fragment Phong interpolates world positions and
normals and lights every pixel, and textured Phong also interpolates uvs and filters the texture. The
creature (about 4,900 faces) is rendered at each level.

Metrics, per level (printed as a table, written to `bench_shading.json`): the varyings interpolated
(channels); the compile time of the whole `render` program and its steady-state frame time; and,
for the shading alone (vertex shader, interpolation, fragment shader, background; the fragments of
`rasterize` given), XLA's flop count and time. Times are medians (and minimum) over `--repeats`
interleaved rounds.

Run: `python experiments/bench_shading.py --out out/bench_shading`.
"""

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxraster as jr
from jaxraster._assets import creature
from jaxraster._render import Uniforms, fragment_stage, phong_shaders, render, vertex_stage
from jaxraster._shading import Material, PointLight


def levels(mesh, view, projection):
    """`(name, shading, attributes, uniforms)` from cheapest to dearest."""
    light = PointLight(jnp.array([-3.0, 3.0, 3.5]))
    lit = Material(ambient=0.15, diffuse=0.75, specular=0.35, shininess=24.0)
    flat = Material(ambient=1.0, diffuse=0.0, color=jnp.array([0.35, 0.65, 0.3]))
    eye = jnp.eye(4)
    shape = {"position": mesh.positions, "normal": mesh.normals}
    return [
        ("flat colour", "unlit", {"position": mesh.positions}, Uniforms(eye, view, projection, (), flat)),
        ("Gouraud", "vertex", shape, Uniforms(eye, view, projection, light, lit)),
        ("per-fragment Phong", "fragment", shape, Uniforms(eye, view, projection, light, lit)),
        ("textured Phong", "fragment", {**shape, "uv": mesh.uvs},
         Uniforms(eye, view, projection, light, lit, mesh.texture)),
    ]


def compiled(fn, *args):
    """`(executable, compile_s)`: `fn` jit-compiled ahead of time for `args`."""
    t0 = time.perf_counter()
    exe = jax.jit(fn).lower(*args).compile()
    return exe, time.perf_counter() - t0


def main(*, out: pathlib.Path, size: int, repeats: int) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    res = (size, size)
    mesh = creature()
    view = jr.look_at(jnp.array([0.0, 0.7, 4.6]), jnp.array([0.0, -0.1, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    projection = jr.perspective(0.75, 1.0, 0.1, 20.0)
    pos_clip = jr.to_clip(mesh.positions, jnp.eye(4), view, projection)
    fragments = jr.rasterize(pos_clip, mesh.faces, resolution=res)

    rows, programs = [], []
    for name, shading, attributes, uniforms in levels(mesh, view, projection):
        vs, fs = phong_shaders(shading=shading)

        def frame(a, u, vs=vs, fs=fs):
            return render(vs, fs, a, mesh.faces, u, resolution=res)

        def shade(a, u, frags, vs=vs, fs=fs):  # the same minus rasterize: its fragments are given
            varyings = vertex_stage(vs, a, u)[1]
            return fragment_stage(fs, varyings, frags, mesh.faces, u, background=None, perspective=True)

        frame_exe, compile_s = compiled(frame, attributes, uniforms)
        shade_exe, _ = compiled(shade, attributes, uniforms, fragments)
        cost = shade_exe.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        _, varyings = jax.eval_shape(jax.vmap(vs, in_axes=(0, None)), attributes, uniforms)
        rows.append({
            "level": name,
            "varyings": sorted(varyings),
            "channels": sum(int(np.prod(v.shape[1:])) for v in jax.tree.leaves(varyings)),
            "shading_mflops": float(cost.get("flops", float("nan"))) / 1e6,
            "compile_s": compile_s,
        })
        programs.append(((frame_exe, (attributes, uniforms)), (shade_exe, (attributes, uniforms, fragments))))

    # Interleaved rounds, so that drift in the machine's speed affects every level alike.
    times = np.zeros((repeats, len(programs), 2))
    for exe_args in programs:
        for exe, args in exe_args:
            jax.block_until_ready(exe(*args))  # warm up
    for r in range(repeats):
        for i, exe_args in enumerate(programs):
            for j, (exe, args) in enumerate(exe_args):
                t0 = time.perf_counter()
                jax.block_until_ready(exe(*args))
                times[r, i, j] = time.perf_counter() - t0
    for row, t in zip(rows, np.transpose(times, (1, 2, 0))):
        row.update(frame_ms=1e3 * float(np.median(t[0])), shading_ms=1e3 * float(np.median(t[1])),
                   shading_min_ms=1e3 * float(np.min(t[1])))

    print(f"creature, {int(mesh.faces.shape[0])} faces, {size}x{size}, median of {repeats} interleaved rounds")
    print(f"{'level':<20} {'varyings':<20} {'ch':>3} {'shading MFLOP':>13} {'compile s':>9} {'frame ms':>9} "
          f"{'shading ms':>10} {'min':>6}")
    for r in rows:
        print(f"{r['level']:<20} {','.join(r['varyings']) or '-':<20} {r['channels']:>3} {r['shading_mflops']:>13.2f} "
              f"{r['compile_s']:>9.2f} {r['frame_ms']:>9.2f} {r['shading_ms']:>10.2f} {r['shading_min_ms']:>6.2f}")
    results = {"size": size, "faces": int(mesh.faces.shape[0]), "repeats": repeats, "levels": rows,
               "jax": jax.__version__, "device": str(jax.devices()[0])}
    (out / "bench_shading.json").write_text(json.dumps(results, indent=2))
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/bench_shading"), help="output folder")
    parser.add_argument("--size", type=int, default=256, help="image height and width in pixels")
    parser.add_argument("--repeats", type=int, default=20, help="timed frames per level")
    args = parser.parse_args()
    main(out=args.out, size=args.size, repeats=args.repeats)
