"""Where a closed-loop step goes: each piece of the hot path timed alone and its
arithmetic counted from the compiled program.

For the PUMA paper scenario, float64, each piece is compiled as
``jit(vmap(piece))`` over a batch (default 1024) of random states on one XLA:CPU
device, timed with ``block_until_ready`` (best of 5), and its *arithmetic* counted
from the optimised HLO: the elementwise and reduction instructions inside the
fused computations (add, multiply, divide, sine, select, compare, ...), i.e. what
one element of the batch executes (scalar instructions, which run once per call, left
out), duplication by XLA's fusion included. The Monte
Carlo program itself is compiled too, and the body of its RK4 stage loop counted,
so ops per sample-step = 4 x stage + once-per-step work (the stage-1 checks, the metrics;
the trace-point branches counted as if taken every step; the health check at trace points,
outside the step loop, not counted).

    python benchmarks/pieces.py [--batch 1024]

Prints a table, writes ``benchmarks/results/pieces.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ARITH = {"add", "subtract", "multiply", "divide", "negate", "abs", "maximum", "minimum",
         "select", "compare", "and", "or", "not", "sqrt", "rsqrt", "exponential", "log",
         "sine", "cosine", "tanh", "power", "clamp", "floor", "ceil", "sign", "logistic",
         "is-finite", "atan2", "reduce", "remainder", "exponential-minus-one",
         "log-plus-one", "round-nearest-even", "xor", "shift-left",
         "shift-right-logical"}


def computations(hlo: str) -> dict:
    comps, cur = {}, None
    for line in hlo.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if m and not line.startswith(" "):
            cur = m.group(1)
            comps[cur] = []
            continue
        if cur is not None:
            if line.startswith("}"):
                cur = None
            else:
                comps[cur].append(line)
    return comps


def arith(lines) -> int:
    """Arithmetic instructions on batch vectors: a scalar one (``f64[]``: the nominal
    model's parameters, shared by the batch, prepared inside a region) runs once per
    call, not once per sample, and is not counted; nor is a division by the broadcast
    bitcast of an integer scalar, ``materialize``'s division by the region's folded one
    (``_linalg._folded_one``), which LLVM removes (no instruction is emitted)."""
    return len(arith_lines(lines))


def arith_lines(lines) -> list:
    """The instruction lines :func:`arith` counts."""
    defs = {}
    for line in lines:
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (\S+) ([a-z][\w-]*)\((.*?)\)", line)
        if m:
            defs[m.group(1)] = (m.group(2), m.group(3), m.group(4), line)
    out = []
    for shape, op, args, line in defs.values():
        if op not in ARITH or re.match(r"\w+\[\]", shape):
            continue
        if op == "divide" and _by_folded_one(defs, args):
            continue
        out.append(line)
    return out


def _by_folded_one(defs, args) -> bool:
    ops = [a.strip().lstrip("%") for a in args.split(",")]
    b = defs.get(ops[1]) if len(ops) == 2 else None
    if b is None or b[1] != "broadcast":
        return False
    src = defs.get(b[2].split(",")[0].strip().lstrip("%"))
    return (src is not None and src[1] == "bitcast-convert" and re.match(r"f\d+\[\]", src[0])
            is not None)


def called(comps, name, seen=None, branches=True):
    """Every computation reachable from ``name`` (fusions, loop bodies, and the branches of
    conditionals unless ``branches`` is false)."""
    seen = set() if seen is None else seen
    keys = "calls|body|condition|to_apply" + ("|true_computation|false_computation"
                                              if branches else "")
    for line in comps.get(name, []):
        for m in re.finditer(rf"(?:{keys})=%?([\w.\-]+)", line):
            if m.group(1) not in seen:
                seen.add(m.group(1))
                called(comps, m.group(1), seen, branches)
        b = re.search(r"branch_computations=\{([^}]*)\}", line) if branches else None
        if b:
            for c in b.group(1).split(","):
                c = c.strip().lstrip("%")
                if c not in seen:
                    seen.add(c)
                    called(comps, c, seen, branches)
    return seen


def fused_ops(comps, roots, branches=True) -> tuple[int, int]:
    """(arithmetic instructions, fusions) in the fused computations under ``roots``."""
    names = set()
    for r in roots:
        names |= called(comps, r, branches=branches) | {r}
    fused = [c for c in names if c.startswith("fused")]
    return sum(arith(comps[c]) for c in fused), len(fused)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--out", default=str(HERE / "results" / "pieces.json"))
    args = ap.parse_args()
    # XLA's own flags, as the commands run them (fusion emitters on): set XLA_FLAGS to
    # measure another configuration.
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from jaxrobust import controller as ctl
    from jaxrobust import dynamics, kinematics, montecarlo, scenario

    scn = scenario.load(overrides={"simulation": {"duration": 0.05, "dt": 1e-3}})
    model, gains, traj, cfg = scn.model, scn.gains, scn.trajectory, scn.controller
    B = args.batch
    rng = np.random.default_rng(0)
    q = jnp.asarray(scn.init.q + 0.05 * rng.standard_normal((B, 6)))
    qd = jnp.asarray(0.2 * rng.standard_normal((B, 6)))
    phi = jnp.broadcast_to(traj.phi_d0, (B, 4))
    e_ref = jnp.broadcast_to(jnp.asarray([1.0, 0, 0, 0]), (B, 4))
    mass = jnp.asarray(model.mass * (1 + 0.1 * rng.standard_normal((B, 6))))
    t = jnp.asarray(0.5)

    def plant_parts(q, mass):
        plant = model.replace(mass=mass)
        dp = dynamics.dyn_params(plant)
        ch = kinematics.chain(plant, list(q))
        return dp, ch, dynamics.inertials(dp, ch), dynamics.robot_links(plant, dp=dp)

    def law(q, qd, phi, e_ref, t):
        c = ctl.law(model, ctl.prepare(model), gains, cfg, traj, t, list(q), list(qd),
                    list(phi), list(e_ref))
        return jnp.stack(c.tau)

    def frames(q):
        return jnp.stack(kinematics.chain(model, list(q)).ee_p)

    def forward_dynamics(q, qd, mass):
        dp, ch, _, lk = plant_parts(q, mass)
        return jnp.stack(dynamics.forward_dynamics_terms(dp, lk, ch, list(qd),
                                                         [x * 0 for x in list(qd)]))

    def mass_matrix(q, mass):
        dp, ch, _, lk = plant_parts(q, mass)
        M = dynamics.composite_mass_matrix(dp, lk, ch)
        return jnp.stack([jnp.stack(r) for r in M])

    def w_theta(q, qd, mass):
        dp, ch, _, lk = plant_parts(q, mass)
        return jnp.stack(dynamics.reference_torque_terms(dp, lk, ch, list(qd),
                                                         list(0.5 * qd), list(2.0 * qd)))

    pieces = [
        ("law (28), nominal model (reference and its derivatives, W theta_hat, robust term)",
         jax.vmap(law, (0, 0, 0, 0, None)), (q, qd, phi, e_ref, t)),
        ("frames of the chain (kinematics.chain)", jax.vmap(frames), (q,)),
        ("plant forward dynamics (frames; RNEA, CRBA in joint frames; Cholesky)",
         jax.vmap(forward_dynamics), (q, qd, mass)),
        ("  of which: mass matrix (frames, CRBA in joint frames)", jax.vmap(mass_matrix),
         (q, mass)),
        ("W theta, bilinear Newton-Euler in joint frames (frames)", jax.vmap(w_theta),
         (q, qd, mass)),
    ]
    rows = []
    for name, f, a in pieces:
        c = jax.jit(f).lower(*a).compile()
        jax.block_until_ready(c(*a))
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(c(*a))
            best = min(best, time.perf_counter() - t0)
        comps = computations(c.as_text())
        ops = sum(arith(v) for k, v in comps.items() if k.startswith("fused"))
        nf = sum(1 for k in comps if k.startswith("fused"))
        us = best / B * 1e6
        rows.append(dict(piece=name, us_per_sample=us, ops=ops, fusions=nf,
                         gops=ops / us * 1e-3))
    # The Monte Carlo program: its RK4 stage loop (trip count 4) and the step loop.
    spec = montecarlo.command_spec(scn, 0.2)
    arrays = montecarlo.scenario_arrays(scn)
    f, _ = montecarlo.batch_function(scn, spec, jax.local_devices()[:1])
    hlo = f.lower(montecarlo.variates_shapes(scn, spec, B), arrays).compile().as_text()
    comps = computations(hlo)
    stage = step = None
    for lines in comps.values():
        for line in lines:
            if " while(" not in line:
                continue
            body = re.search(r"body=%?([\w.\-]+)", line).group(1)
            trips = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
            body_lines = "\n".join(comps[body])
            if trips and trips.group(1) == "4" and "sine" in "".join(
                    "\n".join(comps[c]) for c in called(comps, body) if c in comps):
                stage = body
            if stage and stage in called(comps, body) and step is None and body != stage:
                step = body
            del body_lines
    mc = {}
    if stage:
        # The stage-1 checks are a branch of the stage loop (taken at its first stage only):
        # the stage is counted without them, the step with them once.
        s_ops, s_f = fused_ops(comps, [stage], branches=False)
        mc = dict(stage_ops=s_ops, stage_fusions=s_f)
        if step:
            t_ops, t_f = fused_ops(comps, [step])
            mc.update(step_ops_total=t_ops + 3 * s_ops, step_fusions=t_f)
    report = dict(batch=B, xla_flags=os.environ.get("XLA_FLAGS"), pieces=rows, mc_program=mc)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"| piece (batch {B}, one device) | us / sample | ops / sample | fusions | Gop/s |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['piece']} | {r['us_per_sample']:.2f} | {r['ops']:,} | {r['fusions']} | "
              f"{r['gops']:.1f} |")
    if mc:
        print(f"\nMonte Carlo program: RK4 stage body {mc['stage_ops']:,} ops "
              f"({mc['stage_fusions']} fusions); one sample-step "
              f"{mc.get('step_ops_total', float('nan')):,} ops (4 stages + the step's own)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
