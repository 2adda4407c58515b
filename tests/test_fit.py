"""renderer() and ImageResiduals: parameters replaced, residuals, one trace for a whole solve, a light fit.

Every test shares one scene (the creature at 32 x 32): a program with `rasterize` in it takes about 10 s
to compile, so only two have one (rasterizing the fragments once, and the solve on the whole render).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import jaxraster as jr
from jaxraster._assets import creature

RES = (32, 32)
MESH = creature()
LIGHT = jnp.array([-3.0, 3.0, 3.5])
START = jnp.array([-1.8, 4.0, 2.6])
TRACES = []  # one entry per trace of `counting_shader`
VS, FS = jr.phong_shaders()


def counting_shader(varyings, uniforms):
    """The built-in fragment shader, counting the times JAX traces it."""
    TRACES.append(None)
    return FS(varyings, uniforms)


UNIFORMS = jr.Uniforms(
    jnp.eye(4),
    jr.look_at(jnp.array([0.0, 0.7, 4.6]), jnp.array([0.0, -0.1, 0.0]), jnp.array([0.0, 1.0, 0.0])),
    jr.perspective(0.75, 1.0, 0.1, 20.0),
    jr.PointLight(LIGHT),
    jr.Material(ambient=0.15, diffuse=0.75, specular=0.35, shininess=24.0),
)
ATTRIBUTES = {"position": MESH.positions, "normal": MESH.normals}


def _light(a, u):
    return u.lights[0].position


def _renderer(fragment_shader=FS, *, fixed_fragments=True, where=_light, **kwargs):
    return jr.renderer(VS, fragment_shader, ATTRIBUTES, MESH.faces, UNIFORMS, where=where, resolution=RES,
                       fixed_fragments=fixed_fragments, **kwargs)


def test_where_selects_several_parts():
    image = _renderer(where=lambda a, u: (u.lights[0].position, u.material.diffuse), background=jnp.ones(3))
    attributes, uniforms = image.scene((LIGHT * 2, jnp.array(0.5)))
    np.testing.assert_array_equal(uniforms.lights[0].position, LIGHT * 2)
    assert float(uniforms.material.diffuse) == 0.5 and float(uniforms.material.ambient) == np.float32(0.15)
    np.testing.assert_array_equal(attributes["position"], MESH.positions)
    out = image((LIGHT, jnp.array(0.0)))
    background = np.asarray(image.fragments.triangle_id) < 0
    np.testing.assert_array_equal(np.asarray(out)[background], 1.0)


def test_image_residuals():
    image = _renderer()
    target = image(LIGHT)
    residuals = jr.ImageResiduals(image, target)
    np.testing.assert_allclose(residuals(START), image(START) - target, atol=1e-7)
    assert float(jnp.abs(residuals(LIGHT)).max()) == 0 and float(residuals.loss(LIGHT)) == 0
    loss = 0.5 * jnp.sum((image(START) - target) ** 2)
    np.testing.assert_allclose(residuals.loss(START), loss, rtol=1e-6)

    weight = jnp.zeros(RES + (1,)).at[:16].set(1.0)
    weighted = jr.ImageResiduals(image, target, weight)(START)
    np.testing.assert_allclose(weighted, (image(START) - target) * weight, atol=1e-7)
    assert float(jnp.abs(weighted[16:]).max()) == 0

    views = jr.ImageResiduals((image, image), (target, target + 1))
    r0, r1 = views(START)
    np.testing.assert_allclose(r1, r0 - 1, atol=1e-6)
    np.testing.assert_allclose(views.loss(START), 0.5 * (jnp.sum(r0**2) + jnp.sum(r1**2)), rtol=1e-6)


def test_fifty_step_solve_traces_the_render_once():
    """The target render, a 50-step solve and a second solve for a new target share one trace."""
    TRACES.clear()
    image = _renderer(counting_shader)
    target = image(LIGHT)
    assert len(TRACES) == 1
    solver = optx.LevenbergMarquardt(rtol=0.0, atol=0.0)  # zero tolerances: runs all 50 steps
    solution = optx.least_squares(jr.ImageResiduals(image, target), solver, START, max_steps=50, throw=False)
    assert int(solution.stats["num_steps"]) == 50
    optx.least_squares(jr.ImageResiduals(image, target + 0.01), solver, START, max_steps=50, throw=False)
    assert len(TRACES) == 1


def test_light_fit_converges_on_the_whole_render():
    """Levenberg-Marquardt on the whole render per step, the target from fragments rasterized once:
    the fit ends on the light with a zero residual, so the two pipelines draw the same image."""
    residuals = jr.ImageResiduals(_renderer(fixed_fragments=False), _renderer()(LIGHT))
    solution = optx.least_squares(residuals, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6), START, max_steps=100)
    error = float(jnp.linalg.norm(solution.value - LIGHT) / jnp.linalg.norm(LIGHT))
    assert error < 1e-4 and int(solution.stats["num_steps"]) < 30, (error, solution.value, solution.stats)
    assert float(jnp.abs(solution.state.f_info.residual).max()) < 1e-5


def test_renderer_is_a_pytree_of_traced_arrays():
    """A renderer's arrays are leaves (traced by jit, not baked in); its settings are not."""
    image = _renderer()
    leaves = jax.tree.leaves(eqx.filter(image, eqx.is_array))
    assert any(leaf is MESH.positions for leaf in leaves)
    assert image.resolution == RES and image.fragments is not None
    assert _renderer(fixed_fragments=False).fragments is None
