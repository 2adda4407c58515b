"""Soft rasterization: the K nearest fragments of every pixel, soft coverage, and their blend.

With a hard z-test a pixel's colour does not depend on *which* triangle is in front, so occlusion has
no gradient, and with hard coverage silhouettes have none either. Here:

- `rasterize_layers` keeps the `K` nearest fragments of every pixel (depth peeling with the exact
  coverage and tie rules of `rasterize`: layer 0 *is* `rasterize`'s output), and optionally extends
  every triangle to the pixels within a few `sqrt(sigma)` of its edges with a coverage probability
  `D = sigmoid(+-d^2 / sigma)` (SoftRas), `d` the distance in pixels from the pixel centre to the
  triangle's nearest edge, `+` inside, `-` outside.
- `blend_layers` mixes the layers' colours with weights `D_k exp(zn_k / gamma)`, `zn = 1 - depth`
  (window depth is affine in 1 / z_view, so `zn` is the normalized inverse depth: 1 at the near plane,
  0 at the far plane, nearer is larger), plus a background term at `zn = 0` whose coverage is
  `prod_k (1 - D_k)`, all normalized (SoftRas's aggregation, computed with a max shift: no overflow
  for any `gamma > 0`). A pixel covered by a hard fragment never shows the background, so with hard
  coverage and `K = 1` the blend *is* the hard render, exactly.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._checks import check_resolution, checked_jit, error_if
from ._coverage import SUBPIXEL, inside_edge, mul_exact, nearest_edge_point, pixel_centres
from ._rasterize import Fragments, _fragments, _setup, _SubTriangles
from ._safe import safe_div
from ._visibility import resolve_layers

SUPPORT = math.log(1e4 - 1)  # soft coverage is cut where D < 1e-4: d^2 > SUPPORT * sigma


def _optional_array(x):
    return None if x is None else jnp.asarray(x)


class Layers(eqx.Module):
    """Output of `rasterize_layers` for `K` layers of an `(H, W)` image.

    - `fragments`: `Fragments` whose leaves have a leading `K` axis, nearest first: `triangle_id`
      `(K, H, W)` (`-1` past a pixel's last fragment), `bary`, `bary_screen` `(K, H, W, 3)`, `depth`
      `(K, H, W)`. Map per-layer functions over it with `jax.vmap` (e.g. `interpolate`).
    - `logit`: `(K, H, W)` soft coverage's `+-d^2 / sigma`, or `None` for hard coverage.

    Outside its triangle a soft fragment takes the nearest point of the triangle: barycentrics clamped
    to `[0, 1]` and renormalized, depth clamped to the triangle's depth range.
    """

    fragments: Fragments
    logit: Float[Array, "K H W"] | None

    def coverage(self) -> Float[Array, "K H W"]:
        """`D` per layer: 1 inside (hard) or `sigmoid(logit)` (soft); 0 past the last fragment."""
        hit = self.fragments.triangle_id >= 0
        dtype = self.fragments.depth.dtype
        if self.logit is None:
            return hit.astype(dtype)
        return jnp.where(hit, jax.nn.sigmoid(self.logit), 0)

    def alpha(self) -> Float[Array, "H W"]:
        """Silhouette `1 - prod_k (1 - D_k)`: the probability that some layer covers the pixel."""
        hit = self.fragments.triangle_id >= 0
        if self.logit is None:
            return jnp.any(hit, axis=0).astype(self.fragments.depth.dtype)
        return 1 - jnp.exp(jnp.sum(jnp.where(hit, jax.nn.log_sigmoid(-self.logit), 0), axis=0))


def _soft_fragment(sub_id, frags: Fragments, sub: _SubTriangles, sigma, resolution):
    """Soft coverage of one layer: `(logit, fragments clamped to their triangles outside them)`."""
    h, w = resolution
    hit = sub_id >= 0
    s = jnp.where(hit, sub_id, 0)
    e = jax.tree.map(lambda a: a[s], sub.edges)  # (H, W, 3) fields
    px = SUBPIXEL * jnp.arange(w, dtype=jnp.int32)[None, :] + SUBPIXEL // 2
    py = SUBPIXEL * jnp.arange(h, dtype=jnp.int32)[:, None] + SUBPIXEL // 2
    inside = hit
    for k in range(3):  # the exact coverage test of the resolver: the sign agrees with `rasterize`
        inside &= inside_edge(mul_exact(e.dx[..., k], py - e.ya[..., k]), mul_exact(e.dy[..., k], px - e.xa[..., k]),
                              e.owns[..., k])
    corners = sub.corner_rows(s)
    win = jnp.stack([sub.window[c] for c in corners], axis=-2)  # (H, W, 3, 3), differentiable
    xc, yc = pixel_centres(resolution, win.dtype)
    d2, qx, qy = nearest_edge_point([win[..., k, 0] for k in range(3)], [win[..., k, 1] for k in range(3)], xc, yc)
    logit = jnp.where(hit, jnp.where(inside, d2, -d2) / sigma, 0)
    # Outside its triangle a fragment takes the values at q: screen-affine barycentrics of q in the
    # sub-triangle, made perspective-correct by 1/w (w > 0 after clipping), mapped to the triangle.
    j, k = jnp.array([1, 2, 0]), jnp.array([2, 0, 1])
    ex, ey = win[..., 0] - qx[..., None], win[..., 1] - qy[..., None]
    area = ex[..., j] * ey[..., k] - ex[..., k] * ey[..., j]  # signed like the triangle: q is on it

    def normalized(b):
        return safe_div(b, b[..., 0:1] + b[..., 1:2] + b[..., 2:3])

    def to_triangle(b):
        vb = jnp.stack([sub.vertices[c, 4:] for c in corners], axis=-2)
        return b[..., 0:1] * vb[..., 0, :] + b[..., 1:2] * vb[..., 1, :] + b[..., 2:3] * vb[..., 2, :]

    screen = normalized(jnp.clip(normalized(area), 0, 1))  # rounding can put q a hair outside
    perspective = normalized(safe_div(screen, jnp.stack([sub.vertices[c, 3] for c in corners], axis=-1)))
    depth = screen[..., 0] * win[..., 0, 2] + screen[..., 1] * win[..., 1, 2] + screen[..., 2] * win[..., 2, 2]
    outside = hit & ~inside
    clamped = Fragments(
        triangle_id=frags.triangle_id,
        bary=jnp.where(outside[..., None], to_triangle(perspective), frags.bary),
        bary_screen=jnp.where(outside[..., None], to_triangle(screen), frags.bary_screen),
        depth=jnp.where(outside, depth, frags.depth),
    )
    return logit, clamped


@checked_jit
def _rasterize_layers(pos_clip, faces, resolution, layers, sigma, cull_backfaces, clip) -> Layers:
    tri_clip, sub = _setup(pos_clip, faces, resolution, cull_backfaces, clip)
    edges, frozen = jax.lax.stop_gradient((sub.edges, sub.plane))
    reach2 = None
    if sigma is not None:
        sigma = error_if(sigma, ~(sigma > 0), "sigma must be positive (squared pixels)")
        reach2 = jax.lax.stop_gradient(SUPPORT * sigma).astype(sub.plane.dtype)
    sub_ids = resolve_layers(edges, frozen, sub.live, resolution, sub.slots, layers, reach2)
    frags = jax.vmap(lambda ids: _fragments(ids, tri_clip, sub, resolution))(sub_ids)
    if sigma is None:
        return Layers(frags, None)
    logit, frags = jax.vmap(lambda ids, f: _soft_fragment(ids, f, sub, sigma, resolution))(sub_ids, frags)
    return Layers(frags, logit)


def rasterize_layers(
    pos_clip: Float[ArrayLike, "V 4"],
    faces: Int[ArrayLike, "F 3"],
    *,
    resolution: tuple[int, int],
    layers: int,
    sigma: Float[ArrayLike, ""] | None = None,
    cull_backfaces: bool = False,
    clip: bool = True,
) -> Layers:
    """The `layers` nearest fragments of every pixel, with hard or soft coverage (module docstring).

    **Arguments:** as `rasterize`, and (keyword only)

    - `layers`: `K`, static int >= 1. Memory and time grow as `K` (one stream pass per layer; passes
      stop early once a layer is empty everywhere).
    - `sigma`: soft coverage's width in squared pixels (SoftRas's sigma, in pixel units), or `None` for
      the hard rule. Traced: a new value does not recompile. Fragments with `D < 1e-4` are dropped
      (support `d^2 <= 9.21 sigma`), so cost stays local.

    **Returns:** `Layers`. Everything but `triangle_id` is differentiable in `pos_clip` (for a fixed
    set of layers): depths and soft coverage carry occlusion and silhouette gradients.
    """
    if not isinstance(layers, int) or isinstance(layers, bool) or layers < 1:
        raise ValueError(f"layers must be an int >= 1, got {layers!r}")
    resolution = check_resolution(resolution)
    sigma = None if sigma is None else jnp.asarray(sigma)
    if sigma is not None and sigma.shape != ():
        raise ValueError(f"sigma must be a scalar, got shape {sigma.shape}")
    return _rasterize_layers(pos_clip, faces, resolution, layers, sigma, cull_backfaces, clip)


def blend_layers(
    colors: Float[ArrayLike, "K H W C"],
    layers: Layers,
    *,
    gamma: Float[ArrayLike, ""],
    background: Float[ArrayLike, " C"] | None = None,
) -> Float[Array, "H W C"]:
    """Soft z-test: blend per-layer colours by `D_k exp(zn_k / gamma)` and a background term.

    **Arguments:**

    - `colors`: `(K, H, W, C)` colour of every layer's fragment (anything where a layer is empty).
    - `layers`: the `Layers` the colours were shaded from.
    - `gamma`: `()` positive temperature, in units of normalized inverse depth. As `gamma -> 0` the
      nearest fragment takes all the weight (the hard z-test); larger values blend further layers.
    - `background`: `(C,)` colour of the background term; zeros by default.

    **Returns:** `(H, W, C)`. Differentiable in `colors`, in the depths (occlusion gradients) and in
    soft coverage; the max shifts carry no gradient, so gradients stay finite for tiny `gamma`.
    """
    colors = jnp.asarray(colors)
    frags = layers.fragments
    if colors.ndim != 4 or colors.shape[:3] != frags.triangle_id.shape:
        raise ValueError(f"colors must have shape {frags.triangle_id.shape + ('C',)}, got {colors.shape}")
    gamma = jnp.asarray(gamma, colors.dtype)
    fill = jnp.zeros(colors.shape[-1:], colors.dtype) if background is None else jnp.asarray(background, colors.dtype)
    if fill.shape != colors.shape[-1:]:
        raise ValueError(f"background must have shape {colors.shape[-1:]}, got {fill.shape}")
    hit = frags.triangle_id >= 0
    zn = jnp.where(hit, 1 - frags.depth.astype(colors.dtype), 0)
    top = jax.lax.stop_gradient(jnp.max(zn, axis=0))  # >= 0, the background's zn
    if layers.logit is None:
        log_d = jnp.zeros_like(zn)
        log_bg = jnp.where(jnp.any(hit, axis=0), -jnp.inf, 0)
    else:
        logit = layers.logit.astype(colors.dtype)
        log_d = jax.nn.log_sigmoid(logit)
        log_bg = jnp.sum(jnp.where(hit, jax.nn.log_sigmoid(-logit), 0), axis=0)
    # Log weights relative to the nearest fragment: (zn - top) <= 0 before dividing by gamma.
    log_w = jnp.where(hit, log_d + (zn - top[None]) / gamma, -jnp.inf)
    log_b = log_bg - top / gamma
    shift = jax.lax.stop_gradient(jnp.maximum(jnp.max(log_w, axis=0), log_b))
    w = jnp.where(hit, jnp.exp(jnp.where(hit, log_w - shift[None], 0)), 0)
    w_b = jnp.where(log_b > -jnp.inf, jnp.exp(jnp.where(log_b > -jnp.inf, log_b - shift, 0)), 0)
    # Sums in layer order, nearest first: empty layers past the last fragment add exact zeros.
    total, mixed = w_b, w_b[..., None] * fill[None, None]
    for k in range(colors.shape[0]):
        total, mixed = total + w[k], mixed + w[k][..., None] * colors[k]
    return mixed / total[..., None]  # total >= 1: the largest term is exp(0)


class SoftRaster(eqx.Module):
    """Options of `render`'s soft z-test and soft coverage (`rasterize_layers`, `blend_layers`).

    - `layers`: `K`, static.
    - `gamma`: soft z-test temperature (traced).
    - `sigma`: soft coverage width in squared pixels (traced), or `None` for hard coverage.
    """

    layers: int = eqx.field(static=True, default=4)
    gamma: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=1e-4)
    sigma: Float[Array, ""] | None = eqx.field(converter=_optional_array, default=None)
