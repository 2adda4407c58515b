"""Q: what do the soft z-test and soft coverage cost, and how close do they get to the truth?

A torus seen at an angle (real depth complexity: up to 4 surfaces per pixel) is rendered with
Gouraud-lit vertex colours through `render(..., soft=SoftRaster(K, gamma, sigma))` for K in
{1, 2, 4, 8, 16} and a sweep of gamma and sigma (`sigma=None`: hard coverage). For each setting:

- `forward_ms`, `vjp_ms`: medians of the jit-compiled frame and of the gradient, with respect to the
  torus's translation (3 parameters), of the L2 loss to a target image of the torus moved by
  `TARGET_SHIFT` (the first step of a pose fit);
- `image_error`: mean absolute difference from a 16x supersampled (4 x 4 per pixel) hard render;
- `grad_error`: relative error `|g - g_ref| / |g_ref|` of that gradient, where `g_ref` is the central
  finite difference of the loss between 64x supersampled (8 x 8) hard renders, the antialiased
  images the soft renderer approximates (target included).

Writes `results.json` (a list of rows with `K`, `gamma`, `sigma`, `forward_ms`, `vjp_ms`,
`image_error`, `grad_error`), `results.md` and `pareto.png` (time against error, Pareto fronts
marked), plus the images of a few settings.

Run: `python experiments/soft_tradeoff.py --out out/soft_tradeoff` (about 10 minutes on 2 CPU cores).
"""

import argparse
import json
import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import skimage.io

import jaxraster as jr

LAYERS = (1, 2, 4, 8, 16)
GAMMAS = (1e-4, 1e-3, 1e-2)  # zn = 1 - window depth: about 0.02 for this torus (near 0.1, far 10)
SIGMAS = (None, 0.1, 0.5, 2.0)
TARGET_SHIFT = (0.06, -0.04, 0.05)  # where the target image has the torus


def scene():
    mesh = jr.load_mesh(pathlib.Path(__file__).parent.parent / "assets" / "torus.obj")
    colors = 0.5 + 0.5 * np.asarray(mesh.normals)  # a colour per vertex: every layer looks different
    view = jr.look_at(jnp.array([0.0, 2.2, 2.6]), jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    uniforms = jr.Uniforms(
        model=jnp.eye(4), view=view, projection=jr.perspective(0.9, 1.0, 0.1, 10.0),
        lights=jr.DirectionalLight(jnp.array([-0.4, -1.0, -0.6])), material=jr.Material(ambient=0.3, diffuse=0.7),
    )
    attributes = {"position": mesh.positions, "normal": mesh.normals, "color": jnp.asarray(colors, jnp.float32)}
    return attributes, mesh.faces, uniforms


def make_render(attributes, faces, uniforms, resolution):
    """`image(shift, soft)`: the scene with the torus translated by `shift` `(3,)`."""
    shaders = jr.phong_shaders(shading="vertex")
    background = jnp.array([0.1, 0.1, 0.15])

    def image(shift, soft=None):
        u = jr.Uniforms(jr.translate(shift) @ uniforms.model, uniforms.view, uniforms.projection,
                        uniforms.lights, uniforms.material)
        return jr.render(*shaders, attributes, faces, u, resolution=resolution, background=background, soft=soft)

    return image


def downsample(image, factor):
    h, w, c = image.shape
    return image.reshape(h // factor, factor, w // factor, factor, c).mean(axis=(1, 3))


def median_ms(fn, *args, repeats):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def reference(attributes, faces, uniforms, size, step):
    """The truth the soft renders approximate, from supersampled hard renders: `(16x supersampled image
    at shift 0, 64x supersampled target image at TARGET_SHIFT, central-difference gradient of the L2
    loss between the 64x supersampled image and the target)`."""
    zero = jnp.zeros(3)
    ss16 = jax.jit(make_render(attributes, faces, uniforms, (4 * size, 4 * size)))
    ss64 = jax.jit(make_render(attributes, faces, uniforms, (8 * size, 8 * size)))
    target = downsample(ss64(jnp.asarray(TARGET_SHIFT)), 8)
    loss = lambda shift: float(jnp.sum((downsample(ss64(shift), 8) - target) ** 2))
    grad = np.array([(loss(zero.at[i].set(step)) - loss(zero.at[i].set(-step))) / (2 * step) for i in range(3)])
    return downsample(ss16(zero), 4), target, grad


def pareto(points):
    """Indices of the points (time, error) that no other point beats in both."""
    order = sorted(range(len(points)), key=lambda i: points[i])
    front, best = [], np.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, (time_key, err_key, title) in zip(
        axes, [("forward_ms", "image_error", "image error vs forward time"), ("vjp_ms", "grad_error", "gradient error vs VJP time")]
    ):
        for k in LAYERS:
            sel = [r for r in rows if r["K"] == k]
            ax.scatter([r[time_key] for r in sel], [r[err_key] for r in sel], label=f"K={k}", s=18)
        pts = [(r[time_key], r[err_key]) for r in rows]
        front = pareto(pts)
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=1, label="Pareto front")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(time_key.replace("_", " "))
        ax.set_ylabel(err_key.replace("_", " "))
        ax.set_title(title)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(out: pathlib.Path, size: int, repeats: int, step: float) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    attributes, faces, uniforms = scene()
    supersampled, target_image, g_ref = reference(attributes, faces, uniforms, size, step)
    skimage.io.imsave(out / "supersampled.png", (np.clip(supersampled, 0, 1) * 255).astype(np.uint8),
                      check_contrast=False)
    print(f"reference gradient (64x supersampled, central differences, step {step}): {g_ref}")
    rows = []
    image = make_render(attributes, faces, uniforms, (size, size))
    for k in LAYERS:
        for sigmas in ([None], [x for x in SIGMAS if x is not None]):
            # gamma and sigma are traced: one compile per K and kind of coverage.
            def frame(shift, gamma, sigma, k=k):
                return image(shift, jr.SoftRaster(k, gamma, sigma))

            fwd = jax.jit(frame)
            vjp = jax.jit(jax.grad(lambda shift, g, s: jnp.sum((frame(shift, g, s) - target_image) ** 2)))
            for sigma in sigmas:
                for gamma in GAMMAS:
                    args = (jnp.zeros(3), jnp.float32(gamma), None if sigma is None else jnp.float32(sigma))
                    t0 = time.perf_counter()
                    img = jax.block_until_ready(fwd(*args))
                    first = time.perf_counter() - t0
                    g = np.asarray(vjp(*args))
                    row = {
                        "K": k, "gamma": gamma, "sigma": sigma,
                        "forward_ms": median_ms(fwd, *args, repeats=repeats),
                        "vjp_ms": median_ms(vjp, *args, repeats=repeats),
                        "image_error": float(jnp.mean(jnp.abs(img - supersampled))),
                        "grad_error": float(np.linalg.norm(g - g_ref) / np.linalg.norm(g_ref)),
                        "first_call_s": first,
                    }
                    rows.append(row)
                    print(f"K={k:2d} gamma={gamma:g} sigma={sigma}: forward {row['forward_ms']:.1f} ms, VJP "
                          f"{row['vjp_ms']:.1f} ms, image error {row['image_error']:.4f}, grad error "
                          f"{row['grad_error']:.3f}", flush=True)
                    if gamma == 1e-3 and k in (1, 8):
                        name = f"K{k}_gamma{gamma:g}_sigma{sigma}.png"
                        skimage.io.imsave(out / name, (np.clip(np.asarray(img), 0, 1) * 255).astype(np.uint8),
                                          check_contrast=False)
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    lines = [
        "| K | gamma | sigma | forward ms | VJP ms | image error | grad error |",
        "|---|---|---|---|---|---|---|",
        *(f"| {r['K']} | {r['gamma']:g} | {r['sigma']} | {r['forward_ms']:.1f} | {r['vjp_ms']:.1f} | "
          f"{r['image_error']:.4f} | {r['grad_error']:.3f} |" for r in rows),
        f"\nMachine: {platform.platform()}, {jax.device_count()} {jax.devices()[0].platform} device(s), "
        f"{len(__import__('os').sched_getaffinity(0))} CPUs. {size}^2, medians of {repeats}.",
    ]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot(rows, out / "pareto.png")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, required=True, help="output directory")
    parser.add_argument("--size", type=int, default=96, help="image side in pixels (default 96)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per setting (default 5)")
    parser.add_argument("--step", type=float, default=0.02, help="finite-difference step of the reference (world units)")
    args = parser.parse_args()
    main(args.out, args.size, args.repeats, args.step)
