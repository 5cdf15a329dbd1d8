"""One scenario, one rollout, with full traces: the paper's Section VII and beyond.

:func:`simulate` runs a :class:`~jaxrobust.scenario.Scenario` and returns its
summary (a JSON-able dict) and traces; :func:`self_motion_comparison` runs the
same scenario with the self-motion criteria on and off. Plotting and files
are in :mod:`jaxrobust.plots` and :mod:`jaxrobust.io`.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxrobust import rollout as ro
from jaxrobust import scenario as S
from jaxrobust import subtasks
from jaxrobust.stiffness import stiffness


def status_names(status: int) -> list[str]:
    return [name for name, bit in ro.STATUS_BITS.items() if int(status) & bit]


def summarize(scn: S.Scenario, res: ro.Result) -> dict:
    m = {k: float(v) for k, v in res.metrics._asdict().items()}
    return {
        "robot": scn.model.name,
        "task": scn.controller.task,
        "criteria": list(scn.controller.criteria),
        "dt": scn.rollout.dt,
        "duration": scn.rollout.n_steps * scn.rollout.dt,
        "settle_time": scn.rollout.settle_time,
        "control": scn.rollout.control,
        "status": int(res.status),
        "flags": status_names(int(res.status)),
        "diverged": bool(int(res.status) & ro.NONFINITE),
        "after_transient": {
            "e_p_rms_m": m["e_p_rms"], "e_p_max_m": m["e_p_max"],
            "e_eps_rms": m["e_eps_rms"], "e_eps_max": m["e_eps_max"],
            "one_minus_e_eta_max": m["one_minus_eta_max"],
            "e_N_rms": m["e_N_rms"], "z_sup": m["z_sup"],
        },
        "final": {"e_p_m": m["e_p_final"], "e_eps": m["e_eps_final"],
                  "one_minus_e_eta": m["one_minus_eta_final"]},
        "torque": {"peak_Nm": m["tau_peak"], "limit_excess_Nm": m["tau_excess"]},
        "kinematics": {"manipulability_min": m["manipulability_min"],
                       "sigma_min": m["sigma_min"], "joint_margin_min_rad": m["joint_margin_min"]},
        "assumption_29": {"fraction_of_time_held": m["assumption_frac"],
                          "worst_ratio": m["assumption_ratio_max"]},
        "stiffness": stiffness(scn),
        "metrics": m,
        "initial_q_deg": np.degrees(np.asarray(scn.init.q)).tolist(),
    }


def simulate(scn: S.Scenario) -> tuple[dict, dict]:
    """Run ``scn`` once with full traces; returns ``(summary, traces)``: the JSON-able
    :func:`summarize` (with ``wall_time_s``, the run's wall time including its compile)
    and ``name -> (n_trace, ...)`` NumPy traces (:class:`~jaxrobust.rollout.RolloutConfig`
    ``traces="full"``)."""
    scn = scn.with_rollout(traces="full")
    t0 = time.perf_counter()
    res = jax.block_until_ready(scn.run())
    wall = time.perf_counter() - t0
    summary = summarize(scn, res)
    summary["wall_time_s"] = wall
    traces = {k: np.asarray(v) for k, v in res.traces.items()}
    return summary, traces


def self_motion_comparison(scn: S.Scenario):
    """The scenario as given (criteria on) and with the self-motion gain ``k = 0`` (off).

    Returns ``{"on": (summary, traces), "off": (summary, traces)}``.
    """
    if not scn.controller.criteria or float(scn.gains.k) == 0.0:
        raise S.ConfigError("self-motion comparison needs controller.criteria and gains.k > 0")
    on = simulate(scn)
    off_gains = scn.gains.__class__(**{**scn.gains.__dict__, "k": scn.gains.k * 0.0})
    from dataclasses import replace
    off = simulate(replace(scn, gains=off_gains))
    return {"on": on, "off": off}


def self_motion_rows(scn: S.Scenario, res: dict) -> dict:
    """``{"on": row, "off": row}`` of :func:`self_motion_comparison`'s ``res``: tracking
    after the transient, manipulability (46) mean and min, the smallest joint-limit
    margin (deg) over the run and at the end, the joint-limit measure (47)
    (:func:`jaxrobust.subtasks.joint_limits`) at the end, and the flags."""
    lo, hi = np.asarray(scn.plant.q_min), np.asarray(scn.plant.q_max)
    rows = {}
    for key, (summary, tr) in res.items():
        margin = np.min(np.minimum(tr["q"] - lo, hi - tr["q"]), axis=1)
        rows[key] = {
            "e_p_rms_m": summary["after_transient"]["e_p_rms_m"],
            "e_eps_rms": summary["after_transient"]["e_eps_rms"],
            "manipulability_mean": float(np.mean(tr["manipulability"])),
            "manipulability_min": float(np.min(tr["manipulability"])),
            "joint_margin_min_deg": float(np.degrees(np.min(margin))),
            "joint_margin_final_deg": float(np.degrees(margin[-1])),
            "joint_limit_measure_final": float(subtasks.joint_limits(
                scn.plant, jnp.asarray(tr["q"][-1], scn.plant.q_min.dtype))),
            "flags": summary["flags"],
        }
    return rows
