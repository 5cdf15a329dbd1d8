"""``jaxrobust`` command line: simulate, selfmotion, montecarlo (and merge), tune,
worstcase.

The CLI holds no numerics: it parses arguments, builds a scenario (all input
validated there, before anything compiles), calls the library and writes
files. A bad input prints ``error: <field and allowed range>`` and exits 2,
without a traceback. Float64 is switched on here (the library never does).
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse already exits 2; keep its format short
        self.print_usage(sys.stderr)
        self.exit(2, f"error: {message}\n")


def _common(p: argparse.ArgumentParser, out_default: str):
    p.add_argument("--config", help="scenario TOML file (defaults: the paper's Section VII)")
    p.add_argument("--robot", choices=["puma560", "panda"], help="robot (overrides the config)")
    p.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
    p.add_argument("--duration", type=float, help="simulated time, s")
    p.add_argument("--dt", type=float, help="RK4 step, s")
    p.add_argument("--gains", help="gains TOML file ([gains] table, e.g. written by 'tune')")
    p.add_argument("--float32", action="store_true", help="run in float32 (default float64)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxrobust", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("simulate", help="one closed-loop run with figures (the paper's Figs. 1-3)")
    _common(s, "runs/simulate")
    s = sub.add_parser("selfmotion", help="self-motion criteria on vs off")
    _common(s, "runs/selfmotion")
    s.add_argument("--task", choices=["pose", "position"],
                   help="task (default: pose on the Panda, position on the PUMA)")
    s.add_argument("--k", type=float, default=10.0,
                   help="self-motion gain k of (44) (default 10; criteria weights 0.5, 0.5)")
    s.add_argument("--q3", type=float, default=140.0,
                   help="Panda: start with joint 3 at this angle, deg (default 140, 26 deg from "
                        "its limit; the ready pose has 0)")
    s.add_argument("--tool", type=float, default=0.1,
                   help="PUMA position task: tool length along the flange z axis, m (default 0.1)")
    s = sub.add_parser("montecarlo", help="Monte Carlo robustness study of the UUB claim")
    _common(s, "runs/montecarlo")
    s.add_argument("--samples", type=int, default=256)
    s.add_argument("--uncertainty", type=float, default=0.2)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--chunk", type=int, default=2048,
                   help="largest number of samples per compiled batch, split over the "
                        "devices (default 2048)")
    s.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    s.add_argument("--spec-p", type=float, default=1e-3,
                   help="spec: ||e_p|| after T_s below this (m) for the success probability")
    s.add_argument("--plant-set", choices=["nominal", "akb"],
                   help="parameter set the plants start from (overrides perturbation.plant_set; "
                        "akb: Armstrong, Khatib & Burdick 1986, PUMA 560 only)")
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--no-worst-traces", action="store_true",
                   help="skip re-running the worst sample with full traces for its figures "
                        "(one more compile)")
    d = s.add_argument_group(
        "several processes (jax.distributed)",
        "each process runs its share of the chunks on its local devices into the shared "
        "--out; process 0 merges once every chunk is there. Give the three flags, or "
        "--distributed where JAX detects the job (SLURM: srun; JAX_COORDINATOR_ADDRESS)")
    d.add_argument("--coordinator", metavar="HOST:PORT",
                   help="address of process 0, which hosts the job's coordination service")
    d.add_argument("--num-processes", type=int, metavar="P", help="processes in the job")
    d.add_argument("--process-id", type=int, metavar="I", help="this process, 0 <= I < P")
    d.add_argument("--distributed", action="store_true",
                   help="join a jax.distributed job, letting jax.distributed.initialize() "
                        "detect what the three flags do not give")
    d.add_argument("--wait-timeout", type=float, default=600.0, metavar="S",
                   help="seconds to wait for the coordinator to come up, and (process 0) for "
                        "a lost process to be restarted with --resume (default 600)")
    s = sub.add_parser("merge", help="merge a finished (multi-process) Monte Carlo run in "
                                     "--out into its report, running nothing")
    s.add_argument("--out", default="runs/montecarlo",
                   help="the run's folder (default runs/montecarlo)")
    s.add_argument("--no-worst-traces", action="store_true",
                   help="skip re-running the worst sample with full traces")
    s = sub.add_parser("worstcase", help="worst-case search over the Monte Carlo's "
                       "perturbation box (projected gradient ascent through the rollout)")
    _common(s, "runs/worstcase")
    s.add_argument("--metric", choices=["z_sup", "e_p_max", "tau_peak", "assumption_ratio_max"],
                   default="z_sup", help="what to maximise (default z_sup: sup ||z_q|| after "
                   "T_s; e_p_max: max ||e_p|| after T_s; tau_peak; assumption_ratio_max: (29))")
    s.add_argument("--starts", type=int, default=8, help="starts in the batch (default 8)")
    s.add_argument("--corners", type=int, default=2,
                   help="of which box corners (default 2: all +1, all -1)")
    s.add_argument("--pool", type=int, help="random samples the other starts are the worst "
                   "of (default 2 x starts)")
    s.add_argument("--iterations", type=int, default=10)
    s.add_argument("--lr", type=float, default=0.1,
                   help="Adam step in box units, the box being [-1, 1] per variate (default 0.1)")
    s.add_argument("--surrogate", choices=["lse", "metric"], default="lse",
                   help="smooth surrogate of the max over time (log-sum-exp over the trace) "
                        "or the metric itself")
    s.add_argument("--temperature", type=float, default=0.05,
                   help="log-sum-exp temperature relative to the trace's max (default 0.05)")
    s.add_argument("--uncertainty", type=float, default=0.2)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--plant-set", choices=["nominal", "akb"],
                   help="parameter set the plants start from (as for montecarlo)")
    s.add_argument("--no-random", action="store_true",
                   help="skip random sampling at equal rollouts (only the pool is drawn)")
    s.add_argument("--no-progress", action="store_true")
    s = sub.add_parser("tune", help="gradient tuning of the gains with optax")
    _common(s, "runs/tune")
    s.add_argument("--iterations", type=int, default=40)
    s.add_argument("--batch", type=int, default=16)
    s.add_argument("--uncertainty", type=float, default=0.2)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--lr", type=float, default=0.05,
                   help="Adam learning rate in log-gain space (default 0.05; Adam moves each "
                        "log-gain by about lr per iteration, so iterations x lr bounds the change)")
    s.add_argument("--gradient", choices=("reverse", "forward"), default="reverse",
                   help="reverse mode with jax.checkpoint (default) or forward-mode "
                        "sensitivities (constant memory; slower here, see benchmarks/RESULTS.md)")
    s.add_argument("--no-grad-diagnostic", action="store_true",
                   help="skip the gradient-norm-vs-horizon diagnostic (one more compile)")
    s.add_argument("--no-progress", action="store_true")
    return p


def _gains_table(args) -> dict | None:
    if not args.gains:
        return None
    from jaxrobust import scenario as S
    g = S.load_toml(args.gains)
    unknown = set(g) - {"gains"}
    if unknown:
        raise S.ConfigError(f"{args.gains}: a gains file holds only a [gains] table, "
                            f"found {sorted(unknown)}")
    return g.get("gains", {})


def _overrides(args, gains: dict | None = None) -> dict:
    o: dict = {}
    gains = _gains_table(args) if gains is None else gains
    if gains is not None:
        o["gains"] = gains
    sim = {}
    if args.duration is not None:
        sim["duration"] = args.duration
    if args.dt is not None:
        sim["dt"] = args.dt
    if sim:
        o["simulation"] = sim
    return o


def _scenario(args, extra: dict | None = None):
    import numpy as np

    from jaxrobust import scenario as S
    o = _overrides(args)
    for sec, vals in (extra or {}).items():
        o.setdefault(sec, {}).update(vals)
    return S.load(args.config, robot=args.robot, overrides=o,
                  dtype=np.float32 if args.float32 else np.float64)


def cmd_simulate(args) -> int:
    from jaxrobust import io, plots
    from jaxrobust.simulate import simulate
    scn = _scenario(args)
    out = Path(args.out)
    print(f"simulating {scn.model.name}, {scn.controller.task} task, "
          f"{scn.rollout.n_steps} RK4 steps of {scn.rollout.dt:g} s ...", flush=True)
    summary, tr = simulate(scn)
    io.write_json(out / "summary.json", summary)
    io.write_npz(out / "traces.npz", tr)
    figs = [
        plots.position_errors(tr, out / "position_errors.png"),
        plots.orientation_errors(tr, out / "orientation_errors.png"),
        plots.torques(tr, out / "torques.png", tau_max=summary_tau_max(scn)),
        plots.robustness(tr, out / "robustness.png"),
    ]
    at = summary["after_transient"]
    print(f"after {summary['settle_time']:g} s: RMS ||e_p|| = {at['e_p_rms_m']:.3g} m, "
          f"max ||e_p|| = {at['e_p_max_m']:.3g} m, RMS ||e_eps|| = {at['e_eps_rms']:.3g}, "
          f"max 1 - e_eta = {at['one_minus_e_eta_max']:.3g}")
    print(f"peak torque {summary['torque']['peak_Nm']:.3g} N m; flags: "
          f"{summary['flags'] or 'none'}; (29) held "
          f"{summary['assumption_29']['fraction_of_time_held']:.0%} of the time "
          f"(worst ratio {summary['assumption_29']['worst_ratio']:.3g})")
    print(f"wrote {out / 'summary.json'}, traces.npz and {len(figs)} figures", flush=True)
    return 0


def summary_tau_max(scn):
    import numpy as np
    return np.asarray(scn.plant.tau_max)


def cmd_selfmotion(args) -> int:
    import numpy as np

    from jaxrobust import io, plots
    from jaxrobust.simulate import self_motion_comparison
    robot = args.robot or "panda"
    task = args.task or ("position" if robot == "puma560" else "pose")
    extra = {"controller": {"task": task, "criteria": ["manipulability", "joint_limits"]},
             "gains": {"k": args.k, "weights": [0.5, 0.5]}}
    if robot == "panda" and args.q3 is not None:
        # Start with joint 3 turned towards its limit: there the criteria have work to do.
        from jaxrobust.scenario import panda_joint3_start
        extra["initial"] = panda_joint3_start(args.q3)
    if robot == "puma560" and task == "position":
        # With no tool the PUMA's task point is its wrist centre, and the position task's
        # null space is the wrist alone; a 0.1 m tool couples the whole arm into it.
        extra["robot"] = {"tool": [0.0, 0.0, args.tool]}
    args.robot = robot
    scn = _scenario(args, extra)
    out = Path(args.out) / f"{robot}_{task}"
    print(f"self-motion on vs off: {robot}, {task} task ...", flush=True)
    res = self_motion_comparison(scn)
    rows = {}
    for key, (summary, tr) in res.items():
        tr = dict(tr, q_min=np.asarray(scn.plant.q_min), q_max=np.asarray(scn.plant.q_max))
        res[key] = (summary, tr)
        io.write_json(out / f"summary_{key}.json", summary)
        io.write_npz(out / f"traces_{key}.npz", tr)
        margin = np.min(np.minimum(tr["q"] - tr["q_min"], tr["q_max"] - tr["q"]), axis=1)
        rows[key] = {
            "e_p_rms_m": summary["after_transient"]["e_p_rms_m"],
            "e_eps_rms": summary["after_transient"]["e_eps_rms"],
            "manipulability_mean": float(np.mean(tr["manipulability"])),
            "manipulability_min": float(np.min(tr["manipulability"])),
            "joint_margin_min_deg": float(np.degrees(np.min(margin))),
            "joint_margin_final_deg": float(np.degrees(margin[-1])),
            "joint_limit_measure_final": float(_jl_measure(tr["q"][-1], tr["q_min"], tr["q_max"])),
            "flags": summary["flags"],
        }
    io.write_json(out / "comparison.json", rows)
    plots.self_motion(res["on"][1], res["off"][1], out / "self_motion.png",
                      robot=f"({robot}, {task})")
    for key, r in rows.items():
        print(f"{key:>3}: RMS ||e_p|| {r['e_p_rms_m']:.3g} m, manipulability mean "
              f"{r['manipulability_mean']:.4f} (min {r['manipulability_min']:.4f}), "
              f"joint margin min {r['joint_margin_min_deg']:.1f} deg (at the end "
              f"{r['joint_margin_final_deg']:.1f}), joint-limit measure (47) "
              f"at the end {r['joint_limit_measure_final']:.3f}")
    print(f"wrote {out}", flush=True)
    return 0


def _jl_measure(q, lo, hi):
    import numpy as np
    return np.prod(4 * (hi - q) * (q - lo) / (hi - lo) ** 2)


MC_SETTINGS = ("robot", "duration", "dt", "float32", "samples", "uncertainty", "seed", "chunk",
               "spec_p", "plant_set", "no_worst_traces")


def cmd_montecarlo(args) -> int:
    from jaxrobust import distributed, montecarlo, perturb
    from jaxrobust import scenario as S
    job = distributed.check_args(args.coordinator, args.num_processes, args.process_id,
                                 args.distributed)
    montecarlo.check_args(args)
    # What `jaxrobust merge` needs to rebuild the study, the files' contents included.
    info = {"command": "montecarlo", "settings": {k: getattr(args, k) for k in MC_SETTINGS},
            "config_file": args.config, "config": S.load_toml(args.config) if args.config
            else None, "gains_file": args.gains, "gains": _gains_table(args)}
    if job is not None:
        # A bad input is refused before this process joins the job (the others would wait
        # for it), and the job is joined before anything starts a JAX backend.
        conf = copy.deepcopy(info["config"] or {})
        pert = conf.pop("perturbation", {})
        for sec, vals in _overrides(args, gains=info["gains"]).items():
            conf.setdefault(sec, {}).update(vals)
        S.resolve(conf, robot=args.robot)
        if args.plant_set is not None:
            pert["plant_set"] = args.plant_set
        try:
            perturb.spec_from_dict(pert, args.uncertainty)
        except ValueError as e:
            raise S.ConfigError(str(e)) from None
        distributed.initialize(job, timeout_s=args.wait_timeout)
    return montecarlo.main(args, _scenario(args), info=info)


def cmd_merge(args) -> int:
    import argparse
    import json

    import numpy as np

    from jaxrobust import montecarlo
    from jaxrobust import scenario as S
    path = Path(args.out) / "command.json"
    if not path.is_file():
        raise S.ConfigError(f"{path} does not exist: `jaxrobust merge` merges a run made by "
                            "`jaxrobust montecarlo` (or run that command again with --resume)")
    try:
        info = json.loads(path.read_text())
        st = info["settings"]
        mc = argparse.Namespace(**{k: st[k] for k in MC_SETTINGS}, out=args.out,
                                merge_only=True, resume=True, no_progress=True, gains=None,
                                config=None)
    except (ValueError, KeyError, TypeError) as e:
        raise S.ConfigError(f"{path} is not the settings file of a `jaxrobust montecarlo` run "
                            f"({type(e).__name__}: {e})") from None
    mc.no_worst_traces = bool(st.get("no_worst_traces")) or args.no_worst_traces
    o = _overrides(mc, gains=info.get("gains"))
    conf = copy.deepcopy(info.get("config") or {})
    perturbation = conf.pop("perturbation", {})
    for sec, vals in o.items():
        conf.setdefault(sec, {}).update(vals)
    scn = S.load(None, robot=st["robot"], overrides=conf,
                 dtype=np.float32 if st["float32"] else np.float64)
    scn.config["perturbation"] = perturbation  # as S.load does for a file's table
    return montecarlo.main(mc, scn)


def cmd_worstcase(args) -> int:
    from jaxrobust import worstcase
    return worstcase.main(args, _scenario(args))


def cmd_tune(args) -> int:
    from jaxrobust import tune
    return tune.main(args, _scenario(args))


COMMANDS = {"simulate": cmd_simulate, "selfmotion": cmd_selfmotion,
            "montecarlo": cmd_montecarlo, "merge": cmd_merge, "tune": cmd_tune,
            "worstcase": cmd_worstcase}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    # One XLA host device per core and the faster-compiling loop emitters, unless the
    # user's XLA_FLAGS says otherwise (jaxrobust.xla_setup); before the backend starts.
    from jaxrobust.xla_setup import configure_host
    configure_host()
    import jax
    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))
    from jaxrobust.distributed import DistributedError
    from jaxrobust.scenario import ConfigError
    try:
        return COMMANDS[args.command](args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except DistributedError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
