"""computed_once: the same values and derivatives as the function, whatever its key holds; any_true, count_true,
running_sum; closed-over faces are not folded at compile time."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxraster._xla import any_true, computed_once, count_true, running_sum


@pytest.mark.parametrize("key", [0.0, -3.0, 2.5, np.nan, np.inf])
def test_computed_once_is_the_function_for_any_key(key):
    fn = lambda x, y: (jnp.sin(x) * y, x + 1)
    x, y = jnp.linspace(-1, 1, 7), jnp.arange(7.0)
    run = jax.jit(lambda k, x, y: computed_once(fn, k, x, y))
    for got, want in zip(run(jnp.array([key]), x, y), fn(x, y)):
        np.testing.assert_array_equal(got, want)
    # Reverse and forward mode through it (the key is data, not a tangent).
    loss = lambda k, x: jnp.sum(computed_once(fn, k, x, y)[0] ** 2)
    g = jax.jit(jax.grad(loss, argnums=1))(jnp.array([key]), x)
    np.testing.assert_allclose(g, 2 * jnp.sin(x) * y**2 * jnp.cos(x), rtol=1e-6)
    _, t = jax.jvp(lambda x: computed_once(fn, jnp.array([key]), x, y)[0], (x,), (jnp.ones(7),))
    np.testing.assert_allclose(t, jnp.cos(x) * y, rtol=1e-6)


def test_computed_once_traces_the_function_once():
    """Tracing costs compile time: the `cond`'s zeros branch takes the shapes of the traced function."""
    calls = []

    def fn(x):
        calls.append(None)
        return {"a": jnp.sin(x), "b": (x > 0).astype(jnp.int32)}

    out = jax.jit(lambda x: computed_once(fn, x, x))(jnp.linspace(-1, 1, 5))
    assert len(calls) == 1
    np.testing.assert_array_equal(out["b"], [0, 0, 0, 1, 1])


def test_any_true_is_any():
    """On empty, all-false, one true at either end, and random masks of odd sizes (1 to 10^5 + 7)."""
    rng = np.random.default_rng(2)
    masks = [np.zeros(0, bool), np.zeros(100_007, bool), np.eye(1, 100_007, 0, bool)[0],
             np.eye(1, 100_007, 100_006, bool)[0], np.ones(3, bool)]
    masks += [rng.random(n) < p for n in (1, 33, 1025, 100_007) for p in (0, 1e-5, 0.5)]
    run = jax.jit(any_true)
    for mask in masks:
        assert bool(run(jnp.asarray(mask))) == bool(mask.any())
    assert bool(run(jnp.asarray(masks[3].reshape(-1, 1)))) == bool(jnp.any(masks[3]))  # any shape


def test_count_true_is_exact():
    """The float32 sum counts exactly below 2^24 entries (all true: the largest count), and the integer
    sum takes over from 2^24 entries."""
    rng = np.random.default_rng(3)
    masks = [np.zeros(0, bool), np.ones(2**24 - 1, bool), rng.random(100_007) < 0.3, np.ones(2**24 + 5, bool)]
    for mask in masks:
        got = jax.jit(count_true)(jnp.asarray(mask))
        assert got.dtype == jnp.int32 and int(got) == int(mask.sum())


@pytest.mark.parametrize("precision", [None, "bfloat16"])
def test_running_sum_is_cumsum(precision):
    """Bit for bit `np.cumsum` along the last axis: empty, square and non-square lengths up to the
    stream's largest block (2^15 jobs), 0/1 entries sparse and dense and all ones (the largest sums),
    entries up to a bound that splits the rows' totals into 12-bit halves (a 512^2 frame's most jobs
    per triangle, 2^13, and 2^24: rows of one), more than 256 rows (the totals' own running sum, of
    small sums and of sums past 2^24), sums up to 2^31 - 1, and a batch of two rows, also where the
    default matmul precision is bfloat16 (the products' precision is pinned)."""
    rng = np.random.default_rng(4)
    cases = [(np.zeros(0, np.int32), 1), (np.ones(1, np.int32), 1), (np.ones(17, np.int32), 1),
             (np.ones(2**15, np.int32), 1)]
    cases += [((rng.random(n) < p).astype(np.int32), 1) for n in (2, 4096, 22_500, 2**15) for p in (1e-3, 0.5, 0.999)]
    cases += [(rng.integers(0, bound + 1, n).astype(np.int32), bound)
              for n, bound in ((20_480, 2**13), (100, 2**24), (40_000, 1), (200_000, 2**13))]
    cases += [(np.full(2**15 - 1, 2**16, np.int32), 2**16),  # sums past 2^24, up to 2^31 - 2^16
              (np.r_[np.full(128, 2**24 - 1), 127].astype(np.int32), 2**24 - 1),  # the total 2^31 - 1
              (np.stack([(rng.random(5000) < 0.5), rng.integers(0, 2**13, 5000)]).astype(np.int32), 2**13)]
    with jax.default_matmul_precision(precision):
        for x, bound in cases:
            got = jax.jit(running_sum, static_argnums=1)(jnp.asarray(x), bound)
            assert got.dtype == jnp.int32 and got.shape == x.shape
            np.testing.assert_array_equal(got, np.cumsum(x, axis=-1, dtype=np.int64))


def test_closed_over_faces_are_not_folded_at_compile_time():
    """Faces (and positions) closed over by a jitted function are compile-time constants: XLA would
    evaluate their checks, columns and gathers while compiling (about 0.5 s at 80k faces). The only
    constant of `F` or more rows in the forward and gradient programs is the faces array itself, and
    the positions' finite check is left to run time in the gradient, where they are a constant."""
    import re

    import trimesh

    import jaxraster as jr

    mesh = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces, 642 vertices
    faces = jnp.asarray(mesh.faces, jnp.int32)
    pos = jnp.asarray(np.c_[0.5 * mesh.vertices, np.ones(len(mesh.vertices))], jnp.float32)
    colors = jnp.asarray(np.random.default_rng(0).uniform(size=(len(pos), 3)), jnp.float32)
    image = lambda p, c: jr.interpolate(c, jr.rasterize(p, faces, resolution=(32, 32)), faces)
    for fn, args in [(image, (pos, colors)), (jax.grad(lambda c: jnp.sum(image(pos, c) ** 2)), (colors,))]:
        text = jax.jit(fn).lower(*args).compile().as_text()
        shapes = re.findall(r"= \w+\[([\d,]*)\]\S* constant\(", text)
        large = [s for s in shapes if s and int(s.split(",")[0]) >= faces.shape[0]]
        assert large == ["1280,3"], large
    assert "is-finite(" in text
