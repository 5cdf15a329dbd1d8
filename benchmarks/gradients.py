"""Cost of one tuning gradient against one forward pass, and the gradient norm vs horizon.

The loss is the tuner's own (:func:`jaxrobust.tune.loss_function`: the mean tracking +
torque + limit cost of a batch of perturbed PUMA rollouts, paper scenario, 20 %
uncertainty, gains (51) in log space). For each horizon: the forward loss and its
reverse-mode gradient (``jax.value_and_grad``) with the RK4 step under
``jax.checkpoint`` (as the tuner runs it) and, with ``--no-checkpoint-too``, without.
Unless ``--no-forward``, also the forward-mode gradient (:func:`jaxrobust.tune.value_and_grad`
with ``mode="forward"``: one ``jvp`` per tuned log-gain, all carried through the
rollout together). Each program is lowered and compiled first (timed apart), then run
best of ``--repeats`` with ``block_until_ready``. Memory is XLA's own estimate of the
program's temporaries (``compiled.memory_analysis().temp_size_in_bytes``), not RSS.

    python benchmarks/gradients.py                                  # batch 8, 0.25/0.5/1 s
    python benchmarks/gradients.py --batch 64 --horizons 2,10,20    # the issue's sizes (slow)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import optax  # noqa: E402

from jaxrobust import perturb, tune  # noqa: E402
from jaxrobust import scenario as S  # noqa: E402


def _time(f, *args, repeats):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best, out


def _program(fn, args):
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    mem = compiled.memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", float("nan")) if mem is not None else float("nan")
    return compiled, t1 - t0, t2 - t1, temp


def measure(horizon, batch, dt, repeats, variants):
    scn = S.load(overrides={"simulation": {"duration": horizon, "dt": dt}})
    spec = perturb.Spec(uncertainty=0.2)
    mask = tune.masks(scn.gains)
    p = tune.from_gains(scn.gains)
    b = tune.make_batch(scn, spec, 0, batch)
    rows = []
    cfg = dataclasses.replace(scn.rollout, traces="none")
    loss = tune.loss_function(scn, scn.gains, mask, tune.Objective(), cfg)
    fwd, lo, co, temp = _program(lambda p_, b_: loss(p_, b_)[0], (p, b))
    t_fwd, value = _time(fwd, p, b, repeats=repeats)
    rows.append({"horizon_s": horizon, "batch": batch, "program": "forward", "lower_s": lo,
                 "compile_s": co, "run_s": t_fwd, "temp_MB": temp / 2**20,
                 "loss": float(value)})
    names = {("reverse", True): "grad, checkpoint", ("reverse", False): "grad, no checkpoint",
             ("forward", False): "grad, forward mode"}
    for mode, ckpt in variants:
        cfg = dataclasses.replace(scn.rollout, traces="none", checkpoint=ckpt)
        loss = tune.loss_function(scn, scn.gains, mask, tune.Objective(), cfg)
        g, lo, co, temp = _program(tune.value_and_grad(loss, mask, mode), (p, b))
        t_g, ((val, _), gr) = _time(g, p, b, repeats=repeats)
        rows.append({"horizon_s": horizon, "batch": batch, "program": names[mode, ckpt],
                     "lower_s": lo, "compile_s": co, "run_s": t_g, "temp_MB": temp / 2**20,
                     "loss": float(val), "grad_over_forward": t_g / t_fwd,
                     "grad_norm": float(optax.tree.norm(gr)),
                     "grad_finite": bool(np.all([np.all(np.isfinite(x))
                                                 for x in jax.tree_util.tree_leaves(gr)]))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--horizons", default="0.25,0.5,1.0", help="s, comma-separated")
    ap.add_argument("--dt", type=float, default=2.5e-4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--no-checkpoint-too", action="store_true",
                    help="also the gradient without jax.checkpoint (memory grows with T)")
    ap.add_argument("--no-forward", action="store_true",
                    help="skip the forward-mode gradient (tune.value_and_grad(mode='forward'))")
    ap.add_argument("--out", default="benchmarks/results/gradients.json")
    args = ap.parse_args()
    variants = [("reverse", True)]
    if args.no_checkpoint_too:
        variants.append(("reverse", False))
    if not args.no_forward:
        variants.append(("forward", False))
    rows = []
    for h in (float(x) for x in args.horizons.split(",")):
        rows += measure(h, args.batch, args.dt, args.repeats, variants)
        for r in rows[-1 - len(variants):]:
            print(f"T={r['horizon_s']:g} s B={r['batch']} {r['program']:<20} lower "
                  f"{r['lower_s']:5.1f} s compile {r['compile_s']:5.1f} s run {r['run_s']:7.3f} s"
                  f" temp {r['temp_MB']:8.1f} MB"
                  + (f" grad/fwd {r['grad_over_forward']:.2f} |grad| {r['grad_norm']:.3g}"
                     if "grad_norm" in r else ""), flush=True)
    meta = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "load_avg": os.getloadavg(), "dt": args.dt}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
