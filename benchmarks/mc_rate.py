"""The Monte Carlo rate users get: ``jaxrobust montecarlo`` itself, timed from outside.

Runs the command (default settings: every core as an XLA host device, the default
chunk) on the PUMA paper scenario, float64, 1 s at dt = 1 ms, with 64 and with 4160
samples, each in a fresh process, ``--repeats`` rounds of the two (alternating; default
2), and reports, from each sample count's fastest run of the rounds

* the *marginal* rate ``(4160 - 64) x 1000 / (wall(4160) - wall(64))`` sample-steps/s:
  what one more sample costs, with start-up, compile and report writing cancelled;
  both runs compile cold, each filling an empty persistent compilation cache of its
  own. Their compiles differ by a few seconds from run to run (the two chunk sizes are
  two programs, and the machine's speed drifts), as much as the ~4-5 s of rollouts
  between them, so two more figures are printed: the same difference between *reruns*
  of both, whose programs come from those caches (as when a user repeats a study), and
  the cold runs' wall less their compile; the rounds' fastest runs damp the noise;
* the engine's own figures from each run's ``summary.json`` (compile and run time);
* the peers of :mod:`peers` (a NumPy closed loop and Pinocchio + NumPy, one sample at a
  time, each first checked to agree with the JAX rollout), measured in the same run.

    python benchmarks/mc_rate.py                 # full run (~4 min here)
    python benchmarks/mc_rate.py --samples 64 1088 --no-peers   # quicker

Writes ``benchmarks/results/mc_rate.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def run_cli(samples, duration, dt, extra, out, cache="off"):
    """One ``jaxrobust montecarlo`` process; ``cache``: its persistent compilation cache
    (``$JAXROBUST_COMPILE_CACHE``; "off" compiles every program)."""
    env = dict(os.environ, JAXROBUST_COMPILE_CACHE=str(cache))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd = [sys.executable, "-m", "jaxrobust.cli", "montecarlo", "--samples", str(samples),
           "--duration", str(duration), "--dt", str(dt), "--no-progress", "--out", str(out),
           *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    timing = json.loads((Path(out) / "summary.json").read_text())["timing"]
    return dict(samples=samples, wall_s=wall, cache=str(cache), **timing,
                stdout_tail=proc.stdout[-400:])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, nargs=2, default=(64, 4160))
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--extra", default="", help="more montecarlo arguments, e.g. '--chunk 2048'")
    ap.add_argument("--repeats", type=int, default=2,
                    help="rounds of the four runs; each figure uses each sample count's "
                         "fastest run (default 2)")
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--out", default=str(HERE / "results" / "mc_rate.json"))
    args = ap.parse_args()
    extra = args.extra.split()
    steps = int(round(args.duration / args.dt))
    every, every_rerun = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            # One empty cache per sample count and round: each first run compiles cold and
            # fills its own; the sample counts alternate, so a slow spell of the machine
            # falls on both.
            caches = [Path(tmp) / f"xla-cache-{n}-{k}" for n in args.samples]
            for n, c in zip(args.samples, caches, strict=True):
                print(f"[montecarlo --samples {n}, round {k + 1}] ...", flush=True)
                every.append(run_cli(n, args.duration, args.dt, extra, Path(tmp) / f"mc{n}-{k}",
                                     c))
            # Reruns, as a user repeats a study: their programs come from those caches, so
            # their difference is what the samples cost, with no compile-time noise in it.
            for n, c in zip(args.samples, caches, strict=True):
                print(f"[montecarlo --samples {n}, round {k + 1}, rerun from the compilation "
                      "cache] ...", flush=True)
                every_rerun.append(run_cli(n, args.duration, args.dt, extra,
                                           Path(tmp) / f"re{n}-{k}", c))
    # Each sample count's fastest run of the rounds (the machine's noise only ever adds).
    fastest = lambda rs, n: min((r for r in rs if r["samples"] == n), key=lambda r: r["wall_s"])
    runs = [fastest(every, n) for n in args.samples]
    reruns = [fastest(every_rerun, n) for n in args.samples]
    (a, b), (ra, rb) = runs, reruns
    marginal = (b["samples"] - a["samples"]) * steps / (b["wall_s"] - a["wall_s"])
    engine = (b["samples"] - a["samples"]) * steps / (b["run_s"] - a["run_s"])
    cached = (b["samples"] - a["samples"]) * steps / (rb["wall_s"] - ra["wall_s"])
    no_compile = (b["samples"] - a["samples"]) * steps / (
        (b["wall_s"] - b["compile_s"]) - (a["wall_s"] - a["compile_s"]))
    report = dict(
        machine=dict(cpu=platform.processor() or platform.machine(), cores=os.cpu_count(),
                     python=platform.python_version(), xla_flags=os.environ.get("XLA_FLAGS", ""),
                     load_start=os.getloadavg()),
        settings=dict(duration_s=args.duration, dt_s=args.dt, steps=steps, extra=args.extra),
        repeats=args.repeats, runs=runs, reruns_from_cache=reruns, all_runs=every,
        all_reruns_from_cache=every_rerun, marginal_sample_steps_per_s=marginal,
        marginal_from_cache_sample_steps_per_s=cached,
        marginal_wall_less_compile_sample_steps_per_s=no_compile,
        engine_marginal_sample_steps_per_s=engine)
    if not args.no_peers:
        from throughput import peers
        print("[peers] ...", flush=True)
        report["peers"] = peers(steps_check=200, steps_time=200, timer_repeats=3)
    report["machine"]["load_end"] = os.getloadavg()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print("\n| samples | wall s | compile s | run s | engine sample-steps/s |")
    print("|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['samples']} | {r['wall_s']:.1f} | {r['compile_s']:.1f} | {r['run_s']:.1f} | "
              f"{r.get('sample_steps_per_s', float('nan')):,.0f} |")
    for r in reruns:
        print(f"| {r['samples']}, rerun from the compilation cache | {r['wall_s']:.1f} | "
              f"{r['compile_s']:.1f} | {r['run_s']:.1f} | "
              f"{r.get('sample_steps_per_s', float('nan')):,.0f} |")
    print(f"\nmarginal (wall, cold compiles): {marginal:,.0f} sample-steps/s; from the "
          f"reruns' wall: {cached:,.0f}; wall less compile: {no_compile:,.0f}; engine (run "
          f"time): {engine:,.0f}")
    for name, p in report.get("peers", {}).items():
        if "sample_steps_per_s" in p:
            print(f"peer {name}: {p['sample_steps_per_s']:,.0f} sample-steps/s "
                  f"(agrees with JAX: {p['agrees_1e8']}) -> jaxrobust is "
                  f"{marginal / p['sample_steps_per_s']:,.0f}x")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
