"""Reports: every file a command writes besides the Monte Carlo's chunks (:mod:`jaxrobust.io`).

* Monte Carlo: :func:`write_report` (``samples.npz``, ``samples.csv``,
  ``envelopes.npz``, ``summary.json``, ``report.md`` and figures; the worst sample's
  traces, kept by the batch program, :func:`write_worst_sample`), :func:`render_report`;
* ``simulate`` / ``selfmotion``: :func:`write_simulation`, :func:`write_self_motion`;
* ``tune``: :func:`write_tune`, :func:`gains_toml`, :func:`held_out_reports` (the
  held-out test batch through the Monte Carlo engine, one report per gain set);
* ``worstcase``: :func:`write_worstcase`; the sweeps: :func:`write_sweep`.

Figures are drawn by :mod:`jaxrobust.plots`. The numbers come from the engines and
:mod:`jaxrobust.uub`; nothing is computed here beyond formatting them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from jaxrobust import io, montecarlo, uub
from jaxrobust import rollout as ro


def envelope_series(scn, data: dict, cfg: ro.RolloutConfig):
    """``(t, {name: (n_ok, n_t)})``: the decimated error traces of the samples that did
    not stop, for :func:`jaxrobust.plots.envelopes`."""
    t = cfg.trace_times
    ok = (data["status"] & cfg.stop_mask) == 0
    series = {r"$\|e_p\|$ [m]": data["trace_e_p"][ok], r"$\|z_q\|$": data["trace_z"][ok]}
    if scn.controller.m == 6:
        series[r"$\|e_\varepsilon\|$"] = data["trace_e_eps"][ok]
    return t, series


def write_report(out, scn, spec, data, summary, per, cfg, timing, seed,
                 worst_traces: bool = True) -> list:
    """``samples.npz``, ``samples.csv``, ``summary.json``, figures and ``report.md`` of a
    Monte Carlo run (``summary, per``: :func:`jaxrobust.uub.analyse`).

    ``worst_traces``: the worst sample's error and torque figures
    (:func:`write_worst_sample`, from the traces the batch program kept)."""
    from jaxrobust import plots
    out = Path(out)
    table = per_sample_table(data, per)
    io.write_csv(out / "samples.csv", table)
    npz = {k: v for k, v in data.items() if not k.startswith(("trace_", "worst_"))}
    npz.update({k: v for k, v in per.items()})
    io.write_npz(out / "samples.npz", npz, compress=False)  # 0.01 s, not 0.23 s, at 4160
    t, series = envelope_series(scn, data, cfg)
    io.write_npz(out / "envelopes.npz", {"t": t, "e_p": data["trace_e_p"],
                                         "e_eps": data["trace_e_eps"], "z": data["trace_z"]},
                 compress=False)
    ok = (data["status"] & cfg.stop_mask) == 0
    figs = {}
    if ok.any():
        figs["envelopes"] = plots.envelopes(t, series, out / "envelopes.png",
                                            title=f"Error envelopes over {ok.sum()} samples")
    if ok.any():
        tb, bound_t = uub.bound_curve(scn, data, cfg)
        figs["pointwise_bound"] = plots.envelopes(
            tb, {r"$\|z_q(t)\|$ / bound$(t)$": data["trace_z"][ok] / bound_t[ok]},
            out / "pointwise_bound.png",
            title=f"Theorem 1 pointwise: ||z_q(t)|| over bound(t), {ok.sum()} samples "
                  "(inside while < 1)")
        worst = uub.worst_pointwise(per["pointwise_ratio_max_t_gt_0"], ok, uub.WORST_SHOWN)
        figs["pointwise_bound_worst"] = plots.against_bound(
            tb, data["trace_z"][worst], bound_t[worst],
            [f"#{data['index'][j]}: z(0) {data['m_z0'][j]:.2g}, max_(t>0) z/bound "
             f"{per['pointwise_ratio_max_t_gt_0'][j]:.2g}" for j in worst],
            out / "pointwise_bound_worst.png",
            title=f"The {len(worst)} samples closest to Theorem 1's bound(t) for t > 0\n"
                  "(bound from V(0) <= lambda2' ||z_q(0)||^2: the transient included)")
    bound_med = float(np.median(per["bound_Ts"]))
    figs["bound_histogram"] = plots.histogram(
        data["m_z_sup"][ok], out / "ultimate_bound_histogram.png",
        marks={"Theorem 1 bound (median over samples)": bound_med},
        xlabel=r"empirical ultimate bound $\sup_{t\geq T_s}\|z_q\|$",
        title="Empirical ultimate bounds vs Theorem 1")
    figs["bound_scatter"] = plots.scatter(
        per["bound_Ts"][ok], data["m_z_sup"][ok], out / "empirical_vs_theory.png",
        xlabel="Theorem 1 bound at T_s", ylabel="empirical sup ||z_q|| after T_s",
        title="Empirical vs theoretical bound", color=data["m_assumption_frac"][ok],
        clabel="fraction of time (29) held")
    if ok.any():
        pos = montecarlo.worst_position(data["status"], data["m_z_sup"], cfg.stop_mask)
        summary["worst_sample"] = int(data["index"][pos])
    if ok.any() and worst_traces:
        figs.update(write_worst_sample(out, scn, data, cfg, summary["worst_sample"]))
    sens = summary["sensitivity"][:12]
    if sens:
        figs["sensitivity"] = plots.bars([r["parameter"] for r in sens],
                                         [r["spearman_z_sup"] for r in sens],
                                         out / "sensitivity.png",
                                         xlabel="Spearman rank correlation with sup ||z_q||",
                                         title="What drives the ultimate bound")
    gs = summary.get("gradient_sensitivity")
    if gs and gs["rows"]:
        top = gs["rows"][:12]
        figs["gradient_sensitivity"] = plots.bars(
            [r["parameter"] for r in top],
            [np.nan_to_num(r["sobol_total_upper"]) for r in top],
            out / "gradient_sensitivity.png",
            xlabel=f"DGSM upper bound on the total Sobol index of {gs['metric']}",
            title=f"What drives {gs['metric']}: gradients over {gs['used']} samples")
    summary["timing"] = timing
    summary["perturbation"] = spec.describe()
    summary["figures"] = {k: str(Path(v).name) for k, v in figs.items()}
    io.write_json(out / "summary.json", summary)
    io.write_text(out / "report.md", render_report(scn, summary, cfg))
    return list(figs.values())


def write_worst_sample(out, scn, data: dict, cfg, worst: int) -> dict:
    """Sample ``worst``'s error and torque figures, from the vector traces the batch
    program kept for each chunk's worst sample
    (:func:`jaxrobust.montecarlo.worst_sample_traces`); none if it has none (a run
    folder written before they were kept)."""
    from jaxrobust import plots
    out = Path(out)
    tr = montecarlo.worst_sample_traces(data, cfg, worst)
    if tr is None:
        return {}
    figs = {"worst_position": plots.position_errors(
        tr, out / "worst_position_errors.png", title=f"Worst sample #{worst}: position errors")}
    if scn.controller.m == 6:
        figs["worst_orientation"] = plots.orientation_errors(
            tr, out / "worst_orientation_errors.png",
            title=f"Worst sample #{worst}: orientation errors")
    figs["worst_torques"] = plots.torques(tr, out / "worst_torques.png",
                                          title=f"Worst sample #{worst}: torques")
    return figs


def _fmt(x):
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.3g}"


def ci(c: dict) -> str:
    """``k/n = f (95 % CI [lo, hi])`` of a :func:`jaxrobust.uub.claim`."""
    if not c["n"]:
        return "n/a (no samples)"
    lo, hi = c["clopper_pearson_95"]
    return f"{c['k']}/{c['n']} = {c['fraction']:.1%} (95 % CI [{lo:.1%}, {hi:.1%}])"


def render_report(scn, s, cfg) -> str:
    """``report.md`` of a Monte Carlo run from its ``summary.json`` contents ``s``."""
    u = s["uub"]
    c = s["claims"]
    N = s["samples"]
    lines = [
        f"# Monte Carlo robustness report: {scn.model.name}, {scn.controller.task} task",
        "",
        f"{N} samples, perturbation level {s['perturbation']['uncertainty']:.0%} "
        f"about the {s['perturbation']['plant_set']!r} plant set "
        f"(see `summary.json` for the full spec), {cfg.n_steps} RK4 steps of {cfg.dt:g} s, "
        f"T_s = {cfg.settle_time:g} s. Diverged: {ci(c['diverged'])}; stopped (any stop "
        f"flag): {ci(c['stopped'])}; status counts: {s['status_counts']}.",
        "",
        "Every fraction below counts all samples, with its Clopper-Pearson 95 % interval; a "
        "stopped sample counts as a failure of the claim (`summary.json` `claims` says which "
        "samples each covers). Quantiles cover the non-stopped samples only.",
        "",
        f"## Errors after the transient ({s['quantiles_cover']})",
        "",
        "| metric | p5 | median | p95 | max |",
        "|---|---|---|---|---|",
    ]
    for k, q in s["quantiles"].items():
        lines.append(f"| {k} | {_fmt(q['p5'])} | {_fmt(q['p50'])} | {_fmt(q['p95'])} | "
                     f"{_fmt(q['max'])} |")
    sp = s["spec"]
    sb = s["scenario_bound"]
    lines += [
        "",
        "## Specification and confidence",
        "",
        f"P(max ||e_p|| after T_s < {sp['e_p_max_after_Ts_below_m']:g} m): "
        f"{ci(c['spec_met'])}.",
        "",
        f"Scenario bound (covers {sb['covers']}): a new sample stops or exceeds this run's "
        f"maximum sup ||z_q|| ({_fmt(sb['max_z_sup'])}) with probability at most "
        f"{sb['epsilon_at_beta_0.01']:.2e} at 99 % confidence "
        f"({sb['epsilon_at_beta_0.001']:.2e} at 99.9 %).",
        "",
        "## The UUB claim, sample by sample",
        "",
        f"Theorem 1 (derived from (36) and (39), hemisphere form; lambda3 = "
        f"{u['lambda3']:.3g}; `m1, m2` are estimates: per sample, the extreme eigenvalues of "
        f"the plant's M(q) over the start and {uub.N_RANDOM_CONFIGS} random configurations, not "
        f"certified bounds; smallest m1 estimated {u['m1_min']:.3g}, largest m2 estimated "
        f"{u['m2_max']:.3g}) gives a median bound {_fmt(u['bound_at_Ts']['p50'])} on "
        f"||z_q|| at T_s (limit {_fmt(u['bound_limit']['p50'])}; the paper's form with the "
        f"measured phi = (1 - e_eta)^2: "
        f"{_fmt(u['paper_form_bound_limit_with_measured_phi']['p50'])}).",
        "",
        f"- sup_(t >= T_s) ||z_q|| inside the bound at T_s: {ci(c['inside_bound_at_Ts'])} "
        f"(empirical / bound: median {_fmt(u['ratio_empirical_over_bound'].get('p50'))},"
        f" max {_fmt(u['ratio_empirical_over_bound'].get('max'))})",
        f"- ||z_q(t)|| inside bound(t) at every trace time from t = 0 (pointwise, as Theorem 1 "
        f"states it): {ci(c['inside_bound_pointwise'])} (max over t of ||z_q|| / bound: "
        f"median {_fmt(u['pointwise_ratio_max'].get('p50'))}, max "
        f"{_fmt(u['pointwise_ratio_max'].get('max'))})",
        f"- assumption (29) held at every step: {ci(c['assumption_29_held_throughout'])}; "
        f"on average it held {u['assumption_29_mean_fraction_of_time']:.1%} of the time "
        f"(95 % CI [{u['assumption_29_mean_fraction_of_time_ci95'][0]:.1%}, "
        f"{u['assumption_29_mean_fraction_of_time_ci95'][1]:.1%}], "
        f"{u['assumption_29_mean_covers']})",
        f"- inside the bound where (29) held throughout: {ci(c['inside_bound_where_29_held'])};"
        f" where it failed or the sample stopped: {ci(c['inside_bound_where_29_failed'])}",
        f"- Spearman(worst (29) ratio, sup ||z_q||) = "
        f"{_fmt(u['spearman_assumption_ratio_vs_z_sup'])} (permutation p = "
        f"{_fmt(u['spearman_assumption_ratio_vs_z_sup_p'])})",
    ]
    if "stayed_on_hemisphere" in c:
        lines += [
            f"- the hemisphere form needs e_eta >= 0 throughout: observed in "
            f"{ci(c['stayed_on_hemisphere'])}; certified (e_eta(0) >= 0, V(0) < 2, "
            f"lambda2' eps / lambda3 < 2 and (29) held throughout) in "
            f"{ci(c['hemisphere_certified'])}"]
    if u.get("pointwise_worst_samples"):
        lines += [
            f"- the start: ||z_q(0)|| median {_fmt(u['z0']['p50'])}, max {_fmt(u['z0']['max'])};"
            f" V(0) <= lambda2' ||z_q(0)||^2: median {_fmt(u['V0_upper']['p50'])}, max "
            f"{_fmt(u['V0_upper']['max'])}" + (f"; the certificate's start condition V(0) < 2"
                                               f" in {ci(c['V0_below_2'])}"
                                               if "V0_below_2" in c else "")
            + f"; lambda2' eps / lambda3 <= {_fmt(u['lambda2_eps_over_lambda3_max'])}",
            "- closest to bound(t) for t > 0 (`pointwise_bound_worst.png`; at t = 0 the ratio "
            "is sqrt(lambda1 / lambda2') by construction): " + "; ".join(
                f"#{w['index']} max_(t>0) z/bound {_fmt(w['ratio_max_t_gt_0'])}"
                + (f" (first crossing {w['first_crossing_s']:.3g} s)"
                   if np.isfinite(w["first_crossing_s"]) else "")
                for w in u["pointwise_worst_samples"])]
    if "sub_task" in s:
        st = s["sub_task"]
        lines += [
            "",
            f"## Sub-task error e_N (null space of dimension {st['null_space_dim']})",
            "",
            "The paper's UUB claim for e_N follows from (24): ||e_N|| = ||(I - J+ J) r_q|| <= "
            "||r_q|| <= ||z_q||, so Theorem 1's bound covers it.",
            "",
            f"- sup_(t >= T_s) ||e_N||: median {_fmt(st['e_N_max_after_Ts']['p50'])}, max "
            f"{_fmt(st['e_N_max_after_Ts']['max'])} (over bound at T_s: max "
            f"{_fmt(st['e_N_over_bound_at_Ts'].get('max'))})",
            f"- inside Theorem 1's bound at T_s: {ci(c['e_N_inside_bound_at_Ts'])}",
            f"- below sup ||z_q|| (the identity (24)): {ci(c['e_N_below_z_sup'])}",
        ]
    n_ok = s["claims"]["stopped"]["n"] - s["claims"]["stopped"]["k"]
    perms = s["sensitivity"][0]["permutations"] if s["sensitivity"] else 0
    lines += [
        "",
        f"## Sensitivity (Spearman rank correlation over the {n_ok} non-stopped samples)",
        "",
        f"p: two-sided permutation p-value ({perms} permutations); *: distinguishable from "
        "zero at 5 % family-wise over all the parameters (Holm-Bonferroni).",
        "",
        "| perturbation | vs sup ||z_q|| | p | vs RMS ||e_p|| | p |",
        "|---|---|---|---|---|",
    ]
    for r in s["sensitivity"][:15]:
        star_z = "*" if r.get("significant_z_sup") else ""
        star_p = "*" if r.get("significant_e_p_rms") else ""
        lines.append(f"| {r['parameter']} | {_fmt(r['spearman_z_sup'])}{star_z} | "
                     f"{_fmt(r.get('p_z_sup'))} | {_fmt(r['spearman_e_p_rms'])}{star_p} | "
                     f"{_fmt(r.get('p_e_p_rms'))} |")
    n_sig = sum(bool(r.get("significant_z_sup")) for r in s["sensitivity"])
    lines += ["", f"{n_sig} of {len(s['sensitivity'])} correlations with sup ||z_q|| are "
              "distinguishable from zero at this sample size."]
    lines += gradient_section(s)
    lines += ["", "## Figures", ""]
    for k, f in s["figures"].items():
        lines.append(f"![{k}]({f})")
    t = s["timing"]
    lines += ["", f"Timing: compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s for "
              f"{t['samples_run']} samples"
              + (f" ({t['sample_steps_per_s']:.3g} sample-steps/s)."
                 if "sample_steps_per_s" in t else "."), ""]
    return "\n".join(lines)


def gradient_section(s) -> list:
    """``report.md``'s section on the gradient sensitivities (:mod:`jaxrobust.dgsm`), if
    the run computed them."""
    gs = s.get("gradient_sensitivity")
    if not gs:
        return []
    m = gs["metric"]
    rho = {r["parameter"]: r.get(f"spearman_{m}") for r in s["sensitivity"]}
    lines = [
        "",
        f"## Sensitivity by gradients (d {m} / d u over {gs['used']} of {gs['samples']} "
        "samples)",
        "",
        f"{gs['samples_are']}, {gs['stopped_or_nonfinite']} left out (stopped or a non-finite "
        f"gradient). Coordinates: {gs['coordinates']}. Var({m}) = "
        f"{_fmt(gs['metric_variance'])} over them; the total-Sobol upper bound is C E[(dJ/du)^2]"
        " / Var J (C: the Poincare constant of u's distribution, 4/pi^2 for U(-1, 1)).",
        "",
        "| rank | perturbation | mean dJ/du (95 % CI) | std | E abs(dJ/du) | E (dJ/du)^2 | "
        "total Sobol <= | Spearman |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in gs["rows"][:15]:
        lo, hi = r["mean_ci95"]
        lines.append(f"| {r['rank']} | {r['parameter']} | {_fmt(r['mean'])} ([{_fmt(lo)}, "
                     f"{_fmt(hi)}]) | {_fmt(r['std'])} | {_fmt(r['mean_abs'])} | "
                     f"{_fmt(r['mean_sq'])} | {_fmt(r['sobol_total_upper'])} | "
                     f"{_fmt(rho.get(r['parameter']))} |")
    if "same_rollouts_max_rel_diff" in gs:
        lines += ["", f"The gradient program's {m} equals the Monte Carlo's for the same samples "
                  f"to {gs['same_rollouts_max_rel_diff']:.1e} (relative)."]
    t = gs["timing"]
    lines += ["", f"Gradient timing: compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s."]
    return lines


def per_sample_table(data: dict, per: dict) -> dict:
    """The columns of ``samples.csv``: index, status, metrics, ``m1, m2``, the per-sample
    UUB results and the named draws."""
    cols = {"index": data["index"], "status": data["status"]}
    for k, v in data.items():
        if k.startswith("m_"):
            cols[k[2:]] = v
    cols["m1"], cols["m2"] = data["m1"], data["m2"]
    cols["payload_kg"] = data["payload"]
    for k in ("bound_Ts", "bound_limit", "inside_bound", "inside_bound_pointwise",
              "pointwise_ratio_max", "pointwise_first_crossing_s", "V0_upper",
              "hemisphere_certified", "assumption_held", "spec_met"):
        cols[k] = per[k].astype(float) if per[k].dtype == bool else per[k]
    cols.update(uub.variate_columns(data))
    return cols


# ---- simulate, selfmotion ----------------------------------------------------------------


def write_simulation(out, scn, summary: dict, traces: dict) -> list:
    """``summary.json``, ``traces.npz`` and the paper's Figs. 1-3 (``position_errors.png``,
    ``orientation_errors.png``, ``torques.png``) plus ``robustness.png``."""
    from jaxrobust import plots
    out = Path(out)
    io.write_json(out / "summary.json", summary)
    io.write_npz(out / "traces.npz", traces)
    return [
        plots.position_errors(traces, out / "position_errors.png"),
        plots.orientation_errors(traces, out / "orientation_errors.png"),
        plots.torques(traces, out / "torques.png", tau_max=np.asarray(scn.plant.tau_max)),
        plots.robustness(traces, out / "robustness.png"),
    ]


def write_self_motion(out, scn, res: dict, rows: dict, label: str) -> None:
    """``summary_{on,off}.json``, ``traces_{on,off}.npz`` (with the joint limits),
    ``comparison.json`` and ``self_motion.png`` of
    :func:`jaxrobust.simulate.self_motion_comparison` and its ``rows``."""
    from jaxrobust import plots
    out = Path(out)
    limits = {"q_min": np.asarray(scn.plant.q_min), "q_max": np.asarray(scn.plant.q_max)}
    traces = {}
    for key, (summary, tr) in res.items():
        traces[key] = dict(tr, **limits)
        io.write_json(out / f"summary_{key}.json", summary)
        io.write_npz(out / f"traces_{key}.npz", traces[key])
    io.write_json(out / "comparison.json", rows)
    plots.self_motion(traces["on"], traces["off"], out / "self_motion.png", robot=label)


# ---- tune --------------------------------------------------------------------------------


def gains_toml(g) -> str:
    """A ``[gains]`` table that ``simulate``, ``montecarlo`` and ``tune`` accept (``--gains``)."""
    from jaxrobust.config import GAIN_FIELDS
    lines = ["# Tuned by `jaxrobust tune`", "[gains]"]
    for f in GAIN_FIELDS:
        v = np.asarray(getattr(g, f))
        lines.append(f"{f} = {repr(float(v)) if v.ndim == 0 else [float(x) for x in v]}")
    return "\n".join(lines) + "\n"


def held_out_reports(scn, spec, gains: dict, seed: int, size: int, out) -> dict:
    """The held-out test batch through the Monte Carlo engine once per set of ``gains``
    (``{label: Gains}``; the same samples as :func:`jaxrobust.tune.evaluate` draws with
    ``seed``): a full Monte Carlo folder ``out/test_<label>`` each, and
    ``out/test_envelopes.png`` with their error envelopes on the same axes. Returns
    ``{label: summary of the UUB check}``."""
    from jaxrobust import plots
    out = Path(out)
    groups, rows = {}, {}
    for label, g in gains.items():
        s = dataclasses.replace(scn, gains=g)
        folder = io.fresh_folder(out / f"test_{label}")
        data, timing, cfg = montecarlo.run(s, spec, size, seed, folder, chunk=size,
                                           progress=False)
        summary, per = uub.analyse(s, data, cfg)
        write_report(folder, s, spec, data, summary, per, cfg, timing, seed, worst_traces=False)
        t, groups[label] = envelope_series(s, data, cfg)
        q, u = summary["quantiles"], summary["uub"]
        rows[label] = {"z_sup_median": q["z_sup"]["p50"], "z_sup_max": q["z_sup"]["max"],
                       "e_p_max_p95_m": q["e_p_max"]["p95"],
                       "bound_at_Ts_median": u["bound_at_Ts"]["p50"],
                       "inside_bound": u["fraction_inside_bound"],
                       "assumption_29_held_throughout": u["assumption_29_held_throughout"],
                       "spec_probability": summary["spec"]["probability"],
                       "diverged": summary["diverged"], "stopped": summary["stopped"]}
    plots.envelopes(t, None, out / "test_envelopes.png", groups=groups,
                    title=f"Held-out test batch ({size} samples): " + " vs ".join(gains))
    return rows


def _horizon_summary(diag):
    """Growth of the gradient norm over the second half of the horizon, per gain set."""
    if diag is None:
        return None
    out = {"wall_s": diag["wall_s"]}
    for k in ("before", "after"):
        g = np.asarray(diag[k]["grad_norm"])
        out[k] = {"grad_norm_at_T": float(g[-1]), "grad_norm_at_T_half": float(g[len(g) // 2]),
                  "max_over_h": float(np.max(g))}
    return out


def write_tune(out, scn, res, rs_gains, evaluations: dict, test_mc: dict, diag,
               timing: dict) -> dict:
    """``gains.toml``, ``gains_random_search.toml``, ``summary.json``, ``loss.png``,
    ``gains.png`` and (``diag``) ``grad_vs_horizon.{json,png}`` of a tuning run: ``res``
    (:class:`jaxrobust.tune.TuneResult`), ``evaluations`` (``before``, ``after``,
    ``random_search``: :func:`jaxrobust.tune.evaluate` on the test batch), ``test_mc``
    (:func:`held_out_reports`), ``diag`` (:func:`jaxrobust.tune.gradient_vs_horizon`).
    Returns the summary."""
    from jaxrobust import plots, tune
    out = Path(out)
    if diag is not None:
        io.write_json(out / "grad_vs_horizon.json", diag)
        plots.curves(diag["before"]["horizon_s"],
                     {f"{k} tuning": diag[k]["grad_norm"] for k in ("before", "after")},
                     out / "grad_vs_horizon.png", xlabel="horizon h [s]",
                     ylabel="||dJ(h) / d log-gains||",
                     title=f"Gradient norm vs horizon ({diag['samples']} training samples)",
                     logy=True)
    io.write_text(out / "gains.toml", gains_toml(res.gains))
    io.write_text(out / "gains_random_search.toml", gains_toml(rs_gains))
    before, after = evaluations["before"], evaluations["after"]
    summary = {"before": before, "after": after, "random_search": evaluations["random_search"],
               "improvement_tracking_cost": before["tracking_cost_mean"]
               / max(after["tracking_cost_mean"], 1e-300),
               "test_monte_carlo": test_mc, "grad_vs_horizon": _horizon_summary(diag),
               "timing": dict(res.timing, **timing), "history": res.history,
               "initial_gains": tune.gains_dict(scn.gains),
               "tuned_gains": tune.gains_dict(res.gains)}
    io.write_json(out / "summary.json", summary)
    it = np.arange(1, len(res.history["train"]) + 1)
    plots.curves(it, {"train": res.history["train"], "validation": res.history["val"]},
                 out / "loss.png", xlabel="iteration", ylabel="loss", title="Tuning loss",
                 logy=True)
    gtraj = {f"K_q{j + 1}": [h["K_q"][j] for h in res.history["gains"]]
             for j in range(scn.model.dof)}
    gtraj.update({"rho0": [h["rho"][0] for h in res.history["gains"]],
                  "eps": [h["eps"] for h in res.history["gains"]]})
    plots.curves(it, gtraj, out / "gains.png", xlabel="iteration", ylabel="value",
                 title="Gain trajectories", logy=True)
    return summary


# ---- worstcase ---------------------------------------------------------------------------


def write_worstcase(out, res: dict, scn, spec) -> dict:
    """``summary.json`` (:func:`jaxrobust.worstcase.summarise`), ``worst_variates.npz``,
    ``worst_plant.json``, ``history.npz``, ``worstcase_history.png``, ``worst_traces.png``
    of a :func:`jaxrobust.worstcase.search` result. Returns the summary."""
    from jaxrobust import plots, worstcase
    out = Path(out)
    summary = worstcase.summarise(res, scn, spec)
    best = res["best"]
    io.write_npz(out / "worst_variates.npz", {f"v_{k}": v for k, v in best["variates"].items()
                                             if k != "noise_key"}
                 | {f"u_{k}": v for k, v in best["u"].items()})
    io.write_json(out / "worst_plant.json", {
        "variates": {k: np.asarray(v).tolist() for k, v in best["variates"].items()
                     if k != "noise_key"},
        "box_units": {k: np.asarray(v).tolist() for k, v in best["u"].items()},
        "plant": {k: np.asarray(v).tolist() for k, v in best["plant"].items()},
        "metrics": best["metrics"], "m1_estimate": best["m1"], "m2_estimate": best["m2"]})
    io.write_npz(out / "history.npz", {f"history_{k}": v for k, v in res["history"].items()}
                 | {f"random_{k}": np.asarray(v) for k, v in res["random"].items()})
    m = res["config"]["metric"]
    figs = {"history": plots.search_history(
        res["history"]["score"], out / "worstcase_history.png",
        random_max=summary["random"]["max"] if res["config"]["random_comparison"] else None,
        random_n=summary["random"]["n"], reference=summary["reference"], ylabel=m,
        title=f"Worst-case search: {m}, {len(res['starts'])} starts")}
    figs["traces"] = plots.worst_case_traces(
        best["traces"], best["theorem"]["bound_t"], out / "worst_traces.png",
        title=f"Worst plant found ({best['start_label']}, iteration {best['iteration']})")
    summary["figures"] = {k: Path(v).name for k, v in figs.items()}
    io.write_json(out / "summary.json", summary)
    return summary


# ---- compare -------------------------------------------------------------------------------


def _cell(x, pct=False):
    if isinstance(x, dict):  # a claim
        lo, hi = x["ci95"]
        return f"{x['k']}/{x['n']} [{lo:.0%}, {hi:.0%}]"
    return f"{x:.0%}" if pct else _fmt(x)


COMPARISON_COLUMNS = (  # (row key, markdown header)
    ("e_p_max_p50", "max ||e_p|| after T_s, median [m]"),
    ("e_p_max_p95", "p95"), ("e_p_max_max", "max"),
    ("e_p_rms_p50", "RMS ||e_p|| after T_s, median [m]"),
    ("e_eps_max_p50", "max ||e_eps|| after T_s, median"),
    ("z_sup_p50", "sup ||z_q|| after T_s, median"), ("z_sup_max", "max"),
    ("tau_peak_p50", "peak |tau|, median [N m]"), ("tau_peak_max", "max"),
    ("torque_cost_p50", "int ||tau||^2 dt, median [N^2 m^2 s]"),
    ("spec_met", "P(spec) k/N [95 % CI]"),
    ("inside_theorem1_bound_at_Ts", "inside Theorem 1 bound at T_s"),
    ("stopped", "stopped"),
)


def render_comparison(rows: list, meta: dict) -> str:
    """``comparison.md``: the side-by-side table of :func:`jaxrobust.compare.rows`."""
    from jaxrobust import compare
    cols = [(k, h) for k, h in COMPARISON_COLUMNS if k in rows[0]]
    lines = [
        f"# Baseline controllers on the same samples: {meta['robot']}, {meta['task']} task",
        "",
        f"{meta['samples']} samples per law, perturbation level {meta['uncertainty']:.0%} "
        f"about the {meta['plant_set']!r} plant set, seed {meta['seed']}, "
        f"{meta['duration']:g} s at dt = {meta['dt']:g} s, T_s = {meta['settle_time']:g} s; "
        f"spec: max ||e_p|| after T_s < {meta['spec_p']:g} m. Identical plants, disturbances "
        f"and starts for every law: {meta['same_samples']['identical']} (checked on "
        f"{len(meta['same_samples']['fields'])} per-sample fields: the indices bit for bit, "
        f"the draws and the plants built from them to {compare.SAMPLE_RTOL:g}). Wall time of the "
        f"{len(rows)} Monte Carlo runs: {meta['wall_s']:.0f} s.",
        "",
        "Quantiles cover each law's non-stopped samples; P(spec) and the bound count every "
        "sample (a stopped one fails), with Clopper-Pearson 95 % intervals. Theorem 1's bound "
        "is a theorem about (28) (`robust`) only; for the baselines it is a yardstick.",
        "",
        "| law | " + " | ".join(h.replace("|", "\\|") for _, h in cols) + " | wall [s] |",
        "|---|" + "---|" * (len(cols) + 1),
    ]
    for r in rows:
        lines.append(f"| {r['law']} | " + " | ".join(_cell(r[k]) for k, _ in cols)
                     + f" | {r['wall_s']:.0f} (compile {r['compile_s']:.0f}) |")
    lines += ["", "Laws (`jaxrobust/controller.py`): " + "; ".join(
        f"`{k}`: {v}" for k, v in LAW_TEXT.items() if k in {r['law'] for r in rows}) + ".",
        "", f"![envelopes]({meta['figure']})", ""]
    return "\n".join(lines)


LAW_TEXT = {
    "robust": "the paper's (28)",
    "no_robust": "(28) without its robust term",
    "pd_gravity": "G^(q) + K_q r_q + J_ex^T [e_p; e_eps]",
    "computed_torque": "M^(q) (qdd_r + Lambda r_q) + C^(q, qd) qd + G^(q) + F^(qd), "
                       "Lambda = diag(M^(q))^-1 K_q",
}


def write_comparison(out, spec, results: dict, meta: dict) -> dict:
    """``comparison.{md,csv,json}`` and ``comparison_envelopes.png`` of a
    :func:`jaxrobust.compare.run` with perturbation ``spec``, and each law's Monte Carlo
    report (:func:`write_report`) in ``out/<law>/`` (``meta``: the run's settings for
    the header; the identical-samples check and the rows are added). Returns the JSON
    contents."""
    from jaxrobust import compare, plots
    out = Path(out)
    for law, e in results.items():  # each law's own Monte Carlo report, in out/<law>/
        write_report(out / law, e.scenario, spec, e.data, e.summary, e.per, e.cfg, e.timing,
                     meta["seed"], worst_traces=False)
    rows = compare.rows(results)
    meta = dict(meta, same_samples=compare.same_samples(results),
                figure="comparison_envelopes.png")
    flat = [{k: (v["fraction"] if isinstance(v, dict) else v) for k, v in r.items()}
            for r in rows]
    io.write_csv(out / "comparison.csv", {k: [r.get(k) for r in flat] for k in flat[0]})
    groups = {}
    t = None
    for law, e in results.items():
        t, ser = envelope_series(e.scenario, e.data, e.cfg)
        if len(next(iter(ser.values()))):  # a law all of whose samples stopped has none
            # From the first trace point after t = 0 (the start's error is ~0 on a log axis).
            groups[law] = {k: v[:, t > 0] for k, v in ser.items() if "e_p" in k or "z_q" in k}
    t = None if t is None else t[t > 0]
    if groups:
        plots.envelopes(t, None, out / meta["figure"], groups=groups, bands=False,
                        title=f"{meta['robot']}: {meta['samples']} identical samples per law "
                              "(median solid, max dotted)")
    doc = {"settings": meta, "rows": rows}
    io.write_json(out / "comparison.json", doc)
    io.write_text(out / "comparison.md", render_comparison(rows, meta))
    return doc


# ---- sweeps ------------------------------------------------------------------------------


def write_sweep(out, name: str, samples: int, seed: int, rows: list) -> dict:
    """``OUT/NAME.csv`` and ``OUT/NAME.json`` of a sweep's rows; returns the columns."""
    cols = {k: [r[k] for r in rows] for k in rows[0]}
    io.write_csv(Path(out) / f"{name}.csv", cols)
    io.write_json(Path(out) / f"{name}.json", {"name": name, "samples": samples, "seed": seed,
                                               "rows": rows})
    return cols
