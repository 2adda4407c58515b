"""Perspective-correct and affine interpolation against analytic references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxraster as jr

RES = (48, 64)


def _tilted_plane(dtype):
    """A unit square plane tilted away from the camera, with uv = its own (s, t) coordinates."""
    corners = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
    uv = (corners[:, :2] + 1) / 2
    model = np.asarray(jr.rotate(np.float64(-1.1), np.array([1.0, 0, 0])) , np.float64)
    world = corners @ model[:3, :3].T + np.array([0, -0.2, -2.5])
    eye = np.zeros(3)
    view = jr.look_at(jnp.asarray(eye, dtype), jnp.array([0, 0, -1], dtype), jnp.array([0, 1, 0], dtype))
    proj = jr.perspective(jnp.asarray(0.9, dtype), RES[1] / RES[0], 0.1, 10.0)
    pos = jr.to_clip(jnp.asarray(world, dtype), jnp.eye(4, dtype=dtype), view, proj)
    return pos, np.array([[0, 1, 2], [0, 2, 3]]), uv, world, np.asarray(proj, np.float64) @ np.asarray(view, np.float64)


def _analytic_uv(world, vp):
    """uv of the plane point seen through each pixel centre: ray-plane intersection in float64."""
    h, w = RES
    inv = np.linalg.inv(vp)
    c, r = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    ndc = np.stack([2 * c / w - 1, 1 - 2 * r / h], -1)
    near = np.concatenate([ndc, -np.ones(ndc.shape[:-1] + (1,)), np.ones(ndc.shape[:-1] + (1,))], -1) @ inv.T
    far = np.concatenate([ndc, np.ones(ndc.shape[:-1] + (1,)), np.ones(ndc.shape[:-1] + (1,))], -1) @ inv.T
    p0, p1 = near[..., :3] / near[..., 3:], far[..., :3] / far[..., 3:]
    o, e1, e2 = world[0], world[1] - world[0], world[3] - world[0]
    n = np.cross(e1, e2)
    t = ((o - p0) @ n) / ((p1 - p0) @ n)
    hit = p0 + t[..., None] * (p1 - p0) - o
    # coordinates along the two (orthogonal, length 2) sides
    return np.stack([hit @ e1 / (e1 @ e1), hit @ e2 / (e2 @ e2)], -1)


@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 2e-5), (jnp.float64, 1e-11)])
def test_perspective_correct_uv_on_tilted_plane(dtype, tol, request):
    if dtype == jnp.float64:
        request.getfixturevalue("x64")
    pos, faces, uv, world, vp = _tilted_plane(dtype)
    frags = jr.rasterize(pos, faces, resolution=RES)
    got = np.asarray(jr.interpolate(jnp.asarray(uv, dtype), frags, faces))
    assert got.dtype == dtype
    want = _analytic_uv(world, vp)
    hit = np.asarray(frags.triangle_id) >= 0
    assert hit.mean() > 0.15
    np.testing.assert_allclose(got[hit], want[hit], atol=tol)
    assert (got[~hit] == 0).all()


def test_affine_differs_from_perspective_and_is_screen_linear():
    """perspective=False: uv is affine in screen space within each triangle (second differences
    vanish), and differs visibly from the perspective-correct result on the tilted plane."""
    pos, faces, uv, _, _ = _tilted_plane(jnp.float32)
    frags = jr.rasterize(pos, faces, resolution=RES)
    affine = np.asarray(jr.interpolate(jnp.asarray(uv, jnp.float32), frags, faces, perspective=False), np.float64)
    persp = np.asarray(jr.interpolate(jnp.asarray(uv, jnp.float32), frags, faces), np.float64)
    ids = np.asarray(frags.triangle_id)
    same = (ids[:, :-2] == ids[:, 1:-1]) & (ids[:, 1:-1] == ids[:, 2:]) & (ids[:, 1:-1] >= 0)
    second = affine[:, :-2] - 2 * affine[:, 1:-1] + affine[:, 2:]
    assert np.abs(second[same]).max() < 1e-5
    assert np.abs(affine - persp).max() > 0.02


def test_affine_equals_screen_barycentrics_unclipped():
    """For an unclipped triangle, affine barycentrics are the 2D barycentrics of the pixel centre in
    the window-space triangle (float64 reference)."""
    tri = np.array([[-0.7, -0.6, 0.2, 1.0], [1.6, -0.9, 0.1, 2.0], [0.1, 1.4, 0.6, 1.5]], np.float32)
    frags = jr.rasterize(tri, np.array([[0, 1, 2]]), resolution=RES)
    h, w = RES
    t = tri.astype(np.float64)
    win = np.stack([(t[:, 0] / t[:, 3] + 1) * w / 2, (1 - t[:, 1] / t[:, 3]) * h / 2], -1)
    c, r = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    m = np.stack([win[:, 0], win[:, 1], np.ones(3)])
    want = np.stack([c, r, np.ones_like(c)], -1) @ np.linalg.inv(m).T
    hit = np.asarray(frags.triangle_id) == 0
    np.testing.assert_allclose(np.asarray(frags.bary_screen)[hit], want[hit], atol=2e-5)
    np.testing.assert_allclose(np.asarray(frags.bary).sum(-1)[hit], 1, atol=1e-6)


def test_interpolate_gradients_flow():
    pos, faces, uv, _, _ = _tilted_plane(jnp.float32)

    def loss(p, a):
        return jnp.sum(jr.interpolate(a, jr.rasterize(p, faces, resolution=RES), faces) ** 2)

    gp, ga = jax.grad(loss, argnums=(0, 1))(pos, jnp.asarray(uv, jnp.float32))
    assert np.isfinite(gp).all() and np.isfinite(ga).all()
    assert np.abs(gp).max() > 0 and np.abs(ga).max() > 0


def test_interpolate_rejects_bad_attributes():
    pos, faces, uv, _, _ = _tilted_plane(jnp.float32)
    frags = jr.rasterize(pos, faces, resolution=RES)
    with pytest.raises(ValueError, match="attributes"):
        jr.interpolate(jnp.ones(4), frags, faces)
    with pytest.raises(TypeError, match="attributes"):
        jr.interpolate(jnp.ones((4, 2), jnp.int32), frags, faces)


def test_interpolate_derivatives_equal_the_plain_formula(request):
    """The hand-written JVP of `interpolate` (column gathers, for a fast gradient) against JAX's own
    derivatives of `sum_k bary_k attributes[faces[tid]]_k`, forward and reverse, in float64: with
    respect to attributes alone, positions alone, and both."""
    request.getfixturevalue("x64")
    pos, faces, uv, _, _ = _tilted_plane(jnp.float64)
    attrs = jnp.concatenate([jnp.asarray(uv), jnp.asarray(np.random.default_rng(0).normal(size=(4, 3)))], 1)

    def plain(p, a):
        fr = jr.rasterize(p, faces, resolution=RES)
        hit = fr.triangle_id >= 0
        corners = a[jnp.asarray(faces)[jnp.where(hit, fr.triangle_id, 0)]]
        return jnp.where(hit[..., None], jnp.einsum("hwk,hwkc->hwc", fr.bary, corners), 0)

    ours = lambda p, a: jr.interpolate(a, jr.rasterize(p, faces, resolution=RES), faces)
    rng = np.random.default_rng(1)
    dp, da = jnp.asarray(rng.normal(size=pos.shape)), jnp.asarray(rng.normal(size=attrs.shape))
    cot = jnp.asarray(rng.normal(size=(*RES, 5)))
    for fn_args, tangents in [((0, 1), (dp, da)), ((1,), (da,)), ((0,), (dp,))]:
        def restrict(fn):
            return lambda *x: fn(*[x[fn_args.index(i)] if i in fn_args else (pos, attrs)[i] for i in range(2)])

        primals = tuple((pos, attrs)[i] for i in fn_args)
        out, jvp = jax.jvp(restrict(ours), primals, tangents)
        out_ref, jvp_ref = jax.jvp(restrict(plain), primals, tangents)
        np.testing.assert_allclose(out, out_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jvp, jvp_ref, rtol=1e-10, atol=1e-10)
        vjp = jax.vjp(restrict(ours), *primals)[1](cot)
        vjp_ref = jax.vjp(restrict(plain), *primals)[1](cot)
        for g, g_ref in zip(vjp, vjp_ref):
            np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-10)
        assert max(float(jnp.abs(g).max()) for g in vjp) > 0


def test_interpolate_gradient_of_some_channels_and_of_none(request):
    """Differentiating only some channels (the rest constants, so XLA drops their scatters) gives the
    plain formula's gradient; zero channels give empty values and gradients."""
    request.getfixturevalue("x64")
    pos, faces, uv, _, _ = _tilted_plane(jnp.float64)
    fr = jr.rasterize(pos, faces, resolution=RES)
    hit = fr.triangle_id >= 0
    corners = jnp.asarray(faces)[jnp.where(hit, fr.triangle_id, 0)]
    rng = np.random.default_rng(2)
    fixed, colors = jnp.asarray(rng.normal(size=(4, 4))), jnp.asarray(rng.normal(size=(4, 3)))
    weight = jnp.asarray(rng.normal(size=(*RES, 7)))

    def loss(c, interp):
        return jnp.sum(jnp.sin(interp(jnp.concatenate([fixed, c], 1))) * weight)

    ours = jax.jit(jax.grad(lambda c: loss(c, lambda a: jr.interpolate(a, fr, faces))))(colors)
    plain = jax.grad(lambda c: loss(c, lambda a: jnp.where(hit[..., None], jnp.einsum("hwk,hwkc->hwc", fr.bary, a[corners]), 0)))(colors)
    np.testing.assert_allclose(ours, plain, rtol=1e-10, atol=1e-10)
    assert float(jnp.abs(ours).max()) > 0
    empty = jnp.zeros((4, 0))
    assert jr.interpolate(empty, fr, faces).shape == (*RES, 0)
    assert jax.grad(lambda a: jnp.sum(jr.interpolate(a, fr, faces)))(empty).shape == (4, 0)


def test_interpolate_several_arrays_in_one_pass(request):
    """A tuple or list of attribute arrays: each result equals its own `interpolate`, bit for bit; the
    gradient with respect to one of them (the others constants) equals the plain formula's."""
    request.getfixturevalue("x64")
    pos, faces, uv, _, _ = _tilted_plane(jnp.float64)
    fr = jr.rasterize(pos, faces, resolution=RES)
    rng = np.random.default_rng(3)
    fixed, colors = jnp.asarray(rng.normal(size=(4, 4))), jnp.asarray(rng.normal(size=(4, 3)))
    for several in [(fixed, colors), [fixed, colors, jnp.zeros((4, 0))]]:
        out = jr.interpolate(several, fr, faces, perspective=False)
        assert isinstance(out, tuple) and len(out) == len(several)
        for part, attributes in zip(out, several):
            np.testing.assert_array_equal(part, jr.interpolate(attributes, fr, faces, perspective=False))
    weight = jnp.asarray(rng.normal(size=(*RES, 3)))
    hit = fr.triangle_id >= 0
    corners = jnp.asarray(faces)[jnp.where(hit, fr.triangle_id, 0)]
    ours = jax.grad(lambda c: jnp.sum(jnp.sin(jr.interpolate((fixed, c), fr, faces)[1]) * weight))(colors)
    plain = jax.grad(lambda c: jnp.sum(jnp.sin(jnp.where(hit[..., None], jnp.einsum("hwk,hwkc->hwc", fr.bary, c[corners]), 0)) * weight))(colors)
    np.testing.assert_allclose(ours, plain, rtol=1e-10, atol=1e-10)
    assert float(jnp.abs(ours).max()) > 0
    with pytest.raises(ValueError, match="attributes"):
        jr.interpolate((fixed, colors[:3]), fr, faces)
    with pytest.raises(ValueError, match="attributes"):
        jr.interpolate([], fr, faces)
