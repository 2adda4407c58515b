"""Visibility: the winning sub-triangle of every pixel (coverage plus the hard z-test), no gradient.

Two resolvers give identical results (the tests hold them to it, bit for bit):

- `resolve_all_pairs`, the reference: every pixel against every live sub-triangle, in chunks.
  Cost O(pixels x triangles).
- `resolve_stream`, the default: each live sub-triangle's pixel bounding box is enumerated as a
  stream of candidate fragments, cut into fixed-size blocks; a block is tested and merged into the
  depth and id buffers by scatter-min. Cost O(pixels + triangles + bounding-box pixels), memory
  O(pixels + triangles + block). The stream has no capacity to overflow: a `while_loop` runs as many
  blocks as the frame needs. Sub-triangles whose bounding box is small enough that every edge
  function fits in int32 take plain integer products; the others take the exact limb products.

The winner of a pixel is the lexicographic minimum of (depth, sub-triangle index) over the fragments
covering its centre with depth < 1 (the cleared buffer): strictly nearer wins, exact ties keep the lower
index, independent of the order in which fragments are visited.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._coverage import (
    SUBPIXEL,
    Edges,
    col_terms,
    inside_edge,
    mul_exact,
    pixel_centres,
    plane_depth,
    row_terms,
)

_CHUNK_ELEMENTS = 2**22  # pixels x sub-triangles per chunk of the reference resolver
_BLOCK = 2**16  # candidate fragments per block of the stream resolver
_NONE = jnp.iinfo(jnp.int32).max


def compact(mask: Bool[Array, " S"]) -> tuple[Int[Array, " S"], Int[Array, ""]]:
    """Indices of the true entries of `mask`, in order, padded with 0; and their count. O(S)."""
    pos = jnp.cumsum(mask, dtype=jnp.int32) - 1
    num = mask.shape[0]
    idx = jnp.zeros(num, jnp.int32).at[jnp.where(mask, pos, num)].set(jnp.arange(num, dtype=jnp.int32), mode="drop")
    return idx, pos[-1] + 1


def resolve_all_pairs(edges: Edges, planes: Float[Array, "S 5"], live: Bool[Array, " S"], resolution):
    """Reference resolver: `(H, W)` int32 winning sub-triangle per pixel, `-1` where none."""
    h, w = resolution
    num = live.shape[0]
    chunk = max(1, min(num, _CHUNK_ELEMENTS // (h * w)))
    order, n_live = compact(live)
    order = jnp.concatenate([order, jnp.zeros(-num % chunk, jnp.int32)])
    rows, cols = jnp.arange(h, dtype=jnp.int32), jnp.arange(w, dtype=jnp.int32)
    xc, yc = pixel_centres(resolution, planes.dtype)

    def body(state):
        start, best_z, best_id = state
        idx = jax.lax.dynamic_slice(order, (start,), (chunk,))
        alive = start + jnp.arange(chunk) < n_live
        e = jax.tree.map(lambda a: a[idx], edges)
        r, c = row_terms(e, rows), col_terms(e, cols)
        inside = alive[:, None, None]
        for k in range(3):
            inside &= inside_edge(
                (r[0][:, k, :, None], r[1][:, k, :, None]),
                (c[0][:, k, None, :], c[1][:, k, None, :]),
                e.owns[:, k, None, None],
            )
        z = jnp.where(inside, plane_depth(planes[idx][:, None, None, :], xc[None], yc[None]), jnp.inf)
        k = jnp.argmin(z, axis=0)  # first minimum: the lowest index within the chunk
        z_min = jnp.take_along_axis(z, k[None], axis=0)[0]
        nearer = z_min < best_z  # chunks come in index order: a tie keeps the earlier, lower index
        return start + chunk, jnp.where(nearer, z_min, best_z), jnp.where(nearer, idx[k], best_id)

    init = (jnp.int32(0), jnp.ones((h, w), planes.dtype), jnp.full((h, w), -1, jnp.int32))
    _, _, best = jax.lax.while_loop(lambda s: s[0] < n_live, body, init)
    return best


def _pixel_boxes(x: Int[Array, "S 3"], y: Int[Array, "S 3"], resolution):
    """Pixel-centre bounding boxes `(c0, r0, cols, rows)` clipped to the viewport (empty: 0 cols)."""
    h, w = resolution
    half = SUBPIXEL // 2
    # Pixel c is a candidate when its centre 256 c + 128 lies in [min x, max x].
    c0 = jnp.maximum(0, -((half - jnp.min(x, axis=1)) // SUBPIXEL))
    c1 = jnp.minimum(w - 1, (jnp.max(x, axis=1) - half) // SUBPIXEL)
    r0 = jnp.maximum(0, -((half - jnp.min(y, axis=1)) // SUBPIXEL))
    r1 = jnp.minimum(h - 1, (jnp.max(y, axis=1) - half) // SUBPIXEL)
    return c0, r0, jnp.maximum(c1 - c0 + 1, 0), jnp.maximum(r1 - r0 + 1, 0)


def _small_enough(x: Int[Array, "S 3"], y: Int[Array, "S 3"]) -> Bool[Array, " S"]:
    """Whether every edge function inside the vertex bounding box fits in int32: |E| <= 2 bw bh."""
    bw = (jnp.max(x, axis=1) - jnp.min(x, axis=1)).astype(jnp.float32)
    bh = (jnp.max(y, axis=1) - jnp.min(y, axis=1)).astype(jnp.float32)
    return bw * bh < 2.0**29


def _covered(e: Edges, px: Int[Array, " B"], py: Int[Array, " B"], exact: bool) -> Bool[Array, " B"]:
    """Coverage of pixel centres `(px, py)` (1/256 px units) by the per-candidate edges `e` `(B, 3)`."""
    inside = jnp.ones(px.shape, bool)
    for k in range(3):
        rows_dy, cols_dx = py - e.ya[:, k], px - e.xa[:, k]
        if exact:
            row, col = mul_exact(e.dx[:, k], rows_dy), mul_exact(e.dy[:, k], cols_dx)
            inside &= inside_edge(row, col, e.owns[:, k])
        else:
            edge = e.dx[:, k] * rows_dy - e.dy[:, k] * cols_dx
            inside &= (edge > 0) | ((edge == 0) & e.owns[:, k])
    return inside


def _stream_class(state, members, x, y, edges, planes, resolution, exact: bool):
    """Merge the fragments of the sub-triangles in `members` into `state = (zbuf, idbuf)`."""
    h, w = resolution
    num = members.shape[0]
    c0, r0, cols, rows = _pixel_boxes(x, y, resolution)
    idx, _ = compact(members)
    count = jnp.where(members[idx], cols[idx] * rows[idx], 0)  # padding entries have count 0
    ends = jnp.cumsum(count)
    starts = ends - count
    # int32 candidate offsets: refuse (rather than wrap around) beyond 2^31 candidates per frame.
    too_many = jnp.sum(count.astype(jnp.float32)) > 2.0**31 - 4 * _BLOCK
    total = eqx.error_if(ends[-1], too_many, "more than 2^31 candidate fragments in one frame: render in tiles")
    block = jnp.arange(_BLOCK, dtype=jnp.int32)
    slots = jnp.arange(num, dtype=jnp.int32)

    def body(carry):
        first, zbuf, idbuf = carry
        # Which compacted triangle each candidate of the block belongs to: mark the starts that fall
        # in the block, take the running maximum; slot 0 gets the triangle open at `first`.
        opens = (starts > first) & (starts < first + _BLOCK) & (count > 0)
        mark = jnp.zeros(_BLOCK, jnp.int32).at[jnp.where(opens, starts - first, _BLOCK)].set(slots, mode="drop")
        mark = mark.at[0].set(jnp.searchsorted(ends, first, side="right").astype(jnp.int32))
        t = jnp.minimum(jax.lax.cummax(mark), num - 1)
        s = idx[t]
        local = first + block - starts[t]
        valid = first + block < total
        col = c0[s] + local % jnp.maximum(cols[s], 1)
        row = r0[s] + local // jnp.maximum(cols[s], 1)
        e = jax.tree.map(lambda a: a[s], edges)
        px, py = SUBPIXEL * col + SUBPIXEL // 2, SUBPIXEL * row + SUBPIXEL // 2
        hit = valid & _covered(e, px, py, exact)
        z = plane_depth(planes[s], col.astype(planes.dtype) + 0.5, row.astype(planes.dtype) + 0.5)
        hit &= z < 1  # the cleared buffer: only strictly nearer fragments count
        z = jnp.where(hit, z, jnp.inf)
        pixel = jnp.where(hit, row * w + col, h * w)
        before = zbuf.at[pixel].get(mode="fill", fill_value=jnp.inf)
        zbuf = zbuf.at[pixel].min(z, mode="drop")
        after = zbuf.at[pixel].get(mode="fill", fill_value=jnp.inf)
        # A pixel whose depth improved forgets its old id; then the block's fragments at the new
        # minimum depth (including ties with the stored fragment) take the lowest index.
        idbuf = idbuf.at[jnp.where(after < before, pixel, h * w)].set(_NONE, mode="drop")
        idbuf = idbuf.at[jnp.where(z == after, pixel, h * w)].min(s, mode="drop")
        return first + _BLOCK, zbuf, idbuf

    return jax.lax.while_loop(lambda c: c[0] < total, body, (jnp.int32(0), *state))[1:]


def resolve_stream(edges: Edges, planes: Float[Array, "S 5"], live: Bool[Array, " S"], resolution):
    """Stream resolver: `(H, W)` int32 winning sub-triangle per pixel, `-1` where none."""
    h, w = resolution
    x, y = edges.xa, edges.ya  # the snapped vertices (in edge order)
    small = _small_enough(x, y)
    state = (jnp.ones(h * w, planes.dtype), jnp.full(h * w, _NONE, jnp.int32))
    state = _stream_class(state, live & small, x, y, edges, planes, resolution, exact=False)
    zbuf, idbuf = _stream_class(state, live & ~small, x, y, edges, planes, resolution, exact=True)
    return jnp.where(idbuf == _NONE, -1, idbuf).reshape(h, w)
