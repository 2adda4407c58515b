"""Q: how far are float32 barycentrics from float64, and how far was the cofactor form?

Per scene (`bench_raster.py`'s icospheres, and `tests/test_accuracy.py`'s patch of 2 px triangles
away from the image's centre): `rasterize`'s float32 `bary` against a float64 solve of `[x; y; w] mu =
s (x_ndc, y_ndc, 1)` on the same float32 inputs, at the same pixels; the cofactor form that
`rasterize` used up to 90fc776 (`lambda_i = xn a_i + yn b_i + c_i`, in numpy float32) on the same
pixels; and, for scale, how far rounding the inputs to float32 alone moves the float64 solve.
Prints a markdown table of the max, 99.9th percentile and median absolute errors.

Run: `python experiments/accuracy_bary.py` (`--size`, `--kinds`).
"""

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
import jaxraster as jr
from bench_raster import scene
from test_accuracy import _bary_float64, _patch


def clip_positions(kind: str):
    """`(V, 4)` clip-space positions in float64 (before rounding) and the faces."""
    if kind == "patch":
        pos, faces = _patch()
        return pos.astype(np.float64), faces
    pos, faces, _, vp = scene(kind)
    pos64 = np.concatenate([pos.astype(np.float64), np.ones((len(pos), 1))], 1)
    return pos64 @ vp.astype(np.float64).T, faces


def cofactor_bary(tri: np.ndarray, pixels, resolution) -> np.ndarray:
    """The cofactor form in float32: `lambda_i = xn a_i + yn b_i + c_i`, normalized."""
    h, w = resolution
    rows, cols = pixels
    xn = ((2 * cols.astype(np.float32) + 1) - w) / np.float32(w)
    yn = (h - (2 * rows.astype(np.float32) + 1)) / np.float32(h)
    x, y, ww = tri[..., 0], tri[..., 1], tri[..., 3]
    lam = []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        a = y[:, j] * ww[:, k] - y[:, k] * ww[:, j]
        b = x[:, k] * ww[:, j] - x[:, j] * ww[:, k]
        c = x[:, j] * y[:, k] - x[:, k] * y[:, j]
        lam.append(xn * a + yn * b + c)
    lam = np.stack(lam, -1)
    return lam / lam.sum(-1, keepdims=True)


def errors(got, want) -> str:
    e = np.abs(np.asarray(got, np.float64) - want).max(-1)
    return f"{e.max():.2g} | {np.percentile(e, 99.9):.2g} | {np.median(e):.2g}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--kinds", nargs="+", default=["ico3", "ico5", "ico6", "patch"])
    args = parser.parse_args()
    print("| scene | res | pixels | what | max | p99.9 | median |\n|---|---|---|---|---|---|---|")
    for kind in args.kinds:
        resolution = (256, 256) if kind == "patch" else (args.size, args.size)
        pos64, faces = clip_positions(kind)
        pos32 = pos64.astype(np.float32)
        frags = jax.jit(lambda p: jr.rasterize(p, faces, resolution=resolution))(jnp.asarray(pos32))
        ids, bary = np.asarray(frags.triangle_id), np.asarray(frags.bary)
        pixels, want = _bary_float64(pos32[faces], ids, resolution)
        _, exact = _bary_float64(pos64[faces], ids, resolution)
        rows = [("rasterize, float32", bary[pixels]),
                ("cofactor form (up to 90fc776), float32", cofactor_bary(pos32[faces][ids[pixels]], pixels, resolution)),
                ("float64 solve of the unrounded inputs", exact)]
        for what, got in rows:
            print(f"| {kind} | {resolution[0]}^2 | {len(want)} | {what} | {errors(got, want)} |")


if __name__ == "__main__":
    main()
