"""Q: does jaxraster reproduce the seed's figures, from one command, in well under a minute on CPU?

Writes into `--out`:

- `fig02.png`, `fig03.png`, `fig04.png`: segments, by `seed_segments.py` (white star, coloured star,
  wireframe over a shaded sphere);
- `fig06.png`: a triangle with red, green and blue corners, colours interpolated;
- `fig07.png`: two intersecting triangles resolved by the z-buffer: colour | window depth;
- `fig09.png`: the two-triangle textured plane seen in perspective;
- `fig10.png`: the creature lit by a point light fixed in the world;
- `fig11.png`: the model matrix turns the creature by 45, 90, 135 degrees: the light stays put in the
  world, so the lit side of the creature changes;
- `fig12.png`: the same turns applied in the view matrix: the same silhouettes, but the light turns
  with the world, so the same side of the creature stays lit;
- `fig14.png`: Gouraud shading (Phong at the vertices, colours interpolated);
- `fig15.png`: the creature's texture by uv interpolation (per pixel, perspective-correct);
- `fig16.png`: the texture by colour interpolation (sampled at the vertices, colours interpolated);
- `fig17.png`: the textured creature, per-fragment Phong;
- `fig18.png`: per-fragment Phong on the plane: a specular highlight inside one of its two large
  triangles, whose edges are drawn over it (Gouraud shading cannot show it: no vertex is lit);
- `fig19.png`: the textured plane with the highlight;
- `perspective_vs_affine.png`: a checkerboard plane at a grazing angle, perspective-correct | affine.

Metric (`metrics.json`): seconds per group of figures and in total, and how many of them XLA spent
compiling (`compile_s`, with the number of programs compiled).
Compiling a render program takes seconds while drawing a frame takes milliseconds, so figures share
programs: the same shader settings, mesh and texture shapes, with new values (an ambient-only
material looks unlit; a plain texture looks untextured).

Run: `python experiments/seed_figures.py --out out/seed_figures`.
"""

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import seed_segments  # experiments/seed_segments.py, beside this script
from PIL import Image

import jaxraster as jr
from jaxraster._assets import creature, textured_plane
from jaxraster._render import Uniforms, phong_shaders, render
from jaxraster._shading import Material, PointLight
from jaxraster._texture import sample_texture

LIT = Material(ambient=0.15, diffuse=0.75, specular=0.35, shininess=24.0)
UNLIT = Material(ambient=1.0, diffuse=0.0, specular=0.0, shininess=1.0)  # same pytree as LIT: the texture alone
SKY = jnp.array([0.78, 0.86, 0.96])
Y = jnp.array([0.0, 1.0, 0.0])
X = jnp.array([1.0, 0.0, 0.0])
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


def save(path: pathlib.Path, *panels) -> None:
    """Write panels side by side (white 2-pixel gaps) as an 8-bit PNG."""
    panels = [np.clip(np.asarray(p, np.float64), 0, 1) for p in panels]
    panels = [np.repeat(p, 3, axis=-1) if p.shape[-1] == 1 else p for p in panels]
    gap = np.ones((panels[0].shape[0], 2, 3))
    row = np.concatenate([x for p in panels for x in (p, gap)][:-1], axis=1)
    Image.fromarray(np.round(row * 255).astype(np.uint8)).save(path)


# A user shader pair (the interface the built-in shaders use too): positions are given in clip space,
# and the fragment returns its colour and its window depth as four channels.
def color_depth_vertex(attributes, uniforms):
    pos_clip = jnp.append(attributes["position"], 1.0)
    return pos_clip, {"color": attributes["color"], "depth": 0.5 * attributes["position"][2:] + 0.5}


def color_depth_fragment(varyings, uniforms):
    return jnp.concatenate([varyings["color"], varyings["depth"]])


def triangles(out, res):
    """fig06 and fig07 through one program: fig06's second triangle is collapsed to a point."""
    positions = jnp.array(
        [[-0.8, -0.7, 0.0], [0.8, -0.6, 0.0], [0.0, 0.8, 0.0], [-0.9, 0.5, 0.6], [0.9, 0.3, -0.6], [-0.2, -0.9, 0.0]]
    )
    colors = jnp.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 0.8, 0.2], [1.0, 0.8, 0.2], [1.0, 0.4, 0.1]])
    faces = jnp.array([[0, 1, 2], [3, 4, 5]], jnp.int32)

    def draw(positions, colors):
        return render(color_depth_vertex, color_depth_fragment, {"position": positions, "color": colors}, faces, {},
                      resolution=res, background=jnp.array([0.0, 0.0, 0.0, 1.0]))

    single = positions.at[3:].set(positions[0])  # zero area: covers nothing
    save(out / "fig06.png", draw(single, colors)[..., :3])
    pair = colors.at[:3].set(jnp.array([0.3, 0.6, 1.0]))
    image = draw(positions, pair)
    save(out / "fig07.png", image[..., :3], image[..., 3:])


def plane_scene(res, tilt, eye):
    plane = textured_plane()
    attributes = {"position": plane.positions, "normal": plane.normals, "uv": plane.uvs}
    view = jr.look_at(eye, jnp.zeros(3), Y)
    projection = jr.perspective(0.8, res[1] / res[0], 0.1, 20.0)
    return plane, attributes, jr.rotate(tilt, X), view, projection


def plane_figures(out, res):
    """fig09, fig18, fig19 and perspective_vs_affine: one program, and its affine twin."""
    vs, fs = phong_shaders(shading="fragment")
    plane, attributes, model, view, projection = plane_scene(res, -0.9, jnp.array([0.0, 0.4, 3.2]))
    far_light = PointLight(jnp.array([0.0, 3.0, 3.0]))

    def draw(model, view, light, material, texture, perspective=True):
        uniforms = Uniforms(model, view, projection, light, material, texture)
        return render(vs, fs, attributes, plane.faces, uniforms, resolution=res, background=SKY,
                      perspective=perspective)

    save(out / "fig09.png", draw(model, view, far_light, UNLIT, plane.texture))

    # Highlight: a light close above the middle of face 0 (corners (-1,-1), (1,-1), (1,1)), seen nearly
    # along its mirror direction. Gouraud shading lights only the vertices, far from it.
    model = jr.rotate(-0.5, X)
    view = jr.look_at(jnp.array([0.0, -0.2, 3.0]), jnp.zeros(3), Y)
    light = PointLight(jr.transform_points(model, jnp.array([[0.45, -0.4, 0.8]]))[0, :3])
    shiny = Material(ambient=0.3, diffuse=0.8, specular=0.8, shininess=60.0)
    matte = jnp.broadcast_to(jnp.array([0.7, 0.75, 0.85]), plane.texture.shape)
    image = draw(model, view, light, shiny, matte)
    pos_clip = jr.to_clip(plane.positions, model, view, projection)
    edges = jnp.zeros((4, 3))
    save(out / "fig18.png", jr.wireframe(pos_clip, plane.faces, resolution=res, colors=edges, image=image))
    save(out / "fig19.png", draw(model, view, light, shiny, plane.texture))

    # Grazing checkerboard: perspective-correct against affine (OpenGL's noperspective) uvs.
    u, v = np.meshgrid(np.arange(plane.texture.shape[1]), np.arange(plane.texture.shape[0]))
    squares = ((u * 8 // plane.texture.shape[1]) + (v * 8 // plane.texture.shape[0])) % 2
    checker = jnp.asarray(np.where(squares[..., None], [0.95, 0.95, 0.9], [0.15, 0.3, 0.6]), jnp.float32)
    model = jr.rotate(-1.25, X)
    view = jr.look_at(jnp.array([0.0, 0.35, 1.6]), jnp.array([0.0, 0.0, -0.2]), Y)
    save(
        out / "perspective_vs_affine.png",
        draw(model, view, far_light, UNLIT, checker),
        draw(model, view, far_light, UNLIT, checker, perspective=False),
    )


def creature_figures(out, res):
    """fig10-12, fig14-17: the creature, through a textured Phong program and a Gouraud program."""
    mesh = creature()
    attributes = {"position": mesh.positions, "normal": mesh.normals, "uv": mesh.uvs}
    view = jr.look_at(jnp.array([0.0, 0.7, 4.6]), jnp.array([0.0, -0.1, 0.0]), Y)
    projection = jr.perspective(0.75, res[1] / res[0], 0.1, 20.0)
    light = PointLight(jnp.array([-3.0, 3.0, 3.5]))
    vs, fs = phong_shaders(shading="fragment")

    def draw(model, view, material, texture=mesh.texture):
        uniforms = Uniforms(model, view, projection, light, material, texture)
        return render(vs, fs, attributes, mesh.faces, uniforms, resolution=res, background=SKY)

    eye = jnp.eye(4)
    plain = jnp.broadcast_to(jnp.array([0.45, 0.7, 0.35]), mesh.texture.shape)  # lighting alone
    save(out / "fig10.png", draw(eye, view, LIT, plain))
    turns = [jr.rotate(a, Y) for a in np.radians([45.0, 90.0, 135.0])]
    save(out / "fig11.png", *[draw(turn, view, LIT, plain) for turn in turns])
    save(out / "fig12.png", *[draw(eye, view @ turn, LIT, plain) for turn in turns])
    save(out / "fig15.png", draw(eye, view, UNLIT))
    save(out / "fig17.png", draw(eye, view, LIT))

    gouraud_vs, gouraud_fs = phong_shaders(shading="vertex")
    green = jnp.broadcast_to(jnp.array([0.35, 0.65, 0.3]), mesh.positions.shape)
    texel_colors = sample_texture(mesh.texture, mesh.uvs)  # the texture sampled at the vertices

    def gouraud(colors, material):
        uniforms = Uniforms(eye, view, projection, light, material)
        vertices = {"position": mesh.positions, "normal": mesh.normals, "color": colors}
        return render(gouraud_vs, gouraud_fs, vertices, mesh.faces, uniforms, resolution=res, background=SKY)

    save(out / "fig14.png", gouraud(green, LIT))
    save(out / "fig16.png", gouraud(texel_colors, UNLIT))


def main(*, out: pathlib.Path, size: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    res = (size, size)
    seconds, compiles = {}, []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, duration, **_: compiles.append(duration) if event == COMPILE_EVENT else None
    )
    start = time.perf_counter()
    for name, make in [
        ("segments", lambda: seed_segments.main(out=out, resolution=size, num_rays=48, subdivisions=2)),
        ("triangles", lambda: triangles(out, res)),
        ("plane", lambda: plane_figures(out, res)),
        ("creature", lambda: creature_figures(out, res)),
    ]:
        t0 = time.perf_counter()
        make()
        seconds[name] = time.perf_counter() - t0
    segments = json.loads((out / "metrics.json").read_text())
    metrics = {
        "size": size,
        "seconds": seconds,
        "total_s": time.perf_counter() - start,
        "compile_s": sum(compiles),
        "programs_compiled": len(compiles),
        "segments": segments,
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(json.dumps({k: v for k, v in metrics.items() if k != "segments"}, indent=2))
    return metrics


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/seed_figures"), help="output folder")
    parser.add_argument("--size", type=int, default=160, help="height and width of each panel in pixels")
    args = parser.parse_args()
    main(out=args.out, size=args.size)
