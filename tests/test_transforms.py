"""Transforms against matrices written out by hand and against identities."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxraster as jr


def test_translate_scale_by_hand():
    np.testing.assert_array_equal(
        jr.translate(jnp.array([1.0, 2.0, 3.0])),
        [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]],
    )
    np.testing.assert_array_equal(jr.scale(jnp.array([2.0, 3.0, 4.0])), np.diag([2, 3, 4, 1]))


def test_rotate_by_hand():
    c, s = np.cos(0.3), np.sin(0.3)
    np.testing.assert_allclose(jr.rotate(0.3, jnp.array([0.0, 0.0, 2.0])),
                               [[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(jr.rotate(0.3, jnp.array([1.0, 0.0, 0.0])),
                               [[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(jr.rotate(0.3, jnp.array([0.0, 1.0, 0.0])),
                               [[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(jr.rotate(0.7, jnp.zeros(3)), np.eye(4), atol=1e-7)


def test_perspective_by_hand_and_depth_range():
    f = 1 / np.tan(0.4)
    n, fa = 0.5, 20.0
    m = np.asarray(jr.perspective(0.8, 1.5, n, fa))
    want = [[f / 1.5, 0, 0, 0], [0, f, 0, 0], [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)], [0, 0, -1, 0]]
    np.testing.assert_allclose(m, want, rtol=1e-6)
    for dist, ndc_z in [(n, -1.0), (fa, 1.0)]:
        p = m @ np.array([0, 0, -dist, 1.0])
        np.testing.assert_allclose(p[2] / p[3], ndc_z, atol=1e-6)
        assert p[3] == pytest.approx(dist)


def test_orthographic_maps_box_to_cube():
    m = np.asarray(jr.orthographic(-2.0, 4.0, -1.0, 3.0, 0.5, 10.0))
    for corner, want in [((-2, -1, -0.5), (-1, -1, -1)), ((4, 3, -10), (1, 1, 1))]:
        np.testing.assert_allclose((m @ np.array([*corner, 1.0]))[:3], want, atol=1e-6)


def test_look_at_identities():
    eye, target = jnp.array([1.0, 2.0, 3.0]), jnp.array([-2.0, 0.5, -1.0])
    v = np.asarray(jr.look_at(eye, target, jnp.array([0.0, 1.0, 0.0])))
    np.testing.assert_allclose(v @ np.array([*eye, 1.0]), [0, 0, 0, 1], atol=1e-6)
    t = v @ np.array([*target, 1.0])
    np.testing.assert_allclose(t[:2], 0, atol=1e-6)
    assert t[2] == pytest.approx(-np.linalg.norm(np.asarray(target - eye)), rel=1e-6)
    np.testing.assert_allclose(v[:3, :3] @ v[:3, :3].T, np.eye(3), atol=1e-6)  # rotation
    assert np.linalg.det(v[:3, :3]) == pytest.approx(1, rel=1e-6)  # right-handed
    assert (v[:3, :3] @ np.array([0, 1.0, 0]))[1] > 0  # up stays up


def test_look_at_degenerate_is_finite():
    v = jr.look_at(jnp.zeros(3), jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    g = jax.jacrev(lambda e: jr.look_at(e, jnp.array([0.0, 2.0, 0.0]), jnp.array([0.0, 1.0, 0.0])))(jnp.zeros(3))
    assert np.isfinite(v).all() and np.isfinite(g).all()


def test_viewport_matches_window_convention():
    vp = np.asarray(jr.viewport((30, 40)))
    np.testing.assert_allclose(vp @ [-1, 1, -1, 1], [0, 0, 0, 1])  # NDC top-left -> window (0, 0)
    np.testing.assert_allclose(vp @ [1, -1, 1, 1], [40, 30, 1, 1])


def test_normal_matrix_keeps_normals_perpendicular():
    m = jr.translate(jnp.array([1.0, 0, 0])) @ jr.rotate(0.4, jnp.array([1.0, 1, 0])) @ jr.scale(jnp.array([1.0, 3, 0.5]))
    tangent, normal = np.array([1.0, -1, 0]), np.array([1.0, 1, 0])
    t2 = np.asarray(m)[:3, :3] @ tangent
    n2 = np.asarray(jr.normal_matrix(m)) @ normal
    assert abs(t2 @ n2) < 1e-5


def test_to_clip_float64_and_grad(x64):
    pts = jnp.array([[0.1, 0.2, -0.3], [1.0, -1.0, 0.5]], jnp.float64)
    view = jr.look_at(jnp.array([0.0, 0.0, 3.0]), jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))
    proj = jr.perspective(jnp.float64(0.9), 1.0, 0.1, 10.0)
    clip = jr.to_clip(pts, jnp.eye(4, dtype=jnp.float64), view, proj)
    assert clip.dtype == jnp.float64 and clip.shape == (2, 4)
    want = np.asarray(proj) @ np.asarray(view) @ np.concatenate([np.asarray(pts), np.ones((2, 1))], 1).T
    np.testing.assert_allclose(clip, want.T, rtol=1e-14)
    g = jax.grad(lambda e: jr.to_clip(pts, jnp.eye(4), jr.look_at(e, jnp.zeros(3), jnp.array([0.0, 1, 0])), proj).sum())(
        jnp.array([0.0, 0.5, 3.0]))
    assert np.isfinite(g).all()


def test_vmap_over_angles():
    ms = jax.vmap(lambda a: jr.rotate(a, jnp.array([0.0, 0, 1])))(jnp.linspace(0, 1, 5))
    np.testing.assert_allclose(ms[3], jr.rotate(jnp.linspace(0, 1, 5)[3], jnp.array([0.0, 0, 1])), atol=1e-7)
