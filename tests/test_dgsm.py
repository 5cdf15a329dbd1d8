"""Sensitivity by gradients and the initial-condition report on one tiny Monte Carlo.

Three programs, each compiled once for the module: the Monte Carlo batch (3 samples of
a 50-step rollout, initial joint offsets and rates on), the reverse-mode gradient of
RMS ||e_p|| at the same samples, shared with tests/test_worstcase.py, and a forward batch
for central differences."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close

from jaxrobust import dgsm, montecarlo, perturb, report, uub, worstcase
from jaxrobust import scenario as S

OVERRIDES = {"simulation": {"duration": 0.05, "dt": 1e-3, "settle_time": 0.02}}
SEED, N = 3, 3


@pytest.fixture(scope="module")
def scn():
    return S.load(overrides=OVERRIDES)


# tests/test_worstcase.py searches the same scenario and perturbation for the same metric
# with N starts: it runs the same compiled gradient (worstcase.gradient_program; conftest
# puts both modules on one test worker).
SPEC = perturb.Spec(uncertainty=0.2, q0=perturb.Dist("uniform", 0.02),
                    qd0=perturb.Dist("uniform", 0.1))
METRIC = "e_p_rms"  # smooth: its gradient is the derivative central differences see


@pytest.fixture(scope="module")
def spec():
    return SPEC


@pytest.fixture(scope="module")
def mc(scn, spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("mc")
    data, timing, cfg = montecarlo.run(scn, spec, N, SEED, out, chunk=N, progress=False)
    return out, data, timing, cfg


@pytest.fixture(scope="module")
def grads(scn, spec):
    return dgsm.gradients(scn, spec, SEED, N, METRIC, batch=N)


def test_gradients_equal_central_differences(scn, spec, grads):
    """d e_p_rms / du of sample 0 against central differences in every box coordinate
    that is not flat (plant, disturbance and initial state)."""
    n_dist = scn.disturbance.amplitude.shape[1]
    c, h = worstcase.box(spec, scn.model, n_dist)
    sc = worstcase.SearchConfig(metric=METRIC, starts=1, corners=0, pool=1)
    f, _ = worstcase.evaluate_function(scn, spec, sc)
    v, fixed = worstcase.split(perturb.sample_variates(spec, SEED, 0, scn.model, n_dist))
    u0 = worstcase.to_box(v, c, h)
    coords = [(k, i) for k in u0 for i in np.ndindex(u0[k].shape) if float(h[k][i]) > 0]
    assert any(k == "q0" for k, _ in coords) and any(k == "qd0" for k, _ in coords)
    assert not any(k == "orientation0" for k, _ in coords)  # fixed: a flat coordinate
    step = 1e-5
    pts = [jax.tree_util.tree_map(lambda x: x, u0) for _ in range(2 * len(coords))]
    for j, (k, i) in enumerate(coords):
        for s, p in ((1.0, pts[2 * j]), (-1.0, pts[2 * j + 1])):
            p[k] = p[k].at[i].add(s * step)
    U = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *pts)
    arrays = montecarlo.scenario_arrays(scn)
    J = jax.jit(jax.vmap(lambda u: f(worstcase.to_variates(u, c, h), fixed, arrays)[0]))(U)
    J = np.asarray(J)
    fd = (J[0::2] - J[1::2]) / (2 * step)
    ad = np.asarray([grads["grad"][k][0][i] for k, i in coords])
    assert np.max(np.abs(ad)) > 0
    assert_close(ad, fd, (1e-5, 1e-6 * np.max(np.abs(fd))))
    assert grads["value"][0] == pytest.approx(float(np.mean(J[:2])), rel=1e-8)
    # Flat coordinates have exactly zero gradient (and are left out of the ranking).
    assert float(np.max(np.abs(grads["grad"]["orientation0"]))) == 0.0


def test_ranking_and_report_entries(scn, spec, grads, mc):
    out, data, timing, cfg = mc
    gs = dgsm.summarise(grads, data)
    rows = gs["rows"]
    names = [r["parameter"] for r in rows]
    assert len(names) == len(set(names)) and "q0_J1" in names and "mass_L1" not in names
    key = [r["poincare_constant"] * r["mean_sq"] for r in rows]
    assert key == sorted(key, reverse=True) and [r["rank"] for r in rows] == list(
        range(1, len(rows) + 1))
    r = rows[names.index("q0_J1")]  # the measures are its column's moments, in box units
    col = np.asarray(grads["grad"]["q0"])[:, 0]
    assert r["mean_abs"] == pytest.approx(np.mean(np.abs(col)), rel=1e-12)
    assert r["mean_sq"] == pytest.approx(np.mean(col**2), rel=1e-12)
    assert r["half_width"] == pytest.approx(0.02)
    assert gs["used"] == N and gs["metric_variance"] > 0
    assert all(np.isfinite(x["sobol_total_upper"]) for x in rows)
    # The gradient program ran the Monte Carlo's own samples.
    assert gs["same_rollouts_max_rel_diff"] < 1e-10
    summary, per = uub.analyse(scn, data, cfg)
    summary["gradient_sensitivity"] = gs
    report.write_report(out, scn, spec, data, summary, per, cfg, timing, SEED,
                        worst_traces=False)
    s = json.loads((out / "summary.json").read_text())
    assert s["gradient_sensitivity"]["rows"][0]["parameter"] == names[0]
    assert s["figures"]["gradient_sensitivity"] == "gradient_sensitivity.png"
    assert (out / "gradient_sensitivity.png").is_file()
    md = (out / "report.md").read_text()
    assert f"Sensitivity by gradients (d {METRIC} / d u over 3 of 3 samples)" in md
    assert f"| 1 | {names[0]} |" in md


def test_initial_condition_report(scn, mc):
    """Initial errors on: z_q(0) > 0, bound(t) starts above it and falls to its limit,
    and the report draws the samples closest to it with the start's certificate."""
    out, data, timing, cfg = mc
    assert np.all(data["m_z0"] > 1e-3)
    t, b = uub.bound_curve(scn, data, cfg)
    assert np.all(b[:, 0] >= data["trace_z"][:, 0])
    assert np.all(np.abs(b[:, 0] - b[:, -1]) > 1e-6 * b[:, -1])  # the transient term acts
    summary, per = uub.analyse(scn, data, cfg)
    u = summary["uub"]
    assert len(u["pointwise_worst_samples"]) == N
    assert summary["claims"]["V0_below_2"]["n"] == N
    np.testing.assert_allclose(per["V0_upper"], uub.V0_upper(data, scn.controller.m))
    report.write_report(out, scn, perturb.Spec(), data, summary, per, cfg, timing, SEED,
                        worst_traces=False)
    assert (out / "pointwise_bound_worst.png").is_file()
    md = (out / "report.md").read_text()
    assert "the certificate's start condition V(0) < 2 in" in md
    assert "closest to bound(t) for t > 0" in md
