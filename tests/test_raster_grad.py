"""Gradients of barycentrics, depth and interpolated attributes: finite differences and hostile input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxraster as jr
from jaxraster._clip import clip_mask

RES = (20, 24)


def _scene(dtype):
    """Three overlapping tilted triangles with perspective (w varies), all inside the viewport."""
    pos = np.array(
        [
            [-0.8, -0.7, 0.2, 1.0], [0.9, -0.5, 0.4, 1.3], [0.1, 0.9, -0.1, 0.9],
            [-0.9, 0.6, 0.5, 1.1], [0.7, 0.8, -0.3, 1.0], [0.0, -0.9, 0.0, 1.6],
            [-0.3, -0.3, -0.6, 0.8], [0.5, -0.1, -0.5, 1.0], [-0.1, 0.4, -0.4, 1.2],
        ]
    )
    faces = np.arange(9).reshape(3, 3)
    colors = np.random.default_rng(0).uniform(size=(9, 3))
    return jnp.asarray(pos, dtype), jnp.asarray(faces), jnp.asarray(colors, dtype)


def _outputs(pos, faces, colors):
    frags = jr.rasterize(pos, faces, resolution=RES)
    image = jr.interpolate(colors, frags, faces)
    affine = jr.interpolate(colors, frags, faces, perspective=False)
    return frags.triangle_id, jnp.concatenate(
        [frags.bary.ravel(), frags.depth.ravel(), image.ravel(), affine.ravel()]
    )


def test_jvp_matches_central_differences(x64):
    """JVP of barycentrics, depth and interpolated colours w.r.t. positions and colours equals
    central differences in float64, for perturbations that change no pixel's triangle."""
    pos, faces, colors = _scene(jnp.float64)
    key1, key2 = jax.random.split(jax.random.key(0))
    dpos = jax.random.normal(key1, pos.shape, jnp.float64)
    dcol = jax.random.normal(key2, colors.shape, jnp.float64)
    f = lambda p, c: _outputs(p, faces, c)[1]
    _, tangent = jax.jvp(f, (pos, colors), (dpos, dcol))
    eps = 1e-6
    ids0 = _outputs(pos, faces, colors)[0]
    for sign in (1, -1):
        np.testing.assert_array_equal(_outputs(pos + sign * eps * dpos, faces, colors)[0], ids0)
    fd = (f(pos + eps * dpos, colors + eps * dcol) - f(pos - eps * dpos, colors - eps * dcol)) / (2 * eps)
    scale = np.abs(np.asarray(tangent)).max()
    assert scale > 1e-2
    np.testing.assert_allclose(tangent, fd, rtol=0, atol=1e-6 * scale)


def test_vjp_matches_jvp(x64):
    """<v, J t> from reverse mode equals the forward-mode value: jacrev and jacfwd agree."""
    pos, faces, colors = _scene(jnp.float64)
    f = lambda p: _outputs(p, faces, colors)[1]
    t = jax.random.normal(jax.random.key(1), pos.shape, jnp.float64)
    v = jax.random.normal(jax.random.key(2), f(pos).shape, jnp.float64)
    _, jt = jax.jvp(f, (pos,), (t,))
    _, pullback = jax.vjp(f, pos)
    np.testing.assert_allclose(jnp.vdot(v, jt), jnp.vdot(pullback(v)[0], t), rtol=1e-10)


def _clipped_scene():
    """A triangle across the near plane (its first vertex behind the camera), one across the guard
    band (its second vertex at x / w = 3e4), and one inside, in front of both in places."""
    pos = np.array(
        [
            [-0.6, -0.5, -1.4, 0.5], [0.7, -0.4, 0.3, 1.2], [0.1, 0.8, 0.1, 1.0],
            [-0.8, 0.3, 0.4, 1.1], [3.3e4, 0.1, 0.2, 1.1], [-0.5, -0.9, 0.5, 1.3],
            [-0.2, -0.6, -0.2, 0.9], [0.6, 0.2, -0.1, 1.0], [-0.4, 0.5, 0.0, 1.1],
        ]
    )
    return jnp.asarray(pos), jnp.arange(9).reshape(3, 3)


@pytest.mark.parametrize("sigma", [None, 0.5])
def test_clipped_triangles_jvp_matches_central_differences(x64, sigma):
    """Through clipping at the near plane and the guard band: the JVP of barycentrics (perspective and
    screen-affine) and depth w.r.t. positions, and of soft coverage's logits and clamped fragments,
    equals central differences in float64 (clip vertices slide along their planes)."""
    pos, faces = _clipped_scene()
    assert np.asarray(clip_mask(pos[faces], RES)).tolist() == [True, True, False]

    def outputs(p):
        layers = jr.rasterize_layers(p, faces, resolution=RES, layers=2, sigma=sigma)
        f = layers.fragments
        values = [f.bary, f.bary_screen, f.depth] + ([] if sigma is None else [layers.logit])
        return f.triangle_id, jnp.concatenate([v.ravel() for v in values])

    ids = np.asarray(outputs(pos)[0])
    for t in range(3):
        assert (ids[0] == t).sum() > 10  # every triangle shows in layer 0
    dpos = jax.random.normal(jax.random.key(4), pos.shape, jnp.float64)
    dpos = dpos.at[4, 0].multiply(3e4)  # the guard band vertex moves in proportion
    _, tangent = jax.jvp(lambda p: outputs(p)[1], (pos,), (dpos,))
    eps = 1e-6
    for sign in (1, -1):
        np.testing.assert_array_equal(outputs(pos + sign * eps * dpos)[0], ids)
    fd = (outputs(pos + eps * dpos)[1] - outputs(pos - eps * dpos)[1]) / (2 * eps)
    scale = np.abs(np.asarray(tangent)).max()
    assert scale > 1e-2
    np.testing.assert_allclose(tangent, fd, rtol=0, atol=1e-6 * scale)


def test_float32_gradient_agrees_with_float64(x64):
    pos, faces, colors = _scene(jnp.float64)

    def loss(p):
        frags = jr.rasterize(p, faces, resolution=RES)
        return jnp.sum(jr.interpolate(colors.astype(p.dtype), frags, faces) ** 2) + jnp.sum(frags.depth)

    g64 = jax.grad(loss)(pos)
    g32 = jax.grad(loss)(pos.astype(jnp.float32))
    assert g32.dtype == jnp.float32
    np.testing.assert_allclose(g32, g64, rtol=0, atol=2e-4 * np.abs(g64).max())


def _hostile_scenes():
    tri = lambda *v: np.array(v, np.float64)
    return {
        "zero_area": tri([0.1, 0.1, 0, 1], [0.1, 0.1, 0, 1], [0.1, 0.1, 0, 1]),
        "collinear": tri([-0.5, -0.5, 0, 1], [0.0, 0.0, 0, 1], [0.5, 0.5, 0, 1]),
        "two_coincident_screen": tri([0.2, 0.2, 0, 1], [0.4, 0.4, 0.5, 2], [-0.5, 0.6, 0, 1]),
        "w_zero": tri([-0.5, -0.5, 0.5, 0.0], [0.5, -0.5, 0.0, 1.0], [0.0, 0.5, 0.0, 1.0]),
        "w_zero_apex": tri([0.0, 0.0, 0.5, 0.0], [0.5, -0.5, 0.0, 1.0], [0.0, 0.5, 0.0, 1.0]),
        "w_tiny_positive": tri([-0.5, -0.5, 0.0, 1e-7], [0.5, -0.5, 0.0, 1.0], [0.0, 0.5, 0.0, 1.0]),
        "w_tiny_negative": tri([-0.5, -0.5, 0.0, -1e-7], [0.5, -0.5, 0.0, 1.0], [0.0, 0.5, 0.0, 1.0]),
        "all_behind": tri([-0.5, -0.5, 0.5, -1.0], [0.5, -0.5, 0.5, -1.0], [0.0, 0.5, 0.5, -1.0]),
        "crossing_near": tri([-0.5, -0.5, -2.0, 0.5], [0.5, -0.5, 0.0, 1.0], [0.0, 0.5, 0.0, 1.0]),
        "huge_coordinates": tri([-1e6, -1e6, 0.0, 1.0], [1e6, -1e6, 0.0, 1.0], [0.0, 1e6, 0.1, 1.0]),
        "background_only": tri([5.0, 5.0, 0.0, 1.0], [6.0, 5.0, 0.0, 1.0], [5.0, 6.0, 0.0, 1.0]),
        "sliver": tri([-0.9, -0.9, 0.0, 1.0], [0.9, 0.9, 0.0, 1.0], [0.9, 0.9 + 1e-6, 0.0, 1.0]),
    }


@pytest.mark.parametrize("name", sorted(_hostile_scenes()))
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_hostile_scene_finite_values_and_gradients(name, dtype):
    """Forward values and gradients w.r.t. positions and attributes stay finite, under debug_nans."""
    with jax.enable_x64(dtype == "float64"), jax.debug_nans(True):
        scene = _hostile_scenes()[name]
        # A well-behaved triangle behind the hostile one, so both visible and background pixels exist.
        pos = jnp.asarray(np.concatenate([scene, [[-1, -1, 0.9, 1], [3, -1, 0.9, 1], [-1, 3, 0.9, 1]]]), dtype)
        faces = jnp.array([[0, 1, 2], [3, 4, 5]])
        colors = jnp.asarray(np.random.default_rng(0).uniform(size=(6, 2)), dtype)

        def loss(p, c):
            frags = jr.rasterize(p, faces, resolution=RES)
            img = jr.interpolate(c, frags, faces) + jr.interpolate(c, frags, faces, perspective=False)
            return jnp.sum(img**2) + jnp.sum(frags.depth) + jnp.sum(frags.bary)

        value, grads = jax.value_and_grad(loss, argnums=(0, 1))(pos, colors)
        assert np.isfinite(value)
        assert all(np.isfinite(np.asarray(g)).all() for g in grads)
        frags = jr.rasterize(pos, faces, resolution=RES)
        for leaf in (frags.bary, frags.bary_screen, frags.depth):
            assert np.isfinite(np.asarray(leaf)).all()
        assert ((np.asarray(frags.depth) >= 0) & (np.asarray(frags.depth) <= 1)).all()
