"""Cost of one tuning gradient against one forward pass, and the gradient norm vs horizon.

The programs are the tuner's own (:func:`jaxrobust.tune.program`: the mean tracking +
torque + limit cost of a batch of perturbed PUMA rollouts, paper scenario, 20 %
uncertainty, gains (51) in log space; the batch split over the local devices as
``jaxrobust tune`` splits it). For each horizon: the forward loss (``"loss"``) and its
reverse-mode gradient (``"reverse"``) with the RK4 step under ``jax.checkpoint`` (as the
tuner runs it) and, with ``--no-checkpoint-too``, without. (Forward-mode sensitivities,
one ``jvp`` per tuned log-gain, cost 16x a forward pass against reverse mode's 6.3x in
session 3; the tuner no longer offers them.) Each program is built first (tracing,
lowering and compiling, timed together), then run best of ``--repeats`` with
``block_until_ready``. Memory is XLA's own estimate of the program's temporaries
(``memory_analysis().temp_size_in_bytes``), not RSS. Devices: one per core, as the
commands start XLA (``--devices`` to choose).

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
import numpy as np
import optax

from jaxrobust import perturb, tune
from jaxrobust import scenario as S


def _time(f, *args, repeats):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best, out


def _program(kind, scn, cfg, batch):
    """The tuner's program of ``kind``, built (traced, lowered, compiled) and timed."""
    t0 = time.perf_counter()
    prog = tune.program(kind, scn, tune.Objective(), cfg, batch)
    build = time.perf_counter() - t0
    mem = getattr(prog, "compiled", prog).memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", float("nan")) if mem is not None else float("nan")
    return prog, build, temp


def measure(horizon, batch, dt, repeats, variants):
    scn = S.load(overrides={"simulation": {"duration": horizon, "dt": dt}})
    spec = perturb.Spec(uncertainty=0.2)
    mask = tune.masks(scn.gains)
    p = tune.from_gains(scn.gains)
    b = tune.make_batch(scn, spec, 0, batch)
    args = (p, scn.gains, mask, b)
    devices = tune.batch_mesh(batch)
    devices = 1 if devices is None else int(devices.devices.size)
    rows = []
    cfg = dataclasses.replace(scn.rollout, traces="none")
    fwd, build, temp = _program("loss", scn, cfg, b)
    t_fwd, (value, _) = _time(fwd, *args, repeats=repeats)
    rows.append({"horizon_s": horizon, "batch": batch, "devices": devices, "program": "forward",
                 "build_s": build, "run_s": t_fwd, "temp_MB": temp / 2**20,
                 "loss": float(value)})
    names = {("reverse", True): "grad, checkpoint", ("reverse", False): "grad, no checkpoint"}
    for mode, ckpt in variants:
        cfg = dataclasses.replace(scn.rollout, traces="none", checkpoint=ckpt)
        g, build, temp = _program(mode, scn, cfg, b)
        t_g, ((val, _), gr) = _time(g, *args, repeats=repeats)
        rows.append({"horizon_s": horizon, "batch": batch, "devices": devices,
                     "program": names[mode, ckpt], "build_s": build, "run_s": t_g,
                     "temp_MB": temp / 2**20, "loss": float(val),
                     "grad_over_forward": t_g / t_fwd,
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
    ap.add_argument("--devices", type=int, help="XLA host devices (default: one per core)")
    ap.add_argument("--out", default="benchmarks/results/gradients.json")
    args = ap.parse_args()
    from jaxrobust.xla_setup import configure_host
    configure_host(args.devices)  # before the CPU backend starts; no compilation cache
    jax.config.update("jax_enable_x64", True)
    variants = [("reverse", True)]
    if args.no_checkpoint_too:
        variants.append(("reverse", False))
    rows = []
    for h in (float(x) for x in args.horizons.split(",")):
        rows += measure(h, args.batch, args.dt, args.repeats, variants)
        for r in rows[-1 - len(variants):]:
            print(f"T={r['horizon_s']:g} s B={r['batch']} on {r['devices']} {r['program']:<20} "
                  f"build {r['build_s']:5.1f} s run {r['run_s']:7.3f} s"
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
