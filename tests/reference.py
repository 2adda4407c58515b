"""Independent references for the tests: plain Python / numpy float64, written to be obviously right."""

import math
from fractions import Fraction

import numpy as np

SUB = 256


def stable_mul_np(a, b):
    """numpy twin of `jaxraster._safe.stable_mul`: four exact partial products, summed in order."""
    a, b = np.broadcast_arrays(np.asarray(a), np.asarray(b, dtype=np.asarray(a).dtype))
    # float64: the high part rounded to 26 bits (27 dropped), float32: truncated to 12 (12 dropped).
    ints, drop, half = (np.int64, 27, 1 << 26) if a.dtype == np.float64 else (np.int32, 12, 0)
    mask = ints(~((1 << drop) - 1))
    def high(v):
        bits = np.ascontiguousarray(v).view(ints)
        rounded = ((bits + ints(half)) & mask).view(v.dtype)
        return np.where(np.isinf(rounded), (bits & mask).view(v.dtype), rounded)  # overflow: truncated

    ah, bh = high(a), high(b)
    al, bl = a - ah, b - bh
    return ((ah * bh + ah * bl) + al * bh) + al * bl


def snap_np(pos_clip, resolution):
    """Window coordinates in 1/256 px, replicating the library's float ops in numpy (same dtype)."""
    h, w = resolution
    p = np.asarray(pos_clip)
    one = p.dtype.type(1)
    x = p[:, 0] / p[:, 3]
    y = p[:, 1] / p[:, 3]
    xs = np.round(stable_mul_np(x + one, p.dtype.type(w * SUB // 2)))
    ys = np.round(stable_mul_np(one - y, p.dtype.type(h * SUB // 2)))
    return xs.astype(np.int64), ys.astype(np.int64)


def scanline_triangle(xs, ys, resolution):
    """Pixels covered by one snapped triangle, by a scanline fill: per row, the span between edges.

    `xs`, `ys`: three Python ints (1/256 px). Pixel centres (256 c + 128, 256 r + 128). A centre on a
    left edge (going up the screen) or a top edge (horizontal, interior below) is inside; on a right
    or bottom edge it is outside. Returns a boolean (H, W) mask.
    """
    h, w = resolution
    mask = np.zeros((h, w), bool)
    x = [int(v) for v in xs]
    y = [int(v) for v in ys]
    area2 = (x[1] - x[0]) * (y[2] - y[0]) - (y[1] - y[0]) * (x[2] - x[0])
    if area2 == 0:
        return mask
    if area2 < 0:  # make the interior lie on the positive side of every edge
        x = [x[0], x[2], x[1]]
        y = [y[0], y[2], y[1]]
    edges = [(0, 1), (1, 2), (2, 0)]
    for r in range(h):
        py = SUB * r + SUB // 2
        if py < min(y) or py > max(y):
            continue
        lo, hi = None, None
        empty = False
        for a, b in edges:
            dx, dy = x[b] - x[a], y[b] - y[a]
            if dy == 0:
                if y[a] == py and dx < 0:  # bottom edge on this row: not owned
                    empty = True
                continue
            if not min(y[a], y[b]) <= py <= max(y[a], y[b]):
                continue
            xi = x[a] + Fraction((py - y[a]) * dx, dy)
            if dy < 0:  # left edge: owns ties
                lo = xi if lo is None else max(lo, xi)
            else:  # right edge
                hi = xi if hi is None else min(hi, xi)
        if empty or lo is None or hi is None:
            continue
        c0 = max(0, math.ceil((lo - SUB // 2) / SUB))  # 256 c + 128 >= lo
        c1 = min(w - 1, math.ceil((hi - SUB // 2) / SUB) - 1)  # 256 c + 128 < hi
        if c0 <= c1:
            mask[r, c0 : c1 + 1] = True
    return mask


def scanline_masks(pos_clip, faces, resolution):
    """(F, H, W) coverage of each triangle alone (all vertices must have w > 0, inside the guard band)."""
    xs, ys = snap_np(pos_clip, resolution)
    return np.stack([scanline_triangle(xs[f], ys[f], resolution) for f in np.asarray(faces)])


def ray_cast(tri_clip, resolution, offset=(0.0, 0.0)):
    """Float64 visibility of one clip-space triangle at pixel centres (+ offset px): inside the
    triangle, in front of the near plane and before the far plane. Returns (mask, window depth)."""
    h, w = resolution
    t = np.asarray(tri_clip, np.float64)
    m = t[:, [0, 1, 3]].T  # columns: (x, y, w) of each vertex
    c, r = np.meshgrid(np.arange(w) + 0.5 + offset[0], np.arange(h) + 0.5 + offset[1])
    p = np.stack([2 * c / w - 1, 1 - 2 * r / h, np.ones_like(c)], -1)
    if abs(np.linalg.det(m)) < 1e-300:
        return np.zeros((h, w), bool), np.ones((h, w))
    q = p @ np.linalg.inv(m).T  # (H, W, 3)
    s = q.sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = q / s[..., None]
        wp = 1 / s
        zp = mu @ t[:, 2]
        inside = (s > 0) & np.all(mu >= 0, -1) & (zp + wp >= 0) & (zp < wp)
        depth = np.where(inside, 0.5 * zp / wp + 0.5, 1.0)
    return inside, depth


def stable_ray_cast(tri_clip, resolution, eps=0.02):
    """`ray_cast` at the centre and four offsets of `eps` px: (mask, stable) where `stable` marks
    pixels whose five samples agree (far from any edge, so snapping cannot change them)."""
    base, _ = ray_cast(tri_clip, resolution)
    stable = np.ones_like(base)
    for off in [(eps, 0), (-eps, 0), (0, eps), (0, -eps)]:
        stable &= ray_cast(tri_clip, resolution, off)[0] == base
    return base, stable
