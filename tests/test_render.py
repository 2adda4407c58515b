"""render(): built-in shaders against rasterize + interpolate + phong, world-space lighting, user shaders,
specialisation to the scene, tracing, gradients, bad input, and the figure scripts.

Every render program compiles `rasterize` (seconds), so the tests share a few scenes of fixed shapes.
"""

import importlib.util
import inspect
import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import jaxraster as jr
from jaxraster._assets import creature
from jaxraster._render import (
    PhongFragmentShader,
    PhongVertexShader,
    Uniforms,
    camera_position,
    phong_shaders,
    render,
    vertex_stage,
)
from jaxraster._shading import DirectionalLight, Material, PointLight, phong
from jaxraster._texture import sample_texture

RES = (32, 40)
SKY = jnp.array([0.2, 0.3, 0.4])
EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
MESH = creature()
Y = jnp.array([0.0, 1.0, 0.0])


def _scene(turn=0.4, light=(-3.0, 3.0, 3.5), shininess=24.0):
    """The creature under a model matrix with rotation, non-uniform scale and translation; two lights."""
    model = jr.translate(jnp.array([0.1, -0.1, 0.2])) @ jr.rotate(turn, Y) @ jr.scale(jnp.array([1.0, 1.3, 0.8]))
    view = jr.look_at(jnp.array([0.3, 0.7, 3.4]), jnp.array([0.0, -0.1, 0.0]), Y)
    projection = jr.perspective(0.8, RES[1] / RES[0], 0.1, 20.0)
    lights = (PointLight(jnp.array(light), jnp.array([1.0, 0.9, 0.8])),
              DirectionalLight(jnp.array([0.5, -1.0, -0.2]), jnp.array([0.3, 0.4, 1.0]), 0.5))
    material = Material(0.1, 0.7, 0.4, shininess)
    return Uniforms(model, view, projection, lights, material, MESH.texture)


def _attributes(**extra):
    return {"position": MESH.positions, "normal": MESH.normals, **extra}


def _world(uniforms):
    """World positions and normals, computed here in float64 numpy (inverse transpose for normals)."""
    m = np.asarray(uniforms.model, np.float64)
    positions = np.asarray(MESH.positions, np.float64) @ m[:3, :3].T + m[:3, 3]
    normals = np.asarray(MESH.normals, np.float64) @ np.linalg.inv(m[:3, :3])
    return jnp.asarray(positions, jnp.float32), jnp.asarray(normals, jnp.float32)


def _fragments(uniforms):
    pos_clip = jr.to_clip(MESH.positions, uniforms.model, uniforms.view, uniforms.projection)
    return jr.rasterize(pos_clip, MESH.faces, resolution=RES)


def _phong_at(positions, normals, uniforms, colors):
    eye = jnp.asarray(np.linalg.inv(np.asarray(uniforms.view, np.float64))[:3, 3], jnp.float32)
    return jax.vmap(lambda p, n, c: phong(p, n, eye, uniforms.lights, uniforms.material, color=c))(
        positions, normals, colors
    )


def _untextured(uniforms):
    return eqx.tree_at(lambda u: u.texture, uniforms, None, is_leaf=lambda x: x is None)


def test_gouraud_equals_interpolated_vertex_phong():
    uniforms = _untextured(_scene())
    vs, fs = phong_shaders(shading="vertex")
    image = render(vs, fs, _attributes(), MESH.faces, uniforms, resolution=RES)
    positions, normals = _world(uniforms)
    colors = _phong_at(positions, normals, uniforms, jnp.ones_like(positions))
    frags = _fragments(uniforms)
    want = jr.interpolate(colors, frags, MESH.faces)
    hit = np.asarray(frags.triangle_id) >= 0
    assert 0.2 < hit.mean() < 0.9
    np.testing.assert_allclose(np.asarray(image)[hit], np.asarray(want)[hit], atol=2e-5)
    assert (np.asarray(image)[~hit] == 0).all()


def test_per_fragment_equals_phong_of_interpolated_normals_and_positions():
    uniforms = _untextured(_scene())
    vs, fs = phong_shaders(shading="fragment")
    image = render(vs, fs, _attributes(), MESH.faces, uniforms, resolution=RES, background=SKY)
    frags = _fragments(uniforms)
    positions, normals = (jr.interpolate(x, frags, MESH.faces).reshape(-1, 3) for x in _world(uniforms))
    want = _phong_at(positions, normals, uniforms, jnp.ones_like(positions)).reshape(image.shape)
    hit = np.asarray(frags.triangle_id) >= 0
    np.testing.assert_allclose(np.asarray(image)[hit], np.asarray(want)[hit], atol=2e-5)
    np.testing.assert_array_equal(np.asarray(image)[~hit], np.broadcast_to(np.asarray(SKY), (np.sum(~hit), 3)))


def test_textured_phong_samples_the_interpolated_uvs():
    uniforms = _scene()
    vs, fs = phong_shaders(shading="fragment")
    image = render(vs, fs, _attributes(uv=MESH.uvs), MESH.faces, uniforms, resolution=RES)
    frags = _fragments(uniforms)
    positions, normals = (jr.interpolate(x, frags, MESH.faces).reshape(-1, 3) for x in _world(uniforms))
    texels = sample_texture(MESH.texture, jr.interpolate(MESH.uvs, frags, MESH.faces).reshape(-1, 2))
    want = _phong_at(positions, normals, uniforms, texels).reshape(image.shape)
    hit = np.asarray(frags.triangle_id) >= 0
    np.testing.assert_allclose(np.asarray(image)[hit], np.asarray(want)[hit], atol=2e-5)


def test_textured_gouraud_lights_vertices_and_textures_fragments():
    """Shaders alone (no rasterize): with a texture, Gouraud passes Phong's two factors; a fragment
    with a vertex's own varyings gets exactly that vertex's Phong colour with the texel as colour.
    RGBA vertex colours: the alpha channel is ignored."""
    uniforms = _scene()
    vs, fs = phong_shaders(shading="vertex")
    rgba = jnp.asarray(np.random.default_rng(1).uniform(size=(MESH.positions.shape[0], 4)), jnp.float32)
    pos_clip, varyings = vertex_stage(vs, _attributes(uv=MESH.uvs, color=rgba), uniforms)
    np.testing.assert_allclose(pos_clip, jr.to_clip(MESH.positions, uniforms.model, uniforms.view,
                                                    uniforms.projection), rtol=1e-5, atol=1e-5)
    colors = jax.vmap(fs, in_axes=(0, None))(varyings, uniforms)
    positions, normals = _world(uniforms)
    texels = sample_texture(MESH.texture, MESH.uvs)
    np.testing.assert_allclose(colors, _phong_at(positions, normals, uniforms, rgba[:, :3] * texels), atol=2e-5)


@pytest.mark.parametrize("shading", ["vertex", "fragment"])
def test_lighting_is_in_world_space(shading):
    """Turning the model by R under a world-fixed light changes the shading; turning the view by R
    instead gives the same silhouette, lit as before the turn. Turning the lights by R as well as the
    model makes the two equal: world-space normals, lights and camera all turned together."""
    vs, fs = phong_shaders(shading=shading)
    base = eqx.tree_at(lambda u: u.model, _untextured(_scene()), jnp.eye(4))
    turn = jr.rotate(1.1, Y)
    by_model = eqx.tree_at(lambda u: u.model, base, turn)
    by_view = eqx.tree_at(lambda u: u.view, base, base.view @ turn)
    lights_too = eqx.tree_at(lambda u: (u.lights[0].position, u.lights[1].direction), by_model,
                             (turn[:3, :3] @ base.lights[0].position, turn[:3, :3] @ base.lights[1].direction))
    options = {"background": SKY} if shading == "fragment" else {}  # the programs of the tests above
    draw = [np.asarray(render(vs, fs, _attributes(), MESH.faces, u, resolution=RES, **options))
            for u in (by_model, by_view, lights_too)]
    # The matrices are multiplied in another order: a pixel centre within rounding of an edge may flip.
    same_ids = np.asarray(_fragments(by_model).triangle_id) == np.asarray(_fragments(by_view).triangle_id)
    assert same_ids.mean() > 0.995
    assert np.abs(draw[0] - draw[1]).max() > 0.1
    assert (np.abs(draw[2] - draw[1]).max(-1) < 2e-5).mean() > 0.995


def test_camera_position_inverts_the_view():
    eye = jnp.array([0.3, -1.2, 4.0])
    view = jr.look_at(eye, jnp.array([0.0, 0.5, 0.0]), Y)
    np.testing.assert_allclose(camera_position(view), eye, atol=1e-5)


def _varyings(shading, attributes, uniforms):
    vs, _ = phong_shaders(shading=shading)
    _, varyings = jax.eval_shape(lambda a, u: vertex_stage(vs, a, u), attributes, uniforms)
    return {k: v.shape[1:] for k, v in varyings.items()}


def test_only_what_the_scene_uses_is_interpolated():
    textured, plain = _scene(), _untextured(_scene())
    with_uv = _attributes(uv=MESH.uvs)
    assert _varyings("unlit", {"position": MESH.positions}, plain) == {}
    assert _varyings("vertex", _attributes(), plain) == {"color": (3,)}
    assert _varyings("fragment", _attributes(), plain) == {"position": (3,), "normal": (3,)}
    assert _varyings("fragment", with_uv, plain) == {"position": (3,), "normal": (3,)}  # uvs but no texture
    assert _varyings("fragment", with_uv, textured) == {"position": (3,), "normal": (3,), "uv": (2,)}
    assert _varyings("vertex", with_uv, textured) == {"uv": (2,), "diffuse": (3,), "specular": (3,)}
    no_spec = eqx.tree_at(lambda u: u.material, textured, Material(0.1, 0.7))
    assert _varyings("vertex", with_uv, no_spec) == {"uv": (2,), "diffuse": (3,)}
    colors = jnp.ones((MESH.positions.shape[0], 4))
    assert _varyings("unlit", {"position": MESH.positions, "color": colors}, plain) == {"color": (3,)}


def _fragment_primitives(shading, varyings, uniforms):
    _, fs = phong_shaders(shading=shading)
    many = jax.tree.map(lambda x: jnp.broadcast_to(x, (8, *x.shape)), varyings)  # 8 fragments, as render
    jaxpr = jax.make_jaxpr(jax.vmap(fs, in_axes=(0, None)))(many, uniforms).jaxpr
    names = set()

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            names.add(eqn.primitive.name)
            for value in eqn.params.values():
                sub = getattr(value, "jaxpr", value)
                if hasattr(sub, "eqns"):
                    walk(sub)

    walk(jaxpr)
    return names


def test_fragment_shader_samples_and_powers_only_when_needed():
    point = {"position": jnp.zeros(3), "normal": jnp.ones(3)}
    textured = _fragment_primitives("fragment", {**point, "uv": jnp.zeros(2)}, _scene())
    plain = _fragment_primitives("fragment", point, _untextured(_scene()))
    matte = _fragment_primitives("fragment", point, eqx.tree_at(lambda u: u.material, _untextured(_scene()),
                                                                  Material(0.1, 0.7)))
    assert "gather" in textured and "pow" in textured
    assert "gather" not in plain and "pow" in plain
    assert "gather" not in matte and "pow" not in matte


def test_equal_settings_give_equal_shaders():
    assert phong_shaders(shading="vertex") == phong_shaders(shading="vertex")
    assert hash(phong_shaders(blinn=True)) == hash(phong_shaders(blinn=True))
    assert phong_shaders(shading="vertex") != phong_shaders(shading="fragment")


# A user shader pair: clip positions straight from the attributes, varyings of several shapes.
def _user_vertex(attributes, uniforms):
    return attributes["clip"], {"scalar": attributes["clip"][2], "matrix": uniforms["scale"] * attributes["matrix"]}


def _user_fragment(varyings, uniforms):
    return jnp.concatenate([varyings["scalar"][None], varyings["matrix"].reshape(-1)])


def test_user_shaders_trace_once_and_interpolate_any_varyings():
    rng = np.random.default_rng(0)
    vs = eqx.debug.assert_max_traces(_user_vertex, max_traces=1)
    fs = eqx.debug.assert_max_traces(_user_fragment, max_traces=1)
    num = MESH.positions.shape[0]
    for i in range(3):  # new values, same shapes: one trace
        uniforms = _scene(turn=0.5 * i)
        clip = jr.to_clip(MESH.positions, uniforms.model, uniforms.view, uniforms.projection)
        matrix = jnp.asarray(rng.normal(size=(num, 2, 2)), jnp.float32)
        scale = jnp.float32(i + 1.0)
        # Affine interpolation here; the built-in shaders' tests above interpolate perspective-correctly.
        image = render(vs, fs, {"clip": clip, "matrix": matrix}, MESH.faces, {"scale": scale}, resolution=RES,
                       background=jnp.full(5, -1.0), perspective=False)
        frags = jr.rasterize(clip, MESH.faces, resolution=RES)
        attrs = jnp.concatenate([clip[:, 2:3], scale * matrix.reshape(num, 4)], 1)
        want = jr.interpolate(attrs, frags, MESH.faces, perspective=False)
        hit = np.asarray(frags.triangle_id) >= 0
        np.testing.assert_allclose(np.asarray(image)[hit], np.asarray(want)[hit], atol=1e-5)
        assert (np.asarray(image)[~hit] == -1).all()


def test_flat_colour_has_no_varyings():
    """Unlit with only a material colour: nothing varies, one fragment shader call fills the image."""
    uniforms = eqx.tree_at(lambda u: u.material, _untextured(_scene()), Material(1.0, 0.0, color=[0.2, 0.5, 0.7]))
    vs, fs = phong_shaders(shading="unlit")
    image = np.asarray(render(vs, fs, {"position": MESH.positions}, MESH.faces, uniforms, resolution=RES))
    hit = np.asarray(_fragments(uniforms).triangle_id) >= 0
    np.testing.assert_allclose(image[hit], np.broadcast_to([0.2, 0.5, 0.7], (hit.sum(), 3)), atol=1e-7)
    assert (image[~hit] == 0).all()


def test_gradients_finite_in_every_input():
    """Zero-length normals, a light on the surface, shininess 0: every gradient finite; the light,
    material, texture, vertex and matrix gradients do not vanish."""
    normals = MESH.normals.at[::7].set(0.0)
    uniforms = _scene(shininess=0.0)
    on_surface = (uniforms.model @ jnp.append(MESH.positions[100], 1.0))[:3]
    uniforms = eqx.tree_at(lambda u: u.lights[0].position, uniforms, on_surface)
    attributes = _attributes(uv=MESH.uvs, normal=normals)
    vs, fs = phong_shaders(shading="fragment")

    def loss(attributes, uniforms):
        return jnp.sum(render(vs, fs, attributes, MESH.faces, uniforms, resolution=RES) ** 2)

    g_attr, g_uni = jax.grad(loss, argnums=(0, 1))(attributes, uniforms)
    for leaf in jax.tree.leaves((g_attr, g_uni)):
        assert np.isfinite(np.asarray(leaf)).all()
    for g in [g_uni.lights[0].position, g_uni.lights[1].direction, g_uni.material.ambient,
              g_uni.material.diffuse, g_uni.material.specular, g_uni.texture, g_uni.model, g_uni.view,
              g_attr["position"], g_attr["normal"], g_attr["uv"]]:
        assert np.abs(np.asarray(g)).max() > 0


def _bad_call(case):
    uniforms = _untextured(_scene())
    attributes = _attributes()
    shading = "fragment"
    if case == "texture without uv":
        uniforms = _scene()
    elif case == "unknown attribute":
        attributes = _attributes(uvs=MESH.uvs)
    elif case == "no material":
        uniforms = eqx.tree_at(lambda u: u.material, uniforms, None, is_leaf=lambda x: x is None)
    elif case == "no normal":
        attributes = {"position": MESH.positions}
    elif case == "bad position":
        attributes = _attributes(position=MESH.positions[:, :2])
    elif case == "ragged attributes":
        attributes = _attributes(normal=MESH.normals[:-1])
    elif case == "background":
        vs, fs = phong_shaders(shading=shading)
        return render(vs, fs, attributes, MESH.faces, uniforms, resolution=RES, background=jnp.zeros(4))
    elif case == "clip shape":
        return render(lambda a, u: (a["position"], {}), lambda v, u: jnp.ones(3), attributes, MESH.faces, None,
                      resolution=RES)
    elif case == "colour shape":
        return render(lambda a, u: (jnp.append(a["position"], 1.0), {"z": a["position"]}), lambda v, u: v["z"][0],
                      attributes, MESH.faces, None, resolution=RES)
    elif case == "integer varyings":
        return render(lambda a, u: (jnp.append(a["position"], 1.0), {"i": jnp.int32(1)}), lambda v, u: jnp.ones(3),
                      attributes, MESH.faces, None, resolution=RES)
    vs, fs = phong_shaders(shading=shading)
    return render(vs, fs, attributes, MESH.faces, uniforms, resolution=RES)


@pytest.mark.parametrize(
    "case,exc,match",
    [
        ("texture without uv", ValueError, r"attributes\['uv'\]"),
        ("unknown attribute", ValueError, "unknown keys"),
        ("no material", ValueError, "uniforms.material"),
        ("no normal", ValueError, r"attributes\['normal'\]"),
        ("bad position", ValueError, r"attributes\['position'\]"),
        ("ragged attributes", ValueError, "leading size"),
        ("background", ValueError, "background"),
        ("clip shape", ValueError, "clip position"),
        ("colour shape", ValueError, "colour"),
        ("integer varyings", TypeError, "varyings"),
    ],
)
def test_bad_input_raises_at_trace_time(case, exc, match):
    with pytest.raises(exc, match=match):
        _bad_call(case)


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: phong_shaders(shading="gouraud"), "shading"),
        (lambda: PhongFragmentShader(filter="linear"), "filter"),
        (lambda: PhongFragmentShader(wrap="edge"), "wrap"),
        (lambda: PhongVertexShader(shading="flat"), "shading"),
    ],
)
def test_bad_shader_settings(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_options_are_keyword_only():
    """dm_pix's rule, for the functions of the shading modules: arguments with defaults are keyword only."""
    from jaxraster import _assets, _mesh, _shading, _texture

    functions = [render, phong_shaders, phong, _shading.phong_terms, _texture.sample_texture, _mesh.load_mesh,
                 _assets.creature, _assets.textured_plane, _assets.cube, _assets.sphere]
    for fn in functions:
        params = inspect.signature(fn).parameters.values()
        defaults = [p for p in params if p.default is not inspect.Parameter.empty]
        assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in defaults), fn.__name__


def test_benchmark_levels_add_work_in_order():
    """bench_shading's four scenes: each interpolates more than the one before (no compilation here)."""
    spec = importlib.util.spec_from_file_location("bench_shading", EXPERIMENTS / "bench_shading.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    uniforms = _scene()
    varyings = [_varyings(shading, attributes, u)
                for _, shading, attributes, u in bench.levels(MESH, uniforms.view, uniforms.projection)]
    assert [sorted(v) for v in varyings] == [[], ["color"], ["normal", "position"], ["normal", "position", "uv"]]


def test_seed_figures_script_writes_every_figure(tmp_path):
    # The script compiles a handful of render programs and draws tiny frames: unoptimised XLA code
    # halves its time here.
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0")}
    subprocess.run([sys.executable, str(EXPERIMENTS / "seed_figures.py"), "--out", str(tmp_path), "--size", "32"],
                   check=True, capture_output=True, env=env)
    names = ["fig02", "fig03", "fig04", "fig06", "fig07", "fig09", "fig10", "fig11", "fig12", "fig14", "fig15",
             "fig16", "fig17", "fig18", "fig19", "perspective_vs_affine"]
    for name in names:
        image = np.asarray(Image.open(tmp_path / f"{name}.png"))
        assert image.shape[0] == 32 and image.ndim == 3
        assert image.std() > 5, name  # not blank
    assert (tmp_path / "metrics.json").exists()
