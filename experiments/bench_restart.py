"""Q: how long is the first call of a fresh process, and how much does JAX's persistent compilation cache
save with `set_input_checks("nan")`?

`bench_raster.py`'s forward pass (rasterize + interpolate + diffuse shading) and its VJP, in fresh
processes, three ways, taken in turn `--rounds` times:

- `raise`: the default checks (host callbacks: JAX never caches the programs), cache enabled;
- `nan, cold`: `set_input_checks("nan")` with an empty cache directory (compiles, writes the cache);
- `nan, warm`: the same with the directory the cold run left (loads the programs).

All with `reuse_freed_memory` and JAX's asynchronous CPU dispatch off (`set_input_checks`). Per way:
the first forward call and the first VJP call (seconds: tracing, lowering, and compiling or
loading), the forward median of 30 calls, the persistent-cache hits, and whether the forward image is the
`raise` run's, bit for bit.

Run: `python experiments/bench_restart.py --out out/bench_restart --kinds ico5 --sizes 512 --rounds 3`.
Writes `bench_restart.json` and `bench_restart.md` there.
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def child(mode: str, cache: str, kind: str, size: int, image: str) -> None:
    """One fresh process: time the first calls with `mode` checks and `cache` as JAX's cache directory."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    hits = []
    count_hits = lambda event, **_: hits.append(event) if event.endswith("/cache_hits") else None
    jax.monitoring.register_event_listener(count_hits)
    sys.path.insert(0, str(Path(__file__).parent))
    import jaxraster as jr
    from bench_raster import forward_pass

    jr.set_input_checks(mode)
    jr.reuse_freed_memory()
    # A program without host callbacks runs on a worker thread, whose heap `reuse_freed_memory` does not
    # cover (`set_input_checks`); with callbacks it runs on this thread anyway.
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    shade, args, _, _ = forward_pass(kind, size)
    forward = jax.jit(shade)
    loss = lambda c, light: jnp.mean(shade(args[0], c, light) ** 2)
    vjp = jax.jit(jax.grad(loss, argnums=(0, 1)))
    t0 = time.perf_counter()
    out = jax.block_until_ready(forward(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(vjp(*args[1:]))
    first_vjp = time.perf_counter() - t0
    times = []
    for _ in range(30):
        t0 = time.perf_counter()
        jax.block_until_ready(forward(*args))
        times.append(time.perf_counter() - t0)
    np.save(image, np.asarray(out))
    print(json.dumps({"first_s": first, "first_vjp_s": first_vjp, "forward_ms": 1e3 * statistics.median(times),
                      "cache_hits": len(hits)}))


def run(mode: str, cache: Path, kind: str, size: int, image: Path) -> dict:
    cmd = [sys.executable, __file__, "--child", mode, str(cache), kind, str(size), str(image)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(done.stderr[-3000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--child", nargs=5, metavar=("MODE", "CACHE", "KIND", "SIZE", "IMAGE"))
    parser.add_argument("--out", default="out/bench_restart")
    parser.add_argument("--kinds", nargs="+", default=["ico5"])
    parser.add_argument("--sizes", nargs="+", type=int, default=[512])
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    if args.child:
        mode, cache, kind, size, image = args.child
        return child(mode, cache, kind, int(size), image)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for kind in args.kinds:
            for size in args.sizes:
                runs = {"raise": [], "nan, cold": [], "nan, warm": []}
                same = True
                for r in range(args.rounds):
                    cache = tmp / f"{kind}-{size}-{r}"
                    cache.mkdir()
                    runs["raise"].append(run("raise", cache, kind, size, tmp / "raise.npy"))
                    runs["nan, cold"].append(run("nan", cache, kind, size, tmp / "cold.npy"))
                    runs["nan, warm"].append(run("nan", cache, kind, size, tmp / "warm.npy"))
                    want = np.load(tmp / "raise.npy")
                    same &= all(np.array_equal(np.load(tmp / f), want) for f in ("cold.npy", "warm.npy"))
                for way, samples in runs.items():
                    med = lambda key: statistics.median(s[key] for s in samples)
                    row = {"kind": kind, "size": size, "way": way, "first_s": med("first_s"),
                           "first_s_all": [s["first_s"] for s in samples], "first_vjp_s": med("first_vjp_s"),
                           "forward_ms": med("forward_ms"), "forward_ms_all": [s["forward_ms"] for s in samples],
                           "cache_hits": min(s["cache_hits"] for s in samples), "same_frame": same}
                    rows.append(row)
                    listed = lambda key: ", ".join(f"{t:.2f}" for t in row[key])
                    print(f"{kind} {size}^2 {way:10s} first {row['first_s']:.2f} s ({listed('first_s_all')})"
                          f"  first VJP {row['first_vjp_s']:.2f} s  forward {row['forward_ms']:.2f} ms"
                          f" ({listed('forward_ms_all')})  cache hits {row['cache_hits']}  same frame {same}",
                          flush=True)
    (out / "bench_restart.json").write_text(json.dumps(rows, indent=1))
    lines = ["| scene | res | checks, cache | first forward call s (median; all) | first VJP call s | forward ms "
             "| cache hits | same frame |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        samples = ", ".join(f"{t:.2f}" for t in r["first_s_all"])
        lines.append(f"| {r['kind']} | {r['size']}^2 | {r['way']} | {r['first_s']:.2f} ({samples}) "
                     f"| {r['first_vjp_s']:.2f} | {r['forward_ms']:.2f} | {r['cache_hits']} "
                     f"| {'yes' if r['same_frame'] else 'NO'} |")
    (out / "bench_restart.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
