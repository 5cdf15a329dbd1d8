"""Parameter sweeps on top of the Monte Carlo engine (no loops of their own).

A sweep is a list of points, each a set of scenario overrides (TOML-shaped
dicts) and optionally a perturbation level; every point runs
:func:`jaxrobust.montecarlo.run` and :func:`jaxrobust.uub.analyse` on the
same seed (so the points see the same perturbation draws: common random
numbers), and the sweep collects one row per point: quantiles of the empirical
ultimate bound, Theorem 1's bound, the fraction of samples inside it, the
fraction for which (29) held, the probability of meeting the spec with its
Clopper-Pearson interval, peak torque and divergences. The scripts in
``sweeps/`` are a few lines each on top of :func:`run_sweep`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxrobust import io, montecarlo, perturb, report, uub
from jaxrobust import scenario as S


def run_sweep(name: str, points: list[dict], *, samples: int = 32, seed: int = 0,
              uncertainty: float = 0.2, base: dict | None = None, robot: str | None = None,
              out="runs/sweeps", spec_p: float = 1e-3, chunk: int = 32,
              progress: bool = True, reports: bool = False) -> dict:
    """Run every point; ``points[k] = {"label": x, "overrides": {...}, "uncertainty": u,
    "spec": {Spec field: value}}``.

    Writes ``OUT/NAME.csv`` and ``OUT/NAME.json`` (:func:`jaxrobust.report.write_sweep`)
    and returns the columns. ``reports``: each point's folder also gets the Monte Carlo
    report (:func:`jaxrobust.report.write_report`: ``report.md``, ``summary.json``, figures).
    """
    out = Path(out)
    rows = []
    for k, pt in enumerate(points):
        conf = {sec: dict(v) for sec, v in (base or {}).items()}
        for sec, vals in pt.get("overrides", {}).items():
            conf.setdefault(sec, {}).update(vals)
        scn = S.load(robot=robot, overrides=conf)
        spec = perturb.Spec(uncertainty=pt.get("uncertainty", uncertainty),
                            **pt.get("spec", {}))
        folder = io.fresh_folder(out / name / f"point_{k:02d}")
        if progress:
            print(f"[{name}] point {k + 1}/{len(points)}: {pt['label']}", flush=True)
        data, timing, cfg = montecarlo.run(scn, spec, samples, seed, folder, chunk=chunk,
                                           progress=progress)
        summary, per = uub.analyse(scn, data, cfg, spec_p=spec_p)
        if reports:
            report.write_report(folder, scn, spec, data, summary, per, cfg, timing, seed)
        q = summary["quantiles"]
        u = summary["uub"]
        c = summary["claims"]
        cp = lambda name, c=c: c[name]["clopper_pearson_95"] if name in c else [np.nan] * 2
        rows.append({
            "label": pt["label"],
            "z_sup_p50": q["z_sup"]["p50"], "z_sup_p95": q["z_sup"]["p95"],
            "z_sup_max": q["z_sup"]["max"],
            "e_p_max_p95": q["e_p_max"]["p95"],
            "bound_p50": u["bound_at_Ts"]["p50"],
            "inside_bound": u["fraction_inside_bound"],
            "assumption_held": u["assumption_29_held_throughout"],
            "inside_pointwise": u["fraction_inside_bound_pointwise"],
            "inside_pointwise_ci_low": cp("inside_bound_pointwise")[0],
            "inside_pointwise_ci_high": cp("inside_bound_pointwise")[1],
            "pointwise_ratio_max": u["pointwise_ratio_max"].get("max", np.nan),
            "z0_p50": u["z0"]["p50"], "z0_max": u["z0"]["max"],
            "V0_upper_p50": u["V0_upper"]["p50"], "V0_upper_max": u["V0_upper"]["max"],
            "V0_below_2": u["V0_below_2"] if u["V0_below_2"] is not None else np.nan,
            "hemisphere_observed": (u["stayed_on_hemisphere"]
                                    if u["stayed_on_hemisphere"] is not None else np.nan),
            "hemisphere_certified": (u["hemisphere_certified"]
                                     if u["hemisphere_certified"] is not None else np.nan),
            "hemisphere_certified_ci_low": cp("hemisphere_certified")[0],
            "hemisphere_certified_ci_high": cp("hemisphere_certified")[1],
            "spec_probability": summary["spec"]["probability"],
            "spec_ci_low": summary["spec"]["clopper_pearson_95"][0],
            "spec_ci_high": summary["spec"]["clopper_pearson_95"][1],
            "tau_peak_max": q["tau_peak"]["max"],
            "manipulability_min_p50": q["manipulability_min"]["p50"],
            "joint_margin_min_p50": q["joint_margin_min"]["p50"],
            "manipulability_final_p50": q["manipulability_final"]["p50"],
            "joint_margin_final_p50": q["joint_margin_final"]["p50"],
            "diverged": summary["diverged"], "stopped": summary["stopped"],
            "compile_s": timing["compile_s"], "run_s": timing["run_s"],
        })
    return report.write_sweep(out, name, samples, seed, rows)


def plot_bounds(name: str, x, cols: dict, out="runs/sweeps", xlabel="", logx=True,
                extra: dict | None = None):
    """Empirical ultimate bound (median, p95, max) and Theorem 1's bound against ``x``."""
    from jaxrobust import plots
    ys = {"empirical sup||z|| median": cols["z_sup_p50"],
          "empirical p95": cols["z_sup_p95"], "empirical max": cols["z_sup_max"],
          "Theorem 1 bound (median)": cols["bound_p50"]}
    ys.update(extra or {})
    return plots.curves(np.asarray(x, float), ys, Path(out) / f"{name}.png", xlabel=xlabel,
                        ylabel=r"$\sup_{t \geq T_s}\|z_q\|$", title=name.replace("_", " "),
                        logx=logx, logy=True)
