"""Q: does a frame cost more at a face count just past a multiple of 8 than the work it adds?

XLA:CPU ran the set-up's per-triangle loops several times slower on an odd face count (at 81,921
faces the whole frame at 64^2 took about 1.8 times as long as at 81,920), and `rasterize` now pads the
triangles to a multiple of 8. This compiles `bench_raster.py`'s forward pass (rasterize + interpolate +
diffuse shading) on an icosphere and on it plus 1 to `--most` small triangles (`ico6+k`), all in this
process, times them in turn, and prints the median frames and their ratio to the icosphere's.
`experiments/compare_compile.py --trees <before> . --kind ico6+1` compares the same scene against an
earlier library.

Run: `python experiments/bench_face_count.py --kind ico6 --size 64`
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_raster import forward_pass  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--kind", default="ico6")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--most", type=int, default=4, help="extra triangles: 0 to this many")
    parser.add_argument("--rounds", type=int, default=30, help="rounds of 4 frames per scene")
    args = parser.parse_args()
    import jax

    import jaxraster as jr

    jr.reuse_freed_memory()
    programs = {}
    for k in range(args.most + 1):
        shade, inputs, faces, _ = forward_pass(f"{args.kind}+{k}" if k else args.kind, args.size)
        fn = jax.jit(shade)
        jax.block_until_ready(fn(*inputs))
        programs[len(faces)] = (fn, inputs)
    times = {n: [] for n in programs}
    for _ in range(args.rounds):
        for n, (fn, inputs) in programs.items():
            for _ in range(4):
                t = time.perf_counter()
                jax.block_until_ready(fn(*inputs))
                times[n].append(time.perf_counter() - t)
    first = np.median(times[min(times)])
    print(f"{args.kind} + k small triangles at {args.size}^2, medians of {4 * args.rounds} frames in turn\n")
    print("| faces | faces mod 8 | frame ms (median) | 25th percentile | ratio |")
    print("|---|---|---|---|---|")
    for n, t in times.items():
        print(f"| {n} | {n % 8} | {np.median(t) * 1e3:.2f} | {np.percentile(t, 25) * 1e3:.2f} | {np.median(t) / first:.2f} |")


if __name__ == "__main__":
    main()
