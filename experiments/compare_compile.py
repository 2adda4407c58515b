"""Q: does a change shorten the first call, or slow the frame? Two source trees, compared in one process.

This VM's speed swings by 2x within minutes, more than most changes move a compile time, so fresh
processes taken in turn need many samples. Here each tree's jaxraster lowers `bench_raster.py`'s
forward pass in a subprocess of its own, and this process then compiles the lowered programs in turn,
`--rounds` times, and runs them in turn, 10 frames at a time: both see the same spell of the machine.

- Compile: the program as `rasterize` builds it (with its host-callback checks). XLA's wall and CPU
  seconds, median and minimum, and the median over rounds of each round's CPU seconds over the first
  tree's in the same round (the steadiest measure here).
- Frames: the program lowered with `set_input_checks("nan")` (the same checks without host callbacks,
  which a program compiled from its text cannot call; no check fires on the benchmark's scene). Median
  and 25th percentile, and whether every tree gives the first tree's output, bit for bit.
- `--vjp`: the benchmark's VJP program (the gradient of an L2 image loss with respect to the vertex
  colours and the light) instead of the forward pass; "same frame" compares the colours' gradient.
  `--vjp geometry`: the gradient with respect to the vertex positions too (what a shape fit compiles);
  "same frame" compares the positions' gradient.
- `--options KEY=VALUE ...` (repeatable): a set of XLA compile options (as `jax.jit(...,
  compiler_options=...)`); each tree is then compiled and run without options and with each set, a row
  each.

Tracing and lowering are timed once per tree, in its subprocess.

Run: `python experiments/compare_compile.py --trees ../main . --rounds 12` (`--kind`, `--size`,
`--no-clip` as in `profile_compile.py`; `--vjp`; `--options`; `--frame-rounds` for more frames than
compiles). It uses JAX's private compile entry points (`jax._src`).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def dump(tree: str, out: str, kind: str, size: int, clip: bool, vjp: str | None) -> None:
    """In a subprocess: lower the forward pass (or its VJP) with the jaxraster of `tree`, with the input
    checks of `$CHECKS`, and write its text to `out`."""
    sys.path.insert(0, str(Path(tree).resolve()))
    sys.path.insert(1, str(Path(__file__).parent))
    import jax

    import jaxraster
    from bench_raster import forward_pass, vjp_program

    assert Path(jaxraster.__file__).resolve().is_relative_to(Path(tree).resolve()), jaxraster.__file__
    jaxraster.set_input_checks(os.environ["CHECKS"])
    shade, inputs, _, _ = forward_pass(kind, size, clip)
    if vjp == "geometry":
        import jax.numpy as jnp

        fn = jax.grad(lambda *a: jnp.mean(shade(*a) ** 2), argnums=(0, 1, 2))
    elif vjp:
        fn, inputs = vjp_program(shade, inputs[0], size), inputs[1:]
    else:
        fn = shade
    t0 = time.perf_counter()
    traced = jax.jit(fn).trace(*inputs)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    Path(out).write_text(lowered.as_text())
    print(json.dumps({"trace_s": t1 - t0, "lower_s": t2 - t1}))


def lowered_text(tree: str, out: Path, args, checks: str) -> dict:
    """Run `dump` for `tree` in a fresh process with `set_input_checks(checks)`; its trace and lower seconds."""
    cmd = [sys.executable, __file__, "--dump", tree, str(out), "--kind", args.kind, "--size", str(args.size)]
    cmd += (["--no-clip"] if args.no_clip else []) + (["--vjp", args.vjp] if args.vjp else [])
    done = subprocess.run(cmd, env=dict(os.environ, CHECKS=checks), capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"lowering with {tree} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def option_value(text: str):
    """A compile option's value from the command line: bool, int, float or str, as `jax.jit` takes them."""
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trees", nargs="+", help="source trees, each holding jaxraster/")
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--frame-rounds", type=int, help="rounds of frames, 10 per program each (default: --rounds)")
    parser.add_argument("--kind", default="ico5")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--no-clip", action="store_true")
    parser.add_argument("--vjp", nargs="?", const="colors", choices=["colors", "geometry"],
                        help="the VJP program instead of the forward pass (`geometry`: positions too)")
    parser.add_argument("--options", nargs="+", action="append", default=[], metavar="KEY=VALUE",
                        help="a set of XLA compile options (repeatable)")
    parser.add_argument("--dump", nargs=2, metavar=("TREE", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.dump:
        return dump(*args.dump, args.kind, args.size, not args.no_clip, args.vjp)
    if not args.trees:
        parser.error("--trees is required")

    import jax
    from jax._src import compiler, xla_bridge
    from jax._src.interpreters import mlir
    from jax._src.lib import xla_client
    from jax._src.lib.mlir import ir

    sys.path.insert(0, str(Path(__file__).parent))
    import jaxraster
    from bench_raster import forward_pass

    jaxraster.reuse_freed_memory()
    backend = xla_bridge.get_backend("cpu")
    devices = xla_client.DeviceList(tuple(backend.local_devices()[:1]))

    option_sets = [{}] + [{k: option_value(v) for k, v in (o.split("=", 1) for o in group)} for group in args.options]

    def compile_text(text, overrides):
        with mlir.make_ir_context():
            options = compiler.get_compile_options(1, 1, env_options_overrides=overrides)
            return backend.compile_and_load(ir.Module.parse(text), devices, options)

    with tempfile.TemporaryDirectory() as tmp:
        trees, texts, overrides = {}, {}, {}  # by row: trace and lower seconds, program texts, options
        for i, tree in enumerate(args.trees):
            timed = lowered_text(tree, Path(tmp, f"{i}.mlir"), args, "raise")
            lowered_text(tree, Path(tmp, f"{i}.nan.mlir"), args, "nan")
            text = Path(tmp, f"{i}.mlir").read_text(), Path(tmp, f"{i}.nan.mlir").read_text()
            for group, row_options in zip([[]] + args.options, option_sets):
                row = " ".join([tree, *group])
                trees[row], texts[row], overrides[row] = timed, text, row_options

    _, inputs, _, _ = forward_pass(args.kind, args.size, not args.no_clip)
    inputs = [jax.device_put(a) for a in (inputs[1:] if args.vjp == "colors" else inputs)]
    compiles = {tree: [] for tree in trees}
    for _ in range(args.rounds):
        for tree in trees:
            t0, c0 = time.perf_counter(), time.process_time()
            compile_text(texts[tree][0], overrides[tree])
            compiles[tree].append((time.perf_counter() - t0, time.process_time() - c0))
    runs = {tree: compile_text(texts[tree][1], overrides[tree]) for tree in trees}
    frames = {tree: np.asarray(exe.execute(inputs)[0]) for tree, exe in runs.items()}
    times = {tree: [] for tree in trees}
    for _ in range(args.frame_rounds or args.rounds):
        for tree, exe in runs.items():
            for _ in range(10):
                t0 = time.perf_counter()
                exe.execute(inputs)[0].block_until_ready()
                times[tree].append(time.perf_counter() - t0)

    # Each round's compile against the first tree's in the same round: steadier than the medians on a
    # VM whose speed drifts between rounds.
    first_tree = next(iter(trees))
    ratios = {tree: [b[1] / a[1] for a, b in zip(compiles[first_tree], compiles[tree])] for tree in trees}
    clip = ("" if args.no_clip else " clip=True") + (f" VJP ({args.vjp})" if args.vjp else " forward")
    print(f"{args.kind} {args.size}^2{clip}, {args.rounds} rounds, {len(trees)} programs in turn\n")
    print("| tree | trace s | lower s | XLA s (median, min) | XLA CPU s (median) | XLA CPU / first tree's, same round "
          "(median) | frame ms (median, p25) | same frame |")
    print("|---|---|---|---|---|---|---|---|")
    for tree, (t, c) in ((tree, zip(*compiles[tree])) for tree in trees):
        t, c, ms = list(t), list(c), 1e3 * np.asarray(times[tree])
        print(
            f"| {tree} | {trees[tree]['trace_s']:.2f} | {trees[tree]['lower_s']:.2f} | {statistics.median(t):.2f}, "
            f"{min(t):.2f} | {statistics.median(c):.2f} | {statistics.median(ratios[tree]):.3f} | "
            f"{np.median(ms):.2f}, {np.percentile(ms, 25):.2f} | {np.array_equal(frames[tree], frames[first_tree])} |"
        )


if __name__ == "__main__":
    main()
