"""Exact Bresenham line segments and mesh wireframes, vectorized in JAX.

Conventions: images are `(H, W, C)` with row 0 at the top; pixel coordinates are
`(column, row) = (x, y)` with y pointing down. Depths are "smaller is nearer".

Each segment draws exactly the pixels of the incremental integer Bresenham algorithm
started at its first endpoint, but computed in closed form: at step `i` along the major
axis the minor offset is `k(i) = floor((2 db i + da - 1) / (2 da))` (`da >= db >= 0` are the
major/minor extents), which is the decision rule "step when `D > 0`" with the tie `D == 0`
not stepping, i.e. the ideal line rounded half towards the start. Only the at most
`max(H, W)` steps that can be on screen are enumerated, so endpoints may lie far off screen.
"""

import jax
import jax.numpy as jnp

from ._checks import check_faces, check_float_array, check_resolution, checked_jit, error_if, mesh_or_error
from ._xla import any_true

# Endpoints must satisfy -2**28 <= coordinate < 2**28: then every intermediate of the exact
# int32 arithmetic below stays below 2**31.
_COORD_LIMIT = 2**28
# `wireframe` clamps window coordinates to [-2**20, 2**20] before converting to int32.
_WINDOW_CLAMP = 2.0**20
# `i_lo` (first enumerated step) is below 2**29 for in-range coordinates.
_STEP_BITS = 29


def _mul_divmod(a, i, m, *, bits):
    """Exact `(floor(a * i / m), a * i mod m)` in int32 without overflow.

    Double-and-add over the bits of `i` (most significant first), keeping the running
    product as `q * m + r` with `0 <= r < m`, so no intermediate exceeds `2 m`.

    **Arguments:**

    - `a`, `i`, `m`: int32 arrays of broadcastable shapes with `0 <= a <= m < 2**30`
        and `0 <= i < 2**bits`.
    - `bits`: static number of bits of `i` to process. Keyword only argument.

    **Returns:**

    `(q, r)`: int32 arrays of the broadcast shape.
    """
    shape = jnp.broadcast_shapes(a.shape, i.shape, m.shape)

    def _reduce(q, r):
        carry = r >= m
        return q + carry.astype(jnp.int32), jnp.where(carry, r - m, r)

    def body(step, qr):
        q, r = _reduce(2 * qr[0], 2 * qr[1])
        bit = jnp.right_shift(i, bits - 1 - step) & 1
        return _reduce(q, r + bit * a)

    zero = jnp.zeros(shape, jnp.int32)
    return jax.lax.fori_loop(0, bits, body, (zero, zero))


def _segment_pixels(p0, p1, *, resolution):
    """Candidate Bresenham pixels of each segment, restricted to the on-screen steps.

    **Arguments:**

    - `p0`, `p1`: `(N, 2)` int32 endpoints `(column, row)`, each coordinate in
        `[-2**28, 2**28)`.
    - `resolution`: static `(H, W)`. Keyword only argument.

    **Returns:**

    `(x, y, on)`: three `(N, S)` arrays with `S = max(H, W)`. Entry `[n, j]` is the pixel
    of step `i_lo + j` of segment `n` (steps counted from `p0` along the major axis, `i_lo`
    the first step whose major coordinate is on screen); `on` is True exactly where that
    step exists (`i <= da`) and the pixel lies inside the image. Pixels are listed in
    drawing order.
    """
    height, width = resolution
    num_steps = max(height, width)
    x0, y0, x1, y1 = p0[:, 0], p0[:, 1], p1[:, 0], p1[:, 1]
    dx, dy = x1 - x0, y1 - y0
    # Steep segments (|dy| > |dx|) step along y; the diagonal |dy| == |dx| steps along x.
    steep = jnp.abs(dy) > jnp.abs(dx)
    a0, b0 = jnp.where(steep, y0, x0), jnp.where(steep, x0, y0)
    d_major, d_minor = jnp.where(steep, dy, dx), jnp.where(steep, dx, dy)
    s_major = jnp.where(d_major < 0, jnp.int32(-1), jnp.int32(1))
    s_minor = jnp.where(d_minor < 0, jnp.int32(-1), jnp.int32(1))
    da, db = jnp.abs(d_major), jnp.abs(d_minor)
    size_major = jnp.where(steep, jnp.int32(height), jnp.int32(width))
    # First step whose major coordinate a0 + s_major * i lies in [0, size_major).
    i_lo = jnp.maximum(0, jnp.where(s_major > 0, -a0, a0 - (size_major - 1)))
    # k(i) = floor((2 db i + da - 1) / (2 da)); a zero-length segment has k(0) = 0.
    num = 2 * db
    den = jnp.where(da > 0, 2 * da, 1)
    off = jnp.where(da > 0, da - 1, 0)
    # Split i = i_lo + j: exact quotient/remainder of num * i_lo + off, then of num * j.
    q_lo, r_lo = _mul_divmod(num, i_lo, den, bits=_STEP_BITS)
    r_lo = r_lo + off
    q_lo, r_lo = q_lo + (r_lo >= den).astype(jnp.int32), jnp.where(r_lo >= den, r_lo - den, r_lo)
    j = jnp.arange(num_steps, dtype=jnp.int32)[None, :]
    q_j, r_j = _mul_divmod(num[:, None], j, den[:, None], bits=max(num_steps - 1, 1).bit_length())
    k = q_lo[:, None] + q_j + (r_lo[:, None] + r_j >= den[:, None]).astype(jnp.int32)
    i = i_lo[:, None] + j
    major = a0[:, None] + s_major[:, None] * i
    minor = b0[:, None] + s_minor[:, None] * k
    x = jnp.where(steep[:, None], minor, major)
    y = jnp.where(steep[:, None], major, minor)
    on = (i <= da[:, None]) & (x >= 0) & (x < width) & (y >= 0) & (y < height)
    return x, y, on


def _alpha(px, py, p0, p1, dtype):
    """`clip(dot(q - p0, p1 - p0) / |p1 - p0|**2, 0, 1)` (0 for zero length), as `dtype`.

    `px`, `py` are int32 pixel coordinates broadcastable against `p0[..., 0]`; the ratio is
    formed in float64 for float64 `dtype` and in float32 otherwise.
    """
    work = jnp.float64 if dtype == jnp.float64 else jnp.float32
    dx = (p1[..., 0] - p0[..., 0]).astype(work)
    dy = (p1[..., 1] - p0[..., 1]).astype(work)
    ux = (px - p0[..., 0]).astype(work)
    uy = (py - p0[..., 1]).astype(work)
    length2 = dx * dx + dy * dy
    alpha = (ux * dx + uy * dy) / jnp.where(length2 > 0, length2, 1)
    return jnp.clip(alpha, 0, 1).astype(dtype)


def _draw(p0, p1, c0, c1, mask, image, depth, z0, z1, depth_bias, resolution):
    """Validated core of `draw_segments`; `mask` is `(N,)` bool, `image` is not None."""
    height, width = resolution
    num_pixels = height * width
    if p0.shape[0] == 0:
        return image if depth is None else (image, depth)
    x, y, on = _segment_pixels(p0, p1, resolution=resolution)
    on = on & mask[:, None]
    segment = jnp.broadcast_to(jnp.arange(p0.shape[0], dtype=jnp.int32)[:, None], on.shape)
    # Flat pixel index; slot `num_pixels` collects everything that is not drawn.
    flat = jnp.where(on, y * width + x, num_pixels)
    if depth is not None:
        z_alpha = _alpha(x, y, p0[:, None, :], p1[:, None, :], depth.dtype)
        z = (1 - z_alpha) * z0[:, None] + z_alpha * z1[:, None]
        depth_flat = jnp.append(depth.reshape(-1), jnp.inf)
        on = on & (z - depth_bias.astype(depth.dtype) < depth_flat[flat])
        flat = jnp.where(on, flat, num_pixels)
        # Nearest candidate per pixel, then (below) the latest segment among exact ties.
        z_min = jnp.full(num_pixels + 1, jnp.inf, depth.dtype).at[flat].min(z)
        on = on & (z == z_min[flat])
        flat = jnp.where(on, flat, num_pixels)
    owner = jnp.full(num_pixels + 1, -1, jnp.int32).at[flat].max(segment)[:num_pixels]
    drawn = owner >= 0
    o = jnp.maximum(owner, 0)
    pixel = jnp.arange(num_pixels, dtype=jnp.int32)
    alpha = _alpha(pixel % width, pixel // width, p0[o], p1[o], c0.dtype)[:, None]
    color = (1 - alpha) * c0[o] + alpha * c1[o]
    out = jnp.where(drawn[:, None], color, image.reshape(num_pixels, -1)).reshape(image.shape)
    if depth is None:
        return out
    new_depth = jnp.where(drawn, jnp.minimum(depth_flat[:num_pixels], z_min[:num_pixels]), depth_flat[:num_pixels])
    return out, new_depth.reshape(depth.shape)


def _check_array(x, name, shape, kind):
    """`check_float_array` for other dtype kinds (`jnp.integer`, `jnp.bool_`)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, kind):
        raise TypeError(f"{name} must be a {kind.__name__} array, got dtype {x.dtype}")
    if x.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, x.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {x.shape}")
    return x


def _check_dtype(name, dtype, ref_name, ref_dtype):
    if dtype != ref_dtype:
        raise TypeError(f"{name} has dtype {dtype} but {ref_name} has dtype {ref_dtype}; they must match")


def _check_targets(image, depth, resolution, num_channels, dtype, dtype_name):
    """Validate `image` (default: zeros) and `depth` against the resolution and colors."""
    height, width = resolution
    if image is None:
        image = jnp.zeros((height, width, num_channels), dtype)
    else:
        image = check_float_array(image, "image", (height, width, num_channels))
        _check_dtype("image", image.dtype, dtype_name, dtype)
    if depth is not None:
        depth = check_float_array(depth, "depth", (height, width))
    return image, depth


@checked_jit
def draw_segments(
    p0,
    p1,
    c0,
    c1,
    *,
    resolution,
    image=None,
    mask=None,
    depth=None,
    z0=None,
    z1=None,
    depth_bias=0.0,
):
    """Draws line segments with the exact pixels of the integer Bresenham algorithm.

    Segment `n` covers exactly the pixels the incremental Bresenham loop visits when started
    at `p0[n]` (both endpoints included, a zero-length segment is one pixel), restricted to
    the image; far off-screen endpoints cost nothing extra. Each drawn pixel `q` gets the
    color `(1 - alpha) c0 + alpha c1` with `alpha = dot(q - p0, p1 - p0) / |p1 - p0|**2`
    clamped to `[0, 1]` (`alpha = 0` for a zero-length segment). Where segments overlap,
    the later one (larger index) wins; with `depth`, the nearest one wins and exact depth
    ties go to the later one. The result is deterministic.

    Memory and time are `O(N max(H, W))`. The image is differentiable in `c0`, `c1` and
    `image`; pixel positions are discrete and carry no gradient.

    **Arguments:**

    - `p0`, `p1`: `(N, 2)` integer pixel coordinates `(column, row)`, row 0 at the top. Each
        coordinate must lie in `[-2**28, 2**28)` (checked at run time: `set_input_checks`).
    - `c0`, `c1`: `(N, C)` float colors at `p0` and `p1`, of one dtype.
    - `resolution`: `(H, W)` Python ints. Keyword only argument.
    - `image`: optional `(H, W, C)` image to draw over, of the colors' dtype; zeros if
        omitted. Keyword only argument.
    - `mask`: optional `(N,)` bool; segments where it is False are not drawn. Keyword only
        argument.
    - `depth`: optional `(H, W)` float depth buffer, smaller is nearer. When given, `z0` and
        `z1` are required and a segment pixel is drawn only where
        `z - depth_bias < depth`, with `z = (1 - alpha) z0 + alpha z1` in `depth`'s
        dtype. Keyword only argument.
    - `z0`, `z1`: `(N,)` depths of the endpoints, of `depth`'s dtype. Keyword only
        arguments.
    - `depth_bias`: float or scalar float array (an array is traced, so changing it does
        not recompile) subtracted from segment depths in the depth test, e.g. a small
        positive value so a wireframe is not hidden by its own surface. Keyword only
        argument.

    **Returns:**

    Without `depth`: the `(H, W, C)` image. With `depth`: a tuple `(image, depth)` where the
    new `(H, W)` depth buffer equals `minimum(depth, z)` at each drawn pixel (`z` of the
    segment drawn there, without bias) and the input `depth` elsewhere.

    **Raises:**

    `ValueError` or `TypeError` (naming the argument) for wrong shapes or dtypes, and
    `ValueError` for a `resolution` that is not two positive ints of at most 16384, or for
    `z0`/`z1` given without `depth` or vice versa.
    """
    resolution = check_resolution(resolution)
    p0 = _check_array(p0, "p0", (None, 2), jnp.integer)
    n = p0.shape[0]
    p1 = _check_array(p1, "p1", (n, 2), jnp.integer)
    c0 = check_float_array(c0, "c0", (n, None))
    c1 = check_float_array(c1, "c1", c0.shape)
    _check_dtype("c1", c1.dtype, "c0", c0.dtype)
    image, depth = _check_targets(image, depth, resolution, c0.shape[1], c0.dtype, "c0")
    depth_bias = check_float_array(depth_bias, "depth_bias", ())
    if mask is None:
        mask = jnp.ones((n,), bool)
    else:
        mask = _check_array(mask, "mask", (n,), jnp.bool_)
    if depth is None:
        if z0 is not None or z1 is not None:
            raise ValueError("z0 and z1 are only used together with depth")
    else:
        if z0 is None or z1 is None:
            raise ValueError("depth requires the endpoint depths z0 and z1")
        z0 = check_float_array(z0, "z0", (n,))
        z1 = check_float_array(z1, "z1", (n,))
        _check_dtype("z0", z0.dtype, "depth", depth.dtype)
        _check_dtype("z1", z1.dtype, "depth", depth.dtype)
    bad = any_true((p0 < -_COORD_LIMIT) | (p0 >= _COORD_LIMIT) | (p1 < -_COORD_LIMIT) | (p1 >= _COORD_LIMIT))
    p0, p1 = error_if((p0, p1), bad, "p0 and p1 coordinates must lie in [-2**28, 2**28)")
    return _draw(
        p0.astype(jnp.int32), p1.astype(jnp.int32), c0, c1, mask, image, depth, z0, z1, depth_bias, resolution
    )


def _unique_edges(faces):
    """Triangle edges as sorted vertex pairs, each distinct edge marked once.

    **Arguments:**

    - `faces`: `(F, 3)` int32 vertex indices.

    **Returns:**

    `(edges, first)`: `(3F, 2)` int32 pairs `(lo, hi)` with `lo <= hi`, sorted
    lexicographically, and `(3F,)` bool, True for the first copy of each distinct pair.
    """
    e = jnp.concatenate([faces[:, :2], faces[:, 1:], faces[:, ::2]])
    lo, hi = jnp.minimum(e[:, 0], e[:, 1]), jnp.maximum(e[:, 0], e[:, 1])
    order = jnp.lexsort((hi, lo))
    lo, hi = lo[order], hi[order]
    first = (lo != jnp.roll(lo, 1)) | (hi != jnp.roll(hi, 1)) | (jnp.arange(lo.shape[0]) == 0)
    return jnp.stack([lo, hi], axis=-1), first


@checked_jit
def wireframe(
    pos_clip,
    faces,
    *,
    resolution,
    colors=None,
    image=None,
    depth=None,
    depth_bias=0.0,
):
    """Draws every distinct triangle edge of a mesh given in OpenGL clip space.

    Each edge shared by several faces is drawn once, from its lower to its higher vertex
    index, in order of the sorted `(lo, hi)` vertex pairs (later pairs win overlaps without
    `depth`). Edges are clipped against the near plane `z >= -w` in homogeneous clip space;
    edges entirely behind it are not drawn. The clipped endpoints are mapped to window
    coordinates `x_w = (x/w + 1) W/2`, `y_w = (1 - y/w) H/2` (row 0 at the top), clamped to
    `[-2**20, 2**20]` (this only bends edges whose window coordinates leave that range), and
    drawn with `draw_segments` between the pixels `(floor(x_w), floor(y_w))`. Colors are
    interpolated linearly in clip space by the near clip, then along the drawn segment;
    window depth is interpolated along the drawn segment, which is exact for a projected
    line up to the snapping of its endpoints to pixels.

    **Arguments:**

    - `pos_clip`: `(V, 4)` float clip-space positions `(x, y, z, w)`, finite (checked at run
        time).
    - `faces`: `(F, 3)` integer vertex indices in `[0, V)` (checked at run time).
    - `resolution`: `(H, W)` Python ints. Keyword only argument.
    - `colors`: optional `(V, C)` float per-vertex colors; white `(V, 3)` ones of
        `pos_clip`'s dtype if omitted. Keyword only argument.
    - `image`: optional `(H, W, C)` image to draw over, of the colors' dtype. Keyword only
        argument.
    - `depth`: optional `(H, W)` depth buffer in window depth `0.5 z/w + 0.5` (OpenGL
        default depth range: 0 at the near plane, 1 at the far plane), of `pos_clip`'s
        dtype. Edge pixels are drawn only where nearer, see `draw_segments`. Keyword only
        argument.
    - `depth_bias`: float or scalar float array subtracted from edge depths in the depth
        test; a small positive value (e.g. `1e-4`) keeps a wireframe visible on its own
        rasterized surface. Keyword only argument.

    **Returns:**

    Without `depth`: the `(H, W, C)` image. With `depth`: a tuple `(image, depth)`, the new
    depth buffer as described in `draw_segments`.

    **Raises:**

    `ValueError` or `TypeError` (naming the argument) for wrong shapes or dtypes, and
    `ValueError` for a `resolution` that is not two positive ints of at most 16384.
    """
    resolution = check_resolution(resolution)
    height, width = resolution
    pos_clip = check_float_array(pos_clip, "pos_clip", (None, 4))
    num_vertices = pos_clip.shape[0]
    faces = check_faces(faces)
    if colors is None:
        colors = jnp.ones((num_vertices, 3), pos_clip.dtype)
    else:
        colors = check_float_array(colors, "colors", (num_vertices, None))
    image, depth = _check_targets(image, depth, resolution, colors.shape[1], colors.dtype, "colors")
    depth_bias = check_float_array(depth_bias, "depth_bias", ())
    if depth is not None:
        _check_dtype("depth", depth.dtype, "pos_clip", pos_clip.dtype)
    pos_clip, faces = mesh_or_error(pos_clip, faces)
    edges, first = _unique_edges(faces)
    p, q = pos_clip[edges[:, 0]], pos_clip[edges[:, 1]]
    cp, cq = colors[edges[:, 0]], colors[edges[:, 1]]
    # Signed distance to the near plane z = -w; clip at the crossing p + t (q - p).
    dp, dq = p[:, 2] + p[:, 3], q[:, 2] + q[:, 3]
    crossing = (dp >= 0) != (dq >= 0)
    t = jnp.where(crossing, dp / jnp.where(crossing, dp - dq, 1), 0)[:, None]
    cut, c_cut = p + t * (q - p), cp + t.astype(colors.dtype) * (cq - cp)
    p, cp = jnp.where((dp >= 0)[:, None], p, cut), jnp.where((dp >= 0)[:, None], cp, c_cut)
    q, cq = jnp.where((dq >= 0)[:, None], q, cut), jnp.where((dq >= 0)[:, None], cq, c_cut)
    # Degenerate projections (w <= 0 after clipping, or x/w overflowing) are not drawn.
    ok = first & ((dp >= 0) | (dq >= 0)) & (p[:, 3] > 0) & (q[:, 3] > 0)

    def window(v):
        w = jnp.where(v[:, 3] > 0, v[:, 3], 1)
        xy = jnp.stack([(v[:, 0] / w + 1) * (width / 2), (1 - v[:, 1] / w) * (height / 2)], axis=-1)
        finite = jnp.all(jnp.isfinite(xy), axis=-1)
        pixel = jnp.floor(jnp.clip(jnp.where(finite[:, None], xy, 0), -_WINDOW_CLAMP, _WINDOW_CLAMP))
        return pixel.astype(jnp.int32), finite, 0.5 * v[:, 2] / w + 0.5

    pixel_p, finite_p, zp = window(p)
    pixel_q, finite_q, zq = window(q)
    mask = ok & finite_p & finite_q
    if depth is None:
        zp = zq = None
    return _draw(pixel_p, pixel_q, cp, cq, mask, image, depth, zp, zq, depth_bias, resolution)
