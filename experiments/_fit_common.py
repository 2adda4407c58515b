"""What the inverse-rendering experiments (`fit_light.py`, `fit_material.py`, `fit_texture.py`) share:
the solvers, timed solves, per-step histories, image metrics, PNGs, a line plot and a markdown table."""

import argparse
import importlib.metadata
import json
import os
import platform
import time
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
import optax
import optimistix as optx
from PIL import Image, ImageDraw, ImageFont
from skimage import metrics

import jaxraster as jr

COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf"]


def snake(name: str) -> str:
    """A solver's key in `results.json` and file names: `LevenbergMarquardt` -> `levenberg_marquardt`."""
    return "".join("_" + c.lower() if c.isupper() and i and not name[i - 1].isupper() else c.lower()
                   for i, c in enumerate(name))


def solver(name: str, *, rtol: float, atol: float, adam_lr: float):
    """`(optimistix solver, least_squares)`: least-squares solvers take the residual, minimisers the L2 loss."""
    if name == "LevenbergMarquardt":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol), True
    if name == "GaussNewton":
        return optx.GaussNewton(rtol=rtol, atol=atol), True
    if name == "BFGS":
        return optx.BFGS(rtol=rtol, atol=atol), False
    if name == "Adam":  # a fixed number of steps: zero tolerances never stop it early
        return optx.OptaxMinimiser(optax.adam(adam_lr), rtol=0.0, atol=0.0), False
    raise ValueError(f"unknown solver {name!r}")


def solve(method, residuals: jr.ImageResiduals, y0, max_steps: int) -> optx.Solution:
    """One optimistix solve (compiled on the first call for these shapes and settings)."""
    opt, least_squares = method
    if least_squares:
        return optx.least_squares(residuals, opt, y0, max_steps=max_steps, throw=False)
    return optx.minimise(residuals.loss, opt, y0, max_steps=max_steps, throw=False)


def timed(fn, *args):
    """`(result, seconds)`, waiting for the result's arrays."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def compile_seconds(method, residuals: jr.ImageResiduals, y0, max_steps: int) -> float:
    """The first solve's extra wall time over a second one's: compiling."""
    _, first = timed(solve, method, residuals, y0, max_steps)
    _, again = timed(solve, method, residuals, y0, max_steps)
    return first - again


def solve_stats(name: str, sol: optx.Solution, seconds: float) -> dict:
    """Iterations, wall time and (for optimistix's solvers; None for Adam) convergence of one solve."""
    return {"iterations": int(sol.stats["num_steps"]), "solve_seconds": seconds,
            "converged": None if name == "Adam" else bool(sol.result == optx.RESULTS.successful)}


def aggregate(runs: list[dict], errors: list[str]) -> dict:
    """Worst case (max of the `errors`, iterations and time, min PSNR/SSIM) and medians over the starts,
    and whether every start converged."""
    out = {}
    for k in [*errors, "iterations", "solve_seconds"]:
        if runs[0].get(k) is not None:
            values = [r[k] for r in runs]
            out[k] = max(values)
            out[k + "_median"] = float(np.median(values))
    for k in ["psnr", "ssim"]:
        out[k] = min(r[k] for r in runs)
        out[k + "_median"] = float(np.median([r[k] for r in runs]))
    out["converged"] = all(r.get("converged") is not False for r in runs)
    return out


def history(method, residuals: jr.ImageResiduals, y0, max_steps: int) -> list:
    """The iterates `[y0, y1, ...]` of the same solve, stepped by hand (optimistix's `init`/`step`)."""
    opt, least_squares = method
    fn = residuals if least_squares else residuals.loss
    fn_aux = lambda y, args: (fn(y, args), None)
    options, tags = {}, frozenset()
    f_struct = jax.eval_shape(fn, y0, None)
    state = opt.init(fn_aux, y0, None, options, f_struct, None, tags)
    step = eqx.filter_jit(lambda y, s: opt.step(fn_aux, y, None, options, s, tags)[:2])
    done = eqx.filter_jit(lambda y, s: opt.terminate(fn_aux, y, None, options, s, tags)[0])
    ys, y = [y0], y0
    for _ in range(max_steps):
        y, state = step(y, state)
        ys.append(y)
        if done(y, state):
            break
    return ys


def image_metrics(images, targets) -> dict:
    """Mean PSNR and SSIM (scikit-image, data range 1) of images against targets, over views."""
    psnr, ssim = [], []
    for image, target in zip(images, targets):
        image, target = np.asarray(image, np.float64), np.asarray(target, np.float64)
        with np.errstate(divide="ignore"):  # identical images: infinite PSNR
            psnr.append(metrics.peak_signal_noise_ratio(target, image, data_range=1.0))
        ssim.append(metrics.structural_similarity(target, image, data_range=1.0, channel_axis=-1))
    return {"psnr": float(np.mean(psnr)), "ssim": float(np.mean(ssim))}


def save_png(path: Path, image) -> None:
    """An `(H, W, 3)` float image in [0, 1] (clipped) as an 8-bit PNG."""
    Image.fromarray((np.clip(np.asarray(image), 0, 1) * 255).round().astype(np.uint8)).save(path)


def _ticks(lo: float, hi: float, log: bool) -> list[float]:
    if log:
        return [10.0**k for k in range(int(np.floor(lo)), int(np.ceil(hi)) + 1)]
    raw = max(hi - lo, 1e-12) / 6  # about six ticks, at 1, 2 or 5 times a power of ten
    magnitude = 10 ** np.floor(np.log10(raw))
    step = magnitude * min(m for m in (1, 2, 5, 10) if m * magnitude >= raw)
    return list(np.arange(np.ceil(lo / step) * step, hi + 1e-9 * step, step))


def plot(path: Path, curves: dict, *, title: str, xlabel: str, ylabel: str, logx: bool, floor: float) -> None:
    """Line plot of `{label: (x, y)}` as a PNG (PIL: no plotting library needed), y on a log axis
    with values below `floor` drawn at `floor`; x on a log axis if `logx` (x must then be >= 1)."""
    font = ImageFont.load_default(size=13)
    legend = max(font.getlength(label) for label in curves)
    width, height, left, right, top, bottom = int(600 + legend), 460, 80, int(60 + legend), 40, 50
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    tx = (lambda x: np.log10(x)) if logx else (lambda x: np.asarray(x, float))
    ty = lambda y: np.log10(np.maximum(y, floor))
    xs = np.concatenate([tx(np.asarray(x, float)) for x, _ in curves.values()])
    ys = np.concatenate([ty(np.asarray(y, float)) for _, y in curves.values()])
    x0, x1 = xs.min(), max(xs.max(), xs.min() + 1e-9)
    y0, y1 = np.floor(ys.min()), np.ceil(ys.max()) + (ys.min() == ys.max())
    to_px = lambda x, y: (left + (x - x0) / (x1 - x0) * (width - left - right),
                          height - bottom - (y - y0) / (y1 - y0) * (height - top - bottom))
    draw.rectangle([left, top, width - right, height - bottom], outline="black")
    for t in _ticks(y0, y1, log=True):
        _, py = to_px(x0, np.log10(t))
        draw.line([left, py, width - right, py], fill="#dddddd")
        draw.text((left - 8, py), f"1e{round(float(np.log10(t)))}", font=font, fill="black", anchor="rm")
    for t in _ticks(x0, x1, log=logx):
        value = np.log10(t) if logx else t
        if x0 - 1e-9 <= value <= x1 + 1e-9:
            px, _ = to_px(value, y0)
            draw.line([px, height - bottom, px, height - bottom + 4], fill="black")
            draw.text((px, height - bottom + 6), f"{t:g}", font=font, fill="black", anchor="mt")
    for i, (label, (x, y)) in enumerate(curves.items()):
        color = COLORS[i % len(COLORS)]
        points = [to_px(a, b) for a, b in zip(tx(np.asarray(x, float)), ty(np.asarray(y, float)))]
        if len(points) > 1:
            draw.line(points, fill=color, width=2)
        if len(points) <= 40:  # few iterates: mark each one
            for px, py in points:
                draw.ellipse([px - 2.5, py - 2.5, px + 2.5, py + 2.5], fill=color)
        ly = top + 10 + 20 * i
        draw.line([width - right + 12, ly, width - right + 32, ly], fill=color, width=3)
        draw.text((width - right + 38, ly), label, font=font, fill="black", anchor="lm")
    draw.text((left + (width - left - right) / 2, 12), title, font=font, fill="black", anchor="mt")
    draw.text((left + (width - left - right) / 2, height - 16), xlabel, font=font, fill="black", anchor="mm")
    label = Image.new("RGB", (height - top - bottom, 18), "white")
    ImageDraw.Draw(label).text(((height - top - bottom) / 2, 9), ylabel, font=font, fill="black", anchor="mm")
    image.paste(label.rotate(90, expand=True), (6, top))
    image.save(path)


def table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """A markdown table of `rows`, with `columns` as `(header, key, format)`."""
    lines = ["| " + " | ".join(h for h, _, _ in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = [("-" if row.get(k) is None else format(row[k], f)) for _, k, f in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def machine() -> dict:
    """Where the numbers were measured."""
    return {"platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__,
            "optimistix": importlib.metadata.version("optimistix"), "lineax": importlib.metadata.version("lineax"),
            "device": str(jax.devices()[0])}


def _finite(x):
    """`x` with every non-finite float (an infinite PSNR) as None, which JSON can hold."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def write_json(path: Path, data: dict) -> None:
    """`data` as JSON; non-finite numbers (the PSNR of identical images) as null."""
    path.write_text(json.dumps(_finite(data), indent=2))


def arguments(doc: str, name: str, *, size: int = 256, adam_steps: int, adam_lr: float,
              solver_tolerances: bool = True, starts: bool = False) -> argparse.ArgumentParser:
    """The options every fit script has: `--out`, `--size`, Adam's, (for optimistix's solvers)
    `--rtol`, `--atol`, `--max-steps`, and (for fits from random starts, noise-free and noisy)
    `--starts`, `--noise`, `--seed`."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out") / name, help="output folder")
    parser.add_argument("--size", type=int, default=size, help="image height and width in pixels")
    if solver_tolerances:
        parser.add_argument("--rtol", type=float, default=1e-6, help="relative tolerance of LM, GN and BFGS")
        parser.add_argument("--atol", type=float, default=1e-6, help="absolute tolerance of LM, GN and BFGS")
        parser.add_argument("--max-steps", type=int, default=200, help="step limit of LM, GN and BFGS")
    parser.add_argument("--adam-steps", type=int, default=adam_steps, help="Adam steps")
    parser.add_argument("--adam-lr", type=float, default=adam_lr, help="Adam learning rate")
    if starts:
        parser.add_argument("--starts", type=int, default=5, help="random starts per solver and condition")
        parser.add_argument("--noise", type=float, default=0.02, help="standard deviation of the noisy targets' noise")
        parser.add_argument("--seed", type=int, default=0, help="seed of the starts and the noise")
    return parser


def condition_rows(results: dict) -> list[dict]:
    """One table row per solver and condition (noise-free, noisy) of `results`."""
    return [{"label": r["label"], "condition": c.replace("_", "-"), "compile_seconds": r["compile_seconds"], **r[c]}
            for r in results.values() for c in ["noise_free", "noisy"]]


def report(out: Path, summary: dict, rows: list[dict], columns: list[tuple[str, str, str]]) -> dict:
    """Write `summary` to `out/results.json`, print the table of `rows`; returns `summary`."""
    write_json(out / "results.json", summary)
    print()
    print(table(rows, columns))
    print(f"\nwrote {out}/results.json and PNGs")
    return summary
