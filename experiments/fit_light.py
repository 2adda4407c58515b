"""Q: how well, and how fast, do optimistix's solvers recover a point light from images of the creature?

The creature (about 4,900 faces) under per-fragment Phong (Ka 0.15, Kd 0.75, Ks 0.35, shininess 24)
and one point light is rendered from `--views` cameras at `--size`^2: the targets. From `--starts`
random starts 1 to 2 units from the light, each solver recovers the light's position (and, with
`--fit-color`, its colour), once from the noise-free targets and once from targets with Gaussian
noise of standard deviation `--noise`:

- Levenberg-Marquardt and Gauss-Newton: `optimistix.least_squares` on the residual images
  (forward-mode Jacobians);
- BFGS: `optimistix.minimise` on the L2 loss `0.5 * sum(residual ** 2)`;
- Adam (optax, through `optimistix.OptaxMinimiser`): `--adam-steps` steps of learning rate `--adam-lr`
  on the same loss, the first-order baseline;
- Levenberg-Marquardt again with the whole `render` per iteration instead of fragments rasterized
  once (`fixed_fragments=False`): the cost of re-rasterizing.

Metrics per solver (worst and median over the starts): `position_error` = |p - p_true| / (distance
from the light to the centre of the creature's bounding box); PSNR and SSIM (scikit-image) of the
fitted image against the noise-free target; iterations (optimistix's `num_steps`); `solve_seconds`,
the wall time of a solve once compiled; `compile_seconds`, the first call's extra time.

`--peer mitsuba` runs the same task with Mitsuba 3 (`llvm_ad_rgb`, `direct` integrator, point light,
diffuse BSDF, Adam with the same steps and learning rate) when it is installed. Mitsuba has no ambient
term, its point light falls off with distance and it traces shadows, so its images differ from
jaxraster's: it fits its own target, and only position error and time compare.

Writes `results.json`, `target.png`, `target_noisy.png`, `start.png`, `fit_<solver>.png` (from the
noisy targets), `convergence.png` and `convergence_noisy.png` (relative error per iteration, first
start) to `--out`, and prints a markdown table.

Run: `python experiments/fit_light.py --out out/fit_light --peer mitsuba`.
"""

import glob
import os
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _fit_common import aggregate, arguments, compile_seconds, condition_rows, history, image_metrics, machine, plot, report, save_png, snake, solve, solve_stats, solver, timed

import jaxraster as jr
from jaxraster._assets import creature

TRUE_POSITION = (-3.0, 3.0, 3.5)
TRUE_COLOR = (1.0, 0.85, 0.7)
TARGET = (0.0, -0.1, 0.0)
FOVY = 0.75
# (name, pipeline): the solvers above; "fixed" rasterizes once, "full" renders from scratch each time.
VARIANTS = [("LevenbergMarquardt", "fixed"), ("GaussNewton", "fixed"), ("BFGS", "fixed"), ("Adam", "fixed"),
            ("LevenbergMarquardt", "full")]
COLUMNS = [("solver", "label", "s"), ("targets", "condition", "s"), ("position error (max)", "position_error", ".1e"),
           ("median", "position_error_median", ".1e"), ("PSNR dB (min)", "psnr", ".1f"), ("SSIM (min)", "ssim", ".4f"),
           ("iterations (max)", "iterations", "d"), ("solve s (max)", "solve_seconds", ".3f"),
           ("median s", "solve_seconds_median", ".3f"), ("compile s", "compile_seconds", ".2f")]


def key(name: str, pipeline: str) -> str:
    return snake(name) + ("_full_render" if pipeline == "full" else "")


def eyes(views: int) -> list[np.ndarray]:
    """Camera positions: the first in front of the creature's left flank, the others turned about y."""
    out = []
    for k in range(views):
        angle = np.radians(35.0 * ((k + 1) // 2) * (-1) ** k)  # 0, -35, +35, -70, ... degrees
        out.append(np.array([4.6 * np.sin(angle), 0.7, 4.6 * np.cos(angle)]))
    return out


def build(views: int, size: int, fit_color: bool):
    """The creature, one `Uniforms` per view, the vertex attributes and the `where` of the parameters."""
    mesh = creature()
    projection = jr.perspective(FOVY, 1.0, 0.1, 20.0)
    light = jr.PointLight(jnp.array(TRUE_POSITION), jnp.array(TRUE_COLOR))
    material = jr.Material(ambient=0.15, diffuse=0.75, specular=0.35, shininess=24.0)
    uniforms = [jr.Uniforms(jnp.eye(4), jr.look_at(jnp.asarray(e, jnp.float32), jnp.array(TARGET),
                                                   jnp.array([0.0, 1.0, 0.0])), projection, light, material)
                for e in eyes(views)]
    attributes = {"position": mesh.positions, "normal": mesh.normals}
    if fit_color:
        where = lambda a, u: (u.lights[0].position, u.lights[0].color)
    else:
        where = lambda a, u: u.lights[0].position
    return mesh, uniforms, attributes, where


def position_of(y):
    return y[0] if isinstance(y, tuple) else y


def mitsuba_peer(mesh, eye, size: int, starts: list, steps: int, lr: float, spp: int, scale: float,
                 coverage: np.ndarray) -> dict | None:
    """The same fit in Mitsuba 3 (Adam), or None when Mitsuba is not installed."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ:  # Dr.Jit's CPU backend needs a recent libLLVM (19 here)
        found = sorted(glob.glob("/usr/lib/*/libLLVM-19.so*") + glob.glob("/usr/lib/llvm-19/lib/libLLVM*.so*"))
        if found:
            os.environ["DRJIT_LIBLLVM_PATH"] = found[0]
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError:
        print("peer mitsuba: not installed (pip install mitsuba); skipped")
        return None
    import trimesh

    mi.set_variant("llvm_ad_rgb")
    true = np.array(TRUE_POSITION)
    with tempfile.TemporaryDirectory() as tmp:
        ply = str(Path(tmp) / "creature.ply")
        trimesh.Trimesh(np.asarray(mesh.positions), np.asarray(mesh.faces), vertex_normals=np.asarray(mesh.normals),
                        process=False).export(ply)

        def load(pixel_format):
            return mi.load_dict({
                "type": "scene", "integrator": {"type": "direct"},
                "sensor": {"type": "perspective", "fov": float(np.degrees(FOVY)), "fov_axis": "y",
                           "to_world": mi.ScalarTransform4f().look_at(origin=list(map(float, eye)), target=list(TARGET),
                                                                       up=[0.0, 1.0, 0.0]),
                           "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"},
                                    "pixel_format": pixel_format},
                           "sampler": {"type": "independent", "sample_count": spp}},
                # Radiant intensity pi d^2 (times the colour): at the creature's centre, jaxraster's Kd cos.
                "light": {"type": "point", "position": list(TRUE_POSITION),
                          "intensity": {"type": "rgb", "value": [float(np.pi * scale**2 * c) for c in TRUE_COLOR]}},
                "creature": {"type": "ply", "filename": ply,
                             "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.75}}},
            })

        alpha = np.asarray(mi.render(load("rgba"), spp=spp))[..., 3]
        scene = load("rgb")
    params = mi.traverse(scene)
    target = mi.render(scene, params, spp=spp, seed=0)
    silhouette_iou = float(((alpha > 0.5) & coverage).sum() / ((alpha > 0.5) | coverage).sum())
    runs = []
    for i, y0 in enumerate(starts):
        opt = mi.ad.Adam(lr=lr)
        opt["light.position"] = mi.Point3f(*map(float, y0))
        params.update(opt)
        errors, times = [float(np.linalg.norm(np.asarray(y0) - true) / scale)], []
        for it in range(steps):
            t0 = time.perf_counter()
            image = mi.render(scene, params, spp=spp, seed=it + 1)
            loss = dr.mean(dr.square(image - target))
            dr.backward(loss)
            opt.step()
            params.update(opt)
            position = np.array(params["light.position"]).ravel()
            times.append(time.perf_counter() - t0)
            errors.append(float(np.linalg.norm(position - true) / scale))
            if (it + 1) % 25 == 0:
                print(f"  mitsuba start {i + 1}/{len(starts)} step {it + 1}/{steps}: error {errors[-1]:.2e}", flush=True)
        final = np.asarray(mi.render(scene, params, spp=spp, seed=0))
        runs.append({"start": i, "position": position.tolist(), "position_error": errors[-1], "errors": errors,
                     "solve_seconds": float(np.sum(times)), "compile_seconds": float(times[0] - np.median(times[1:])),
                     **image_metrics([final], [np.asarray(target)])})
    return {"runs": runs, "target": np.asarray(target), "silhouette_iou": silhouette_iou, "spp": spp, "steps": steps,
            "lr": lr, "variant": "llvm_ad_rgb", "integrator": "direct", "mitsuba": mi.__version__}


def main(args) -> dict:
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    mesh, uniforms, attributes, where = build(args.views, args.size, args.fit_color)
    lo, hi = np.asarray(mesh.positions).min(0), np.asarray(mesh.positions).max(0)
    true = np.array(TRUE_POSITION)
    scale = float(np.linalg.norm(true - (lo + hi) / 2))  # the light's distance from the creature

    def renderers(fixed):
        return tuple(jr.renderer(*jr.phong_shaders(), attributes, mesh.faces, u, where=where,
                                 resolution=(args.size, args.size), fixed_fragments=fixed) for u in uniforms)

    (fixed, setup_seconds) = timed(lambda: renderers(True))
    pipelines = {"fixed": fixed, "full": renderers(False)}
    truth = (jnp.array(TRUE_POSITION), jnp.array(TRUE_COLOR)) if args.fit_color else jnp.array(TRUE_POSITION)
    clean = tuple(r(truth) for r in fixed)
    noise_keys = jax.random.split(jax.random.key(args.seed), len(clean))
    noisy = tuple(t + args.noise * jax.random.normal(k, t.shape) for t, k in zip(clean, noise_keys))
    starts = []
    for _ in range(args.starts):
        direction = rng.normal(size=3)
        position = true + direction / np.linalg.norm(direction) * rng.uniform(1.0, 2.0)
        color = rng.uniform(0.5, 1.0, 3)
        p = jnp.asarray(position, jnp.float32)
        starts.append((p, jnp.asarray(color, jnp.float32)) if args.fit_color else p)
    print(f"creature, {int(mesh.faces.shape[0])} faces, {args.views} view(s) at {args.size}^2; light at {TRUE_POSITION}, "
          f"{scale:.2f} from the creature; {args.starts} starts; fragments rasterized once in {setup_seconds:.1f} s "
          "(compile included)", flush=True)

    def errors_of(y):
        p = np.asarray(position_of(y))
        color = float(np.linalg.norm(np.asarray(y[1]) - np.array(TRUE_COLOR))) if args.fit_color else None
        return float(np.linalg.norm(p - true) / scale), color

    results, histories = {}, {}
    for name, pipeline in VARIANTS:
        k = key(name, pipeline)
        label = name + (" (full render)" if pipeline == "full" else "")
        method = solver(name, rtol=args.rtol, atol=args.atol, adam_lr=args.adam_lr)
        max_steps = args.adam_steps if name == "Adam" else args.max_steps
        entry = {"label": label, "pipeline": pipeline}
        for condition, targets in [("noise_free", clean), ("noisy", noisy)]:
            residuals = jr.ImageResiduals(pipelines[pipeline], targets)
            if condition == "noise_free":
                entry["compile_seconds"] = compile_seconds(method, residuals, starts[0], max_steps)
            runs = []
            for i, y0 in enumerate(starts):
                sol, seconds = timed(solve, method, residuals, y0, max_steps)
                position_error, color_error = errors_of(sol.value)
                runs.append({"start": i, "position": np.asarray(position_of(sol.value)).tolist(),
                             "position_error": position_error, "color_error": color_error,
                             **solve_stats(name, sol, seconds),
                             **image_metrics([r(sol.value) for r in fixed], clean)})
                print(f"{label:>32} {condition:>10} start {i + 1}/{len(starts)}: error {position_error:.2e}, "
                      f"{runs[-1]['iterations']} iterations, {seconds:.3f} s", flush=True)
                if condition == "noisy" and i == 0 and pipeline == "fixed":
                    save_png(out / f"fit_{k}.png", fixed[0](sol.value))
            entry[condition] = {**aggregate(runs, ["position_error", "color_error"]), "runs": runs}
            if pipeline == "fixed":
                ys = history(method, residuals, starts[0], max_steps)
                histories.setdefault(condition, {})[label] = [errors_of(y)[0] for y in ys]
        results[k] = {**entry, **{m: v for m, v in entry["noise_free"].items() if m != "runs"}}

    save_png(out / "target.png", clean[0])
    save_png(out / "target_noisy.png", noisy[0])
    save_png(out / "start.png", fixed[0](starts[0]))
    peers = {}
    if args.peer == "mitsuba":
        coverage = np.asarray(fixed[0].fragments.triangle_id) >= 0
        peer = mitsuba_peer(mesh, eyes(1)[0], args.size, [position_of(s) for s in starts], args.adam_steps,
                            args.adam_lr, args.mitsuba_spp, scale, coverage)
        if peer is not None:
            save_png(out / "mitsuba_target.png", peer.pop("target"))
            runs = peer.pop("runs")
            peers["mitsuba"] = {**peer, "label": f"Mitsuba 3 Adam (peer, spp {args.mitsuba_spp})",
                                "condition": "noise_free", **aggregate(runs, ["position_error", "color_error"]),
                                "compile_seconds": float(np.median([r["compile_seconds"] for r in runs])),
                                "iterations": args.adam_steps, "runs": runs}
            histories["noise_free"][peers["mitsuba"]["label"]] = runs[0]["errors"]
            print(f"Mitsuba silhouette against jaxraster's coverage: IoU {peer['silhouette_iou']:.4f}")

    for condition, curves in histories.items():
        plot(out / ("convergence.png" if condition == "noise_free" else "convergence_noisy.png"),
             {label: (np.arange(1, len(e) + 1), e) for label, e in curves.items()},
             title=f"light position, {condition.replace('_', '-')} target{'s' if args.views > 1 else ''}, first start",
             xlabel="iteration + 1", ylabel="relative position error", logx=True, floor=1e-8)

    summary = {
        "question": "recover a point light's position from images of the creature",
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "true_position": TRUE_POSITION, "true_color": TRUE_COLOR, "light_distance": scale,
        "faces": int(mesh.faces.shape[0]), "setup_seconds": setup_seconds,
        "starts": [np.asarray(position_of(s)).tolist() for s in starts],
        "solvers": results, "peers": peers, "machine": machine(),
    }
    rows = condition_rows(results) + [{**p, "condition": "noise-free"} for p in peers.values()]
    return report(out, summary, rows, COLUMNS)


def parse(argv=None):
    parser = arguments(__doc__, "fit_light", adam_steps=100, adam_lr=0.05, starts=True)
    parser.add_argument("--views", type=int, default=1, help="number of target images (cameras)")
    parser.add_argument("--fit-color", action="store_true", help="also recover the light's RGB colour")
    parser.add_argument("--peer", choices=["mitsuba"], help="also run the task with this renderer, if installed")
    parser.add_argument("--mitsuba-spp", type=int, default=4, help="Mitsuba samples per pixel")
    return parser.parse_args(argv)


if __name__ == "__main__":
    main(parse())
