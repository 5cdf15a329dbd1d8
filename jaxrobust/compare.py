"""Baseline controllers on the same samples: one Monte Carlo per control law.

:func:`run` runs the Monte Carlo engine (:func:`jaxrobust.montecarlo.run`, the same
batch program with only ``ControllerConfig.law`` changed, one compile per law) once
per law of :data:`jaxrobust.controller.LAWS` asked for, with the same perturbation
spec and seed: sample ``i`` is :func:`jaxrobust.perturb.draw` of ``(seed, i)``, which
does not read the controller, so every law meets the identical plant, disturbance,
start and measurement-noise key. :func:`same_samples` checks that on the results
(the draws, the plants' inertials and payloads, bit for bit), and :func:`rows` is the
side-by-side table; :func:`jaxrobust.report.write_comparison` writes the files.

The laws (:mod:`jaxrobust.controller`): ``robust`` (28), ``no_robust`` (28) without
its robust term, ``pd_gravity`` and ``computed_torque`` on the nominal model. Theorem
1's bound is computed for every law, from the same gains, but it is a theorem about
(28) only: for a baseline it is a yardstick, not a guarantee.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from jaxrobust import io, montecarlo, perturb, stats, uub
from jaxrobust import rollout as ro
from jaxrobust import scenario as S
from jaxrobust.config import ConfigError
from jaxrobust.controller import LAWS
from jaxrobust.xla_setup import DEFAULT_CHUNK


@dataclass(frozen=True)
class Entry:
    """One law's Monte Carlo: its scenario, merged ``data``, :func:`jaxrobust.uub.analyse`
    ``summary`` and ``per`` sample results, rollout ``cfg``, engine ``timing`` and the
    law's wall time ``wall_s`` (compile, rollouts, merge and analysis)."""

    scenario: S.Scenario
    data: dict
    summary: dict
    per: dict
    cfg: ro.RolloutConfig
    timing: dict
    wall_s: float


def check_laws(laws) -> tuple[str, ...]:
    """``laws`` (names, or one comma-separated string) as a tuple of known, distinct laws;
    else a ``ConfigError`` naming ``laws`` and the allowed names."""
    if isinstance(laws, str):
        laws = [x.strip() for x in laws.split(",") if x.strip()]
    laws = tuple(laws)
    bad = [x for x in laws if x not in LAWS]
    if not laws or bad or len(set(laws)) != len(laws):
        raise ConfigError(f"laws = {','.join(laws) or '(none)'} is not allowed; expected "
                          f"distinct names from {', '.join(LAWS)}, comma-separated")
    return laws


def run(scn: S.Scenario, spec: perturb.Spec, laws, n_samples: int, seed: int, out, *,
        chunk: int = DEFAULT_CHUNK, spec_p: float = 1e-3, resume: bool = False,
        progress: bool = True) -> dict[str, Entry]:
    """One Monte Carlo of ``n_samples`` per law into ``out/<law>/`` (a run folder each,
    :func:`jaxrobust.montecarlo.run`), on identical samples; ``{law: Entry}`` in the
    order of ``laws``."""
    laws = check_laws(laws)
    out = Path(out)
    results = {}
    for law in laws:
        s = replace(scn, controller=replace(scn.controller, law=law))
        if progress:
            print(f"law {law!r}: {n_samples} samples -> {out / law}", flush=True)
        t0 = time.perf_counter()
        data, timing, cfg = montecarlo.run(s, spec, n_samples, seed, out / law, chunk=chunk,
                                           resume=resume, progress=progress)
        summary, per = uub.analyse(s, data, cfg, spec_p=spec_p)
        wall = time.perf_counter() - t0
        # A resumed comparison reports the timing of the calls that computed the samples.
        path = out / law / TIMING_FILE
        if timing["samples_run"]:
            io.write_json(path, dict(timing, wall_s=wall))
        elif path.is_file():
            timing = dict(io.read_json(path), reused_from=TIMING_FILE)
            wall = timing["wall_s"]
        results[law] = Entry(s, data, summary, per, cfg, timing, wall)
    return results


TIMING_FILE = "timing.json"  # in out/<law>/: the timing of the call that ran its samples


# What a sample is: its draws (v_*), the true plant, and its index.
SAMPLE_FIELDS = ("index",)  # bit for bit
PLANT_FIELDS = ("plant_mass", "plant_inertia", "payload")  # built from the draws v_*
SAMPLE_RTOL = 1e-13


def same_samples(results: dict[str, Entry]) -> dict:
    """Whether every law ran the identical samples: ``{"identical", "fields",
    "differ", "max_rel_diff"}``. :data:`SAMPLE_FIELDS` must agree bit for bit, the
    draws ``v_*`` and the plants built from them (:data:`PLANT_FIELDS`) to
    :data:`SAMPLE_RTOL`: sample ``i``'s random bits are those of ``(seed, i)`` for every
    law, but each law's batch program computes the draws and plants from them itself, and
    XLA may round the same expression differently in two programs (seen at ``-O0``: 1 ulp
    of a normalised inertia axis and of the rotated inertia tensors)."""
    entries = list(results.values())
    first = entries[0].data
    exact = list(SAMPLE_FIELDS)
    close = sorted(k for k in first if k.startswith("v_")) + list(PLANT_FIELDS)
    differ, rel = set(), 0.0
    for e in entries[1:]:
        differ |= {k for k in exact if k not in e.data or not np.array_equal(e.data[k],
                                                                              first[k])}
        for k in close:
            if k not in e.data or np.shape(e.data[k]) != np.shape(first[k]):
                differ.add(k)
                continue
            a, b = np.asarray(e.data[k], float), np.asarray(first[k], float)
            d = float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300), initial=0.0))
            rel = max(rel, d)
            if not d <= SAMPLE_RTOL:
                differ.add(k)
    return {"identical": not differ, "fields": exact + close,
            "differ": sorted(differ), "max_rel_diff": rel}


def _claim(c: dict) -> dict:
    return {"k": c["k"], "n": c["n"], "fraction": c["fraction"],
            "ci95": list(c["clopper_pearson_95"])}


def rows(results: dict[str, Entry]) -> list[dict]:
    """The comparison table: one row per law. Quantiles (``p50``, ``p95``, ``max``) are
    over each law's non-stopped samples (``quantiles_cover``); the claims count every
    sample, a stopped one as a failure, with Clopper-Pearson 95 % intervals."""
    out = []
    for law, e in results.items():
        s, q = e.summary, e.summary["quantiles"]
        c = s["claims"]
        row = {"law": law, "samples": s["samples"], "diverged": s["diverged"],
               "stopped": s["stopped"]}
        for m in ("e_p_rms", "e_p_max", "e_eps_max", "z_sup", "tau_peak"):
            if m == "e_eps_max" and e.scenario.controller.m != 6:
                continue
            for k in ("p50", "p95", "max"):
                row[f"{m}_{k}"] = q[m][k]
        ok = (e.data["status"] & e.cfg.stop_mask) == 0
        row["torque_cost_p50"] = stats.quantiles(e.data["m_torque_cost"][ok])["p50"]
        row["spec_met"] = _claim(c["spec_met"])
        row["inside_theorem1_bound_at_Ts"] = _claim(c["inside_bound_at_Ts"])
        row["theorem1_bound_at_Ts_p50"] = s["uub"]["bound_at_Ts"]["p50"]
        row["compile_s"] = e.timing.get("compile_s", 0.0)
        row["run_s"] = e.timing.get("run_s", 0.0)
        row["wall_s"] = e.wall_s
        if "sample_steps_per_s" in e.timing:
            row["sample_steps_per_s"] = e.timing["sample_steps_per_s"]
        out.append(row)
    return out
