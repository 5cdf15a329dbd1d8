"""Where the Monte Carlo program's kernel time goes, per function of the hot path.

Compiles the Monte Carlo batch program (PUMA paper scenario, float64, the default
uncertainty) with XLA:CPU's per-thunk trace events on
(``--xla_cpu_enable_xprof_traceme=true``) and the hot-path functions wrapped in
``jax.named_scope`` (this script only: the library is not changed), runs it once
under ``jax.profiler.trace``, and sums each fused loop's measured duration over the
scopes of the instructions it holds (split in proportion when a loop mixes scopes).
Rows are "where: scope > inner scope", where = ``stage`` (two or more loops deep: the
RK4 stage loop, and also the bisection steps of the trace-point health check,
``smallest_eigenvalue_sym``), ``step`` (the step or trace-point loop) or ``main`` (once per
chunk: the draws, the plants, the mass matrices). The trace events slow the whole run
several-fold, but each loop's own duration is measured around the loop alone, so
read the shares, not the totals.

    python benchmarks/kernel_profile.py [--batch 1024] [--steps 40] [--trace-every 5]

Prints a table, writes ``benchmarks/results/kernel_profile.json``.
"""

from __future__ import annotations

import argparse
import collections
import functools
import glob
import json
import os
import re
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from pieces import computations  # noqa: E402

SCOPED = {  # module -> functions wrapped in a named scope of their own name
    "controller": ("law", "task_terms", "solved", "effort", "_kinematic_terms",
                   "_reference_velocity", "_torque", "subtask_error", "task_error_terms"),
    "dynamics": ("reference_torque_terms", "forward_dynamics_terms", "bias_terms",
                 "mass_solve", "inertials", "composite_mass_matrix", "friction_terms",
                 "gravity_terms"),
    "kinematics": ("chain", "jacobian_columns"),
    "quaternion": ("from_matrix_entries", "to_matrix_entries", "derivative_entries"),
    "_linalg": ("cholesky", "cho_solve_list", "smallest_eigenvalue_sym",
                "tridiagonal_sym", "gram_lower", "sincos"),
}


def add_scopes(jax):
    import importlib

    names = []
    for mod_name, fns in SCOPED.items():
        mod = importlib.import_module(f"jaxrobust.{mod_name}")
        for fn in fns:
            f = getattr(mod, fn)

            def scoped(*a, _f=f, _n=fn, **k):
                with jax.named_scope(_n):
                    return _f(*a, **k)

            setattr(mod, fn, functools.wraps(f)(scoped))
            names.append(fn)
    return set(names) | {"cond"}


def fused_op_names(hlo: str):
    """``(fusion instruction -> its fused computation, computation -> op_names)``; the
    HLO's computations split by :func:`pieces.computations`."""
    comps = {}
    for name, lines in computations(hlo).items():
        comps[name] = [m.group(1) for line in lines
                       if " parameter(" not in line and " constant(" not in line
                       for m in [re.search(r'op_name="([^"]*)"', line)] if m]
    calls = {}
    for line in hlo.splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = .*? fusion\(.*calls=%([\w.\-]+)", line)
        if m:
            calls[m.group(1)] = m.group(2)
    return calls, comps


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=40, help="steps of 1 ms (>= 10)")
    ap.add_argument("--trace-every", type=int, default=5,
                    help="steps per trace point (the health check's rate; 5 as in "
                         "mc_rate.py's 1 s runs, whatever --steps is)")
    ap.add_argument("--depth", type=int, default=3, help="scopes per row")
    ap.add_argument("--out", default=str(HERE / "results" / "kernel_profile.json"))
    args = ap.parse_args()
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_enable_xprof_traceme=true").strip()
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from jax._src.lib import _profile_data

    from jaxrobust import montecarlo, scenario

    scopes = add_scopes(jax)
    # Trace points as often as in the runs users make (about 200 per run, every 5 steps
    # at 1 s and 1 ms), not every step of this short horizon.
    montecarlo.TRACE_POINTS = max(1, args.steps // args.trace_every)
    scn = scenario.load(overrides={"simulation": {"duration": args.steps * 1e-3, "dt": 1e-3}})
    spec = montecarlo.command_spec(scn, 0.2)
    arrays = montecarlo.scenario_arrays(scn)
    f, sharding = montecarlo.batch_function(scn, spec, jax.local_devices()[:1])
    v = montecarlo.draws(scn, spec, 0, np.arange(args.batch))
    compiled = f.lower(v, arrays).compile()
    calls, comps = fused_op_names(compiled.as_text())
    x = jax.device_put(v, sharding)
    jax.block_until_ready(compiled(x, arrays))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            jax.block_until_ready(compiled(x, arrays))
        prof = _profile_data.ProfileData.from_file(
            glob.glob(d + "/**/*.xplane.pb", recursive=True)[0])
    ns = collections.Counter()
    for plane in prof.planes:
        for line in plane.lines:
            for ev in line.events:
                if ev.name in calls:
                    ns[ev.name] += ev.duration_ns

    def row(op):
        where = ("stage" if op.count("while/body") >= 2 else
                 "step" if "while/body" in op else "main")
        inner = [p for p in re.split(r"[/()]", op) if p in scopes][:args.depth]
        return f"{where}: {' > '.join(inner) or '-'}"

    share, loops, total = collections.Counter(), collections.Counter(), 0
    for name, t in ns.items():
        ops = comps.get(calls[name], [])
        if not ops:
            continue
        rows = collections.Counter(row(o) for o in ops)
        for r, c in rows.items():
            share[r] += t * c / len(ops)
        loops[rows.most_common(1)[0][0]] += 1
        total += t
    table = [dict(where=r, share=share[r] / total, loops=loops[r]) for r, _ in share.most_common()]
    print(f"| where: scope (batch {args.batch}, {args.steps} steps, one device) | "
          "kernel time | loops |\n|---|---|---|")
    for t in table:
        if t["share"] >= 0.005:
            print(f"| {t['where']} | {100 * t['share']:.1f} % | {t['loops']} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(batch=args.batch, steps=args.steps,
                                              kernel_ms=total / 1e6, rows=table), indent=2))
    print(f"kernel time {total / 1e6:.0f} ms in {len(ns)} loops; wrote {args.out}")


if __name__ == "__main__":
    main()
