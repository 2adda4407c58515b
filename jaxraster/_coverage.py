"""Exact coverage: snapped window coordinates and integer edge functions with the top-left rule.

Window coordinates are snapped to 1/256 pixel (8 subpixel bits) and held as int32 in those units. Pixel
`(r, c)` is sampled at its centre, `(256 c + 128, 256 r + 128)` in units. The edge function of the edge
`a -> b` at point `p` is

    E(p) = (x_b - x_a) (p_y - y_a) - (y_b - y_a) (p_x - x_a),

positive on the interior side of a triangle oriented so that all three are positive inside (in y-down
window space that is clockwise on screen). Its factors stay below 2^27 in magnitude thanks to the guard
band (`_clip.GUARD_PX`) and resolutions up to `MAX_RESOLUTION`, so each product is formed exactly as a
pair of int32 limbs (`hi * 2^28 + lo`, `0 <= lo < 2^28`) and compared exactly: no float rounding and no
64-bit integers, whatever `jax_enable_x64` says.

Ties (a centre exactly on an edge) follow the top-left rule: the pixel belongs to the triangle for which
that edge is a top edge (horizontal, interior below it, at larger rows) or a left edge (interior to its
right). With the interior on the positive side, an edge `a -> b` is top or left exactly when
`dy < 0 or (dy == 0 and dx > 0)`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._safe import safe_div, stable_mul

SUBPIXEL = 256
MAX_RESOLUTION = 16384
_LIMB = 14
_LIMB_MASK = (1 << _LIMB) - 1
_LO_BITS = 2 * _LIMB
_LO_MASK = (1 << _LO_BITS) - 1
_UNIT_BOUND = 2**26  # |snapped coordinate| never exceeds this (guard band + viewport, with margin)


def snap(
    ndc_x: Float[Array, "*S"], ndc_y: Float[Array, "*S"], resolution: tuple[int, int]
) -> tuple[Int[Array, "*S"], Int[Array, "*S"]]:
    """NDC to window coordinates in 1/256 pixel units, rounded to nearest (ties to even), as int32.

    `X = round((x + 1) * W * 128)`, `Y = round((1 - y) * H * 128)`: row 0 at the top. The products
    are `stable_mul`'s (correctly rounded whenever `W` and `H` have at most 12 significant bits).
    """
    h, w = resolution
    # stable_mul: the same bits in every compiled program (XLA may otherwise distribute the constant
    # and fuse into an FMA), so coverage never depends on how the surrounding code was fused.
    x = jnp.round(stable_mul(ndc_x + 1, jnp.full_like(ndc_x, w * SUBPIXEL // 2)))
    y = jnp.round(stable_mul(1 - ndc_y, jnp.full_like(ndc_y, h * SUBPIXEL // 2)))
    bound = float(_UNIT_BOUND)
    return (
        jnp.clip(x, -bound, bound).astype(jnp.int32),
        jnp.clip(y, -bound, bound).astype(jnp.int32),
    )


def mul_exact(a: Int[Array, "*S"], b: Int[Array, "*S"]) -> tuple[Int[Array, "*S"], Int[Array, "*S"]]:
    """Exact product of int32 `a`, `b` with `|a|, |b| <= 2^27` as `(hi, lo)`: `a b = hi 2^28 + lo`."""
    ah, al = a >> _LIMB, a & _LIMB_MASK  # arithmetic shift: a = ah 2^14 + al, 0 <= al < 2^14
    bh, bl = b >> _LIMB, b & _LIMB_MASK
    mid = ah * bl + al * bh  # |mid| < 2^28
    lo = al * bl + ((mid & _LIMB_MASK) << _LIMB)  # < 2^29
    hi = ah * bh + (mid >> _LIMB) + (lo >> _LO_BITS)
    return hi, lo & _LO_MASK


def greater(a: tuple, b: tuple) -> Bool[Array, "*S"]:
    """`a > b` for exact `(hi, lo)` integers from `mul_exact`."""
    return (a[0] > b[0]) | ((a[0] == b[0]) & (a[1] > b[1]))


def equal(a: tuple, b: tuple) -> Bool[Array, "*S"]:
    """`a == b` for exact `(hi, lo)` integers from `mul_exact`."""
    return (a[0] == b[0]) & (a[1] == b[1])


class Edges(eqx.Module):
    """Snapped triangles' vertices `xa = xy[..., 0, :]`, `ya = xy[..., 1, :]` `(S, 3)` int32 (`(*N, 3)`
    once gathered by ids of shape `N`), ordered so the interior is on the positive side of the edges
    `v0 -> v1`, `v1 -> v2`, `v2 -> v0`; in one array, so that a table of them is one kernel to write
    and one gather to read. Their directions `dx`, `dy` and `owns` (whether a tie on the edge is
    covered: a top or left edge) are derived where they are used, so that a gather of `Edges` moves
    only the vertices."""

    xy: Int[Array, "S 2 3"]

    @property
    def xa(self) -> Int[Array, "S 3"]:
        return self.xy[..., 0, :]

    @property
    def ya(self) -> Int[Array, "S 3"]:
        return self.xy[..., 1, :]

    @property
    def dx(self) -> Int[Array, "S 3"]:
        return self.xa[..., _NEXT] - self.xa

    @property
    def dy(self) -> Int[Array, "S 3"]:
        return self.ya[..., _NEXT] - self.ya

    @property
    def owns(self) -> Bool[Array, "S 3"]:
        dx, dy = self.dx, self.dy
        return (dy < 0) | ((dy == 0) & (dx > 0))


_NEXT = (1, 2, 0)


def setup_edges(x: Int[Array, "S 3"], y: Int[Array, "S 3"]) -> tuple[Edges, Int[Array, " S"]]:
    """`Edges` of triangles with snapped vertex coordinates `x`, `y` `(S, 3)` (int32, 1/256 px), and
    the sign of twice their snapped signed area `(S,)` (+1: clockwise on screen, i.e. back-facing in
    OpenGL's default)."""
    dx01, dy01 = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0]
    a = mul_exact(dx01, y[:, 2] - y[:, 0])
    b = mul_exact(dy01, x[:, 2] - x[:, 0])
    area_sign = greater(a, b).astype(jnp.int32) - greater(b, a).astype(jnp.int32)
    flip = (area_sign < 0)[:, None]
    x = jnp.where(flip, x[:, jnp.array([0, 2, 1])], x)
    y = jnp.where(flip, y[:, jnp.array([0, 2, 1])], y)
    return Edges(jnp.stack([x, y], axis=1)), area_sign


def row_terms(edges: Edges, rows: Int[Array, " R"]) -> tuple:
    """`dx (p_y - y_a)` for pixel-centre rows `rows`: exact `(hi, lo)` of shape `(S, 3, R)`."""
    py = (SUBPIXEL * rows + SUBPIXEL // 2)[None, None, :]
    return mul_exact(edges.dx[..., None], py - edges.ya[..., None])


def col_terms(edges: Edges, cols: Int[Array, " C"]) -> tuple:
    """`dy (p_x - x_a)` for pixel-centre columns `cols`: exact `(hi, lo)` of shape `(S, 3, C)`."""
    px = (SUBPIXEL * cols + SUBPIXEL // 2)[None, None, :]
    return mul_exact(edges.dy[..., None], px - edges.xa[..., None])


def tile_threshold(
    dx: Int[Array, "*S"], dy: Int[Array, "*S"], ox: Int[Array, "*S"], oy: Int[Array, "*S"], owns: Bool[Array, "*S"]
) -> Int[Array, "*S"]:
    """One edge's coverage test over a tile of pixel centres as one int32 comparison per pixel.

    `(ox, oy) = p0 - a` is the offset of the tile's first centre `p0` from the edge's start `a`. The centre
    `i` rows below and `j` columns right of `p0` has `E = E(p0) + 256 (dx i - dy j)`, so it is covered
    (`E > 0`, or `E = 0` on an owned edge) exactly when `dx i - dy j > T = floor((-E(p0) - owns) / 256)`.
    `T` is clamped to about `+-1.5 2^30`, which changes no comparison for `i, j >= 0`, `i + j <= 10`
    (`|dx i - dy j| <= 10 2^27 = 1.25 2^30`), and leaves `dx i - T` in int32 range for `i <= 3`.
    """
    h1, l1 = mul_exact(dx, oy)
    h2, l2 = mul_exact(dy, ox)
    high = jnp.clip(h2 - h1, -1536, 1536)  # -E(p0) = (h2 - h1) 2^28 + (l2 - l1)
    return (high << 20) + ((l2 - l1 - owns.astype(jnp.int32)) >> 8)  # >> is floor division


def inside_edge(row: tuple, col: tuple, owns: Bool[Array, "*S"]) -> Bool[Array, "*S"]:
    """Coverage by one edge from broadcast row and column terms: `E > 0`, or `E == 0` on an owned edge."""
    return greater(row, col) | (equal(row, col) & owns)


def pixel_centres(resolution: tuple[int, int], dtype) -> tuple[Array, Array]:
    """Window coordinates of pixel centres: `x (1, W)` and `y (H, 1)`."""
    h, w = resolution
    return (jnp.arange(w, dtype=dtype) + 0.5)[None, :], (jnp.arange(h, dtype=dtype) + 0.5)[:, None]


def depth_plane(win: Float[Array, "S 3 3"]) -> Float[Array, "S 5"]:
    """Screen-space plane of window depth through each triangle, as `(z0, dz/dx, dz/dy, x0, y0)`.

    `win` holds float window coordinates `(x_w, y_w, z_w)` of the three vertices. Depth at window point
    `(x, y)` is `z0 + dz/dx (x - x0) + dz/dy (y - y0)`: exactly `z0` for a triangle of constant depth.
    """
    x, y, z = win[..., 0], win[..., 1], win[..., 2]
    ex1, ey1, ez1 = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0], z[:, 1] - z[:, 0]
    ex2, ey2, ez2 = x[:, 2] - x[:, 0], y[:, 2] - y[:, 0], z[:, 2] - z[:, 0]
    area = stable_mul(ex1, ey2) - stable_mul(ex2, ey1)
    dzdx = safe_div(stable_mul(ez1, ey2) - stable_mul(ez2, ey1), area)
    dzdy = safe_div(stable_mul(ex1, ez2) - stable_mul(ex2, ez1), area)
    return jnp.stack([z[:, 0], dzdx, dzdy, x[:, 0], y[:, 0]], axis=-1)


def plane_depth(plane: Float[Array, "*S 5"], x: Float[Array, "*S"], y: Float[Array, "*S"]) -> Float[Array, "*S"]:
    """Evaluate `depth_plane` planes at window points `(x, y)`, clamped below at 0; bitwise
    reproducible across programs (see `stable_mul`)."""
    return plane_sum(plane[..., 0], plane_step(plane[..., 1], plane[..., 3], x), plane_step(plane[..., 2], plane[..., 4], y))


def plane_step(slope: Float[Array, "*S"], origin: Float[Array, "*S"], x: Float[Array, "*S"]) -> Float[Array, "*S"]:
    """One separable term of `plane_depth`, `slope (x - origin)`: per column (or row) of a tile, the
    same bits as inside `plane_depth`."""
    return stable_mul(slope, x - origin)


def plane_sum(z0: Float[Array, "*S"], step_x: Float[Array, "*S"], step_y: Float[Array, "*S"]) -> Float[Array, "*S"]:
    """`plane_depth` from its terms."""
    return jnp.maximum(z0 + step_x + step_y, 0)


def nearest_edge_point(x: tuple, y: tuple, px: Array, py: Array) -> tuple[Array, Array, Array]:
    """`(d2, qx, qy)`: the point `q` of a triangle's edges nearest to the points `(px, py)` and its
    squared distance, for the vertex coordinates `x`, `y` (three arrays each, broadcast against the
    points). Soft coverage's distance; differentiable."""
    best = None
    for k in range(3):
        ex, ey = x[(k + 1) % 3] - x[k], y[(k + 1) % 3] - y[k]
        ax, ay = px - x[k], py - y[k]
        t = jnp.clip(safe_div(ax * ex + ay * ey, ex * ex + ey * ey), 0, 1)
        rx, ry = ax - t * ex, ay - t * ey  # from q to the point
        here = (rx * rx + ry * ry, px - rx, py - ry)
        best = here if best is None else jax.tree.map(lambda u, v: jnp.where(here[0] < best[0], u, v), here, best)
    return best
