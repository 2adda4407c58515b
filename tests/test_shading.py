"""Phong and Blinn-Phong against a float64 numpy implementation of the seed's formula."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxraster._shading import DirectionalLight, Material, PointLight, clamped_pow, phong, phong_terms


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0, v / np.where(n > 0, n, 1), 0)


def _reference(position, normal, eye, lights, ka, kd, ks, e, color, blinn=False):
    """c = (Ia + sum Id) * color + sum Is, Ia = Ka, Id = L Kd clamp(<n, u_L>, 0, 1),
    Is = L Ks clamp(<s, t>, 0, 1) ** e, t = 2 <n, u_L> n - u_L (or <n, h> for Blinn-Phong)."""
    n, s = _unit(normal), _unit(eye - position)
    diffuse = np.broadcast_to(np.asarray(ka, np.float64), position.shape).copy()
    specular = np.zeros(position.shape)
    for kind, where, rgb in lights:
        u = _unit(where - position) if kind == "point" else np.broadcast_to(_unit(-where), position.shape)
        n_u = np.sum(n * u, -1, keepdims=True)
        diffuse += rgb * kd * np.clip(n_u, 0, 1)
        half_or_reflected = (n, _unit(u + s)) if blinn else (s, 2 * n_u * n - u)
        cosine = np.sum(half_or_reflected[0] * half_or_reflected[1], -1, keepdims=True)
        specular += rgb * ks * np.clip(cosine, 0, 1) ** e
    return diffuse * color + specular


def _lights(rng, num):
    """Point and directional lights with colours and intensities: jax lights and their reference form."""
    jax_lights, ref = [], []
    for i in range(num):
        color, intensity = rng.uniform(0.2, 1, 3), rng.uniform(0.5, 2)
        where = rng.normal(size=3) * 3
        if i % 2 == 0:
            jax_lights.append(PointLight(jnp.asarray(where), jnp.asarray(color), jnp.asarray(intensity)))
        else:
            jax_lights.append(DirectionalLight(jnp.asarray(where), jnp.asarray(color), jnp.asarray(intensity)))
        ref.append(("point" if i % 2 == 0 else "directional", where, intensity * color))
    return jax_lights, ref


def _batch(rng, num=400):
    position = rng.normal(size=(num, 3))
    normal = rng.normal(size=(num, 3)) * rng.uniform(0.1, 3, (num, 1))  # not unit
    eye = rng.normal(size=3) * 4
    color = rng.uniform(size=(num, 3))
    return position, normal, eye, color


@functools.partial(jax.vmap, in_axes=(0, 0, None, None, None, 0))
def shade(position, normal, eye, lights, material, color):
    return phong(position, normal, eye, lights, material, color=color)


@pytest.mark.parametrize("shininess", [0.0, 1.0, 1000.0])
@pytest.mark.parametrize("num_lights", [1, 3])
@pytest.mark.parametrize("blinn", [False, True])
def test_phong_matches_reference(shininess, num_lights, blinn, x64):
    rng = np.random.default_rng(int(shininess) + 10 * num_lights + blinn)
    position, normal, eye, color = _batch(rng)
    lights, ref_lights = _lights(rng, num_lights)
    ka, kd, ks = rng.uniform(0, 0.3, 3), 0.7, rng.uniform(0.2, 1, 3)  # per channel and scalar
    material = Material(jnp.asarray(ka), jnp.asarray(kd), jnp.asarray(ks), jnp.asarray(shininess))
    got = jax.vmap(lambda p, n, c: phong(p, n, jnp.asarray(eye), lights, material, color=c, blinn=blinn))(
        jnp.asarray(position), jnp.asarray(normal), jnp.asarray(color)
    )
    want = _reference(position, normal, eye, ref_lights, ka, kd, ks, shininess, color, blinn)
    assert got.dtype == jnp.float64
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_seed_formula_one_white_light_and_light_behind(x64):
    """One white light of intensity 1: c = (Ka + Kd clamp(<n, u_L>, 0, 1)) color + Ks clamp(<s, t>, 0, 1)^e,
    written out here once more; lights behind the surface give no diffuse term, and (as in the seed)
    their specular term is not masked."""
    rng = np.random.default_rng(3)
    position, normal, eye, color = _batch(rng)
    light = rng.normal(size=3) * 3
    n, u, s = _unit(normal), _unit(light - position), _unit(eye - position)
    n_u = np.sum(n * u, -1, keepdims=True)
    highlight = 0.5 * np.clip(np.sum(s * (2 * n_u * n - u), -1, keepdims=True), 0, 1) ** 20
    want = (0.1 + 0.6 * np.clip(n_u, 0, 1)) * color + highlight
    got = shade(jnp.asarray(position), jnp.asarray(normal), jnp.asarray(eye), PointLight(jnp.asarray(light)),
                Material(0.1, 0.6, 0.5, 20.0), jnp.asarray(color))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    behind = n_u[:, 0] < 0
    assert behind.mean() > 0.3 and (highlight[behind] > 1e-3).any()
    np.testing.assert_allclose(got[behind], 0.1 * color[behind] + highlight[behind], rtol=1e-12, atol=1e-12)


def test_no_specular_material_matches_and_material_color(x64):
    rng = np.random.default_rng(4)
    position, normal, eye, color = _batch(rng, 50)
    lights, ref = _lights(rng, 2)
    material = Material(0.2, 0.8, color=jnp.array([0.5, 1.0, 0.25]))
    got = shade(jnp.asarray(position), jnp.asarray(normal), jnp.asarray(eye), lights, material, jnp.asarray(color))
    want = _reference(position, normal, eye, ref, 0.2, 0.8, 0.0, 1.0, color * np.array([0.5, 1.0, 0.25]))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    white = phong(jnp.zeros(3), jnp.array([0.0, 0, 1]), jnp.array([0.0, 0, 5]), [], Material(0.25, 1.0))
    np.testing.assert_allclose(white, [0.25, 0.25, 0.25])  # no lights, no colour: ambient on white


def _primitives(jaxpr) -> set[str]:
    """Names of every primitive in `jaxpr` and the jaxprs nested in its equations' parameters."""
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else [value]:
                sub = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr holds its Jaxpr
                if hasattr(sub, "eqns"):
                    names |= _primitives(sub)
    return names


def test_absent_specular_is_not_computed():
    args = (jnp.zeros(3), jnp.array([0.0, 0, 1]), jnp.array([0.0, 0, 5]), PointLight(jnp.ones(3)))
    with_spec = jax.make_jaxpr(lambda m: phong(*args, m))(Material(0.1, 0.8, 0.5, 10.0))
    without = jax.make_jaxpr(lambda m: phong(*args, m))(Material(0.1, 0.8))
    assert "pow" in _primitives(with_spec.jaxpr)
    assert "pow" not in _primitives(without.jaxpr)
    diffuse, specular = phong_terms(*args, Material(0.1, 0.8))
    assert specular is None and diffuse.shape == (3,)


def test_clamped_pow_values_and_gradients():
    x = jnp.array([0.0, 0.0, 0.0, 1e-40, 0.5, 1.0])
    e = jnp.array([0.0, 1.0, 0.5, 0.0, 0.0, 1000.0])
    np.testing.assert_allclose(clamped_pow(x, e), [1.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    gx, ge = jax.grad(lambda x, e: jnp.sum(clamped_pow(x, e)), argnums=(0, 1))(x, e)
    assert np.isfinite(gx).all() and np.isfinite(ge).all()
    np.testing.assert_allclose(gx[:4], 0)
    np.testing.assert_allclose(gx[4:], [0.0, 1000.0], rtol=1e-6)


@pytest.mark.parametrize("blinn", [False, True])
def test_gradients_finite_in_degenerate_cases(blinn):
    """Zero normal, light on the surface point, eye on the point, shininess 0, grazing light."""
    p = jnp.array([0.3, -0.2, 0.1])
    cases = [
        (p, jnp.zeros(3), jnp.array([0.0, 0, 5]), p + jnp.array([0.0, 1, 0]), 0.0),
        (p, jnp.array([0.0, 1, 0]), jnp.array([0.0, 0, 5]), p, 0.0),
        (p, jnp.array([0.0, 1, 0]), p, p + 1, 8.0),
        (p, jnp.array([0.0, 1, 0]), jnp.array([0.0, 5, 0]), p + jnp.array([1.0, 0, 0]), 0.0),
        (p, jnp.array([0.0, 1, 0]), jnp.array([0.0, 5, 0]), p + jnp.array([0.0, 2, 0]), 0.0),
    ]
    for position, normal, eye, light, shininess in cases:

        def loss(position, normal, eye, light, ka, ks, e):
            m = Material(ka, 0.7, ks, e)
            lights = [PointLight(light), DirectionalLight(-normal)]
            return jnp.sum(phong(position, normal, eye, lights, m, blinn=blinn))

        args = (position, normal, eye, light, jnp.float32(0.1), jnp.float32(0.5), jnp.float32(shininess))
        value = loss(*args)
        grads = jax.grad(loss, argnums=range(7))(*args)
        assert np.isfinite(value)
        for g in grads:
            assert np.isfinite(g).all(), (position, normal, eye, light, shininess, grads)


def test_float32_follows_inputs():
    light, material = PointLight(jnp.ones(3)), Material(0.1, 0.8, 0.5, 8.0)
    out = phong(jnp.zeros(3), jnp.array([0.0, 0, 1]), jnp.array([0.0, 0, 5]), light, material)
    assert out.dtype == jnp.float32


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: Material(0.1, 0.8, specular=0.5), "shininess"),
        (lambda: Material(0.1, 0.8, shininess=5.0), "shininess"),
        (lambda: phong(jnp.zeros(2), jnp.ones(3), jnp.ones(3), [], Material(0.1, 0.8)), "position"),
        (lambda: phong(jnp.zeros(3), jnp.ones(3), jnp.ones(3), [PointLight(jnp.ones(2))], Material(0.1, 0.8)),
         r"lights\[0\].position"),
        (lambda: phong(jnp.zeros(3), jnp.ones(3), jnp.ones(3), [], Material(jnp.ones(2), 0.8)), "material.ambient"),
        (lambda: phong(jnp.zeros(3), jnp.ones(3), jnp.ones(3), ["sun"], Material(0.1, 0.8)), r"lights\[0\]"),
    ],
)
def test_bad_input_names_the_argument(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()
