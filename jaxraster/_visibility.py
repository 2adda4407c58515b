"""Visibility: the winning sub-triangle of every pixel (coverage plus the hard z-test), no gradient.

Two resolvers give identical results (the tests hold them to it, bit for bit):

- `resolve_all_pairs`, the reference: every pixel against every live sub-triangle, in chunks.
  Cost O(pixels x triangles).
- `resolve_stream`, the default: each live sub-triangle's pixel bounding box is cut into jobs of 4
  rows by 8 columns, enumerated as a stream and processed a fixed-size block at a time; a block is
  tested and merged into the depth and id buffers by integer scatter-min (depths as `depth_key`s), a
  row window per job row. The stream runs in decreasing rank, so that a merge never has to forget a
  pixel's old id. Cost O(pixels + triangles + bounding-box pixels), each block O(block), memory
  O(pixels + triangles + block). The stream has no capacity to overflow: a `while_loop` runs as many
  blocks as the frame needs.

The winner of a pixel is the lexicographic minimum of (depth, rank) over the fragments covering its
centre with depth < 1 (the cleared buffer): strictly nearer wins, exact ties keep the lower rank.
Sub-triangles come slot-major, `slots` fan triangles per triangle (sub-triangle `s` is slot `s // T`
of triangle `s % T`, `T = S / slots`), and the rank orders them by triangle, then slot:
`rank(s) = (s % T) slots + s // T`.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._coverage import (
    SUBPIXEL,
    Edges,
    col_terms,
    inside_edge,
    nearest_edge_point,
    pixel_centres,
    plane_depth,
    plane_step,
    plane_sum,
    row_terms,
    tile_threshold,
)
from ._checks import error_if
from ._xla import any_true, computed_once, running_sum

_CHUNK_ELEMENTS = 2**22  # pixels x sub-triangles per chunk of the reference resolver
_BLOCK = (2**17, 2**20)  # candidate fragments per block of the stream resolver: 2 H W, clipped to this
_JOB = (4, 8)  # job of the stream resolver: pixel rows, columns (`tile_threshold`'s bound)
_NONE = jnp.iinfo(jnp.int32).max
_MAX_JOBS = 2.0**31  # per frame: job offsets are int32
_TOO_MANY = "more than 2^31 rasterization jobs in one frame: render in tiles"


def compact(mask: Bool[Array, " S"]) -> tuple[Int[Array, " S"], Int[Array, ""]]:
    """Indices of the true entries of `mask`, in order, padded with 0; and their count. O(S)."""
    pos = jnp.cumsum(mask, dtype=jnp.int32) - 1
    num = mask.shape[0]
    idx = jnp.zeros(num, jnp.int32).at[jnp.where(mask, pos, num)].set(jnp.arange(num, dtype=jnp.int32), mode="drop")
    return idx, pos[-1] + 1


def triangle_and_slot(s: Int[Array, "*N"], tris: int) -> tuple[Int[Array, "*N"], Int[Array, "*N"]]:
    """Triangle `s % T` and fan slot `s // T` of sub-triangles `s >= 0` (truncating division: for
    `s >= 0` the same, without the sign fix-up of Python's `%`)."""
    tris = jnp.asarray(tris, s.dtype)
    return jax.lax.rem(s, tris), jax.lax.div(s, tris)


def _rank(s: Int[Array, "*N"], tris: int, slots: int) -> Int[Array, "*N"]:
    """Tie rank of sub-triangles `s >= 0` (module docstring)."""
    triangle, slot = triangle_and_slot(s, tris)
    return triangle * slots + slot


def _unrank(rank: Int[Array, "*N"], tris: int, slots: int) -> Int[Array, "*N"]:
    """The sub-triangles of tie ranks `rank >= 0`: `_rank`'s inverse."""
    triangle = jax.lax.div(rank, jnp.asarray(slots, rank.dtype))
    return (rank - triangle * slots) * tris + triangle  # one division: its remainder by a product


def _divmod(q: Int[Array, "*N"], n: Int[Array, "*N"]) -> tuple[Int[Array, "*N"], Int[Array, "*N"]]:
    """`(q // n, q % n)` for `0 <= q <= 2^24` and `n >= 1` by one float32 division, truncated: integer
    division is many times slower on CPU. Exact: `q` and `n` are exact in float32, and the quotient's
    rounding error (at most `q/n 2^-24 <= 1/n`) never reaches the next integer, `1/n` or more away."""
    d = (q.astype(jnp.float32) / n.astype(jnp.float32)).astype(jnp.int32)
    return d, q - d * n


def resolve_all_pairs(edges: Edges, planes: Float[Array, "S 5"], live: Bool[Array, " S"], resolution, slots: int):
    """Reference resolver: `(H, W)` int32 winning sub-triangle per pixel, `-1` where none."""
    h, w = resolution
    num = live.shape[0]
    tris = num // slots
    chunk = max(1, min(num, _CHUNK_ELEMENTS // (h * w)))
    ranks, n_live = compact(live.reshape(slots, tris).T.reshape(-1))  # live sub-triangles in rank order
    order = _unrank(ranks, tris, slots)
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
        k = jnp.argmin(z, axis=0)  # first minimum: the lowest rank within the chunk
        z_min = jnp.take_along_axis(z, k[None], axis=0)[0]
        nearer = z_min < best_z  # chunks come in rank order: a tie keeps the earlier, lower rank
        return start + chunk, jnp.where(nearer, z_min, best_z), jnp.where(nearer, idx[k], best_id)

    init = (jnp.int32(0), jnp.ones((h, w), planes.dtype), jnp.full((h, w), -1, jnp.int32))
    _, _, best = jax.lax.while_loop(lambda s: s[0] < n_live, body, init)
    return best


def _pixel_boxes(x: Int[Array, "S 3"], y: Int[Array, "S 3"], resolution, margin=0):
    """Pixel-centre bounding boxes `(c0, r0, cols, rows)`, grown by `margin` units (1/256 px) on every
    side and clipped to the viewport (empty: 0 cols)."""
    h, w = resolution
    half = SUBPIXEL // 2
    # Written out: XLA on CPU reduces over a short last axis many times slower, in kernels of their own.
    low = lambda a: jnp.minimum(jnp.minimum(a[:, 0], a[:, 1]), a[:, 2])
    high = lambda a: jnp.maximum(jnp.maximum(a[:, 0], a[:, 1]), a[:, 2])
    # Pixel c is a candidate when its centre 256 c + 128 lies in [min x - margin, max x + margin].
    c0 = jnp.maximum(0, -((half - low(x) + margin) // SUBPIXEL))
    c1 = jnp.minimum(w - 1, (high(x) + margin - half) // SUBPIXEL)
    r0 = jnp.maximum(0, -((half - low(y) + margin) // SUBPIXEL))
    r1 = jnp.minimum(h - 1, (high(y) + margin - half) // SUBPIXEL)
    return c0, r0, jnp.maximum(c1 - c0 + 1, 0), jnp.maximum(r1 - r0 + 1, 0)


_WINDOWS = jax.lax.ScatterDimensionNumbers(
    update_window_dims=(1,), inserted_window_dims=(), scatter_dims_to_operand_dims=(0,)
)  # row windows along the last axis of the updates, one flat start index each
_DROP = jax.lax.GatherScatterMode.FILL_OR_DROP


def _gather_rows(buf: Int[Array, " P"], starts: Int[Array, "N 1"], tile: int) -> Int[Array, "N tile"]:
    """`(N, tile)`: the row windows of `tile` pixels at flat `starts` of `buf`; the dtype's maximum for
    a window past the end."""
    numbers = jax.lax.GatherDimensionNumbers(offset_dims=(1,), collapsed_slice_dims=(), start_index_map=(0,))
    fill = jnp.iinfo(buf.dtype).max
    return jax.lax.gather(buf, starts, numbers, (tile,), mode=_DROP, fill_value=fill)


def depth_key(z: Float[Array, "*N"]) -> Int[Array, "*N"]:
    """Depths `z >= 0` (or `inf`) as integers of the same order, their bits (int32 for float32, int64
    for float64): an integer scatter-min is several times faster than a float one on CPU. Negative
    depths (`-0.0`, `-inf`) map to `+0.0`'s key."""
    bits = jax.lax.bitcast_convert_type(z, jnp.int32 if z.dtype.itemsize == 4 else jnp.int64)
    return jnp.maximum(bits, 0)


def _merge(zbuf, idbuf, starts, z, rank):
    """Merge candidate fragments into the flat buffers (`H W + tile - 1` long): row windows of `tile`
    pixels at flat `starts` (`(N, 1)`, past the end where the row has none), depth keys `z` (`(N,
    tile)`, `depth_key`; that of `inf` where none) and the window's sub-triangle tie rank `rank` (`(N,
    1)`), lower than the rank of every fragment merged before (the stream comes in decreasing rank).
    Lexicographic minimum of (depth, rank) per pixel: the fragments at the pixel's new minimum depth
    keep the lowest rank, and beat the fragment stored before at that depth, of a higher rank. One
    index per window: XLA:CPU scatters and gathers a row window 2-3 times faster than its pixels one
    by one."""
    tile = z.shape[1]
    nearer = jax.lax.scatter_min(zbuf, starts, z, _WINDOWS, mode=_DROP)
    ranks = jnp.where(z == _gather_rows(nearer, starts, tile), rank, _NONE)
    return nearer, jax.lax.scatter_min(idbuf, starts, ranks, _WINDOWS, mode=_DROP)


def _merge_tiles(state, members, edges: Edges, planes, resolution, slots, floor=None, reach2=None):
    """Merge the fragments of the sub-triangles in `members`, cut into jobs of `_JOB = (rows, columns)`
    pixels, into the flat depth and rank buffers `state` (`_buffers`).

    Jobs are enumerated as a stream (a triangle whose bounding box spans n tiles contributes n jobs),
    `block // (rows columns)` jobs per loop iteration (`block`: `2 H W` clipped to `_BLOCK`, as merging
    a block costs O(block + H W)). Within a job the edge functions and the depth plane are separable:
    each edge's exact value at the job's first centre becomes an int32 threshold (`tile_threshold`),
    the depth plane's terms are formed per row and per column, and each candidate costs three int32
    comparisons and two additions.

    With `floor` (flat depth and rank buffers of a previous layer), only fragments whose key
    (depth, rank) is lexicographically greater than the pixel's floor count: the next layer. With
    `reach2` (squared pixels), a fragment is also produced at centres outside the triangle within
    `sqrt(reach2)` of one of its edges (soft coverage's support), with the depth of the triangle's
    point nearest to the centre.

    Returns the two buffers and whether the frame has more than `_MAX_JOBS` jobs (then it merges
    nothing; the caller raises).
    """
    h, w = resolution
    tile_h, tile_w = _JOB
    num = members.shape[0]
    margin = 0 if reach2 is None else jnp.ceil(jnp.sqrt(reach2) * SUBPIXEL).astype(jnp.int32)
    block = min(max(2 * h * w, _BLOCK[0]), _BLOCK[1])
    tris = num // slots
    most_tiles = -(-w // tile_w) * -(-h // tile_h)  # jobs of a member: its box is within the viewport

    # Without clipping, the rows past fan slot 0 are all dead, and only slot 0's rows are enumerated
    # (O(F), not O(S)): `n` slots per triangle.
    n_slots = jnp.where(any_true(members[tris:]), slots, 1) if slots > 1 else 1

    def enumerate_chunk(c, carry):
        """Append the members among the sub-triangles of rank order `p` in `(n - 1 - c) T ..< (n - c) T`
        (`p = triangle n + slot`), in decreasing `p`, to the members in order, `idx`, with the running
        count of their jobs, `ends`."""
        idx, ends, n_members, n_jobs, n_jobs_float = carry
        p = ((n_slots - c) * tris - 1 - jnp.arange(tris)).astype(jnp.int32)
        s = jnp.where(n_slots == 1, p, _unrank(p, tris, slots))  # with all slots, p is the rank
        e = jax.tree.map(lambda a: a[s], edges)
        _, _, cols, box_rows = _pixel_boxes(e.xa, e.ya, resolution, margin)
        tiles = -(-cols // tile_w) * -(-box_rows // tile_h)
        member = members[s] & (tiles > 0)  # every member has a job
        count = jnp.where(member, tiles, 0)  # jobs per member
        # One running sum for both the members' places and their jobs' ends (each sum is kernels of
        # its own), and the members moved to their places in one scatter.
        place, end = running_sum(jnp.stack([member.astype(jnp.int32), count]), most_tiles)
        rows = jnp.broadcast_to(jnp.array([0, _NONE], jnp.int32), (tris, 2))  # past the last member: no end
        rows = rows.at[jnp.where(member, place - 1, tris)].set(jnp.stack([s, n_jobs + end], axis=1), mode="drop")
        # In bounds: before chunk c come at most c T members.
        idx = jax.lax.dynamic_update_slice(idx, rows[:, 0], (n_members,))
        ends = jax.lax.dynamic_update_slice(ends, rows[:, 1], (n_members,))
        n_float = jnp.sum(count, dtype=jnp.float32)
        return idx, ends, n_members + place[-1], n_jobs + end[-1], n_jobs_float + n_float

    jobs = max(1, block // (tile_h * tile_w))
    # `ends` past the last member: `_NONE`, `jobs` of them beyond the `S` rows for the block's slice.
    ends = jnp.full(num + jobs, _NONE, jnp.int32)
    start = (jnp.zeros(num, jnp.int32), ends, jnp.int32(0), jnp.int32(0), jnp.float32(0))
    idx, ends, n_members, n_jobs, n_jobs_float = jax.lax.fori_loop(0, n_slots, enumerate_chunk, start)
    # int32 job offsets: refuse (rather than wrap around) beyond 2^31 jobs per frame. The caller checks
    # `too_many` outside the loops that this may run in (`resolve_layers`).
    too_many = n_jobs_float > _MAX_JOBS - 4 * block
    total = jnp.where(too_many, 0, n_jobs)
    assert tile_h <= 4 and tile_h + tile_w <= 12, "tile_threshold holds for i <= 3 rows, i + j <= 10 steps"
    # Index ranges made in the loop body where they are used: closed over, each would be a loop operand
    # in memory, a kernel of its own.
    job_slots = lambda: jnp.arange(jobs, dtype=jnp.int32)
    steps = lambda: tuple(jnp.arange(n, dtype=jnp.int32)[None, :] for n in _JOB)  # rows, columns

    def block_jobs(first, open_at_first):
        """The jobs `first ..< first + jobs` of the members from `open_at_first` on (the member of job
        `first`), one value each: sub-triangle, first pixel column and row, their ends, the edges'
        directions and thresholds at the first centre (`tile_threshold`; `(jobs, 3)`, the three edges in
        one array: an array is a kernel), and the depth plane; and the member of job `first + jobs`."""
        # The member each job belongs to: mark where the members after the one open at `first` start
        # (a block of `jobs` jobs meets at most `jobs` of them; the end of one is the start of the
        # next), count the starts up to each job, offset by the open one.
        slot = job_slots()
        opens = jax.lax.dynamic_slice(ends, (open_at_first,), (jobs,)) - first  # members open + 1 + slot, > 0
        starts = jnp.zeros(jobs, jnp.int32).at[opens].set(1, mode="drop")
        t = jnp.minimum(open_at_first + running_sum(starts, 1), num - 1)
        # The next block's open member: the last job's, or the one after it where that job is its last
        # (every member has a job). Carried, not searched: a search is a loop of kernels of its own.
        open_next = t[-1] + (ends[t[-1]] <= first + jobs)
        s = idx[t]
        q = first + slot - jnp.where(t > 0, ends[jnp.maximum(t - 1, 0)], 0)  # job number within its triangle
        # q <= 2^24 on every job in the frame (boxes are clipped to the viewport); padding jobs past
        # the end may exceed it, and are masked by `col_end`.
        e = jax.tree.map(lambda a: a[s], edges)
        c0, r0, cols, rows = _pixel_boxes(e.xa, e.ya, resolution, margin)  # per job: no table to gather
        tile_row, tile_col = _divmod(q, jnp.maximum(-(-cols // tile_w), 1))
        col0, row0 = c0 + tile_w * tile_col, r0 + tile_h * tile_row
        col_end = jnp.where(first + slot < total, c0 + cols, 0)
        px0, py0 = SUBPIXEL * col0 + SUBPIXEL // 2, SUBPIXEL * row0 + SUBPIXEL // 2
        dx, dy, owns = e.dx, e.dy, e.owns
        thresholds = tile_threshold(dx, dy, px0[:, None] - e.xa, py0[:, None] - e.ya, owns)
        return (s, col0, row0, col_end, r0 + rows, dx, dy, thresholds, planes[s]), open_next

    def job_terms(job):
        """Per job, its sub-triangle, the flat starts of its `tile_h` row windows (`_merge`; past the end
        where a row is outside the box), the separable terms of the edge tests, `(jobs, 3, tile_h)` and
        `(jobs, 3, tile_w)` for the three edges (`inside(i, j) = rows_k[i] > cols_k[j]`, from
        `dx i - dy j > T`; `T` on the shorter side, in int32 range), and those of the depth plane. Outside
        the box, edge 0's terms are int32's extremes, which no in-box term reaches (`tile_threshold`):
        the box test is edge 0's, with no arrays of its own (each array in memory is a kernel). With
        `reach2`, also the `(jobs, tile_h)` pixel rows and `(jobs, tile_w)` columns and whether they are
        in the box."""
        s, col0, row0, col_end, row_end, dx, dy, thresholds, plane = job
        step_r, step_c = steps()
        col, row = col0[:, None] + step_c, row0[:, None] + step_r
        ok_row, ok_col = row < row_end[:, None], col < col_end[:, None]
        edge0 = np.array([True, False, False])[None, :, None]  # a constant: an array would be a kernel
        rows_k = dx[..., None] * step_r[:, None] - thresholds[..., None]
        rows_k = jnp.where(edge0 & ~ok_row[:, None, :], jnp.iinfo(jnp.int32).min, rows_k)
        cols_k = jnp.where(edge0 & ~ok_col[:, None, :], jnp.iinfo(jnp.int32).max, dy[..., None] * step_c[:, None])
        # Row windows: job row i starts at flat pixel (row0 + i) W + col0. Its pixels past the box's (or
        # the image's) last column hold `inf`.
        starts = jnp.where(ok_row, row * w + col0[:, None], h * w + tile_w)
        dz_col = plane_step(plane[:, 1, None], plane[:, 3, None], col.astype(plane.dtype) + 0.5)
        dz_row = plane_step(plane[:, 2, None], plane[:, 4, None], row.astype(plane.dtype) + 0.5)
        extras = () if reach2 is None else (row, col, ok_row, ok_col)
        return s, starts, rows_k, cols_k, plane, dz_col, dz_row, *extras

    def block_candidates(job):
        """The block's candidates as row windows (`_merge`): depths `(jobs tile_h, tile_w)`, `inf` where
        none (outside, not nearer than the cleared buffer, or not behind the floor); flat starts and
        ranks `(jobs tile_h, 1)`."""
        s, starts, rows_k, cols_k, plane, dz_col, dz_row, *extras = job
        inside = rows_k[:, 0, :, None] > cols_k[:, 0, None, :]
        for k in (1, 2):
            inside &= rows_k[:, k, :, None] > cols_k[:, k, None, :]
        z = plane_sum(plane[:, 0, None, None], dz_col[:, None, :], dz_row[:, :, None])
        if reach2 is not None:  # outside: the depth of the nearest point of the triangle
            row, col, ok_row, ok_col = extras
            corner = lambda a, k: a[s, k, None, None].astype(plane.dtype) / SUBPIXEL  # (jobs, 1, 1), pixels
            d2, qx, qy = nearest_edge_point(
                [corner(edges.xa, k) for k in range(3)], [corner(edges.ya, k) for k in range(3)],
                (col.astype(plane.dtype) + 0.5)[:, None, :], (row.astype(plane.dtype) + 0.5)[:, :, None],
            )
            near = ok_row[:, :, None] & ok_col[:, None, :] & ~inside & (d2 <= reach2)
            z = jnp.where(near, plane_depth(plane[:, None, None, :], qx, qy), z)
            inside |= near
        starts = starts.reshape(-1, 1)
        rank = _rank(s, num // slots, slots)
        keep = inside & (z < 1)  # strictly nearer than the cleared buffer
        key = depth_key(z)
        if floor is not None:
            key_floor, rank_floor = (_gather_rows(a, starts, tile_w).reshape(z.shape) for a in floor)
            keep &= (key > key_floor) | ((key == key_floor) & (rank[:, None, None] > rank_floor))
        none = depth_key(jnp.array(jnp.inf, z.dtype))
        return jnp.where(keep, key, none).reshape(-1, tile_w), starts, jnp.repeat(rank, tile_h)[:, None]

    def body(carry):
        first, open_at_first, zbuf, idbuf = carry
        # Two stages computed once into memory: fused into their consumers, the thresholds' exact
        # products would be recomputed per row and column of a job, and the candidates per scatter of
        # the merge. The job terms, the operands of the candidates' stage, are in memory too (per job
        # row and column): the integer ones recomputed per candidate inside it, the frame took 18% longer.
        job, open_next = computed_once(block_jobs, first, first, open_at_first)
        z, starts, rank = computed_once(block_candidates, first, job_terms(job))
        return (first + jobs, open_next, *_merge(zbuf, idbuf, starts, z, rank))

    start = (jnp.int32(0), jnp.int32(0), *state)  # job 0 is member 0's
    return *jax.lax.while_loop(lambda c: c[0] < total, body, start)[2:], too_many


def _buffers(pixels: int, dtype, depth=1, rank=_NONE):
    """Flat depth-key (`depth_key`) and rank buffers filled with `depth` and `rank` (default: cleared),
    with `_JOB[1] - 1` cells of padding at the end for the last row's windows."""
    key = depth_key(jnp.array(depth, dtype))
    return jnp.full(pixels + _JOB[1] - 1, key), jnp.full(pixels + _JOB[1] - 1, rank, jnp.int32)


def resolve_stream(edges: Edges, planes: Float[Array, "S 5"], live: Bool[Array, " S"], resolution, slots: int):
    """Stream resolver: `(H, W)` int32 winning sub-triangle per pixel, `-1` where none.

    Every live sub-triangle's pixel bounding box is cut into `_JOB` jobs. (Several job sizes,
    each in a loop of its own, waste fewer candidates but measured slower here and compile far
    longer: one loop per size.)
    """
    h, w = resolution
    _, ranks, too_many = _merge_tiles(_buffers(h * w, planes.dtype), live, edges, planes, resolution, slots)
    # Through the check's output, so that the check stays in the program.
    ranks = jnp.where(error_if(too_many, too_many, _TOO_MANY), _NONE, ranks[: h * w])
    return jnp.where(ranks == _NONE, -1, _unrank(ranks, live.shape[0] // slots, slots)).reshape(h, w)


def resolve_layers(
    edges: Edges, planes: Float[Array, "S 5"], live: Bool[Array, " S"], resolution, slots: int, layers: int,
    reach2=None,
) -> Int[Array, "K H W"]:
    """Depth peeling: `(K, H, W)` int32, the sub-triangles of the `K = layers` nearest fragments of every
    pixel in order of (depth, rank), `-1` past the last. Layer 0 is `resolve_stream`'s result, bit for bit.

    Layer k is a stream pass that keeps only fragments behind layer k - 1's key; passes stop as soon as
    one finds nothing. With `reach2`, fragments include soft coverage's support (`_merge_tiles`).
    """
    h, w = resolution
    fresh = _buffers(h * w, planes.dtype)

    def peel(carry, _):
        floor, more = carry
        z, ids, too_many = jax.lax.cond(
            more,
            lambda: _merge_tiles(fresh, live, edges, planes, resolution, slots, floor, reach2),
            lambda: (*fresh, jnp.bool_(False)),
        )
        return ((z, ids), any_true(ids != _NONE)), (ids, too_many)

    start = _buffers(h * w, planes.dtype, 0, -1)  # (depth 0, rank -1): below every fragment's key
    _, (ranks, too_many) = jax.lax.scan(peel, (start, jnp.bool_(True)), length=layers)
    too_many = any_true(too_many)
    ranks = jnp.where(error_if(too_many, too_many, _TOO_MANY), _NONE, ranks[:, : h * w])
    return jnp.where(ranks == _NONE, -1, _unrank(ranks, live.shape[0] // slots, slots)).reshape(layers, h, w)
