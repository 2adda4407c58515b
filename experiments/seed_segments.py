"""Q: does `draw_segments` give Bresenham pixels in every octant, and what does it cost?

Draws a star of rays through all octants (and their boundaries) at a small resolution and
checks each ray, drawn alone, against two properties of the Bresenham line: one pixel per
major-axis step (`max(|dx|, |dy|) + 1` pixels) and every pixel within half a pixel of the
ideal line along the minor axis. A `wireframe` of an icosphere, hidden-line removed with
the depth buffer of an analytic sphere just inside it, shows the depth test.

Metrics (written to `metrics.json`): `count_mismatches` (must be 0), `max_minor_deviation`
(must be <= 0.5), and first-call (compile) vs steady-state seconds of each op.

Figures: `fig02.png` white star, `fig03.png` the star with interpolated colors,
`fig04.png` the icosphere wireframe over a shaded sphere.

Run: `python experiments/seed_segments.py --out out/seed_segments`.
"""

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from PIL import Image

from jaxraster._segments import draw_segments, wireframe


def timed(fn, *args, **kwargs):
    """`(result, first_call_s, steady_s)`: the first call includes compilation."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args, **kwargs))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, first, time.perf_counter() - t0


def star(resolution, num_rays):
    """Rays from the centre at evenly spaced angles (multiples of 45 degrees included)."""
    height, width = resolution
    centre = np.array([width // 2, height // 2])
    angles = np.arange(num_rays) * 2 * np.pi / num_rays
    radius = 0.45 * min(height, width)
    ends = centre + np.round(radius * np.stack([np.cos(angles), np.sin(angles)], axis=-1)).astype(int)
    return np.broadcast_to(centre, ends.shape).astype(np.int32), ends.astype(np.int32), angles


def bresenham_properties(p0, p1, masks):
    """Pixel-count mismatches and max minor-axis distance to the ideal line, per ray."""
    mismatches, deviation = 0, 0.0
    for (x0, y0), (x1, y1), mask in zip(p0.tolist(), p1.tolist(), masks):
        ys, xs = np.nonzero(mask)
        dx, dy = x1 - x0, y1 - y0
        mismatches += int(len(xs) != max(abs(dx), abs(dy)) + 1)
        if abs(dy) > abs(dx):
            deviation = max(deviation, float(np.max(np.abs(xs - (x0 + (ys - y0) * dx / dy)))))
        elif dx != 0:
            deviation = max(deviation, float(np.max(np.abs(ys - (y0 + (xs - x0) * dy / dx)))))
    return mismatches, deviation


def hue(angles):
    """Fully saturated RGB colors for angles in radians."""
    return np.clip(np.abs(((angles[:, None] / (2 * np.pi) * 6 + [0, 4, 2]) % 6) - 3) - 1, 0, 1)


def perspective(fovy, aspect, near, far):
    """OpenGL projection matrix (camera looks down -z)."""
    f = 1 / np.tan(fovy / 2)
    a, b = (far + near) / (near - far), 2 * far * near / (near - far)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0], [0, 0, a, b], [0, 0, -1, 0]])


def sphere_depth_and_shading(resolution, proj, centre, radius):
    """Window depth (1 = background) and Lambert shading of an analytic sphere."""
    height, width = resolution
    xn = (np.arange(width) + 0.5) / width * 2 - 1
    yn = 1 - (np.arange(height) + 0.5) / height * 2
    xn, yn = np.meshgrid(xn, yn)
    d = np.stack([xn / proj[0, 0], yn / proj[1, 1], -np.ones_like(xn)], axis=-1)  # eye rays
    b = d @ centre
    disc = b**2 - (d * d).sum(-1) * (centre @ centre - radius**2)
    hit = disc > 0
    t = (b - np.sqrt(np.where(hit, disc, 0))) / (d * d).sum(-1)
    z_eye = -t
    depth = np.where(hit, 0.5 * (proj[2, 2] * z_eye + proj[2, 3]) / -z_eye + 0.5, 1.0)
    normal = (t[..., None] * d - centre) / radius
    light = np.array([-0.4, 0.6, 0.7]) / np.linalg.norm([-0.4, 0.6, 0.7])
    shade = np.where(hit, 0.15 + 0.35 * np.clip(normal @ light, 0, 1), 0.0)
    return depth, shade


def save(path, image):
    Image.fromarray(np.round(np.clip(np.asarray(image), 0, 1) * 255).astype(np.uint8)).save(path)


def main(*, out, resolution, num_rays, subdivisions):
    out.mkdir(parents=True, exist_ok=True)
    res = (resolution, resolution)
    metrics = {"resolution": resolution, "num_rays": num_rays, "subdivisions": subdivisions}

    p0, p1, angles = star(res, num_rays)
    white = jnp.ones((num_rays, 3), jnp.float32)
    image, metrics["star_first_s"], metrics["star_steady_s"] = timed(
        draw_segments, jnp.asarray(p0), jnp.asarray(p1), white, white, resolution=res
    )
    save(out / "fig02.png", image)

    one = jax.vmap(lambda a, b: draw_segments(a[None], b[None], white[:1], white[:1], resolution=res)[..., 0])
    masks = np.asarray(one(jnp.asarray(p0), jnp.asarray(p1))) > 0
    metrics["count_mismatches"], metrics["max_minor_deviation"] = bresenham_properties(p0, p1, masks)

    c1 = jnp.asarray(hue(angles), jnp.float32)
    save(out / "fig03.png", draw_segments(jnp.asarray(p0), jnp.asarray(p1), white, c1, resolution=res))

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    inradius = float(np.min(np.abs(np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles[:, 0]))))
    rotation = trimesh.transformations.rotation_matrix(0.6, [1, 1, 0])[:3, :3]
    centre = np.array([0.0, 0.0, -3.2])
    eye = mesh.vertices @ rotation.T + centre
    proj = perspective(np.radians(45), 1.0, 0.5, 10.0)
    pos_clip = np.concatenate([eye, np.ones((len(eye), 1))], axis=-1) @ proj.T
    depth, shade = sphere_depth_and_shading(res, proj, centre, 0.995 * inradius)
    colors = 0.5 * (mesh.vertex_normals @ rotation.T) + 0.5
    background = np.repeat(shade[..., None], 3, axis=-1)
    (image, _), metrics["wireframe_first_s"], metrics["wireframe_steady_s"] = timed(
        wireframe,
        jnp.asarray(pos_clip, jnp.float32),
        jnp.asarray(mesh.faces, jnp.int32),
        resolution=res,
        colors=jnp.asarray(colors, jnp.float32),
        image=jnp.asarray(background, jnp.float32),
        depth=jnp.asarray(depth, jnp.float32),
    )
    save(out / "fig04.png", image)
    metrics["num_edges"] = int(len(mesh.edges_unique))

    metrics.update(jax=jax.__version__, device=str(jax.devices()[0]))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(json.dumps(metrics, indent=2))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/seed_segments"), help="output folder")
    parser.add_argument("--resolution", type=int, default=256, help="image height and width in pixels")
    parser.add_argument("--num-rays", type=int, default=48, help="rays in the star (multiples of 8 hit octant edges)")
    parser.add_argument("--subdivisions", type=int, default=2, help="icosphere subdivisions")
    args = parser.parse_args()
    main(out=args.out, resolution=args.resolution, num_rays=args.num_rays, subdivisions=args.subdivisions)
