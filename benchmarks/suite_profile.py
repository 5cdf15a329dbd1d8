"""Where the test suite's time goes: tracing, MLIR and XLA compile, per test.

Runs the README's test command (``pytest -q``, two xdist workers) with a
``sitecustomize.py`` on ``PYTHONPATH`` that registers ``jax.monitoring`` listeners in
every Python process the suite starts (the CLI subprocesses of ``test_distributed``,
``test_montecarlo``, ... included). Each listener logs JAX's compile events
(``/jax/core/compile/jaxpr_trace_duration``, ``..._to_mlir_module_duration``,
``backend_compile_duration``, the compilation cache's hits and misses) with the test
that caused it (``PYTEST_CURRENT_TEST``, which subprocesses inherit). Per test, tracing
and MLIR are the union of their intervals (nested ``jit``s report nested events), the
compile the sum of its events.

The listener imports JAX at interpreter start-up, so the two tests that check that
``import jaxrobust`` does not (``test_config_imports_no_jax``,
``test_public_surface_is_stated_and_lazy``) are deselected here.

    python benchmarks/suite_profile.py [--top 40] [-- extra pytest arguments]

Prints a table, writes ``benchmarks/results/suite_profile.json``.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from throughput import machine  # noqa: E402

LAZY_IMPORT_TESTS = ("tests/test_config.py::test_config_imports_no_jax",
                     "tests/test_docs.py::test_public_surface_is_stated_and_lazy")

SITECUSTOMIZE = '''
import json, os, time
_out = os.environ.get("JAXROBUST_SUITE_PROFILE_DIR")
if _out:
    import jax.monitoring as _m
    _f = open(os.path.join(_out, f"{os.getpid()}.jsonl"), "a", buffering=1)

    def _log(event, duration, name=""):
        _f.write(json.dumps([event, time.time(), duration,
                             os.environ.get("PYTEST_CURRENT_TEST", ""), name]) + "\\n")

    def _duration(event, duration, **kw):
        if event.startswith(("/jax/core/compile", "/jax/compilation_cache")):
            _log(event, duration, str(kw.get("fun_name", "")))

    def _event(event, **kw):
        if event.startswith("/jax/compilation_cache"):
            _log(event, 0.0)

    _m.register_event_duration_secs_listener(_duration)
    _m.register_event_listener(_event)
'''

PHASES = {"/jax/core/compile/jaxpr_trace_duration": "trace",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "mlir",
          "/jax/core/compile/backend_compile_duration": "compile"}


def _union(intervals) -> float:
    total, cur = 0.0, None
    for s, e in sorted(intervals):
        if cur is None or s > cur[1]:
            if cur is not None:
                total += cur[1] - cur[0]
            cur = [s, e]
        else:
            cur[1] = max(cur[1], e)
    return total + (cur[1] - cur[0] if cur is not None else 0.0)


def summarise(folder: str) -> tuple[list[dict], list[dict]]:
    """Per test (tracing, MLIR, compile, counts), and per (program name, test) the XLA
    compiles longer than a second, longest first: the same name in several tests is a
    candidate for one shared program."""
    per = collections.defaultdict(lambda: collections.defaultdict(list))
    counts = collections.defaultdict(collections.Counter)
    programs = collections.defaultdict(list)
    for path in glob.glob(os.path.join(folder, "*.jsonl")):
        for line in open(path):
            try:
                event, end, duration, test, *name = json.loads(line)
            except ValueError:
                continue
            test = test.rsplit(" (", 1)[0]  # drop pytest's "(setup)" / "(call)"
            if event in PHASES:
                per[test][PHASES[event]].append((end - duration, end))
                if PHASES[event] == "compile":
                    counts[test]["compiles"] += 1
                    if duration > 1.0:
                        programs[(name[0] if name else "", test)].append(duration)
            elif event.endswith("cache_hits"):
                counts[test]["cache_hits"] += 1
            elif event.endswith("cache_misses"):
                counts[test]["cache_misses"] += 1
    rows = []
    for test, d in per.items():
        trace, mlir = _union(d["trace"]), _union(d["mlir"])
        comp = sum(e - s for s, e in d["compile"])
        rows.append(dict(test=test, total_s=trace + mlir + comp, trace_s=trace, mlir_s=mlir,
                         compile_s=comp, **counts[test]))
    progs = [dict(program=p, test=t, compiles=len(d), compile_s=sum(d))
             for (p, t), d in programs.items()]
    return (sorted(rows, key=lambda r: -r["total_s"]),
            sorted(progs, key=lambda r: -r["compile_s"]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--out", default=str(HERE / "results" / "suite_profile.json"))
    ap.add_argument("pytest_args", nargs="*")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="jaxrobust-suite-profile-") as tmp:
        site, events = Path(tmp, "site"), Path(tmp, "events")
        site.mkdir()
        events.mkdir()
        (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
        env = dict(os.environ, JAXROBUST_SUITE_PROFILE_DIR=str(events),
                   PYTHONPATH=os.pathsep.join([str(site)] + [p for p in [
                       os.environ.get("PYTHONPATH")] if p]))
        cmd = [sys.executable, "-m", "pytest", "-q",
               *(f"--deselect={t}" for t in LAZY_IMPORT_TESTS), *args.pytest_args]
        t0, c0 = time.perf_counter(), os.times()
        rc = subprocess.run(cmd, cwd=ROOT, env=env).returncode
        wall = time.perf_counter() - t0
        c1 = os.times()
        cpu = (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system)
        rows, progs = summarise(str(events))
    totals = {k: sum(r[k] for r in rows) for k in ("total_s", "trace_s", "mlir_s", "compile_s")}
    print(f"\npytest rc {rc}: wall {wall:.0f} s, CPU {cpu:.0f} s; building programs "
          f"{totals['total_s']:.0f} s (tracing {totals['trace_s']:.0f}, MLIR "
          f"{totals['mlir_s']:.0f}, XLA compile {totals['compile_s']:.0f})\n")
    print("| test | all s | trace | MLIR | compile | compiles | cache hits | misses |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows[:args.top]:
        print(f"| {r['test']} | {r['total_s']:.1f} | {r['trace_s']:.1f} | {r['mlir_s']:.1f} | "
              f"{r['compile_s']:.1f} | {r.get('compiles', 0)} | {r.get('cache_hits', 0)} | "
              f"{r.get('cache_misses', 0)} |")
    print("\n| program (XLA compiles > 1 s) | test | compiles | compile s |")
    print("|---|---|---|---|")
    for r in progs[:args.top]:
        print(f"| {r['program']} | {r['test']} | {r['compiles']} | {r['compile_s']:.1f} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    json.dump(dict(machine=machine(), rc=rc, wall_s=wall, cpu_s=cpu, totals=totals, rows=rows,
                   programs=progs), open(args.out, "w"), indent=1)
    print(f"\nwrote {args.out}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
