"""Soft z-test and soft coverage: layers against a per-triangle oracle, limits, gradients, a fit."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import jaxraster as jr

RES = (20, 24)
COUNT = 6  # triangles of the test scenes: one shape, so the jitted functions below compile once
LAYERS = 6


def _stack(dtype=jnp.float32, seed=0, count=COUNT):
    """`count` large random triangles overlapping in the middle of the screen, perspective (w varies)."""
    pos, faces = _stack_np(seed, count)
    return jnp.asarray(pos, dtype), jnp.asarray(faces)


def _stack_np(seed=0, count=COUNT):
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-0.3, 0.3, size=(count, 1, 2))
    angle = rng.uniform(0, 2 * np.pi, size=(count, 1)) + np.array([0, 2, 4]) * np.pi / 3 + rng.uniform(-0.4, 0.4, (count, 3))
    radius = rng.uniform(0.5, 0.9, size=(count, 3, 1))
    xy = centre + radius * np.stack([np.cos(angle), np.sin(angle)], -1)
    z = rng.uniform(-0.8, 0.8, size=(count, 3, 1))
    w = rng.uniform(0.8, 1.5, size=(count, 3, 1))
    pos = np.concatenate([xy * w, z * w, w], axis=-1).reshape(-1, 4)
    return pos, np.arange(3 * count, dtype=np.int32).reshape(count, 3)


def _layer_oracle(pos, faces, depth_layers):
    """Per pixel, every covering triangle sorted by (depth, id), each triangle rasterized on its own."""
    single = [jr.rasterize(pos, faces[i : i + 1], resolution=RES) for i in range(faces.shape[0])]
    ids = np.full((depth_layers,) + RES, -1)
    depth = np.ones((depth_layers,) + RES, np.asarray(pos).dtype)
    for r in range(RES[0]):
        for c in range(RES[1]):
            hits = sorted((float(f.depth[r, c]), i) for i, f in enumerate(single) if f.triangle_id[r, c] == 0)
            for k, (z, i) in enumerate(hits[:depth_layers]):
                ids[k, r, c], depth[k, r, c] = i, z
    return ids, depth


@pytest.mark.parametrize("seed", [0, 1])
def test_layers_are_the_sorted_fragments(seed):
    """Layer k holds the (k+1)-th nearest covering triangle, depth bit for bit, as each triangle alone
    rasterizes it; layer 0 is `rasterize`; layers past the depth complexity are empty."""
    pos, faces = _stack(seed=seed)
    layers = jr.rasterize_layers(pos, faces, resolution=RES, layers=LAYERS + 2)
    ids, depth = _layer_oracle(pos, faces, LAYERS + 2)
    assert (ids[2] >= 0).sum() > 20  # real depth complexity
    np.testing.assert_array_equal(layers.fragments.triangle_id, ids)
    np.testing.assert_array_equal(layers.fragments.depth, depth)
    hard = jr.rasterize(pos, faces, resolution=RES)
    np.testing.assert_array_equal(layers.fragments.triangle_id[0], hard.triangle_id)
    np.testing.assert_array_equal(layers.fragments.depth[0], hard.depth)
    np.testing.assert_allclose(layers.fragments.bary[0], hard.bary, atol=1e-6)


def _colors(dtype, count=COUNT):
    return jnp.asarray(np.random.default_rng(5).uniform(size=(3 * count, 3)), dtype)


@functools.partial(jax.jit, static_argnames="layers")
def _blend(pos, faces, colors, gamma, sigma=None, layers=LAYERS):
    """Soft render of interpolated vertex colours over a grey-blue background."""
    soft = jr.rasterize_layers(pos, faces, resolution=RES, layers=layers, sigma=sigma)
    shaded = jax.vmap(lambda f: jr.interpolate(colors, f, faces))(soft.fragments)
    return jr.blend_layers(shaded, soft, gamma=gamma, background=jnp.array([0.2, 0.3, 0.4], colors.dtype))


@jax.jit
def _hard(pos, faces, colors):
    frags = jr.rasterize(pos, faces, resolution=RES)
    image = jr.interpolate(colors, frags, faces)
    return jnp.where((frags.triangle_id >= 0)[..., None], image, jnp.array([0.2, 0.3, 0.4], colors.dtype))


@jax.jit
def _loss_and_grads(pos, colors, gamma, sigma):
    """A soft image loss plus the silhouette, and its gradients in every input."""

    def loss(p, c, g, s):
        faces = jnp.arange(p.shape[0], dtype=jnp.int32).reshape(-1, 3)
        image = _blend(p, faces, c, g, s)
        return jnp.sum(image**2) + jnp.sum(jr.rasterize_layers(p, faces, resolution=RES, layers=LAYERS, sigma=s).alpha())

    return jax.value_and_grad(loss, argnums=(0, 1, 2) if sigma is None else (0, 1, 2, 3))(pos, colors, gamma, sigma)


def test_limits_of_the_soft_z_test():
    """gamma -> 0 converges to the hard render; layers beyond the depth complexity change nothing."""
    pos, faces = _stack()
    colors = _colors(jnp.float32)
    hard = _hard(pos, faces, colors)
    errors = [float(jnp.abs(_blend(pos, faces, colors, g) - hard).max()) for g in (1e-1, 1e-2, 1e-3, 1e-8)]
    assert errors[0] > 0.05 and all(a > b for a, b in zip(errors, errors[1:-1]))
    assert errors[-1] < 1e-6
    many = _blend(pos, faces, colors, 0.05, layers=COUNT + 3)
    np.testing.assert_array_equal(many, _blend(pos, faces, colors, 0.05))  # depth complexity <= COUNT


def test_one_layer_is_the_hard_render_exactly():
    """K = 1 with hard coverage: through `render`, bit for bit, for any gamma."""
    pos, faces = _stack()
    colors = _colors(jnp.float32)
    attributes = {"position": pos, "color": colors}
    vertex = lambda a, u: (a["position"], {"color": a["color"]})
    fragment = lambda v, u: v["color"]
    kwargs = dict(resolution=RES, background=jnp.array([0.2, 0.3, 0.4]))
    hard = jr.render(vertex, fragment, attributes, faces, None, **kwargs)
    for gamma in (1e-6, 0.3):
        soft = jr.render(vertex, fragment, attributes, faces, None, soft=jr.SoftRaster(1, gamma), **kwargs)
        np.testing.assert_array_equal(soft, hard)


def test_tiny_gamma_stays_finite():
    """gamma = 1e-8 in float32: no overflow in value or gradient, even for exactly coincident depths."""
    pos, _ = _stack()
    pos = pos.at[3:6].set(pos[0:3] + jnp.array([[0.05, 0.0, 0.0, 0.0]]))  # triangle 1 nearly on triangle 0
    pos = pos.at[3:6, 2].set(pos[0:3, 2])
    with jax.debug_nans(True):
        for sigma in (1e-8, 1.0):
            value, grads = _loss_and_grads(pos, _colors(jnp.float32), jnp.float32(1e-8), jnp.float32(sigma))
            assert np.isfinite(value) and all(np.isfinite(g).all() for g in grads)


def test_soft_coverage_converges_to_hard_coverage():
    """sigma -> 0: soft silhouette and image converge to the hard ones."""
    pos, faces = _stack()
    colors = _colors(jnp.float32)
    hard = jr.rasterize_layers(pos, faces, resolution=RES, layers=1)
    errors = []
    for sigma in (1.0, 0.1, 1e-3, 1e-6):
        soft = jr.rasterize_layers(pos, faces, resolution=RES, layers=LAYERS, sigma=sigma)
        errors.append(float(jnp.abs(soft.alpha() - hard.alpha()).mean()))
    assert errors[0] > 0.01 and all(a > b for a, b in zip(errors, errors[1:-1])) and errors[-1] < 1e-3
    image = _blend(pos, faces, colors, 1e-6, 1e-6)
    assert float(jnp.abs(image - _hard(pos, faces, colors)).mean()) < 1e-3


def test_soft_coverage_matches_float64_distances(x64):
    """D of every soft fragment is sigmoid(+-d^2 / sigma) of the distance to its triangle's nearest
    edge (numpy, float64); inside fragments include every hard fragment."""
    pos, faces = _stack(jnp.float64, count=4)
    sigma = 2.0
    soft = jr.rasterize_layers(pos, faces, resolution=RES, layers=12, sigma=sigma)
    ids = np.asarray(soft.fragments.triangle_id)
    p = np.asarray(pos)
    win = np.stack([(p[:, 0] / p[:, 3] + 1) * RES[1] / 2, (1 - p[:, 1] / p[:, 3]) * RES[0] / 2], -1)[np.asarray(faces)]
    hard = _layer_oracle(pos, faces, 12)[0]
    coverage = np.asarray(soft.coverage())
    checked = 0
    for k, r, c in zip(*np.nonzero(ids >= 0)):
        tri = win[ids[k, r, c]]
        point = np.array([c + 0.5, r + 0.5])
        d2 = min(_segment_distance2(point, tri[i], tri[(i + 1) % 3]) for i in range(3))
        inside = ids[k, r, c] in hard[:, r, c]
        expected = 1 / (1 + np.exp(-(d2 if inside else -d2) / sigma))
        np.testing.assert_allclose(coverage[k, r, c], expected, rtol=1e-9, atol=1e-12)
        checked += 1
    assert checked > 500
    for r in range(RES[0]):  # no hard fragment is missing from the soft layers
        for c in range(RES[1]):
            assert set(hard[:, r, c][hard[:, r, c] >= 0]) <= set(ids[:, r, c])


def _segment_distance2(p, a, b):
    t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
    return float(np.sum((p - a - t * (b - a)) ** 2))


def test_position_gradients_match_central_differences(x64):
    """Reverse mode through the blended image w.r.t. vertex positions (depths, barycentrics and soft
    coverage): `<v, J t>` equals float64 central differences where the perturbation changes no layer."""
    pos, faces = _stack(jnp.float64)
    colors = _colors(jnp.float64)
    sigma = 1.5
    f = lambda p: _blend(p, faces, colors, 0.05, jnp.float64(sigma))
    ids = lambda p: jr.rasterize_layers(p, faces, resolution=RES, layers=LAYERS, sigma=sigma).fragments.triangle_id
    direction = jax.random.normal(jax.random.key(3), pos.shape, jnp.float64)
    eps = 1e-6
    for sign in (1, -1):
        np.testing.assert_array_equal(ids(pos + sign * eps * direction), ids(pos))
    fd = (f(pos + eps * direction) - f(pos - eps * direction)) / (2 * eps)
    image, vjp = jax.vjp(f, pos)
    for key in range(3):
        v = jax.random.normal(jax.random.key(4 + key), image.shape, jnp.float64)
        expected = float(jnp.vdot(v, fd))
        assert abs(expected) > 1e-2
        np.testing.assert_allclose(float(jnp.vdot(vjp(v)[0], direction)), expected, rtol=1e-6)


def test_occlusion_gradient_reaches_the_hidden_triangle():
    """With the soft z-test the depth of the hidden triangle gets a gradient; with the hard one not."""
    pos, faces = _stack()
    ndc = pos[0:3, :2] / pos[0:3, 3:]  # the last triangle: a shrunk copy of the first, behind everything
    shrunk = jnp.mean(ndc, axis=0, keepdims=True) + 0.5 * (ndc - jnp.mean(ndc, axis=0, keepdims=True))
    pos = pos.at[-3:].set(jnp.concatenate([shrunk, jnp.full((3, 1), 0.99), jnp.ones((3, 1))], axis=1))
    colors = _colors(jnp.float32)
    hard = jr.rasterize(pos, faces, resolution=RES)
    layers = jr.rasterize_layers(pos, faces, resolution=RES, layers=LAYERS)
    hidden = set(np.unique(layers.fragments.triangle_id[1:])) - set(np.unique(hard.triangle_id))
    assert hidden  # triangles seen only behind others
    hard_grad = jax.grad(lambda p: jnp.sum(_hard(p, faces, colors)))(pos)
    soft_grad = _loss_and_grads(pos, colors, jnp.float32(0.05), jnp.float32(1e-6))[1][0]
    for tri in hidden:  # no hard gradient reaches their depth, a soft one does
        assert float(jnp.abs(hard_grad[3 * tri : 3 * tri + 3, 2]).max()) == 0
        assert float(jnp.abs(soft_grad[3 * tri : 3 * tri + 3, 2]).max()) > 0


def _polygon(params):
    """A hexagon (fan of 4 triangles) translated by params[:2] and scaled by exp(params[2]), clip space."""
    angle = jnp.arange(6) * (2 * jnp.pi / 6) + 0.3
    xy = jnp.stack([jnp.cos(angle), 0.8 * jnp.sin(angle)], -1) * jnp.exp(params[2]) + params[None, :2]
    return jnp.concatenate([xy, jnp.zeros((6, 1)), jnp.ones((6, 1))], -1), jnp.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])


def test_silhouette_fit_recovers_translation_and_scale():
    """Levenberg-Marquardt on soft-silhouette residuals recovers the shape's translation and scale."""

    def silhouette(params):
        pos, faces = _polygon(params)
        return jr.rasterize_layers(pos, faces, resolution=(32, 32), layers=4, sigma=2.0).alpha()

    truth = jnp.array([0.12, -0.08, jnp.log(0.55)])
    target = silhouette(truth)
    residual = lambda params, _: (silhouette(params) - target).ravel()
    solution = optx.least_squares(residual, optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8), jnp.array([0.0, 0.0, jnp.log(0.4)]),
                                  max_steps=100)
    np.testing.assert_allclose(solution.value, truth, atol=2e-3)


def _hostile_scenes(dtype):
    """(name, pos_clip of COUNT triangles): the test stack with its last triangle replaced by a
    degenerate one, w = 0, w near 0, near-plane crossing, huge, off screen."""
    good = _stack_np()[0][:-3]
    scenes = {
        "zero_area": [[-0.5, -0.5, 0, 1], [0.5, 0.5, 0, 1], [0.0, 0.0, 0, 1]],
        "two_coincident": [[0.2, 0.1, 0, 1], [0.2, 0.1, 0, 1], [-0.4, 0.6, 0, 1]],
        "three_coincident": [[0.2, 0.1, 0, 1]] * 3,
        "w_zero": [[-0.5, -0.5, 0, 0], [0.5, -0.5, 0, 1], [0.0, 0.5, 0, 1]],
        "w_tiny_pos": [[-0.5, -0.5, 0, 1e-7], [0.5, -0.5, 0, 1], [0.0, 0.5, 0, 1]],
        "w_tiny_neg": [[-0.5, -0.5, 0, -1e-7], [0.5, -0.5, 0, 1], [0.0, 0.5, 0, 1]],
        "crossing_near": [[-0.5, -0.5, -2.0, 0.5], [0.5, -0.5, 0.5, 1], [0.0, 0.5, 0.5, 1]],
        "huge": [[-1e6, -1e6, 0, 1], [1e6, -1e6, 0, 1], [0.0, 1e6, 0, 1]],
        "off_screen": [[5, 5, 0, 1], [6, 5, 0, 1], [5, 6, 0, 1]],
    }
    for name, tri in scenes.items():
        yield name, jnp.asarray(np.concatenate([good, np.array(tri, float)]), dtype)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_hostile_scenes_have_finite_soft_gradients(dtype):
    """Values and gradients (positions, colours, gamma, sigma) finite under `jax_debug_nans`, with
    hard and with soft coverage."""
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        with jax.debug_nans(True):
            for name, pos in _hostile_scenes(dt):
                hard = [(1e-8, None)] if dtype == "float32" else []
                for gamma, sigma in hard + [(1e-8, 1e-8), (0.1, 1.0), (10.0, 1e3)]:
                    sigma = None if sigma is None else jnp.asarray(sigma, dt)
                    value, grads = _loss_and_grads(pos, _colors(dt), jnp.asarray(gamma, dt), sigma)
                    assert np.isfinite(value), name
                    assert all(np.isfinite(g).all() for g in grads), name


def test_bad_options_raise():
    pos, faces = _stack()
    with pytest.raises(ValueError, match="layers"):
        jr.rasterize_layers(pos, faces, resolution=RES, layers=0)
    with pytest.raises(ValueError, match="sigma"):
        jr.rasterize_layers(pos, faces, resolution=RES, layers=2, sigma=jnp.ones(2))
    with pytest.raises(Exception, match="sigma must be positive"):
        jr.rasterize_layers(pos, faces, resolution=RES, layers=2, sigma=-1.0)
    layers = jr.rasterize_layers(pos, faces, resolution=RES, layers=2)
    with pytest.raises(ValueError, match="colors"):
        jr.blend_layers(jnp.zeros((3,) + RES + (3,)), layers, gamma=0.1)


def test_new_gamma_and_sigma_do_not_retrace():
    pos, faces = _stack()
    colors = _colors(jnp.float32)
    traces = []

    @jax.jit
    def image(gamma, sigma):
        traces.append(1)
        return _blend(pos, faces, colors, gamma, sigma)

    for gamma, sigma in [(0.1, 1.0), (0.01, 0.5), (1e-4, 3.0)]:
        image(jnp.float32(gamma), jnp.float32(sigma))
    assert len(traces) == 1
