"""Q: are the Phong coefficients Ka, Kd, Ks and the shininess recovered from one image of the creature?

The creature under per-fragment Phong and one known point light (as in `fit_light.py`) is rendered
at `--size`^2 with Ka 0.15, Kd 0.75, Ks 0.35 and shininess 24: the target. From `--starts` random
materials (Ka in [0.05, 0.4], Kd in [0.3, 1], Ks in [0.1, 0.6], shininess in [6, 80]) each solver
recovers the four, from the noise-free target and from one with Gaussian noise of standard
deviation `--noise`. The unknowns are `(Ka, Kd, Ks, log shininess)`, all of order one: a small
`equinox.Module` maps them to the renderer's parameters. Solvers as in `fit_light.py`:
Levenberg-Marquardt and Gauss-Newton on the residual image, BFGS and Adam (`--adam-steps`,
`--adam-lr`) on the L2 loss.

Metrics per solver (worst and median over the starts): `parameter_error`, the largest relative error
of the four; PSNR and SSIM of the fitted image against the noise-free target; iterations;
`solve_seconds` once compiled; `compile_seconds`, the first call's extra time.

Writes `results.json`, `target.png`, `fit_<solver>.png` (from the noisy target) and `convergence.png`
(parameter error per iteration, first start, noise-free) to `--out`, and prints a markdown table.

Run: `python experiments/fit_material.py --out out/fit_material`.
"""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from _fit_common import aggregate, arguments, compile_seconds, condition_rows, history, image_metrics, machine, plot, report, save_png, snake, solve, solve_stats, solver, timed

import jaxraster as jr
from jaxraster._assets import creature

TRUE = np.array([0.15, 0.75, 0.35, 24.0])  # Ka, Kd, Ks, shininess
LOW, HIGH = np.array([0.05, 0.3, 0.1, 6.0]), np.array([0.4, 1.0, 0.6, 80.0])
SOLVERS = ["LevenbergMarquardt", "GaussNewton", "BFGS", "Adam"]
COLUMNS = [("solver", "label", "s"), ("targets", "condition", "s"), ("parameter error (max)", "parameter_error", ".1e"),
           ("median", "parameter_error_median", ".1e"), ("PSNR dB (min)", "psnr", ".1f"), ("SSIM (min)", "ssim", ".4f"),
           ("iterations (max)", "iterations", "d"), ("solve s (max)", "solve_seconds", ".3f"),
           ("compile s", "compile_seconds", ".2f")]


class LogShininess(eqx.Module):
    """`(Ka, Kd, Ks, log shininess) -> image`, through a renderer whose `where` picks the four."""

    render: jr.Renderer

    def __call__(self, y):
        return self.render((y[0], y[1], y[2], jnp.exp(y[3])))


def to_unknowns(material: np.ndarray) -> jnp.ndarray:
    return jnp.asarray(np.concatenate([material[:3], np.log(material[3:])]), jnp.float32)


def to_material(y) -> np.ndarray:
    y = np.asarray(y, np.float64)
    return np.concatenate([y[:3], np.exp(y[3:])])


def main(args) -> dict:
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    mesh = creature()
    view = jr.look_at(jnp.array([0.0, 0.7, 4.6]), jnp.array([0.0, -0.1, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    material = jr.Material(*map(float, TRUE))
    uniforms = jr.Uniforms(jnp.eye(4), view, jr.perspective(0.75, 1.0, 0.1, 20.0),
                           jr.PointLight(jnp.array([-3.0, 3.0, 3.5])), material)
    where = lambda a, u: (u.material.ambient, u.material.diffuse, u.material.specular, u.material.shininess)
    attributes = {"position": mesh.positions, "normal": mesh.normals}
    image, setup_seconds = timed(lambda: LogShininess(jr.renderer(
        *jr.phong_shaders(), attributes, mesh.faces, uniforms, where=where, resolution=(args.size, args.size),
        fixed_fragments=True)))
    clean = image(to_unknowns(TRUE))
    noisy = clean + args.noise * jax.random.normal(jax.random.key(args.seed), clean.shape)
    starts = [to_unknowns(rng.uniform(LOW, HIGH)) for _ in range(args.starts)]
    print(f"creature, {int(mesh.faces.shape[0])} faces, {args.size}^2, material {TRUE.tolist()}; {args.starts} starts; "
          f"fragments rasterized once in {setup_seconds:.1f} s (compile included)", flush=True)

    def error_of(y) -> float:
        return float(np.max(np.abs(to_material(y) - TRUE) / TRUE))

    results, curves = {}, {}
    for name in SOLVERS:
        method = solver(name, rtol=args.rtol, atol=args.atol, adam_lr=args.adam_lr)
        max_steps = args.adam_steps if name == "Adam" else args.max_steps
        entry = {"label": name}
        for condition, target in [("noise_free", clean), ("noisy", noisy)]:
            residuals = jr.ImageResiduals(image, target)
            if condition == "noise_free":
                entry["compile_seconds"] = compile_seconds(method, residuals, starts[0], max_steps)
            runs = []
            for i, y0 in enumerate(starts):
                sol, seconds = timed(solve, method, residuals, y0, max_steps)
                runs.append({"start": i, "material": to_material(sol.value).tolist(), "parameter_error": error_of(sol.value),
                             **solve_stats(name, sol, seconds),
                             **image_metrics([image(sol.value)], [clean])})
                print(f"{name:>20} {condition:>10} start {i + 1}/{len(starts)}: error {runs[-1]['parameter_error']:.2e}, "
                      f"{runs[-1]['iterations']} iterations, {seconds:.3f} s", flush=True)
                if condition == "noisy" and i == 0:
                    save_png(out / f"fit_{snake(name)}.png", image(sol.value))
            entry[condition] = {**aggregate(runs, ["parameter_error"]), "runs": runs}
        curves[name] = [error_of(y) for y in history(method, jr.ImageResiduals(image, clean), starts[0], max_steps)]
        results[snake(name)] = {**entry, **{k: v for k, v in entry["noise_free"].items() if k != "runs"}}

    save_png(out / "target.png", clean)
    plot(out / "convergence.png", {k: (np.arange(1, len(e) + 1), e) for k, e in curves.items()},
         title="Ka, Kd, Ks and shininess, noise-free target, first start", xlabel="iteration + 1",
         ylabel="largest relative parameter error", logx=True, floor=1e-8)
    summary = {
        "question": "recover Ka, Kd, Ks and the shininess from one image of the creature",
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "true_material": TRUE.tolist(), "faces": int(mesh.faces.shape[0]), "setup_seconds": setup_seconds,
        "starts": [to_material(s).tolist() for s in starts], "solvers": results, "machine": machine(),
    }
    return report(out, summary, condition_rows(results), COLUMNS)


def parse(argv=None):
    return arguments(__doc__, "fit_material", adam_steps=200, adam_lr=0.05, starts=True).parse_args(argv)


if __name__ == "__main__":
    main(parse())
