"""Gradients you can trust (issue 6): render's JVPs and VJPs against central differences in float64,
jacfwd == jacrev, float32 against float64, a hostile-scene suite under `jax_debug_nans`, the public
`check_gradients` helper and the safe building blocks, and named regression tests.

Every render program compiles `rasterize` (seconds on CPU), so each test compiles at most two of them
and runs many scenes of the same shapes through them: the scenes differ in values only.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxraster as jr
from jaxraster._assets import cube
from jaxraster._render import vertex_stage
from jaxraster._shading import phong

# Unoptimised LLVM code compiles in about half the time (render's VJP: some 10 s instead of 20 s on
# this machine's CPU): used for the programs of every test but one of the hostile suite's, which
# compiles as users do (default options).
FAST_COMPILE = {"xla_backend_optimization_level": 0}

# Paths the issue lists, as attribute names of the built-in shaders' inputs.
ATTRIBUTE_PATHS = ["position", "normal", "uv", "color"]


def _uniform_paths(uniforms: jr.Uniforms) -> dict:
    """The gradient paths of the issue inside a `Uniforms` (light, material, texture, matrices)."""
    return {
        "model": uniforms.model,
        "view": uniforms.view,
        "projection": uniforms.projection,
        "point.position": uniforms.lights[0].position,
        "point.color": uniforms.lights[0].color,
        "point.intensity": uniforms.lights[0].intensity,
        "directional.direction": uniforms.lights[1].direction,
        "directional.color": uniforms.lights[1].color,
        "directional.intensity": uniforms.lights[1].intensity,
        "material.ambient": uniforms.material.ambient,
        "material.diffuse": uniforms.material.diffuse,
        "material.specular": uniforms.material.specular,
        "material.shininess": uniforms.material.shininess,
        "material.color": uniforms.material.color,
        "texture": uniforms.texture,
    }


def _gradient_paths(attributes: dict, uniforms: jr.Uniforms) -> dict:
    return {**{a: attributes[a] for a in ATTRIBUTE_PATHS}, **_uniform_paths(uniforms)}


def _uniforms(model, view, projection, light, material, texture) -> jr.Uniforms:
    point_position, point_color, point_intensity, direction, dir_color, dir_intensity = light
    lights = (jr.PointLight(point_position, point_color, point_intensity),
              jr.DirectionalLight(direction, dir_color, dir_intensity))
    ambient, diffuse, specular, shininess, color = material
    return jr.Uniforms(model, view, projection, lights,
                       jr.Material(ambient, diffuse, specular, shininess, color=color), texture)


# ---------------------------------------------------------------------------------------------------
# Finite differences through render (float64)

FD_RES = (16, 20)
CUBE = cube()
CONFIGS = {"fragment-phong": ("fragment", False), "vertex-blinn": ("vertex", True)}


def _fd_scene():
    """The cube under a model matrix with rotation, scale and translation, seen in perspective, with
    jittered (non-unit, varying) normals, vertex colours, uvs partly outside [0, 1] (repeat wrap), a
    4 x 5 texture, a point and a directional light and every material term."""
    rng = np.random.default_rng(0)
    num = CUBE.positions.shape[0]
    attributes = {
        "position": np.asarray(CUBE.positions, np.float64),
        "normal": np.asarray(CUBE.normals, np.float64) + 0.3 * rng.normal(size=(num, 3)),
        "uv": np.asarray(CUBE.uvs, np.float64) * 1.2 - 0.1,
        "color": rng.uniform(0.3, 1.0, (num, 3)),
    }
    model = np.asarray(jr.translate(np.array([0.1, -0.05, 0.0])) @ jr.rotate(0.6, np.array([1.0, 1.0, 0.3]))
                       @ jr.scale(np.array([1.0, 1.2, 0.9])), np.float64)
    view = np.asarray(jr.look_at(np.array([0.4, 0.5, 2.1]), np.zeros(3), np.array([0.0, 1.0, 0.0])), np.float64)
    projection = np.asarray(jr.perspective(0.9, FD_RES[1] / FD_RES[0], 0.1, 10.0), np.float64)
    light = (np.array([-2.0, 3.0, 3.0]), np.array([1.0, 0.9, 0.8]), np.float64(1.2),
             np.array([0.5, -1.0, -0.7]), np.array([0.3, 0.4, 1.0]), np.float64(0.7))
    material = (np.array([0.1, 0.2, 0.15]), np.float64(0.7), np.array([0.4, 0.5, 0.3]), np.float64(8.0),
                np.array([0.9, 0.8, 1.0]))
    texture = rng.uniform(size=(4, 5, 3))
    return attributes, _uniforms(model, view, projection, light, material, texture)


def _image_and_ids(shaders, resolution):
    """`(attributes, uniforms) -> (render's image, triangle ids)`: the ids are an integer output, which
    `check_gradients` requires to be unchanged at every finite-difference point (visibility fixed)."""
    vs, fs = shaders

    def fn(attributes, uniforms):
        image = jr.render(vs, fs, attributes, CUBE.faces, uniforms, resolution=resolution)
        pos_clip, _ = vertex_stage(vs, attributes, uniforms)
        return image, jr.rasterize(pos_clip, CUBE.faces, resolution=resolution).triangle_id

    return fn


@pytest.mark.parametrize("config", ["fragment-phong", "vertex-blinn"])
def test_render_jvp_and_vjp_match_central_differences(config):
    """Per-fragment Phong and Gouraud Blinn-Phong, textured: every entry of J t (forward mode) and
    <J^T v, t> (reverse mode) against central differences in float64, with relative error below 1e-6,
    along two random directions of each of the 19 inputs (every coordinate of the scalar ones: light
    intensities, Kd, shininess), none of which changes any pixel's triangle."""
    shading, blinn = CONFIGS[config]
    fn = _image_and_ids(jr.phong_shaders(shading=shading, blinn=blinn), FD_RES)
    attributes, uniforms = _fd_scene()
    result = jr.check_gradients(fn, attributes, uniforms, rtol=1e-6, eps=1e-6, directions=2, max_exhaustive=1,
                                compiler_options=FAST_COMPILE)
    assert result.ok and not result.discrete_changes  # check_gradients raised otherwise
    assert result.max_rel_error < 1e-6
    # Every gradient path is exercised: the image depends on each input leaf.
    assert len(result.input_scales) == 19
    assert all(scale > 1e-3 for scale in result.input_scales.values()), result.input_scales
    # Several faces and some background, so there are edges between pixel centres (clip positions from
    # numpy: this compiles rasterize alone, not another render).
    mvp = np.asarray(uniforms.projection) @ np.asarray(uniforms.view) @ np.asarray(uniforms.model)
    pos_clip = np.concatenate([attributes["position"], np.ones((len(attributes["position"]), 1))], 1) @ mvp.T
    ids = np.asarray(jr.rasterize(pos_clip.astype(np.float32), CUBE.faces, resolution=FD_RES).triangle_id)
    assert 0.2 < (ids >= 0).mean() < 0.9 and len(np.unique(ids[ids >= 0])) >= 4


# Tiny scene for the full Jacobians: the hostile suite's benign scene (five triangles), 6 x 8 pixels.
JAC_RES = (6, 8)


def test_jacfwd_equals_jacrev_on_a_tiny_scene(x64):
    """The full Jacobian of a rendered image (fragment Blinn-Phong, textured) with respect to every
    input, by jacfwd and by jacrev."""
    scene = _hostile_base()
    attributes, uniforms = _hostile_pytrees(scene, jnp.float64)
    vs, fs = jr.phong_shaders(shading="fragment", blinn=True)
    image = lambda a, u: jr.render(vs, fs, a, HOSTILE_FACES, u, resolution=JAC_RES)
    fwd = jax.jit(jax.jacfwd(image, argnums=(0, 1)), compiler_options=FAST_COMPILE)(attributes, uniforms)
    rev = jax.jit(jax.jacrev(image, argnums=(0, 1)), compiler_options=FAST_COMPILE)(attributes, uniforms)
    fwd_paths, rev_paths = _gradient_paths(*fwd), _gradient_paths(*rev)
    for name in fwd_paths:
        f, r = np.asarray(fwd_paths[name]), np.asarray(rev_paths[name])
        assert f.shape == JAC_RES + (3,) + np.shape(_gradient_paths(attributes, uniforms)[name])
        assert np.abs(f).max() > 0, name
        np.testing.assert_allclose(f, r, rtol=1e-9, atol=1e-12 * np.abs(f).max(), err_msg=name)


# ---------------------------------------------------------------------------------------------------
# Hostile scenes: finite values and gradients, float32 and float64, under jax_debug_nans

HOSTILE_RES = (12, 16)
# A backdrop quad (two triangles) at z = -3 that leaves some background, and three slot triangles
# in front of it that the cases below replace. The camera sits at the origin looking down -z.
HOSTILE_FACES = jnp.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 12]], jnp.int32)
QUAD = [[-1.2, -1.0, -3.0], [1.6, -1.0, -3.0], [1.6, 1.3, -3.0], [-1.2, 1.3, -3.0]]
SLOTS = [[-0.6, -0.4, -2.0], [0.3, -0.5, -2.2], [-0.1, 0.5, -1.8],
         [0.0, -0.2, -2.5], [0.9, 0.0, -2.4], [0.4, 0.8, -2.6],
         [-0.9, 0.2, -2.1], [-0.3, 0.1, -2.3], [-0.7, 0.9, -2.0]]
# The Gouraud configuration samples a 1 x 1 texture, the per-fragment one a 2 x 3 texture.
HOSTILE_CONFIGS = {"fragment-phong": ("fragment", False, (2, 3, 3)), "vertex-blinn": ("vertex", True, (1, 1, 3))}


def _perspective(near, far):
    return np.asarray(jr.perspective(0.9, HOSTILE_RES[1] / HOSTILE_RES[0], near, far), np.float64)


def _hostile_base(texture_shape=(2, 3, 3)) -> dict:
    rng = np.random.default_rng(7)
    normals = np.array([0.0, 0.0, 1.0]) + 0.3 * rng.normal(size=(13, 3))
    return {
        "position": np.array(QUAD + SLOTS),
        "normal": normals / np.linalg.norm(normals, axis=-1, keepdims=True),
        "uv": rng.uniform(size=(13, 2)),
        "color": rng.uniform(0.3, 1.0, (13, 3)),
        "model": np.eye(4),
        "view": np.eye(4),
        "projection": _perspective(0.1, 10.0),
        "light": [np.array([0.5, 1.0, 0.5]), np.array([1.0, 0.9, 0.8]), np.float64(1.2),
                  np.array([0.3, -0.5, -1.0]), np.array([0.3, 0.4, 1.0]), np.float64(0.6)],
        "material": [np.array([0.1, 0.1, 0.15]), np.float64(0.7), np.float64(0.5), np.float64(8.0),
                     np.array([0.9, 0.8, 1.0])],
        "texture": rng.uniform(size=texture_shape),
    }


def _hostile_pytrees(scene: dict, dtype) -> tuple[dict, jr.Uniforms]:
    cast = lambda x: jnp.asarray(x, dtype)
    attributes = {name: cast(scene[name]) for name in ATTRIBUTE_PATHS}
    uniforms = _uniforms(cast(scene["model"]), cast(scene["view"]), cast(scene["projection"]),
                         [cast(x) for x in scene["light"]], [cast(x) for x in scene["material"]],
                         cast(scene["texture"]))
    return attributes, uniforms


def _set(**changes):
    def apply(scene, dtype):
        for name, value in changes.items():
            scene[name] = value(scene, dtype) if callable(value) else value
        return scene

    return apply


def _slot(index, vertices):
    """Replace the vertices of slot triangle `index` (0, 1, 2)."""

    def positions(scene, dtype):
        p = scene["position"].copy()
        p[4 + 3 * index : 7 + 3 * index] = vertices
        return p

    return _set(position=positions)


def _light(index, value):
    def light(scene, dtype):
        out = list(scene["light"])
        out[index] = value(scene) if callable(value) else value
        return out

    return light


def _shininess(value):
    def material(scene, dtype):
        out = list(scene["material"])
        out[3] = np.float64(value)
        return out

    return material


def _translate(offset):
    return np.asarray(jr.translate(np.asarray(offset, np.float64)), np.float64)


HOSTILE_CASES = {
    "benign": _set(),
    "zero_area": _slot(0, [[0.1, 0.1, -2.0]] * 3),
    "collinear": _slot(0, [[-0.5, -0.5, -2.0], [0.0, 0.0, -2.0], [0.5, 0.5, -2.0]]),
    "two_coincident_screen_vertices": _slot(0, [[0.2, 0.1, -2.0], [0.3, 0.15, -3.0], [-0.5, 0.5, -2.0]]),
    "three_coincident_screen_vertices": _slot(0, [[0.2, 0.1, -2.0], [0.25, 0.125, -2.5], [0.3, 0.15, -3.0]]),
    "w_zero": _slot(0, [[0.4, 0.2, 0.0], [0.3, -0.5, -2.2], [-0.1, 0.5, -1.8]]),
    "w_zero_at_the_eye": _slot(0, [[0.0, 0.0, 0.0], [0.3, -0.5, -2.2], [-0.1, 0.5, -1.8]]),
    "w_slightly_positive": _slot(0, [[0.4, 0.2, -1e-7], [0.3, -0.5, -2.2], [-0.1, 0.5, -1.8]]),
    "w_slightly_negative": _slot(0, [[0.4, 0.2, 1e-7], [0.3, -0.5, -2.2], [-0.1, 0.5, -1.8]]),
    "crossing_the_near_plane": _slot(0, [[-0.6, -0.4, -2.0], [0.3, -0.5, -2.2], [0.2, 0.3, 1.0]]),
    "all_behind_the_camera": _slot(0, [[-0.6, -0.4, 2.0], [0.3, -0.5, 2.2], [-0.1, 0.5, 1.8]]),
    "zero_normals_and_light_direction": _set(normal=np.zeros((13, 3)), light=_light(3, np.zeros(3))),
    "tiny_normals": _set(normal=lambda s, dt: s["normal"] * (1e-16 if dt == jnp.float32 else 1e-130)),
    "light_on_the_surface": _set(light=_light(0, np.array([0.1, 0.2, -3.0]))),
    "light_at_a_vertex": _set(light=_light(0, lambda s: s["position"][0].copy())),
    "camera_on_the_surface": _slot(0, [[-1.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 0.0, -2.0]]),  # eye inside it
    "camera_on_the_backdrop": _set(view=_translate([-0.3, -0.2, 3.0])),
    "shininess_0": _set(material=_shininess(0.0)),
    "shininess_1": _set(material=_shininess(1.0)),
    "shininess_1000": _set(material=_shininess(1000.0)),
    "all_background": _set(model=_translate([0.0, 100.0, 0.0])),
    "near_far_1e-4": _set(projection=_perspective(1e-3, 10.0)),
    "near_far_1e-2": _set(projection=_perspective(0.05, 5.0)),
    "near_far_1e2": _set(projection=_perspective(10.0, 0.1)),
    "near_far_1e4": _set(projection=_perspective(10.0, 1e-3)),
    "huge_triangle": _slot(0, [[-1e6, -1e6, -2.0], [1e6, -1e6, -2.0], [0.0, 1e6, -2.0]]),
    "coordinates_of_1e6": _set(model=_translate([1e6, -1e6, 1e6]), view=_translate([-1e6, 1e6, -1e6]),
                               light=_light(0, np.array([1e6 + 0.5, -1e6 + 1.0, 1e6 + 0.5]))),
    "uv_far_outside": _set(uv=lambda s, dt: s["uv"] * 1e3 + np.array([1e5, -3e5])),
}

_HOSTILE_PROGRAMS = {}


def _hostile_program(config, dtype):
    """value_and_grad of a loss on the image, with the image as aux; one program per config and dtype."""
    key = (config, jnp.dtype(dtype).name)
    if key not in _HOSTILE_PROGRAMS:
        shading, blinn, _ = HOSTILE_CONFIGS[config]
        vs, fs = jr.phong_shaders(shading=shading, blinn=blinn)
        weights = jnp.asarray(np.random.default_rng(3).uniform(size=HOSTILE_RES + (3,)), dtype)

        def loss(attributes, uniforms):
            image = jr.render(vs, fs, attributes, HOSTILE_FACES, uniforms, resolution=HOSTILE_RES)
            return jnp.sum(weights * image) + 0.5 * jnp.sum(image * image), image

        # Per-fragment Phong in float32 compiles as users run it (default options: its rounding is what
        # the guards must survive); the other three programs with FAST_COMPILE (about half the time).
        options = None if (config, dtype) == ("fragment-phong", jnp.float32) else FAST_COMPILE
        _HOSTILE_PROGRAMS[key] = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True),
                                         compiler_options=options)
    return _HOSTILE_PROGRAMS[key]


@pytest.mark.parametrize("config", list(HOSTILE_CONFIGS))
def test_hostile_scenes_give_finite_values_and_gradients(config):
    """Every case of HOSTILE_CASES in float32 and float64, under jax_debug_nans: the image, the loss
    and the gradient of every light, material, texture, uv, colour, normal, position and matrix
    entry are finite. On the benign scene every one of those gradients is nonzero, and float32
    agrees with float64: images within 1e-5, gradients within 2e-4 of the largest entry of each."""
    texture_shape = HOSTILE_CONFIGS[config][2]
    benign = {}
    for dtype in (jnp.float32, jnp.float64):
        with jax.enable_x64(dtype == jnp.float64), jax.debug_nans(True):
            program = _hostile_program(config, dtype)
            for name, case in HOSTILE_CASES.items():
                attributes, uniforms = _hostile_pytrees(case(_hostile_base(texture_shape), dtype), dtype)
                (value, image), grads = program(attributes, uniforms)
                paths = _gradient_paths(*grads)
                assert image.dtype == dtype and np.isfinite(np.asarray(image)).all(), (name, dtype)
                assert np.isfinite(float(value)), (name, dtype)
                assert len(jax.tree.leaves(grads)) == len(paths)  # nothing else is differentiable
                for path, grad in paths.items():
                    assert grad.dtype == dtype and np.isfinite(np.asarray(grad)).all(), (name, dtype, path)
                if name == "benign":
                    benign[dtype] = (np.asarray(image), {p: np.asarray(g) for p, g in paths.items()})
                    covered = (np.asarray(image) != 0).any(-1)
                    assert 0.3 < covered.mean() < 0.95
                    dead = [p for p, g in paths.items() if not np.abs(np.asarray(g)).max() > 0]
                    # A 1 x 1 texture is constant: its colour has no uv gradient.
                    assert dead == (["uv"] if texture_shape[:2] == (1, 1) else []), (dtype, dead)
                if name == "all_background":
                    assert (np.asarray(image) == 0).all()
                    assert all((np.asarray(g) == 0).all() for g in paths.values())
    (image32, grads32), (image64, grads64) = benign[jnp.float32], benign[jnp.float64]
    np.testing.assert_allclose(image32, image64, rtol=0, atol=1e-5)
    for path in grads64:
        scale = np.abs(grads64[path]).max()
        np.testing.assert_allclose(grads32[path], grads64[path], rtol=0, atol=2e-4 * scale, err_msg=path)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_one_texel_texture_far_uvs_finite_under_debug_nans(dtype):
    """sample_texture on a 1 x 1 texture, and on a 2 x 3 one at uvs far outside [0, 1], every filter
    and wrap mode: finite values, finite texture and uv gradients; the 1 x 1 texture is a constant
    colour (uv gradient 0, texture gradient = the cotangent's sum)."""
    modes = [(shape, filt, wrap) for shape in [(1, 1, 3), (2, 3, 3)] for filt in ("nearest", "bilinear")
             for wrap in ("repeat", "clamp", "mirror")]

    @jax.jit
    def all_modes(textures, uv, weights):  # one program for the twelve lookups
        out = {}
        for shape, filt, wrap in modes:
            def loss(t, uv, filt=filt, wrap=wrap):
                return jnp.sum(weights * jr.sample_texture(t, uv, filter=filt, wrap=wrap))

            out[shape, filt, wrap] = jax.value_and_grad(loss, argnums=(0, 1))(textures[shape], uv)
        return out

    with jax.enable_x64(dtype == "float64"), jax.debug_nans(True):
        uv = jnp.asarray([[0.5, 0.5], [1e6, -1e6], [-3e5 - 0.25, 7.75], [0.0, 1.0], [-1e-30, 1e-30]], dtype)
        weights = jnp.asarray(np.random.default_rng(0).uniform(size=(5, 3)), dtype)
        textures = {shape: jnp.asarray(np.random.default_rng(1).uniform(size=shape), dtype)
                    for shape in [(1, 1, 3), (2, 3, 3)]}
        for (shape, filt, wrap), (value, (g_texture, g_uv)) in all_modes(textures, uv, weights).items():
            assert np.isfinite(float(value)) and np.isfinite(np.asarray(g_texture)).all(), (shape, filt, wrap)
            assert np.isfinite(np.asarray(g_uv)).all() and g_uv.dtype == dtype, (shape, filt, wrap)
            if shape == (1, 1, 3):
                assert (np.asarray(g_uv) == 0).all()
                np.testing.assert_allclose(g_texture[0, 0], jnp.sum(weights, 0), rtol=1e-6)
            elif filt == "bilinear":
                assert np.abs(np.asarray(g_uv)).max() > 0


# ---------------------------------------------------------------------------------------------------
# Regression tests: one per bug found


def test_regression_tiny_normal_gradients_finite_in_float32():
    """Bug: the shading's unit vector (`v * rsqrt(|v|^2)`) had inf / NaN gradients in float32 for
    vectors of length about 1e-19 to 1e-13 (the derivative of rsqrt forms |v|^-3, which overflows):
    tiny normals, or a light or camera within 1e-13 of the surface point. Fixed with an explicit
    derivative (I - u u^T) / |v|. The float32 gradients must now equal the float64 ones."""
    position, origin = np.array([0.3, -0.2, 0.1]), np.zeros(3)  # offsets of 1e-16 from 0 are representable
    cases = {
        "tiny normal": (position, 1e-16 * np.array([1.0, 2.0, 2.0]) / 3, np.array([0.0, 0.0, 5.0]),
                        np.array([1.0, 2.0, 3.0])),
        "light at 1e-16": (origin, np.array([0.0, 1.0, 0.2]), np.array([0.0, 0.0, 5.0]),
                           1e-16 * np.array([0.6, 0.8, 0.0])),
        "eye at 1e-16": (origin, np.array([0.0, 1.0, 0.2]), 1e-16 * np.array([0.0, 0.6, 0.8]),
                         np.array([1.0, 2.0, 3.0])),
    }

    def loss(p, n, eye, light):
        dtype = p.dtype
        material = jr.Material(jnp.asarray(0.1, dtype), jnp.asarray(0.7, dtype), jnp.asarray(0.5, dtype),
                               jnp.asarray(4.0, dtype))
        return jnp.sum(phong(p, n, eye, jr.PointLight(light), material) * jnp.asarray([1.0, 2.0, 3.0], dtype))

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))
    for name, args in cases.items():
        grads = {}
        for dtype in (jnp.float32, jnp.float64):
            with jax.enable_x64(dtype == jnp.float64):
                grads[dtype] = [np.asarray(g, np.float64) for g in grad(*[jnp.asarray(x, dtype) for x in args])]
        for g32, g64 in zip(grads[jnp.float32], grads[jnp.float64]):
            assert np.isfinite(g32).all(), name
            np.testing.assert_allclose(g32, g64, rtol=1e-4, atol=1e-6 * np.abs(g64).max(), err_msg=name)
        assert max(np.abs(g).max() for g in grads[jnp.float64]) > 1e10  # the 1 / |v| gradient is exercised


# ---------------------------------------------------------------------------------------------------
# The documented boundary behaviour (docs/readme_gradients.md)


@pytest.mark.parametrize("blinn", [False, True])
def test_zero_normal_value_and_gradient_are_as_documented(blinn, x64):
    """A zero normal: no diffuse term; Phong's reflected direction becomes -u_L (so the highlight is
    Ks clamp(<s, -u_L>, 0, 1) ** e), Blinn's <n, h> is 0 (no highlight); the normal's gradient is 0."""
    p, eye, light = jnp.array([0.0, 0.0, 0.0]), jnp.array([0.0, -1.0, 3.0]), jnp.array([0.0, 1.0, -3.0])
    material = jr.Material(jnp.array([0.1, 0.2, 0.3]), 0.7, 0.5, 4.0)
    value, grad = jax.jit(jax.value_and_grad(lambda n: jnp.sum(phong(p, n, eye, jr.PointLight(light), material,
                                                                      blinn=blinn))))(jnp.zeros(3))
    s, u = np.array([0.0, -1.0, 3.0]) / np.sqrt(10), np.array([0.0, 1.0, -3.0]) / np.sqrt(10)
    highlight = 0.0 if blinn else 0.5 * np.clip(s @ -u, 0, 1) ** 4
    np.testing.assert_allclose(value, 0.6 + 3 * highlight, rtol=1e-12)
    assert highlight == 0 or highlight > 0.4
    np.testing.assert_array_equal(grad, 0.0)


# ---------------------------------------------------------------------------------------------------
# The safe building blocks


def test_safe_building_blocks_values_and_gradients_at_the_guards():
    """Values and gradients at and around each guard, float32, against float64 numpy."""
    tiny = float(jnp.finfo(jnp.float32).tiny)
    # safe_sqrt: 0 with zero gradient at and below the smallest normal number, sqrt and 1/(2 sqrt) above.
    x = jnp.array([-1.0, 0.0, tiny / 2, tiny * 2, 1e-30, 4.0], jnp.float32)
    value, grad = jax.jit(jax.vmap(jax.value_and_grad(jr.safe_sqrt)))(x)
    want = np.where(np.asarray(x, np.float64) > tiny, np.sqrt(np.maximum(np.asarray(x, np.float64), 0)), 0)
    np.testing.assert_allclose(value, want, rtol=1e-6)
    np.testing.assert_allclose(grad, np.where(want > 0, 0.5 / np.where(want > 0, want, 1), 0), rtol=1e-6)
    # safe_norm: exact for tiny and huge vectors (no under- or overflow of |v|^2), gradient v / |v|.
    v = jnp.array([[0.0, 0.0, 0.0], [1e-30, -2e-30, 2e-30], [3e30, 0.0, -4e30], [1.0, 2.0, 2.0]], jnp.float32)
    value, grad = jax.jit(jax.vmap(jax.value_and_grad(jr.safe_norm)))(v)
    v64 = np.asarray(v, np.float64)
    norm = np.linalg.norm(v64, axis=-1)
    np.testing.assert_allclose(value, norm, rtol=1e-6)
    np.testing.assert_allclose(grad, v64 / np.where(norm > 0, norm, 1)[:, None], rtol=1e-6, atol=1e-7)
    assert jr.safe_norm(v, keepdims=True).shape == (4, 1)
    # safe_normalize: zero vector and squared length below tiny -> 0 with zero gradient; overflow -> 0.
    w = jnp.array([[0.0, 0.0, 0.0], [1e-20, 0.0, 0.0], [1e-16, 0.0, 1e-16], [3e19, 0.0, 4e19]], jnp.float32)
    unit = np.asarray(jr.safe_normalize(w))
    jac = np.asarray(jax.jit(jax.vmap(jax.jacrev(jr.safe_normalize)))(w))
    np.testing.assert_array_equal(unit[[0, 1, 3]], 0.0)
    np.testing.assert_allclose(unit[2], np.array([1.0, 0.0, 1.0]) / np.sqrt(2), rtol=1e-6)
    assert np.isfinite(np.asarray(jac)).all()
    np.testing.assert_array_equal(jac[[0, 1, 3]], 0.0)
    # safe_div: 0 with zero gradients where |den| is below tiny.
    num, den = jnp.array([1.0, 1.0, 3.0], jnp.float32), jnp.array([0.0, tiny / 4, 2.0], jnp.float32)
    value = jr.safe_div(num, den)
    g_num, g_den = jax.jit(jax.grad(lambda a, b: jnp.sum(jr.safe_div(a, b)), argnums=(0, 1)))(num, den)
    np.testing.assert_array_equal(value, [0.0, 0.0, 1.5])
    np.testing.assert_array_equal(g_num, [0.0, 0.0, 0.5])
    np.testing.assert_array_equal(g_den, [0.0, 0.0, -0.75])
    # clamped_pow: 0 ** 0 = 1 and zero gradients at the base 0; finite gradients for 0 < e < 1 near 0.
    base = jnp.array([0.0, 0.0, 1e-30, 0.25], jnp.float32)
    expo = jnp.array([0.0, 0.5, 0.5, 3.0], jnp.float32)
    value = jr.clamped_pow(base, expo)
    g_base, g_expo = jax.jit(jax.grad(lambda a, b: jnp.sum(jr.clamped_pow(a, b)), argnums=(0, 1)))(base, expo)
    np.testing.assert_allclose(value, [1.0, 0.0, 1e-15, 0.25**3], rtol=1e-6)
    np.testing.assert_allclose(g_base, [0.0, 0.0, 0.5e15, 3 * 0.25**2], rtol=1e-5)
    np.testing.assert_allclose(g_expo, [0.0, 0.0, np.log(1e-30) * 1e-15, np.log(0.25) * 0.25**3], rtol=1e-5)


def test_safe_building_blocks_match_finite_differences_away_from_the_guards():
    rng = np.random.default_rng(5)
    v = rng.normal(size=(6, 3))
    jr.check_gradients(jr.safe_normalize, v)
    jr.check_gradients(lambda v: jr.safe_norm(v), v * 1e-3)
    jr.check_gradients(jr.safe_sqrt, rng.uniform(0.1, 4.0, size=5))
    jr.check_gradients(jr.safe_div, rng.normal(size=5), rng.uniform(0.5, 2.0, size=5))
    jr.check_gradients(jr.clamped_pow, rng.uniform(0.1, 1.0, size=5), rng.uniform(0.0, 20.0, size=5))


# ---------------------------------------------------------------------------------------------------
# The check_gradients helper itself (cheap functions: compiled in milliseconds)


def _wrong_jvp():
    """sin with a derivative 0.1% too large, in both modes (jvp and its transpose)."""

    @jax.custom_jvp
    def f(x):
        return jnp.sin(x)

    f.defjvp(lambda primals, tangents: (jnp.sin(primals[0]), 1.001 * jnp.cos(primals[0]) * tangents[0]))
    return f


def _wrong_vjp():
    """sin whose reverse mode is 0.1% too large (custom_vjp: no forward mode)."""

    @jax.custom_vjp
    def f(x):
        return jnp.sin(x)

    f.defvjp(lambda x: (jnp.sin(x), x), lambda x, g: (1.001 * jnp.cos(x) * g,))
    return f


def test_check_gradients_passes_on_pytrees_and_casts_to_float64():
    seen = []

    def fn(params, data):
        seen.append((params["w"].dtype, params["layers"][0].dtype, data["x"].dtype, data["n"]))
        y = jnp.tanh(params["layers"][0] @ data["x"] + params["w"]) * params["layers"][1]
        return {"y": y, "sum": jnp.sum(y**2), "sign": (y > 0)}

    params = {"w": jnp.array([0.1, -0.3], jnp.float32), "layers": (jnp.ones((2, 3), jnp.float32) * 0.2,
                                                                    jnp.float32(1.5))}
    data = {"x": np.array([0.3, -1.0, 2.0], np.float32), "n": 3}
    result = jr.check_gradients(fn, params, data)
    assert result.ok and result.num_failed == 0 and result.max_rel_error < 1e-7
    assert all(dtypes[:3] == (jnp.float64,) * 3 and dtypes[3] == 3 for dtypes in seen)
    assert set(result.input_scales) == {"args[0]['w']", "args[0]['layers'][0]", "args[0]['layers'][1]",
                                        "args[1]['x']"}
    assert str(result).startswith("check_gradients passed") and "worst comparisons" in str(result)
    assert all(e.input.startswith(("args[0]['w']", "args[0]['layers']", "args[1]['x']")) for e in result.worst)
    only = jr.check_gradients(fn, params, data, argnums=1)
    assert set(only.input_scales) == {"args[1]['x']"}
    assert jax.config.jax_enable_x64 is False  # x64 only inside the check


@pytest.mark.parametrize("wrong,mode", [("jvp", "fwd"), ("jvp", "rev"), ("vjp", "rev")])
def test_check_gradients_reports_a_wrong_derivative(wrong, mode):
    """A 0.1% error in one leaf's derivative (a custom JVP rule, which reverse mode transposes, or a
    custom VJP rule): the check raises, and its report names that leaf, the mode and the values."""
    f = _wrong_jvp() if wrong == "jvp" else _wrong_vjp()
    fn = lambda a, b: {"good": jnp.cos(a["p"]) * 2.0, "bad": f(b) + a["q"]}
    a = {"p": jnp.linspace(0.1, 1.0, 6), "q": np.float64(0.5)}
    b = jnp.linspace(-1.0, 1.0, 12)
    with pytest.raises(AssertionError) as info:
        jr.check_gradients(fn, a, b, mode=mode)
    report = str(info.value)
    assert report.startswith("check_gradients FAILED") and "args[1] (random direction" in report
    assert ("out['bad'][" if mode == "fwd" else "<v0, out>") in report
    result = jr.check_gradients(fn, a, b, mode=mode, throw=False)
    assert not result.ok and result.num_failed > 0 and not result.discrete_changes
    assert all(e.input.startswith("args[1]") for e in result.worst if e.failed)
    worst = result.worst[0]
    assert worst.mode == mode and worst.failed and 1e-4 < worst.rel_error < 2e-3
    assert worst.abs_error == pytest.approx(abs(worst.analytic - worst.numeric))
    assert f"{worst.analytic:.9g}" in report and f"{worst.numeric:.9g}" in report
    assert jr.check_gradients(fn, a, b, argnums=0, mode=mode).ok  # the other argument's gradients are right


def test_check_gradients_detects_discrete_changes_and_bad_output_dtype():
    fn = lambda x: (2.0 * x, jnp.floor(x * 1e7).astype(jnp.int32))
    x = jnp.array([0.1, 0.25])  # 0.1 * 1e7 is an integer: the +-eps points fall on both sides
    result = jr.check_gradients(fn, x, throw=False)
    assert not result.ok and result.discrete_changes
    assert result.discrete_changes[0].output == "out[1]" and "discrete output out[1] changed" in str(result)
    with pytest.raises(TypeError, match="float32"):
        jr.check_gradients(lambda x: (x * 2).astype(jnp.float32), x)
    with pytest.raises(ValueError, match="mode"):
        jr.check_gradients(fn, x, mode="backward")


def test_check_gradients_compiles_once_for_new_values():
    traces = []

    def fn(x, y):
        traces.append(None)
        return jnp.sin(x) * y

    for i in range(3):
        jr.check_gradients(fn, np.full(3, 0.1 * i), np.float64(i + 1.0))
    # value is not needed with "fwd"; one trace each of the jvp and the vjp program
    assert len(traces) == 2
