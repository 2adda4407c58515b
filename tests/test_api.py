"""Bad input raises clear errors naming the argument; API conventions; jit, vmap and tracing."""

import inspect

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxraster as jr

TRI = np.array([[-0.5, -0.5, 0, 1], [0.5, -0.5, 0, 1], [0, 0.5, 0, 1]], np.float32)
FACES = np.array([[0, 1, 2]], np.int32)


@pytest.mark.parametrize(
    "pos,faces,res,exc,match",
    [
        (TRI[None], FACES, (8, 8), ValueError, "pos_clip"),
        (TRI[:, :3], FACES, (8, 8), ValueError, "pos_clip"),
        (TRI.astype(np.int32), FACES, (8, 8), TypeError, "pos_clip"),
        (TRI, FACES.astype(np.float32), (8, 8), TypeError, "faces"),
        (TRI, FACES[:, :2], (8, 8), ValueError, "faces"),
        (TRI, FACES[0], (8, 8), ValueError, "faces"),
        (TRI, FACES, (8,), ValueError, "resolution"),
        (TRI, FACES, (8, 0), ValueError, "resolution"),
        (TRI, FACES, (8.0, 8), ValueError, "resolution"),
        (TRI, FACES, (True, 8), ValueError, "resolution"),
        (TRI, FACES, 8, ValueError, "resolution"),
        (TRI, FACES, (8, 100000), ValueError, "resolution"),
    ],
)
def test_bad_input_raises_at_trace_time(pos, faces, res, exc, match):
    with pytest.raises(exc, match=match):
        jr.rasterize(pos, faces, resolution=res)


@pytest.mark.parametrize("faces", [np.array([[0, 1, 3]]), np.array([[0, -1, 2]])])
def test_out_of_range_faces_raise(faces):
    with pytest.raises(Exception, match="faces has vertex indices outside"):
        jr.rasterize(TRI, faces, resolution=(8, 8)).triangle_id.block_until_ready()


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite_positions_raise_under_jit(bad):
    pos = TRI.copy()
    pos[1, 0] = bad
    f = jax.jit(lambda p: jr.rasterize(p, FACES, resolution=(8, 8)).depth)
    with pytest.raises(Exception, match="pos_clip contains NaN or inf"):
        f(pos).block_until_ready()


def test_nan_positions_and_bad_faces_together_name_the_positions():
    """One check for both (one host callback): NaN positions are named first, the faces otherwise."""
    pos = TRI.copy()
    pos[0, 1] = np.nan
    f = jax.jit(lambda p, faces: jr.rasterize(p, faces, resolution=(8, 8)).depth)
    with pytest.raises(Exception, match="pos_clip contains NaN or inf"):
        f(pos, np.array([[0, 1, 7]])).block_until_ready()
    with pytest.raises(Exception, match="faces has vertex indices outside"):
        f(TRI, np.array([[0, 1, 7]])).block_until_ready()
    assert np.isfinite(np.asarray(f(TRI, FACES))).all()


def test_no_faces_is_background():
    frags = jr.rasterize(TRI, np.zeros((0, 3), np.int32), resolution=(5, 7))
    assert (np.asarray(frags.triangle_id) == -1).all() and (np.asarray(frags.depth) == 1).all()


def test_public_functions_take_keyword_only_options():
    """Options after the data arguments are keyword only (dm_pix's API rule)."""
    for name in ["rasterize", "interpolate"]:
        params = inspect.signature(getattr(jr, name)).parameters.values()
        defaults = [p for p in params if p.default is not inspect.Parameter.empty]
        assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in defaults), name


def _scene(key, n=30):
    k1, k2 = jax.random.split(key)
    xy = jax.random.uniform(k1, (n, 2), minval=-1.2, maxval=1.2)
    z = jax.random.uniform(k2, (n, 1), minval=-0.9, maxval=0.9)
    pos = jnp.concatenate([xy, z, jnp.ones((n, 1))], 1)
    faces = jnp.arange(n - n % 3, dtype=jnp.int32).reshape(-1, 3)
    return pos, faces


def test_repeated_calls_trace_once():
    faces = _scene(jax.random.key(0))[1]

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def render(pos):
        frags = jr.rasterize(pos, faces, resolution=(16, 16))
        return jr.interpolate(pos[:, 2:3], frags, faces)

    for i in range(4):
        render(_scene(jax.random.key(i))[0]).block_until_ready()


def test_vmap_equals_loop():
    keys = jax.random.split(jax.random.key(1), 4)
    pos = jnp.stack([_scene(k)[0] for k in keys])
    faces = _scene(keys[0])[1]
    batched = jax.vmap(lambda p: jr.rasterize(p, faces, resolution=(20, 24)))(pos)
    for i in range(4):
        one = jr.rasterize(pos[i], faces, resolution=(20, 24))
        np.testing.assert_array_equal(batched.triangle_id[i], one.triangle_id)
        np.testing.assert_array_equal(batched.depth[i], one.depth)
        # To rounding, as jit against eager: under vmap the barycentrics' stages fuse differently (XLA
        # contracts other products into FMAs), and Cramer's rule magnifies an ulp.
        np.testing.assert_allclose(batched.bary[i], one.bary, atol=1e-6)


def test_jit_equals_eager():
    pos, faces = _scene(jax.random.key(2))
    jitted = jr.rasterize(pos, faces, resolution=(12, 10))
    with jax.disable_jit():
        eager = jr.rasterize(pos, faces, resolution=(12, 10))
    np.testing.assert_array_equal(jitted.triangle_id, eager.triangle_id)
    np.testing.assert_allclose(jitted.depth, eager.depth, atol=1e-7)
    np.testing.assert_allclose(jitted.bary, eager.bary, atol=1e-6)


def test_float64_ids_match_float32_and_keep_dtype(x64):
    pos, faces = _scene(jax.random.key(3))
    f64 = jr.rasterize(pos.astype(jnp.float64), faces, resolution=(20, 24))
    f32 = jr.rasterize(pos.astype(jnp.float32), faces, resolution=(20, 24))
    assert f64.bary.dtype == jnp.float64 and f64.depth.dtype == jnp.float64
    assert f32.bary.dtype == jnp.float32
    assert (np.asarray(f64.triangle_id) == np.asarray(f32.triangle_id)).mean() > 0.99
