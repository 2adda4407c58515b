"""Render the built-in scene (assets/: sphere, cube, torus on a ground plane that passes under the
camera) to PNGs: shaded image, triangle ids, depth, and a wireframe overlay.

Q: does the whole core pipeline (transforms, near-plane clipping, exact coverage, z-buffer,
perspective-correct interpolation) produce a correct picture, and how long does it take?
Metric: compile and steady-state time of rasterize + interpolate + diffuse shading.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from skimage import io

import jaxraster as jr

ASSETS = Path(__file__).resolve().parent.parent / "assets"


def build_scene():
    """World-space positions, faces, normals and colours of the whole scene, as one mesh."""
    parts = [
        (jr.load_mesh(ASSETS / "sphere.obj"), jr.translate(jnp.array([-1.3, 0.0, 0.0])), (0.9, 0.35, 0.3)),
        (jr.load_mesh(ASSETS / "cube.obj"),
         jr.translate(jnp.array([1.3, -0.25, 0.2])) @ jr.rotate(0.6, jnp.array([0.0, 1.0, 0.0])), (0.3, 0.6, 0.9)),
        (jr.load_mesh(ASSETS / "torus.obj"),
         jr.translate(jnp.array([0.0, 0.1, -1.6])) @ jr.rotate(1.2, jnp.array([1.0, 0.0, 0.0])), (0.95, 0.8, 0.3)),
    ]
    # Ground plane far larger than the view, reaching behind the camera: needs near-plane clipping.
    ground = jr.Mesh(
        positions=jnp.array([[-50.0, -0.75, -50.0], [50.0, -0.75, -50.0], [50.0, -0.75, 50.0], [-50.0, -0.75, 50.0]]),
        faces=jnp.array([[0, 2, 1], [0, 3, 2]], jnp.int32),
        normals=jnp.tile(jnp.array([[0.0, 1.0, 0.0]]), (4, 1)),
    )
    parts.append((ground, jnp.eye(4), (0.6, 0.6, 0.6)))
    positions, faces, normals, colors, offset = [], [], [], [], 0
    for mesh, model, color in parts:
        positions.append(jr.transform_points(model, mesh.positions)[:, :3])
        normals.append(mesh.normals @ jr.normal_matrix(model).T)
        faces.append(mesh.faces + offset)
        colors.append(jnp.tile(jnp.array([color]), (mesh.positions.shape[0], 1)))
        offset += mesh.positions.shape[0]
    return tuple(jnp.concatenate(x) for x in (positions, faces, normals, colors))


def make_render(faces, resolution):
    view = jr.look_at(jnp.array([0.0, 1.2, 4.5]), jnp.array([0.0, -0.2, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    proj = jr.perspective(0.8, resolution[1] / resolution[0], 0.1, 30.0)

    @jax.jit
    def render(positions, normals, colors, light_dir):
        pos_clip = jr.to_clip(positions, jnp.eye(4), view, proj)
        frags = jr.rasterize(pos_clip, faces, resolution=resolution)
        attrs = jr.interpolate(jnp.concatenate([normals, colors], 1), frags, faces)
        n = jr.safe_normalize(attrs[..., :3])
        diffuse = jnp.clip(jnp.sum(n * jr.safe_normalize(light_dir), -1, keepdims=True), 0, 1)
        image = attrs[..., 3:] * (0.15 + 0.85 * diffuse)
        sky = jnp.array([0.75, 0.85, 1.0])
        image = jnp.where(frags.triangle_id[..., None] >= 0, image, sky)
        return image, frags, pos_clip

    return render


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/scene"), help="output folder")
    parser.add_argument("--size", type=int, default=256, help="image height; width is 4/3 of it")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    resolution = (args.size, args.size * 4 // 3)
    positions, faces, normals, colors = build_scene()
    render = make_render(faces, resolution)
    light = jnp.array([0.4, 1.0, 0.6])

    t0 = time.perf_counter()
    image, frags, pos_clip = jax.block_until_ready(render(positions, normals, colors, light))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(render(positions, normals, colors, light))
        times.append(time.perf_counter() - t0)

    wire = jr.wireframe(pos_clip, faces[:-2], resolution=resolution, colors=jnp.zeros((positions.shape[0], 3)),
                        image=image, depth=frags.depth, depth_bias=1e-4)[0]
    ids = np.asarray(frags.triangle_id)
    palette = np.random.default_rng(0).uniform(0.2, 1.0, size=(faces.shape[0], 3))
    id_image = np.where(ids[..., None] >= 0, palette[np.maximum(ids, 0)], 0.0)
    depth = np.asarray(frags.depth)
    to_png = lambda a: (np.clip(np.asarray(a), 0, 1) * 255).round().astype(np.uint8)
    io.imsave(args.out / "scene.png", to_png(image), check_contrast=False)
    io.imsave(args.out / "ids.png", to_png(id_image), check_contrast=False)
    io.imsave(args.out / "depth.png", to_png((1 - depth) * 4), check_contrast=False)
    io.imsave(args.out / "wireframe.png", to_png(wire), check_contrast=False)
    metrics = {
        "resolution": resolution,
        "faces": int(faces.shape[0]),
        "compile_s": compile_s,
        "render_ms_median": 1e3 * float(np.median(times)),
        "covered_fraction": float((ids >= 0).mean()),
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
    }
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(json.dumps(metrics, indent=2))
    print(f"wrote {args.out}/scene.png, ids.png, depth.png, wireframe.png")


if __name__ == "__main__":
    main()
