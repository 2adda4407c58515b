"""Q: where does the first call's time go? Tracing, lowering and XLA's compile, by region of the program.

Compiles `bench_raster.py`'s forward pass (rasterize + interpolate + diffuse shading) for one scene in
this process, with XLA's compile under `jax.profiler`, and prints:

- the wall seconds of tracing, lowering, XLA's compile and the first run, and XLA's CPU seconds
  (its compile runs on every core);
- the kernels of the compiled program (fusions and other ops that run code: XLA:CPU compiles each
  fusion into an LLVM module of its own, about 10 ms each however small);
- per region of the program (a kernel's `op_name` path, its last `--depth` components dropped: the
  jitted functions, loops and branches it sits in), the kernels and their `FusionCompiler` time, the
  first step of each kernel's compile. The time after it (LLVM's codegen) is not attributed to kernels in
  the profile; it is printed in total.

Compare programs by the kernel counts, which do not depend on the machine's load. Wall times on a
shared VM vary by 2x within minutes: compare them only in alternating fresh processes.

Run: `python experiments/profile_compile.py --out out/profile_compile --kind ico5 --size 512`
(`--no-clip` for `rasterize(..., clip=False)`). Writes `profile_compile.json` there.
"""

import argparse
import collections
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import jax

import jaxraster

sys.path.insert(0, str(Path(__file__).parent))
from bench_raster import forward_pass  # noqa: E402

# Ops that run no kernel of their own on XLA:CPU (control flow runs its branches' and bodies' kernels).
_NO_KERNEL = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while", "conditional", "call"}
_PUBLIC = set(dir(jaxraster))  # jaxraster's own jitted functions, kept in a region's path


def kernels(hlo: str) -> list[tuple[str, str, str]]:
    """`(name, op, op_name)` of every kernel in an optimized HLO module's text (not the instructions
    inside fusions)."""
    out = []
    for computation in re.split(r"\n(?=\S)", hlo):
        head = computation.split("\n", 1)[0]
        if "fused_computation" in head.split("(")[0] or head.startswith(("%wrapped", "HloModule")):
            continue  # the body of a fusion, not a kernel
        for line in computation.split("\n")[1:]:
            m = re.search(r"%(\S+) = (?:\([^=]*?\)|\S+) ([a-z][a-z\-]*)\(", line)
            if m and m.group(2) not in _NO_KERNEL:
                name = re.search(r'op_name="([^"]+)"', line)
                out.append((m.group(1), m.group(2), name.group(1) if name else "?"))
    return out


def region(op_name: str, depth: int) -> str:
    """The jaxraster functions, loops and branches of an `op_name` path, shortened: the path without
    its last `depth` components, the outer `jit(...)` of the whole program and jnp's own jitted helpers
    (`jit(_where)`, `jit(cumsum)`, ...); a scan's body as `scan`, a loop's as `loop`, branch k of a
    cond as `branchk`."""
    if op_name == "?":
        return "(no op_name: XLA's copies and zero fills)"
    parts = op_name.split("/")[1:]
    parts = parts[: max(len(parts) - depth, 1)]
    parts = [p for p in parts if not (p.startswith("jit(") and p[4:-1] not in _PUBLIC)]
    path = "/".join(parts).replace("while/body/closed_call", "scan").replace("while/body", "loop")
    path = path.replace("while/cond", "loop-test")
    return re.sub(r"cond/branch_(\d+)_fun", r"branch\1", path) or "(top level)"


def compile_events(trace_dir: str) -> dict[str, list[dict]]:
    """The profile's complete events by name (the Perfetto trace that `jax.profiler` writes)."""
    (path,) = Path(trace_dir).rglob("*.trace.json.gz")
    events = collections.defaultdict(list)
    for event in json.load(gzip.open(path))["traceEvents"]:
        if event.get("ph") == "X":
            events[event["name"]].append(event)
    return events


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/profile_compile"))
    parser.add_argument("--kind", default="ico5", help="a scene of bench_raster.py (ico2-ico6, quad, ico5floor, ...)")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--no-clip", action="store_true", help="rasterize(..., clip=False)")
    parser.add_argument("--depth", type=int, default=1, help="op_name components dropped per region")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    shade, inputs, _, _ = forward_pass(args.kind, args.size, clip=not args.no_clip)
    jax.block_until_ready(inputs)
    t0 = time.perf_counter()
    traced = jax.jit(shade).trace(*inputs)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    cpu0 = time.process_time()
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            compiled = lowered.compile()
            t3, cpu1 = time.perf_counter(), time.process_time()
        events = compile_events(trace_dir)
    t4 = time.perf_counter()
    jax.block_until_ready(compiled(*inputs))
    t5 = time.perf_counter()

    found = kernels(compiled.as_text())
    fusion_ms = {}
    for event in events.get("FusionCompiler::Compile", []):
        module = re.sub(r"^__compute_module_|_kernel_module$", "", event["args"].get("module", ""))
        fusion_ms[module] = fusion_ms.get(module, 0.0) + event["dur"] / 1e3
    regions = collections.defaultdict(lambda: {"kernels": 0, "fusions": 0, "fusion_compiler_ms": 0.0})
    for name, op, op_name in found:
        r = regions[region(op_name, args.depth)]
        r["kernels"] += 1
        r["fusions"] += op == "fusion"
        r["fusion_compiler_ms"] += fusion_ms.get(name, 0.0)
    codegen_ms = sum(e["dur"] for e in events.get("TaskDispatcher::dispatch", [])) / 1e3
    result = {
        "kind": args.kind, "size": args.size, "clip": not args.no_clip,
        "trace_s": t1 - t0, "lower_s": t2 - t1, "xla_s": t3 - t2, "xla_cpu_s": cpu1 - cpu0, "first_run_s": t5 - t4,
        "kernels": len(found), "fusions": sum(op == "fusion" for _, op, _ in found),
        "fusion_compiler_ms": sum(fusion_ms.values()), "codegen_tasks_ms": codegen_ms,
        "regions": dict(sorted(regions.items(), key=lambda kv: -kv[1]["fusion_compiler_ms"])),
    }
    (args.out / "profile_compile.json").write_text(json.dumps(result, indent=1))

    print(f"{args.kind} {args.size}^2 clip={not args.no_clip}: trace {result['trace_s']:.2f} s, lower "
          f"{result['lower_s']:.2f} s, XLA {result['xla_s']:.2f} s ({result['xla_cpu_s']:.2f} s of CPU), first run "
          f"{result['first_run_s']:.3f} s")
    print(f"{result['kernels']} kernels ({result['fusions']} fusions); FusionCompiler {result['fusion_compiler_ms']:.0f} ms "
          f"of CPU, codegen tasks {codegen_ms:.0f} ms of CPU")
    print("\n| region | kernels | fusions | FusionCompiler ms |\n|---|---|---|---|")
    for name, r in result["regions"].items():
        print(f"| {name} | {r['kernels']} | {r['fusions']} | {r['fusion_compiler_ms']:.0f} |")


if __name__ == "__main__":
    main()
