"""sample_texture against a float64 numpy reference: texel convention, filters, wrap modes, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxraster._texture import sample_texture


def _texel(index: int, size: int, wrap: str) -> int:
    """Texel of the infinite texture at integer `index`, written as the three OpenGL definitions."""
    if wrap == "repeat":
        return index % size
    if wrap == "clamp":
        return min(max(index, 0), size - 1)
    period, within = divmod(index, size)  # mirror: every odd period reversed
    return within if period % 2 == 0 else size - 1 - within


def _reference(texture: np.ndarray, uv: np.ndarray, filter: str, wrap: str) -> np.ndarray:
    """Texel (c, r) has its centre at u = (c + 0.5) / W, v = 1 - (r + 0.5) / H; a tent (bilinear) or box
    (nearest) filter of one texel, summed over the texels of the infinite, wrapped texture."""
    h, w = texture.shape[:2]
    out = np.zeros(uv.shape[:-1] + texture.shape[2:])
    for idx in np.ndindex(uv.shape[:-1]):
        x = uv[idx][0] * w - 0.5
        y = (1 - uv[idx][1]) * h - 0.5
        total = np.zeros(texture.shape[2:])
        for r in range(int(np.floor(y)) - 1, int(np.floor(y)) + 3):
            for c in range(int(np.floor(x)) - 1, int(np.floor(x)) + 3):
                if filter == "bilinear":
                    weight = max(0.0, 1 - abs(x - c)) * max(0.0, 1 - abs(y - r))
                else:  # the texel whose cell [c - 0.5, c + 0.5) holds the point
                    weight = float(c - 0.5 <= x < c + 0.5 and r - 0.5 <= y < r + 0.5)
                total += weight * texture[_texel(r, h, wrap), _texel(c, w, wrap)]
        out[idx] = total
    return out


SHAPES = [(1, 1, 1), (2, 3, 4), (5, 4, 3)]  # 1 x 1; non-square; channels 1, 4, 3


@pytest.mark.parametrize("wrap", ["repeat", "clamp", "mirror"])
@pytest.mark.parametrize("filter", ["nearest", "bilinear"])
@pytest.mark.parametrize("shape", SHAPES)
def test_texel_centres_return_texels(shape, filter, wrap, x64):
    h, w, _ = shape
    texture = np.random.default_rng(0).uniform(size=shape)
    c, r = np.meshgrid(np.arange(w), np.arange(h))
    uv = np.stack([(c + 0.5) / w, 1 - (r + 0.5) / h], -1)
    got = sample_texture(jnp.asarray(texture), jnp.asarray(uv), filter=filter, wrap=wrap)
    np.testing.assert_allclose(got, texture, rtol=0, atol=1e-14)


def test_v_points_up():
    """OpenGL's convention: v = 0 is the bottom row of the image, u = 0 its left column."""
    texture = jnp.arange(6.0).reshape(2, 3, 1)  # rows [0 1 2] (top) and [3 4 5] (bottom)
    corners = jnp.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9], [0.9, 0.9]])
    got = sample_texture(texture, corners, filter="nearest", wrap="clamp")[:, 0]
    np.testing.assert_array_equal(got, [3.0, 5.0, 0.0, 2.0])


@pytest.mark.parametrize("wrap", ["repeat", "clamp", "mirror"])
@pytest.mark.parametrize("filter", ["nearest", "bilinear"])
@pytest.mark.parametrize("shape", SHAPES)
def test_matches_reference_between_centres_and_across_wraps(shape, filter, wrap, x64):
    rng = np.random.default_rng(1)
    texture = rng.uniform(size=shape)
    h, w, _ = shape
    uv = rng.uniform(-2.3, 3.1, size=(60, 2))
    # And exactly on the wrap boundaries and texel edges (integer uv, half-texel offsets).
    edges = np.array([[0.0, 0.0], [1.0, 1.0], [-1.0, 2.0], [1 / w, 1 - 1 / h], [0.5 / w, 1.0], [1.0, 0.5 / h]])
    uv = np.concatenate([uv, edges])
    got = sample_texture(jnp.asarray(texture), jnp.asarray(uv), filter=filter, wrap=wrap)
    np.testing.assert_allclose(got, _reference(texture, uv, filter, wrap), rtol=0, atol=1e-12)


def test_any_leading_shape_and_float32():
    texture = jnp.asarray(np.random.default_rng(2).uniform(size=(4, 5, 3)), jnp.float32)
    uv = jnp.asarray(np.random.default_rng(3).uniform(size=(2, 3, 7, 2)), jnp.float32)
    got = sample_texture(texture, uv)
    assert got.shape == (2, 3, 7, 3) and got.dtype == jnp.float32
    np.testing.assert_allclose(got[1, 2], sample_texture(texture, uv[1, 2]), atol=1e-7)
    assert sample_texture(texture, uv[0, 0, 0]).shape == (3,)


@pytest.mark.parametrize("wrap", ["repeat", "clamp", "mirror"])
def test_texel_gradient_is_the_filter_weights(wrap, x64):
    texture = np.random.default_rng(4).uniform(size=(3, 4, 2))
    uv = np.array([[0.37, 0.81], [-0.2, 1.3], [0.99, 0.02]])
    probe = np.random.default_rng(5).uniform(size=(3, 2))  # a linear functional of the samples

    def loss(t):
        return jnp.sum(jnp.asarray(probe) * sample_texture(t, jnp.asarray(uv), wrap=wrap))

    grad = jax.grad(loss)(jnp.asarray(texture))
    # The reference's weights: the same functional applied to one-hot textures.
    want = np.zeros_like(texture)
    for idx in np.ndindex(texture.shape):
        onehot = np.zeros_like(texture)
        onehot[idx] = 1
        want[idx] = np.sum(probe * _reference(onehot, uv, "bilinear", wrap))
    np.testing.assert_allclose(grad, want, atol=1e-12)


def test_nearest_texel_gradient_is_one_hot_and_uv_gradient_zero(x64):
    texture = jnp.asarray(np.random.default_rng(6).uniform(size=(4, 4, 1)))
    uv = jnp.array([0.6, 0.3])
    g_tex, g_uv = jax.grad(lambda t, p: sample_texture(t, p, filter="nearest")[0], argnums=(0, 1))(texture, uv)
    assert np.sum(g_tex) == 1 and np.sum(g_tex != 0) == 1
    assert np.all(g_uv == 0)


@pytest.mark.parametrize("wrap", ["repeat", "clamp", "mirror"])
def test_uv_gradient_matches_finite_differences_between_centres(wrap, x64):
    texture = jnp.asarray(np.random.default_rng(7).uniform(size=(5, 6, 3)))
    rng = np.random.default_rng(8)
    for uv in rng.uniform(-0.5, 1.5, size=(10, 2)):
        jac = jax.jacfwd(lambda p: sample_texture(texture, p, wrap=wrap))(jnp.asarray(uv))
        eps = 1e-7
        for k in range(2):
            step = np.eye(2)[k] * eps
            fd = (sample_texture(texture, jnp.asarray(uv + step), wrap=wrap)
                  - sample_texture(texture, jnp.asarray(uv - step), wrap=wrap)) / (2 * eps)
            np.testing.assert_allclose(jac[:, k], fd, atol=1e-6)


def test_uv_gradient_does_not_vanish_at_texel_centres(x64):
    """At a texel centre the bilinear taps are floor and floor + 1: the gradient is the one-sided
    difference towards the next texel (right in u, down the rows in -v), never zero by construction."""
    rng = np.random.default_rng(9)
    h, w = 4, 8  # powers of two: (c + 0.5) / w * w - 0.5 is exactly c
    texture = rng.uniform(size=(h, w, 2))
    for r, c in [(0, 0), (1, 2), (3, 7), (2, 5)]:
        uv = jnp.array([(c + 0.5) / w, 1 - (r + 0.5) / h])
        jac = np.asarray(jax.jacfwd(lambda p: sample_texture(jnp.asarray(texture), p))(uv))
        right, below = texture[r, (c + 1) % w], texture[(r + 1) % h, c]
        np.testing.assert_allclose(jac[:, 0], w * (right - texture[r, c]), atol=1e-12)
        np.testing.assert_allclose(jac[:, 1], -h * (below - texture[r, c]), atol=1e-12)
        assert np.abs(jac).min() > 0


def test_gradients_finite_for_1x1_and_far_uv():
    texture = jnp.ones((1, 1, 3))
    uv = jnp.array([[1e6, -3e5], [0.5, 0.5]])
    g_tex, g_uv = jax.grad(lambda t, p: jnp.sum(sample_texture(t, p, wrap="mirror")), argnums=(0, 1))(texture, uv)
    assert np.isfinite(g_tex).all() and np.isfinite(g_uv).all()
    np.testing.assert_allclose(g_tex, np.full((1, 1, 3), 2.0))


@pytest.mark.parametrize(
    "texture,uv,kwargs,exc,match",
    [
        (np.ones((2, 2, 3)), np.zeros(2), {"filter": "linear"}, ValueError, "filter"),
        (np.ones((2, 2, 3)), np.zeros(2), {"wrap": "border"}, ValueError, "wrap"),
        (np.ones((2, 2)), np.zeros(2), {}, ValueError, "texture"),
        (np.ones((2, 2, 3), np.uint8), np.zeros(2), {}, TypeError, "texture"),
        (np.ones((2, 2, 3)), np.zeros(3), {}, ValueError, "uv"),
        (np.ones((2, 2, 3)), np.zeros(2, np.int32), {}, TypeError, "uv"),
    ],
)
def test_bad_input_names_the_argument(texture, uv, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        sample_texture(texture, uv, **kwargs)
