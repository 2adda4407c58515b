"""float32 outputs against float64 references computed from the same (float32) inputs."""

import jax.numpy as jnp
import numpy as np

import jaxraster as jr

RES = (256, 256)


def _patch(n=40):
    """A perspective grid of `2 n^2` small triangles (about 2 px) in the image's upper right, away from
    the centre, where the terms of a cofactor form are many times the triangles' size."""
    u, v = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    w = 2 + 2 * u + v  # depth varies: perspective-correct and screen-affine barycentrics differ
    ndc_x, ndc_y = 0.3 + 0.65 * u, 0.3 + 0.65 * v
    pos = np.stack([ndc_x * w, ndc_y * w, 0.5 * w - 1, w], -1).reshape(-1, 4)
    i = np.arange(n * n).reshape(n, n) + np.arange(n)[:, None]  # lower-left corner of each cell
    a, b, c, d = i, i + 1, i + n + 1, i + n + 2
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    return pos.astype(np.float32), faces.astype(np.int32)


def _bary_float64(tri_clip, ids, resolution):
    """Perspective-correct barycentrics of the pixel centres in triangles `ids` (>= 0), in float64:
    the solution of `[x; y; w] mu = s (x_ndc, y_ndc, 1)` with `sum(mu) = 1`."""
    h, w = resolution
    rows, cols = np.nonzero(ids >= 0)
    m = np.asarray(tri_clip, np.float64)[ids[rows, cols]][:, :, [0, 1, 3]].transpose(0, 2, 1)
    p = np.stack([(2 * cols + 1) / w - 1, 1 - (2 * rows + 1) / h, np.ones(len(rows))], -1)
    q = np.linalg.solve(m, p[..., None])[..., 0]
    return (rows, cols), q / q.sum(-1, keepdims=True)


def test_float32_barycentrics_of_small_off_centre_triangles():
    """Within 1e-6 of float64 on the same inputs (the error of the float32 pixel-relative vertices).
    The cofactor form `xn a + yn b + c`, used up to 90fc776, was off by 4.5e-4 here."""
    pos, faces = _patch()
    frags = jr.rasterize(jnp.asarray(pos), faces, resolution=RES)
    ids = np.asarray(frags.triangle_id)
    assert (ids >= 0).sum() > 0.1 * ids.size  # the patch covers about 11% of the image
    pixels, want = _bary_float64(pos[faces], ids, RES)
    got = np.asarray(frags.bary, np.float64)[pixels]
    err = np.abs(got - want).max()
    assert err < 1e-6, err
