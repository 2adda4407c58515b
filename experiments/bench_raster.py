"""Q: how fast is rasterize + interpolate + diffuse shading, and its VJP, against peers?

Scenes: an icosphere (subdivisions 2-6, 320 to 81,920 faces) filling about half the image under a
perspective camera, a full-screen triangle pair, and (`uv100k`) a UV sphere of 101,120 faces, the
memory check (1024^2 with 100k faces under 2 GiB), at 256^2, 512^2 and 1024^2; a kind ending in
`floor` (`ico5floor`) adds a floor that runs behind the camera, two triangles that need clipping; one
ending in `behind` (`ico5behind`) adds a copy of the scene behind the camera, dropped unclipped; one
ending in `+k` (`ico6+1`) adds k small triangles in front of the sphere (face counts off a multiple of 8).
Per configuration: compile time, forward median (>= 10 runs), VJP median (L2 image loss w.r.t.
vertex colours and the light position), peak resident memory. Each configuration runs in processes of
its own: with `jaxraster.reuse_freed_memory()` (the numbers compared with the peers), with glibc's
default `malloc`, whose per-call page faults cost XLA:CPU a quarter to a third of the time, and, except
on scenes that need clipping, with `rasterize(..., clip=False)` (no clipping branch; its forward image
is compared with the default's, bit for bit). Peers, when
installed, render the same scenes in the same run: Mesa llvmpipe through moderngl (real OpenGL: the
same frame, diffuse shading per fragment, depth test and readback; and per-vertex colours only, the
cheaper frame of earlier runs) and jaxrenderer (the same frame, a shader on its API, in the virtual
environment `--jaxrenderer-python`, which needs an old jax; `experiments/peers/jaxrenderer_peer.py`).
Each peer's image is checked against jaxraster's: the share of pixels within 1/255 in every channel.
jaxrenderer costs O(pixels x faces): it runs only where pixels x faces <= `--jaxrenderer-max-work`,
under a timeout. Writes results.json and results.md.
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SUBDIVISIONS = [2, 3, 4, 5, 6]
RESOLUTIONS = [256, 512, 1024]
PEERS = Path(__file__).parent / "peers"
# jaxrenderer runs on XLA:CPU too: the same malloc settings as `jaxraster.reuse_freed_memory`.
REUSE_FREED_MEMORY = {"MALLOC_MMAP_THRESHOLD_": str(2**30), "MALLOC_TRIM_THRESHOLD_": str(2**30)}
LIGHT = (2.0, 3.0, 4.0)  # the point light of every renderer's frame, world space


def scene(kind: str):
    """World positions (V, 3) float32, faces (F, 3) int32, colours (V, 3), view-projection (4, 4)."""
    import trimesh

    if kind.endswith("floor"):  # the scene and a floor under it that runs behind the camera: clipping
        pos, faces, colors, vp = scene(kind[: -len("floor")])
        floor = np.array([[-20, -1.2, 10], [20, -1.2, 10], [20, -1.2, -20], [-20, -1.2, -20]], np.float32)
        quads = len(pos) + np.array([[0, 1, 2], [0, 2, 3]], np.int32)
        colors = np.concatenate([colors, np.full((4, 3), 0.6, np.float32)])
        return np.concatenate([pos, floor]), np.concatenate([faces, quads]), colors, vp
    if kind.endswith("behind"):  # the scene and a copy of it behind the camera: all of it outside the near plane
        pos, faces, colors, vp = scene(kind[: -len("behind")])
        behind = pos + np.array([0, 0, 6.4], np.float32)  # the sphere's centre at camera z = +3.2
        return np.concatenate([pos, behind]), np.concatenate([faces, faces + len(pos)]), np.concatenate([colors] * 2), vp
    if "+" in kind:  # the scene and k more small triangles, at the bottom of the image
        kind, k = kind.split("+")
        pos, faces, colors, vp = scene(kind)
        extra = np.array([[-1, -0.9, 1.5], [1, -0.9, 1.5], [-1, -0.7, 1.5]], np.float32)
        colors = np.concatenate([colors, np.full((3, 3), 0.6, np.float32)])
        more = np.broadcast_to(np.arange(len(pos), len(pos) + 3, dtype=np.int32), (int(k), 3))
        return np.concatenate([pos, extra]), np.concatenate([faces, more]), colors, vp
    if kind == "quad":
        pos = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32)
        faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
        vp = np.eye(4, dtype=np.float32)  # the quad is the whole screen in NDC
    else:
        if kind == "uv100k":
            mesh = trimesh.creation.uv_sphere(radius=1.0, count=[160, 160])  # 101,120 faces
        else:
            mesh = trimesh.creation.icosphere(subdivisions=int(kind[3:]))
        pos, faces = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)
        f = 1 / np.tan(0.4)
        near, far = 0.1, 10.0
        proj = np.array([[f, 0, 0, 0], [0, f, 0, 0], [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)],
                         [0, 0, -1, 0]], np.float32)
        view = np.eye(4, dtype=np.float32)
        view[2, 3] = -3.2  # sphere of radius 1 at distance 3.2: about half the image
        vp = proj @ view
    colors = np.random.default_rng(0).uniform(0.2, 1.0, size=pos.shape).astype(np.float32)
    return pos, faces, colors, vp


def forward_pass(kind: str, size: int, clip: bool = True):
    """The benchmark's forward pass on one scene: `shade(positions, colors, light)` -> `(H, W, 3)` (rasterize,
    interpolate, diffuse shading; not jitted), its arguments, and the faces and view-projection."""
    import jax
    import jax.numpy as jnp

    import jaxraster as jr

    pos, faces, colors, vp = scene(kind)
    faces = jnp.asarray(faces)
    resolution = (size, size)
    normals = jr.safe_normalize(jnp.asarray(pos))

    def inverse_length(a, b, c):
        """`1 / |(a, b, c)|` per pixel, 0 for a (near) zero vector, whose gradient stays finite."""
        n2 = a * a + b * b + c * c
        ok = n2 > 1e-12
        return jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, n2, 1)), 0)

    def shade(positions, colors, light):
        pos_clip = jnp.concatenate([positions, jnp.ones_like(positions[:, :1])], 1) @ jnp.asarray(vp).T
        frags = jr.rasterize(pos_clip, faces, resolution=resolution, clip=clip)
        # Three arrays in one pass, not one of 9 channels: the gradient then moves only the colours'
        # channels. The undifferentiated vectors by `(H, W)` planes, the dot product written out: XLA
        # on CPU reduces over a size-3 last axis many times slower. The light by components: its
        # gradient is then three sums over the image. The diffuse factor repeated over the channels:
        # the gradient of a broadcast would be such a reduction. README, "Performance notes for your own shaders".
        normal, position, color = jr.interpolate((normals, positions, colors), frags, faces)
        n = [normal[..., i] for i in range(3)]
        to_light = [light[i] - position[..., i] for i in range(3)]
        cosine = n[0] * to_light[0] + n[1] * to_light[1] + n[2] * to_light[2]
        cosine = cosine * inverse_length(*n) * inverse_length(*to_light)
        diffuse = (0.1 + 0.9 * jnp.clip(cosine, 0, 1))[..., None]
        return color * jnp.concatenate([diffuse] * 3, axis=-1)

    return shade, (jnp.asarray(pos), jnp.asarray(colors), jnp.array(LIGHT)), faces, vp


def vjp_program(shade, positions, size: int):
    """The benchmark's VJP, `(colors, light) -> (d loss / d colors, d loss / d light)` (not jitted): the
    gradient of an L2 image loss against a black image, at fixed `positions`."""
    import jax
    import jax.numpy as jnp

    target = jnp.zeros((size, size, 3))
    loss = lambda colors, light: jnp.mean((shade(positions, colors, light) - target) ** 2)
    return jax.grad(loss, argnums=(0, 1))


def run_one(kind: str, size: int, repeats: int, reuse: bool, image_path: Path | None = None, clip: bool = True) -> dict:
    """Time jaxraster on one configuration (called in a fresh process), with `reuse_freed_memory` or
    glibc's default `malloc`, and with `rasterize(..., clip=clip)`; save the forward image (H, W, 3) to
    `image_path` if given."""
    import jax
    import jax.numpy as jnp

    import jaxraster as jr

    if reuse:
        assert jr.reuse_freed_memory()

    shade, args, faces, vp = forward_pass(kind, size, clip)
    resolution = (size, size)
    forward = jax.jit(shade)
    vjp = jax.jit(vjp_program(shade, args[0], size))

    def median_ms(fn, *a):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(times))

    t0 = time.perf_counter()
    image = jax.block_until_ready(forward(*args))
    compile_s = time.perf_counter() - t0
    fwd = median_ms(forward, *args)
    t0 = time.perf_counter()
    jax.block_until_ready(vjp(*args[1:]))
    vjp_compile_s = time.perf_counter() - t0
    bwd = median_ms(vjp, *args[1:])
    if image_path is not None:
        np.save(image_path, np.asarray(image))
    frags = jax.jit(lambda p: jr.rasterize(p, faces, resolution=resolution))(
        jnp.concatenate([args[0], jnp.ones_like(args[0][:, :1])], 1) @ jnp.asarray(vp).T)
    return {
        "kind": kind, "size": size, "faces": int(faces.shape[0]), "compile_s": compile_s,
        "forward_ms": fwd, "vjp_compile_s": vjp_compile_s, "vjp_ms": bwd,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "coverage": float((np.asarray(frags.triangle_id) >= 0).mean()),
        "checksum": float(np.asarray(image).sum()),
    }


# jaxraster's forward frame in GLSL: perspective-correct normal, position and colour, diffuse per fragment.
_GL_DIFFUSE = ("""#version 330
uniform mat4 vp; in vec3 p; in vec3 n; in vec3 c; out vec3 v_n; out vec3 v_p; out vec3 v_c;
void main() { gl_Position = vp * vec4(p, 1.0); v_n = n; v_p = p; v_c = c; }""", """#version 330
uniform vec3 light; in vec3 v_n; in vec3 v_p; in vec3 v_c; out vec4 f;
void main() {
    float d = 0.1 + 0.9 * clamp(dot(normalize(v_n), normalize(light - v_p)), 0.0, 1.0);
    f = vec4(v_c * d, 1.0);
}""", "3f 3f 3f", ("p", "n", "c"))
# The cheaper frame of earlier benchmarks: per-vertex colours, no lighting.
_GL_COLOUR = ("""#version 330
uniform mat4 vp; in vec3 p; in vec3 c; out vec3 v_c; void main() { gl_Position = vp * vec4(p, 1.0); v_c = c; }""",
              "#version 330\nin vec3 v_c; out vec4 f; void main() { f = vec4(v_c, 1.0); }", "3f 12x 3f", ("p", "c"))


def _agreement(image: np.ndarray, reference: Path | None):
    """Share of pixels of `image` (H, W, 3, in [0, 1] or 8-bit) whose 8-bit colour is within 1 of
    jaxraster's saved image in every channel (NaN counts as disagreeing), or None without one."""
    if reference is None or not reference.exists():
        return None
    to_8bit = lambda a: np.round(np.clip(a, 0, 1) * 255) if a.dtype != np.uint8 else a.astype(float)
    return float((np.abs(to_8bit(image) - to_8bit(np.load(reference))).max(-1) <= 1).mean())


def run_llvmpipe(kind: str, size: int, repeats: int, reference: Path | None = None):
    """jaxraster's forward frame on Mesa's llvmpipe (the same diffuse shading per fragment, depth test,
    8-bit readback), and the cheaper frame of per-vertex colours only; or None. With `reference`
    (jaxraster's image), the share of pixels whose 8-bit values agree within 1 in every channel."""
    try:
        import moderngl
    except ImportError:
        return None
    pos, faces, colors, vp = scene(kind)
    try:
        ctx = moderngl.create_standalone_context(backend="egl")
    except Exception as err:  # no EGL / llvmpipe on this machine
        print(f"  llvmpipe unavailable: {err}", file=sys.stderr)
        return None
    normals = pos / np.maximum(np.linalg.norm(pos, axis=1, keepdims=True), 1e-30)
    vbo = ctx.buffer(np.concatenate([pos, normals, colors], 1).astype("f4").tobytes())
    ibo = ctx.buffer(faces.astype("i4").tobytes())
    fbo = ctx.framebuffer(ctx.renderbuffer((size, size)), ctx.depth_renderbuffer((size, size)))
    fbo.use()
    ctx.enable(moderngl.DEPTH_TEST)  # GL_LESS: strictly nearer wins, as in jaxraster
    out = {"renderer": ctx.info["GL_RENDERER"]}
    for name, (vertex, fragment, layout, attributes) in (("forward_ms", _GL_DIFFUSE), ("colour_only_ms", _GL_COLOUR)):
        prog = ctx.program(vertex_shader=vertex, fragment_shader=fragment)
        prog["vp"].write(vp.T.astype("f4").tobytes())
        if "light" in prog:
            prog["light"].value = LIGHT
        vao = ctx.vertex_array(prog, [(vbo, layout, *attributes)], ibo)

        def frame():
            fbo.clear(0, 0, 0, 1, depth=1.0)
            vao.render()
            return fbo.read(components=3)

        image = frame()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            frame()
            times.append(time.perf_counter() - t0)
        out[name] = 1e3 * float(np.median(times))
        if name == "forward_ms":
            out["agree"] = _agreement(np.frombuffer(image, np.uint8).reshape(size, size, 3)[::-1], reference)  # GL: y up
    ctx.release()
    return out


def run_jaxrenderer(kind: str, size: int, repeats: int, python: Path, max_work: float, timeout_s: float,
                    reference: Path | None = None):
    """jaxraster's frame through jaxrenderer (`peers/jaxrenderer_peer.py`'s diffuse shader per fragment)
    in its own environment, with its agreement with `reference` (`_agreement`); or None if absent."""
    if not python.exists():
        return None
    pos, faces, colors, vp = scene(kind)
    if size * size * len(faces) > max_work:
        return {"status": "skipped", "why": f"pixels x faces > {max_work:.0e}"}
    with tempfile.TemporaryDirectory() as tmp:
        path, image = Path(tmp) / "scene.npz", Path(tmp) / "image.npy"
        np.savez(path, pos=pos, faces=faces, colors=colors, view=np.eye(4, dtype=np.float32), proj=vp,
                 light=np.array(LIGHT, np.float32), size=size, repeats=repeats)
        limit = lambda: resource.setrlimit(resource.RLIMIT_AS, (8 << 30, 8 << 30))  # fail, not swap
        try:
            done = subprocess.run([str(python), str(PEERS / "jaxrenderer_peer.py"), str(path), "--image", str(image)],
                                  cwd=tmp, capture_output=True, text=True, timeout=timeout_s, preexec_fn=limit,
                                  check=False, env={**os.environ, **REUSE_FREED_MEMORY})
        except subprocess.TimeoutExpired:
            return {"status": "timeout", "why": f"over {timeout_s:.0f} s"}
        agree = _agreement(np.load(image), reference) if done.returncode == 0 else None
    if done.returncode != 0:
        oom = done.returncode == -9 or any(m in done.stderr for m in ("RESOURCE_EXHAUSTED", "MemoryError", "bad_alloc"))
        print(f"  jaxrenderer failed: {done.stderr[-500:]}", file=sys.stderr)
        return {"status": "OOM" if oom else "error", "why": done.stderr[-200:]}
    return {"status": "ok", **json.loads(done.stdout.splitlines()[-1]), "agree": agree}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/bench_raster"))
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--sizes", type=int, nargs="*", default=RESOLUTIONS)
    parser.add_argument("--kinds", nargs="*", default=[f"ico{s}" for s in SUBDIVISIONS] + ["quad"])
    parser.add_argument("--jaxrenderer-python", type=Path, default=Path("/opt/jr-venv/bin/python"))
    parser.add_argument("--jaxrenderer-max-work", type=float, default=4e8, help="max pixels x faces")
    parser.add_argument("--jaxrenderer-timeout", type=float, default=300.0, help="seconds per config")
    parser.add_argument("--one", nargs=3, metavar=("KIND", "SIZE", "MALLOC"), help=argparse.SUPPRESS)
    parser.add_argument("--image", type=Path, help=argparse.SUPPRESS)  # with --one: save the forward image
    parser.add_argument("--no-clip", action="store_true", help=argparse.SUPPRESS)  # with --one: clip=False
    args = parser.parse_args()
    if args.one:
        reuse = args.one[2] == "reuse"
        print(json.dumps(run_one(args.one[0], int(args.one[1]), args.repeats, reuse, args.image, not args.no_clip)))
        return
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for size in args.sizes:
        for kind in args.kinds:
            image = args.out / f"image_{kind}_{size}.npy"
            one = lambda malloc, *more: json.loads(subprocess.run(
                [sys.executable, __file__, "--one", kind, str(size), malloc, "--repeats", str(args.repeats), *more],
                capture_output=True, text=True, check=True).stdout.splitlines()[-1])
            row, default = one("reuse", "--image", str(image)), one("default")
            row["default_malloc"] = {k: default[k] for k in ("forward_ms", "vjp_ms", "peak_rss_mib")}
            if not kind.endswith("floor"):  # `clip=False`, in a process of its own: its first call compiles afresh
                unclipped = args.out / f"image_{kind}_{size}_no_clip.npy"
                no_clip = one("reuse", "--no-clip", "--image", str(unclipped))
                row["no_clip"] = {k: no_clip[k] for k in ("compile_s", "forward_ms", "vjp_ms")}
                row["no_clip"]["same_frame"] = bool(np.array_equal(np.load(unclipped), np.load(image)))
                unclipped.unlink()
            row["llvmpipe"] = run_llvmpipe(kind, size, args.repeats, image)
            row["jaxrenderer"] = run_jaxrenderer(kind, size, args.repeats, args.jaxrenderer_python,
                                                 args.jaxrenderer_max_work, args.jaxrenderer_timeout, image)
            image.unlink(missing_ok=True)
            rows.append(row)
            print(f"{kind:6s} {size:5d}^2 F={row['faces']:6d}  compile {row['compile_s']:.2f}s  "
                  f"fwd {row['forward_ms']:8.2f} ms  vjp {row['vjp_ms']:8.2f} ms  peak {row['peak_rss_mib']:.0f} MiB  "
                  f"(default malloc: fwd {default['forward_ms']:.2f} vjp {default['vjp_ms']:.2f})  "
                  f"llvmpipe {_ms(row['llvmpipe'])}  jaxrenderer {_ms(row['jaxrenderer'])}", flush=True)
    machine = {"platform": platform.platform(), "processor": cpu_model(), "cpus": os.cpu_count()}
    (args.out / "results.json").write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))
    (args.out / "results.md").write_text(markdown(rows, machine))
    print(markdown(rows, machine))


def _ms(peer):
    if not peer:
        return "-"
    return f"{peer['forward_ms']:.2f} ms" if "forward_ms" in peer else f"{peer['status']} ({peer['why']})"


def _ratio(peer, row):
    """`peer ms (ratio to jaxraster)`, or why there is no number."""
    if not peer:
        return "-"
    if "forward_ms" not in peer:
        return peer["status"]
    return f"{peer['forward_ms']:.2f} ({peer['forward_ms'] / row['forward_ms']:.2g}x)"


def cpu_model() -> str:
    """The CPU's model name (Linux's `/proc/cpuinfo`), else `platform.processor()`: the VM's host
    changes, and with it every timing."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def markdown(rows, machine) -> str:
    head = ("| scene | faces | res | compile s | forward ms | VJP ms | peak MiB | default malloc: forward / VJP ms "
            "| `clip=False`: compile s / forward / VJP ms, same frame | llvmpipe ms (ratio) | llvmpipe agrees "
            "| llvmpipe, colours only | jaxrenderer ms (ratio) | jaxrenderer agrees |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        d, gl, jr = r["default_malloc"], r["llvmpipe"] or {}, r.get("jaxrenderer") or {}
        share = lambda peer: f"{100 * peer['agree']:.2f}%" if peer.get("agree") is not None else "-"
        colour_only = _ratio({"forward_ms": gl["colour_only_ms"]}, r) if "colour_only_ms" in gl else "-"
        nc = r.get("no_clip")
        no_clip = (f"{nc['compile_s']:.2f} / {nc['forward_ms']:.2f} / {nc['vjp_ms']:.2f}, "
                   f"{'yes' if nc['same_frame'] else 'NO'}" if nc else "-")
        lines.append(f"| {r['kind']} | {r['faces']} | {r['size']}^2 | {r['compile_s']:.2f} | {r['forward_ms']:.2f} "
                     f"| {r['vjp_ms']:.2f} | {r['peak_rss_mib']:.0f} | {d['forward_ms']:.2f} / {d['vjp_ms']:.2f} "
                     f"| {no_clip} | {_ratio(r['llvmpipe'], r)} | {share(gl)} | {colour_only} | {_ratio(r.get('jaxrenderer'), r)} "
                     f"| {share(jr)} |")
    why = sorted({f"{p['status']}: {p['why']}" for r in rows if (p := r.get("jaxrenderer")) and "why" in p
                  and p["status"] != "error"})
    note = (f"\n\nMachine: {machine['platform']}, {machine['processor']}, {machine['cpus']} CPUs. jaxraster and "
            "jaxrenderer with `reuse_freed_memory` (its malloc settings), except the default-malloc column. "
            "`clip=False`: `rasterize` without its clipping branch, in a fresh process (*same frame*: the forward "
            "image equals the default's, bit for bit). Ratio = peer time / jaxraster time (above 1: jaxraster is "
            "faster). llvmpipe renders jaxraster's frame (diffuse shading per fragment); *agrees*: the share of "
            "pixels whose 8-bit colour is within 1 of jaxraster's in every channel; *colours only*: per-vertex "
            "colours without lighting, the cheaper frame of earlier runs. "
            "jaxrenderer renders jaxraster's frame too (a shader of `peers/jaxrenderer_peer.py`); jaxrenderer "
            + (", ".join(why) if why else "ran everywhere") + ".\n")
    return head + "\n".join(lines) + note


if __name__ == "__main__":
    main()
