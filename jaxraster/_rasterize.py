"""rasterize(): which triangle covers each pixel centre, with perspective-correct barycentrics and depth.

The pipeline, per call:

1. gather the triangles' clip-space vertices and clip them (`_clip.py`) into fans of sub-triangles;
2. snap the sub-triangles to 1/256 pixel and set up exact integer edge functions (`_coverage.py`);
3. resolve visibility (coverage plus a hard z-test) with no gradient, giving each pixel the index of
   its winning sub-triangle;
4. compute, differentiably and only for the winners, barycentrics with respect to the *original*
   triangle (2D homogeneous rasterization, Olano and Greer 1997) and window depth.

Step 3 streams candidate fragments (`_visibility.resolve_stream`); `rasterize_reference` runs the
same pipeline with the all-pairs reference resolver, the oracle of the tests.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._checks import check_faces, check_float_array, check_resolution, checked_jit, error_if, mesh_or_error
from ._clip import (
    MAX_SUB, clip_mask, clip_polygons, constrained_vertices, cull_mask, fan_corners, unclipped_polygons,
)
from ._coverage import SUBPIXEL, Edges, depth_plane, pixel_centres, plane_depth, setup_edges, snap
from ._safe import safe_div, stable_mul
from ._visibility import resolve_all_pairs, resolve_stream, triangle_and_slot
from ._xla import any_true, computed_once, count_true, with_derivative_of

_CLIP_CHUNK = 512  # triangles per clipping step (`_sub_triangles`)
_GROUP = 16  # steps per group of the set-up loop: a group with nothing to clip is skipped at once
# The triangles are padded to a multiple of this: XLA:CPU ran the set-up's per-triangle loops several
# times slower on an odd count (the orientation's: 1.8 ms at 81,921 triangles, 0.2 ms at 81,920).
_FACE_MULTIPLE = 8


class Fragments(eqx.Module):
    """Per-pixel output of `rasterize`, for an image of `(H, W)` pixels, row 0 at the top.

    - `triangle_id`: `(H, W)` int32 index into `faces` of the visible triangle, `-1` on background.
    - `bary`: `(H, W, 3)` perspective-correct barycentrics with respect to the vertices of
      `faces[triangle_id]`, in that order; zeros on background.
    - `bary_screen`: `(H, W, 3)` screen-affine barycentrics (what `noperspective` interpolation uses);
      zeros on background.
    - `depth`: `(H, W)` window depth in `[0, 1]` (`0.5 z/w + 0.5`); `1.0` on background.
    """

    triangle_id: Int[Array, "H W"]
    bary: Float[Array, "H W 3"]
    bary_screen: Float[Array, "H W 3"]
    depth: Float[Array, "H W"]


class _SubTriangles(eqx.Module):
    """Clipped fan triangles. Triangle `f` is clipped to a polygon of up to 8 vertices, cut into a fan
    of `MAX_SUB` slots; the `S = MAX_SUB F` sub-triangles are slot-major, `s = k F + f` is slot `k`
    (corners `0, k + 1, k + 2`) of triangle `f`. A triangle that needs no clipping is its own polygon
    and slot 0, its other slots are dead; one wholly outside a clip plane is its own polygon, dead in
    every slot. Ties between sub-triangles go to the lower `(triangle, slot)`.
    Without clipping (`clip=False`) there is one slot, the triangle: `S = F`."""

    vertices: Float[Array, "F*8 7"]  # polygon vertices: clip-space position, barycentrics w.r.t. the triangle
    window: Float[Array, "F*8 3"]  # their float window coordinates (x_w, y_w, z_w), unsnapped
    live: Bool[Array, " S"]  # exists, nonzero snapped area, not culled, touches the viewport
    edges: Edges
    plane: Float[Array, "S 5"]  # depth plane (`depth_plane`)

    @property
    def slots(self) -> int:
        """Fan slots per triangle: `MAX_SUB`, or 1 without clipping."""
        return self.live.shape[0] // (self.vertices.shape[0] // 8)

    def corner_rows(self, s: Int[Array, "*N"]) -> list[Int[Array, "*N"]]:
        """Rows of `vertices` and `window` holding the three corners of sub-triangles `s >= 0`."""
        f, k = triangle_and_slot(s, self.vertices.shape[0] // 8)
        return [8 * f, 8 * f + k + 1, 8 * f + k + 2]


def _window(clip: Float[Array, "*S 4"], resolution: tuple[int, int]) -> Float[Array, "*S 3"]:
    """Clip space to float window coordinates `(x_w, y_w, z_w)`; `w = 0` maps to NDC 0."""
    h, w = resolution
    x, y, z = (safe_div(clip[..., i], clip[..., 3]) for i in range(3))
    # stable_mul: the same bits in every program (XLA may otherwise distribute and fuse into FMAs).
    half_w, half_h = jnp.full_like(x, w / 2), jnp.full_like(y, h / 2)
    return jnp.stack([stable_mul(x + 1, half_w), stable_mul(1 - y, half_h), z * 0.5 + 0.5], axis=-1)


def _sub_triangles(tri_clip: Float[Array, "F 3 4"], resolution: tuple[int, int], cull_backfaces: bool, clip: bool):
    h, w = resolution
    num = tri_clip.shape[0]

    def fan_setup(corners, win, valid):  # (R, 3, 4) clip-space corners, (R, 3, 3) their window: R rows
        def snapped():
            ndc = [safe_div(corners[..., i], corners[..., 3]) for i in (0, 1)]
            return snap(*jax.lax.stop_gradient(ndc), resolution)

        # In memory: fused, each of the edge table's six corners and the live flag snapped again, in one
        # kernel whose code XLA:CPU took 0.2-0.3 s of CPU to compile (docs/speed.md, "Compile time follows ...").
        x, y = computed_once(snapped, corners)
        edges, area_sign = setup_edges(x, y)
        # Each corner compared: a reduction over the 3 corners would be a slow kernel of its own.
        on_screen = (
            ((x[:, 0] >= 0) | (x[:, 1] >= 0) | (x[:, 2] >= 0))
            & ((x[:, 0] <= SUBPIXEL * w) | (x[:, 1] <= SUBPIXEL * w) | (x[:, 2] <= SUBPIXEL * w))
            & ((y[:, 0] >= 0) | (y[:, 1] >= 0) | (y[:, 2] >= 0))
            & ((y[:, 0] <= SUBPIXEL * h) | (y[:, 1] <= SUBPIXEL * h) | (y[:, 2] <= SUBPIXEL * h))
        )
        # Back faces are clockwise on screen (OpenGL's default front face is counter-clockwise).
        facing = area_sign < 0 if cull_backfaces else area_sign != 0
        return valid & facing & on_screen, edges, depth_plane(win)

    # Triangles wholly outside one clip plane (behind the camera, say) are dead without clipping.
    seen = ~cull_mask(tri_clip, resolution)
    outside = clip_mask(tri_clip, resolution) & seen  # the triangles that clipping cuts
    if not clip:  # one slot per triangle: no clipping, no dead slots, a third fewer kernels
        # Each stage in memory: fused, the window would be recomputed per column of the depth plane.
        polygons = unclipped_polygons(tri_clip)[0]
        window = computed_once(lambda: _window(tri_clip, resolution), tri_clip)
        live, edges, plane = computed_once(lambda: fan_setup(tri_clip, window, seen), tri_clip)
        unused = jnp.zeros((num, 8 - 3, 3), window.dtype)  # window of the polygons' unused vertices
        window = jnp.concatenate([window, unused], axis=1)
        message = "a triangle needs clipping (it crosses the near plane or the guard band): use clip=True"
        live = error_if(live, any_true(outside), message)
        return _SubTriangles(polygons.reshape(-1, 7), window.reshape(-1, 3), live, edges, plane)

    # The loop runs without derivatives: differentiated, its steps' residuals and their transpose took
    # 0.7 s of a position gradient's 2 s of tracing at 20k faces. The polygons' derivatives come from
    # their vertices' constraints after it (`constrained_vertices`), and the depth's from `_fragments`.
    differentiable, tri_clip = tri_clip, jax.lax.stop_gradient(tri_clip)
    polygons, _, marks = unclipped_polygons(tri_clip)  # step 0's polygons: the triangles
    # One set-up for every row, in a loop of steps of `rows` rows each: step 0 sets up every triangle
    # as itself (fan slot 0; the other slots stay dead), step i >= 1 clips chunk i - 1 of the triangles
    # that need it, sorted to the front (clipping costs microseconds per triangle; a triangle that needs
    # none would come back unchanged, bit for bit), and sets up all their fan slots. The steps past the
    # clipped triangles do nothing. A set-up of its own for the clipped fans compiled as long again.
    chunk = min(_CLIP_CHUNK, -(-num // MAX_SUB))  # its fans fit in a step's rows
    rows = max(num, MAX_SUB * chunk)
    n_sub = MAX_SUB * num  # table rows: every fan slot of every triangle
    groups = -(-(1 + -(-num // chunk)) // _GROUP)
    n_clip = count_true(outside)
    # The triangles to clip first, each part in index order: a sort, not a running sum (a few kernels,
    # not a chain of them), run only where some need clipping. One operand of distinct int32 keys, not
    # `argsort`'s stable sort of (flag, index) pairs: 0.5 against 4.6 ms at 20k triangles.
    iota = jnp.arange(num, dtype=jnp.int32)

    def sort():
        order = jax.lax.sort(jnp.where(outside, 0, num) + iota)
        return jnp.where(order >= num, order - num, order)

    order = jax.lax.cond(n_clip > 0, sort, lambda: iota)
    place = jnp.arange(groups * _GROUP * chunk, dtype=jnp.int32)
    order = jnp.where(place < n_clip, jnp.pad(order, (0, place.shape[0] - num)), num)  # `F`: padding, dropped
    active = lambda i: (i == 0) | ((i - 1) * chunk < n_clip)
    pad = lambda a: jnp.pad(a, [(0, rows - a.shape[0])] + [(0, 0)] * (a.ndim - 1))

    def step_rows(i):
        """`rows` fan triangles, their clip-space corners and whether they exist, and the polygons they
        come from."""
        f = jax.lax.dynamic_slice_in_dim(order, (i - 1) * chunk, chunk)

        def triangles():
            return pad(tri_clip), pad(seen), jnp.zeros((chunk, 8, 7), tri_clip.dtype), jnp.zeros((chunk, 8), jnp.int32)

        def clipped():
            poly, count, poly_marks = clip_polygons(tri_clip.at[f].get(mode="fill", fill_value=0), resolution)
            # All fan slots in the step's rows (slot-major): a loop over them costs kernels of its own.
            fans = jnp.concatenate([fan_corners(poly[..., :4], jnp.int32(k)) for k in range(MAX_SUB)])
            exists = (jnp.arange(MAX_SUB)[:, None] + 2 < count[None, :]).reshape(-1)
            return pad(fans), pad(exists), poly, poly_marks

        return f, jax.lax.cond(i == 0, triangles, clipped)

    def step(i, state):
        def run(state):
            f, (corners, exists, poly, poly_marks) = step_rows(i)
            # In memory: fused, the window would be recomputed per column of the depth plane.
            win = computed_once(lambda: _window(corners, resolution), corners)
            table = fan_setup(corners, win, exists)

            # The table rows that the step's rows go to, one scatter for every step (a write in a cond's
            # branch copied the whole tables first, and each branch's write was kernels of its own): slot
            # 0 of each triangle at step 0, the fan slots of the clipped triangles after it (slot-major);
            # past the end, dropped, for padding.
            drop = n_sub
            slot_rows = jnp.arange(MAX_SUB, dtype=jnp.int32)[:, None] * num
            fans = jnp.where(f[None, :] < num, slot_rows + f[None, :], drop).reshape(-1)
            fans = jnp.pad(fans, (0, rows - fans.shape[0]), constant_values=drop)
            row = jnp.arange(rows, dtype=jnp.int32)
            target = jnp.where(i == 0, jnp.where(row < num, row, drop), fans)
            tables, polygons, window, marks = state
            put = lambda a, at, new: a.at[at].set(new, mode="drop", unique_indices=True)  # distinct rows
            tables = jax.tree.map(lambda a, new: put(a, target, new), tables, table)

            def put_polygons(polygons, window, marks):  # the clipped triangles' polygons, window, constraints
                window = put(window, f, _window(poly[..., :4], resolution))
                return put(polygons, f, poly), window, put(marks, f, poly_marks)

            def put_window(polygons, window, marks):  # step 0: the triangles' window
                return polygons, jax.lax.dynamic_update_slice_in_dim(window, win[:num], 0, 0), marks

            return tables, *jax.lax.cond(i == 0, put_window, put_polygons, polygons, window, marks)

        return jax.lax.cond(active(i), run, lambda a: a, state)

    def group(g, state):  # `_GROUP` steps, skipped at once where none is active
        steps = lambda state: jax.lax.fori_loop(0, _GROUP, lambda j, state: step(g * _GROUP + j, state), state)
        return jax.lax.cond(active(g * _GROUP), steps, lambda a: a, state)

    # The tables, every row dead: `fan_setup`'s types, written out (`jax.eval_shape` of it would trace
    # it once more, 40-60 ms of tracing).
    dead = jnp.zeros(n_sub, bool), Edges(jnp.zeros((n_sub, 2, 3), jnp.int32)), jnp.zeros((n_sub, 5), tri_clip.dtype)
    # The polygons, their window (step 0 writes the triangles') and their vertices' constraints are
    # only read by `bary_screen`, soft coverage and derivatives: where nobody reads them, XLA drops them
    # from the loop.
    window = jnp.zeros((num, 8, 3), tri_clip.dtype)
    (live, edges, plane), polygons, window, marks = jax.lax.fori_loop(0, groups, group, (dead, polygons, window, marks))

    def exact(tri_clip, marks):  # the polygons and their window as functions of the triangles
        vertices = constrained_vertices(tri_clip, marks, resolution)
        return vertices, _window(vertices[..., :4], resolution)

    polygons, window = with_derivative_of(exact, (polygons, window), differentiable, marks)
    return _SubTriangles(polygons.reshape(-1, 7), window.reshape(-1, 3), live, edges, plane)


def _fragments(
    sub_id: Int[Array, "H W"], tri_clip: Float[Array, "F 3 4"], sub: _SubTriangles, resolution
) -> Fragments:
    """Differentiable per-pixel barycentrics and depth of the winning (sub-)triangles.

    Per-triangle values are gathered one column at a time: XLA on CPU fuses such gathers into the
    per-pixel arithmetic (gathers of (H, W, 3, k) blocks are many times slower), and the columns of an
    output that nobody reads are never gathered.
    """
    h, w = resolution
    hit = sub_id >= 0
    s = jnp.where(hit, sub_id, 0)
    f, _ = triangle_and_slot(s, tri_clip.shape[0])
    xc, yc = pixel_centres(resolution, tri_clip.dtype)
    xn, yn = (2 * xc - w) / w, (h - 2 * yc) / h  # NDC of pixel centres, correctly rounded
    # Cramer's rule on [x; y; w] lambda = (xn, yn, 1): perspective-correct barycentrics, valid for any w.
    # With the vertices taken relative to the pixel centre, u_i = (x_i - xn w_i, y_i - yn w_i), it is
    # lambda_i = u_j x u_k ((i, j, k) cyclic): the sub-triangles' areas, as in screen space. The
    # cofactor form xn a_i + yn b_i + c_i is the same in exact arithmetic, but its terms are the size
    # of the vertices' coordinates and cancel down to the triangle's: in float32 a small triangle away
    # from the centre came out up to 3e-3 off; now 5e-7 (experiments/accuracy_bary.py,
    # tests/test_accuracy.py). Here the error is that of u.
    # The corners' (x, y, w) as `(3, 3, F)` rows, one kernel: gathers from them are contiguous.
    xyw = computed_once(lambda: jnp.stack([tri_clip[:, :, c].T for c in (0, 1, 3)], 1), tri_clip)

    def lambdas():
        u = [(x[f] - xn * ww[f], y[f] - yn * ww[f]) for x, y, ww in xyw]
        cross = lambda j, k: u[j][0] * u[k][1] - u[k][0] * u[j][1]
        return jnp.stack([cross((i + 1) % 3, (i + 2) % 3) for i in range(3)])

    # In (3, H, W) memory: fused into the stacked output, each channel would gather and compute all three
    # again (for the normalizing sum). Keyed on `tri_clip`, as `area` below.
    lam = computed_once(lambdas, tri_clip)
    total = lam[0] + lam[1] + lam[2]
    bary = jnp.stack([safe_div(lam_i, total) for lam_i in lam], axis=-1)
    # Screen-affine barycentrics inside the sub-triangle (areas of the sub-triangles the pixel centre
    # cuts it into), mapped back to the original triangle through its vertices' barycentrics vb.
    corners = sub.corner_rows(s)
    ex = [sub.window[:, 0][c] - xc for c in corners]
    ey = [sub.window[:, 1][c] - yc for c in corners]
    # In (3, H, W) memory: fused into the (H, W, 3) output, each of its channels would gather and compute
    # all three again (for the normalizing sum). Keyed on `tri_clip`, not on the ids: under
    # `rasterize_layers`' vmap over layers it stays a `cond`, compiled as in `rasterize`.
    cross = lambda i, j: ex[i] * ey[j] - ex[j] * ey[i]
    area = computed_once(lambda: jnp.stack([cross((i + 1) % 3, (i + 2) % 3) for i in range(3)]), tri_clip)
    total = area[0] + area[1] + area[2]
    screen = [safe_div(area[i], total) for i in range(3)]
    vb = [[sub.vertices[:, 4 + m][c] for m in range(3)] for c in corners]
    bary_screen = jnp.stack([screen[0] * vb[0][m] + screen[1] * vb[1][m] + screen[2] * vb[2][m] for m in range(3)], -1)
    # The depth plane's value (the z-test's), with the derivative of z / w at the triangle's point seen
    # through the pixel, `sum(lambda z) / sum(lambda w)`: exact through clipping, whose set-up has none.
    depth = plane_depth(jnp.stack([sub.plane[:, m][s] for m in range(5)], axis=-1), xc, yc)
    z, ww = ([tri_clip[:, i, c][f] for i in range(3)] for c in (2, 3))
    dot = lambda lam, a: lam[0] * a[0] + lam[1] * a[1] + lam[2] * a[2]
    depth = with_derivative_of(lambda lam, z, ww: 0.5 * safe_div(dot(lam, z), dot(lam, ww)) + 0.5, depth, lam, z, ww)
    return Fragments(
        triangle_id=jnp.where(hit, f, -1),
        bary=jnp.where(hit[..., None], bary, 0),
        bary_screen=jnp.where(hit[..., None], bary_screen, 0),
        depth=jnp.where(hit, depth, 1),
    )


@checked_jit
def rasterize(
    pos_clip: Float[ArrayLike, "V 4"],
    faces: Int[ArrayLike, "F 3"],
    *,
    resolution: tuple[int, int],
    cull_backfaces: bool = False,
    clip: bool = True,
) -> Fragments:
    """Rasterize triangles with OpenGL's coverage rules and a hard z-buffer.

    Coverage is exact: window coordinates snapped to 1/256 pixel, pixel centres sampled, edge
    functions evaluated in integer arithmetic, ties broken by the top-left rule, so a closed mesh covers
    every pixel exactly once. Triangles are clipped to the near plane in clip space; fragments at or
    beyond the far plane fail the depth test. The depth buffer starts at 1 and a fragment wins when it
    is strictly nearer, so exact ties keep the lower triangle id.

    **Arguments:**

    - `pos_clip`: `(V, 4)` float clip-space vertex positions (OpenGL: NDC = xyz / w in `[-1, 1]`).
    - `faces`: `(F, 3)` int32 vertex indices. Both windings are drawn unless `cull_backfaces`.
    - `resolution`: `(H, W)` static ints. Keyword only.
    - `cull_backfaces`: drop triangles that are clockwise on screen (OpenGL's default culling with
      counter-clockwise front faces). Keyword only.
    - `clip`: clip to the near plane and the guard band (default). `False` compiles a smaller
      program without the clipping branch (a first call about a third shorter; the same frames, bit
      for bit) for scenes that need no clipping: no triangle crosses the near plane or the band
      `GUARD_PX = 2^17` pixels around the viewport. (A triangle wholly behind the near plane, or
      wholly past the band, is dropped either way.) A frame with a triangle that needs clipping then
      raises a runtime error (also under `jit`), never a wrong image. Keyword only.

    **Returns:** `Fragments`. `bary` and `depth` are differentiable in `pos_clip` (visibility held
    fixed); `triangle_id` is not.

    NaN or inf positions and out-of-range face indices raise a runtime error (also under `jit`), or
    mark the outputs (`set_input_checks`).
    """
    return _rasterize(pos_clip, faces, resolution, cull_backfaces, clip, resolve_stream)


@checked_jit
def rasterize_reference(
    pos_clip: Float[ArrayLike, "V 4"],
    faces: Int[ArrayLike, "F 3"],
    *,
    resolution: tuple[int, int],
    cull_backfaces: bool = False,
    clip: bool = True,
) -> Fragments:
    """`rasterize` with the O(pixels x triangles) reference resolver: the same output, bit for bit."""
    return _rasterize(pos_clip, faces, resolution, cull_backfaces, clip, resolve_all_pairs)


def _setup(pos_clip, faces, resolution, cull_backfaces, clip) -> tuple[Float[Array, "F 3 4"], _SubTriangles]:
    """Checked inputs to `(tri_clip, sub-triangles)`, the input of every resolver."""
    for name, flag in (("cull_backfaces", cull_backfaces), ("clip", clip)):
        if not isinstance(flag, bool):
            raise TypeError(f"{name} must be a bool, got {flag!r}")
    pos_clip = check_float_array(pos_clip, "pos_clip", (None, 4))
    faces = check_faces(faces)
    pos_clip, faces = mesh_or_error(pos_clip, faces)
    # Padded to a multiple of `_FACE_MULTIPLE` triangles (at least one) with degenerate ones, all
    # corners 0: no area, never live, so no id refers to them.
    padded = max(1, -(-faces.shape[0] // _FACE_MULTIPLE)) * _FACE_MULTIPLE
    tri_clip = jnp.pad(pos_clip[faces], [(0, padded - faces.shape[0]), (0, 0), (0, 0)])
    sub = _sub_triangles(tri_clip, resolution, cull_backfaces, clip)
    return tri_clip, sub


def _rasterize(pos_clip, faces, resolution, cull_backfaces, clip, resolve) -> Fragments:
    resolution = check_resolution(resolution)
    tri_clip, sub = _setup(pos_clip, faces, resolution, cull_backfaces, clip)
    edges, frozen = jax.lax.stop_gradient((sub.edges, sub.plane))
    sub_id = resolve(edges, frozen, sub.live, resolution, sub.slots)
    return _fragments(sub_id, tri_clip, sub, resolution)
