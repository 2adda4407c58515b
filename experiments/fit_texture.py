"""Q: how fast is a 128^2 RGB texture recovered from 4 views of the textured creature with known lighting,
by matrix-free Gauss-Newton against first-order Adam?

The creature with its procedural skin (128 x 128 texels, bilinear, repeat) under per-fragment Phong
(Ka 0.3, Kd 0.7, Ks 0.2, shininess 24) and one known point light is rendered from 4 cameras at
`--size`^2 (left and right flanks, above, below): the targets. The fragments are rasterized once
(`fixed_fragments`): the geometry and the light are known, so every pixel is an affine function of
the texels, and the texture is found from a grey start (0.5) by

- Gauss-Newton: `--gn-steps` steps (1 by default: with an affine image one step is exact up to the
  linear solve), each one linear least-squares solve `J dx = -r` that never forms `J`: `J` is the
  `jax.linearize` of the renderers and `J^T` its `jax.linear_transpose`. The texels are first scaled
  by `1 / sqrt((J^T J 1)_i)` (Jacobi preconditioning with the lumped diagonal, one `J` and one
  `J^T`). Two lineax solvers: LSMR on `J` itself, and CG on the normal equations `J^T J dx = -J^T r`
  (`lineax.Normal(lineax.CG)`), whose columns are scaled to norm 100 because lineax's CG reports a
  breakdown (NaN) where `p^T A p / p^T p < 100 eps n`, about 0.6 here, an absolute threshold.
- Adam (optax, through `optimistix.OptaxMinimiser`): `--adam-steps` steps of learning rate
  `--adam-lr` on the L2 loss `0.5 * sum(residual ** 2)`.

Metrics per solver: `texel_rmse` over the RGB texels that some view sees (a pixel's uv falls in the
texel: what nearest filtering would read), `texel_rmse_touched` over every texel that some pixel's
bilinear footprint touches (including texels only grazed at the edge of the uv chart, which the
images hardly determine); `psnr` of 2 novel views rendered with the texture (against the true
texture's), `iterations` (for Gauss-Newton: inner LSMR/CG iterations, each one `J` and one `J^T`;
for Adam: steps, each one forward and one reverse pass), `solve_seconds` once compiled and
`compile_seconds` (the first call's extra time).

Writes `results.json`, `views.png` (the targets), `texture_true.png`, `texture_<solver>.png`,
`error_<solver>.png` (|error| x 10), `seen.png`, `novel_<solver>.png` (true | fitted) and
`convergence.png` (texel RMSE against J/J^T or forward/reverse passes) to `--out`, and prints a
markdown table.

Run: `python experiments/fit_texture.py --out out/fit_texture`.
"""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
from _fit_common import arguments, history, image_metrics, machine, plot, report, save_png, solve, solver, timed

import jaxraster as jr
from jaxraster._assets import creature

CENTRE = (-0.15, -0.05, 0.0)
EYES = [(0.0, 0.7, 4.6), (0.3, 0.7, -4.6), (0.2, 4.6, 0.6), (0.2, -4.0, 1.5)]  # left, right, above, below
NOVEL = [(3.0, 1.5, 3.3), (-3.2, -0.5, -3.3)]
CURVE_STEPS = (4, 8, 16, 32, 64, 128, 256)  # inner iterations at which the convergence plot samples GN
COLUMNS = [("solver", "label", "s"), ("texel RMSE (seen)", "texel_rmse", ".1e"),
           ("max error (seen)", "texel_max_error", ".1e"), ("texel RMSE (touched)", "texel_rmse_touched", ".1e"),
           ("novel-view PSNR dB", "psnr", ".1f"), ("iterations", "iterations", "d"),
           ("solve s", "solve_seconds", ".2f"), ("compile s", "compile_seconds", ".2f")]


def renderers(mesh, eyes, size: int, texture) -> tuple:
    """One renderer per camera, `texture -> image`, fragments rasterized once."""
    projection = jr.perspective(0.75, 1.0, 0.1, 20.0)
    light = jr.PointLight(jnp.array([-3.0, 3.0, 3.5]))
    material = jr.Material(ambient=0.3, diffuse=0.7, specular=0.2, shininess=24.0)
    attributes = {"position": mesh.positions, "normal": mesh.normals, "uv": mesh.uvs}
    out = []
    for eye in eyes:
        up = jnp.array([1.0, 0.0, 0.0]) if abs(eye[1]) > 4 else jnp.array([0.0, 1.0, 0.0])  # above and below
        view = jr.look_at(jnp.array(eye), jnp.array(CENTRE), up)
        uniforms = jr.Uniforms(jnp.eye(4), view, projection, light, material, texture)
        out.append(jr.renderer(*jr.phong_shaders(), attributes, mesh.faces, uniforms, where=lambda a, u: u.texture,
                               resolution=(size, size), fixed_fragments=True))
    return tuple(out)


def seen_texels(mesh, views, size: int) -> np.ndarray:
    """`(N, N)` bool: texels in which some covered pixel's uv falls (the texel nearest filtering reads)."""
    seen = np.zeros((size, size), bool)
    for r in views:
        hit = np.asarray(r.fragments.triangle_id) >= 0
        uv = np.asarray(jr.interpolate(mesh.uvs, r.fragments, mesh.faces))[hit]
        seen[np.floor((1 - uv[:, 1]) * size).astype(int) % size, np.floor(uv[:, 0] * size).astype(int) % size] = True
    return seen


def gauss_newton_step(residuals: jr.ImageResiduals, texture, linear_solver, column_norm: float):
    """One matrix-free Gauss-Newton step: `(texture + dx, inner iterations, lineax result)`."""
    r, jvp = jax.linearize(residuals, texture)  # J as a function; no matrix
    transpose = jax.linear_transpose(jvp, texture)  # J^T, the same way
    lumped = transpose(jvp(jnp.ones_like(texture)))[0]  # J^T J 1: the diagonal, lumped (J >= 0 here)
    scale = column_norm * jnp.where(lumped > 0, jax.lax.rsqrt(jnp.where(lumped > 0, lumped, 1)), 0)
    operator = lx.FunctionLinearOperator(lambda z: jvp(scale * z), jax.eval_shape(lambda: texture))
    solution = lx.linear_solve(operator, jax.tree.map(jnp.negative, r), linear_solver, throw=False)
    return texture + scale * solution.value, solution.stats["num_steps"], solution.result


@eqx.filter_jit
def gauss_newton(residuals: jr.ImageResiduals, texture, linear_solver, steps: int, column_norm: float):
    """`steps` Gauss-Newton steps on `texture`: `(texture, inner iterations, lineax result)`."""
    iterations = 0
    for _ in range(steps):
        texture, num_steps, result = gauss_newton_step(residuals, texture, linear_solver, column_norm)
        iterations = iterations + num_steps
    return texture, iterations, result


def linear_solver(name: str, max_steps: int, tol: float):
    """`(lineax solver, column norm)`. `max_steps` is an array, traced: one program for every limit."""
    if name == "LSMR":
        return lx.LSMR(rtol=tol, atol=tol, max_steps=jnp.asarray(max_steps)), 1.0
    return lx.Normal(lx.CG(rtol=tol, atol=tol, max_steps=jnp.asarray(max_steps))), 100.0


def main(args) -> dict:
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    mesh = creature(texture_size=args.texture_size)
    truth = mesh.texture
    start = jnp.full_like(truth, 0.5)
    (views, setup_seconds) = timed(lambda: renderers(mesh, EYES, args.size, truth))
    novel = renderers(mesh, NOVEL, args.size, truth)
    targets = tuple(r(truth) for r in views)
    novel_targets = [r(truth) for r in novel]
    residuals = jr.ImageResiduals(views, targets)
    seen = seen_texels(mesh, views, args.texture_size)
    touched = np.asarray(jax.grad(lambda t: sum(jnp.sum(r(t)) for r in views))(start)).max(-1) > 0
    print(f"creature, {int(mesh.faces.shape[0])} faces, {len(EYES)} views at {args.size}^2, "
          f"{args.texture_size}^2 texels: {seen.sum()} seen, {touched.sum()} touched; fragments rasterized once "
          f"in {setup_seconds:.1f} s (compile included)", flush=True)

    def errors(texture) -> dict:
        err = np.asarray(texture) - np.asarray(truth)
        return {"texel_rmse": float(np.sqrt(np.mean(err[seen] ** 2))), "texel_max_error": float(np.abs(err[seen]).max()),
                "texel_rmse_touched": float(np.sqrt(np.mean(err[touched] ** 2)))}

    results, curves = {}, {}
    for name in ["LSMR", "CG"]:
        label = f"Gauss-Newton + {name}" if name == "LSMR" else "Gauss-Newton + CG (normal equations)"
        max_steps = args.lsmr_steps if name == "LSMR" else args.cg_steps
        lin, column_norm = linear_solver(name, max_steps, args.tol)
        _, first = timed(gauss_newton, residuals, start, lin, args.gn_steps, column_norm)
        (texture, iterations, result), seconds = timed(gauss_newton, residuals, start, lin, args.gn_steps, column_norm)
        results[f"gauss_newton_{name.lower()}"] = {
            "label": label, **errors(texture), **image_metrics([r(texture) for r in novel], novel_targets),
            "iterations": int(iterations), "gauss_newton_steps": args.gn_steps, "solve_seconds": seconds,
            "compile_seconds": first - seconds, "converged": bool(result == lx.RESULTS.successful)}
        print(f"{label}: texel RMSE {results[f'gauss_newton_{name.lower()}']['texel_rmse']:.2e}, "
              f"{int(iterations)} iterations, {seconds:.2f} s", flush=True)
        save_png(out / f"texture_gauss_newton_{name.lower()}.png", texture)
        save_png(out / f"error_gauss_newton_{name.lower()}.png", 10 * np.abs(np.asarray(texture - truth)))
        save_png(out / f"novel_gauss_newton_{name.lower()}.png",
                 np.concatenate([novel_targets[0], novel[0](texture)], axis=1))
        curve = [(0, errors(start)["texel_rmse"])]
        for k in [k for k in CURVE_STEPS if k < iterations]:  # the same solve, stopped after k iterations
            texture_k, _, _ = gauss_newton(residuals, start, linear_solver(name, k, args.tol)[0], 1, column_norm)
            curve.append((k, errors(texture_k)["texel_rmse"]))
            print(f"  convergence curve: {label}, {k} iterations: {curve[-1][1]:.2e}", flush=True)
        curves[label] = curve + [(int(iterations), results[f"gauss_newton_{name.lower()}"]["texel_rmse"])]

    method = solver("Adam", rtol=0.0, atol=0.0, adam_lr=args.adam_lr)
    _, first = timed(solve, method, residuals, start, args.adam_steps)
    sol, seconds = timed(solve, method, residuals, start, args.adam_steps)
    texture = jnp.clip(sol.value, 0, 1)
    results["adam"] = {"label": f"Adam (lr {args.adam_lr})", **errors(texture),
                       **image_metrics([r(texture) for r in novel], novel_targets),
                       "iterations": int(sol.stats["num_steps"]), "solve_seconds": seconds,
                       "compile_seconds": first - seconds}
    print(f"Adam: texel RMSE {results['adam']['texel_rmse']:.2e}, {args.adam_steps} steps, {seconds:.2f} s", flush=True)
    save_png(out / "texture_adam.png", texture)
    save_png(out / "error_adam.png", 10 * np.abs(np.asarray(texture - truth)))
    save_png(out / "novel_adam.png", np.concatenate([novel_targets[0], novel[0](texture)], axis=1))
    ys = history(method, residuals, start, args.adam_steps)
    curves[results["adam"]["label"]] = [(i, errors(y)["texel_rmse"]) for i, y in enumerate(ys)]

    save_png(out / "views.png", np.concatenate(targets, axis=1))
    save_png(out / "texture_true.png", truth)
    save_png(out / "seen.png", np.repeat(seen[..., None] * 1.0, 3, axis=-1))
    plot(out / "convergence.png", {k: ([i + 1 for i, _ in c], [e for _, e in c]) for k, c in curves.items()},
         title=f"{args.texture_size}^2 texture from {len(EYES)} views at {args.size}^2", logx=True, floor=1e-7,
         xlabel="iterations + 1 (J and J^T, or forward and reverse)", ylabel="texel RMSE (seen texels)")
    summary = {
        "question": "recover a 128^2 RGB texture from 4 views with known lighting",
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "faces": int(mesh.faces.shape[0]), "seen_texels": int(seen.sum()), "touched_texels": int(touched.sum()),
        "setup_seconds": setup_seconds, "solvers": results, "convergence": curves, "machine": machine(),
    }
    return report(out, summary, list(results.values()), COLUMNS)


def parse(argv=None):
    parser = arguments(__doc__, "fit_texture", adam_steps=300, adam_lr=0.02, solver_tolerances=False)
    parser.add_argument("--texture-size", type=int, default=128, help="texture height and width in texels")
    parser.add_argument("--gn-steps", type=int, default=1, help="Gauss-Newton steps")
    parser.add_argument("--lsmr-steps", type=int, default=500, help="iteration limit of LSMR")
    parser.add_argument("--cg-steps", type=int, default=64, help="iteration limit of CG")
    parser.add_argument("--tol", type=float, default=1e-6, help="rtol and atol of LSMR and CG")
    return parser.parse_args(argv)


if __name__ == "__main__":
    main(parse())
