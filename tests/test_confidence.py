"""Honest confidence in the Monte Carlo analysis: stopped samples are failures, the bound is
checked pointwise, every fraction has an interval. Data built by hand: no rollout, no compile."""

import json

import numpy as np
import pytest

from jaxrobust import montecarlo, report, stats, uub
from jaxrobust import rollout as ro
from jaxrobust import scenario as S

OVERRIDES = {"simulation": {"duration": 0.06, "dt": 1e-3, "settle_time": 0.02}}
METRICS = ro.Metrics._fields


@pytest.fixture(scope="module")
def scn():
    return S.load(overrides=OVERRIDES)


@pytest.fixture(scope="module")
def cfg(scn):
    return montecarlo.mc_rollout_config(scn)


def make_data(cfg, n=8, seed=0):
    """``n`` well-behaved samples: small errors, far inside Theorem 1's bound, (29) held."""
    rng = np.random.default_rng(seed)
    d = {f"m_{k}": np.full(n, 1e-4) for k in METRICS}
    d.update(m_e_eta_min=np.full(n, 0.999), m_assumption_frac=np.ones(n),
             m_assumption_ratio_max=rng.uniform(0.2, 0.9, n), m_z_sup=rng.uniform(1e-3, 2e-3, n),
             m_z0=np.full(n, 0.01), m_phi0=np.zeros(n), m_e_N_max=np.full(n, 1e-17),
             m_t_fail=np.full(n, np.inf))
    d["index"] = np.arange(n)
    d["status"] = np.zeros(n, np.int32)
    d["m1"], d["m2"] = np.full(n, 0.3), np.full(n, 4.0)
    d["trace_z"] = np.full((n, cfg.n_trace), 1e-3)
    d["trace_e_p"] = d["trace_e_eps"] = d["trace_ratio29"] = np.full((n, cfg.n_trace), 1e-3)
    d["v_mass"] = rng.uniform(-0.2, 0.2, (n, 6))
    return d


def test_a_stopped_sample_lowers_fraction_inside_bound(scn, cfg):
    data = make_data(cfg)
    s0, _ = uub.analyse(scn, data, cfg)
    assert s0["uub"]["fraction_inside_bound"] == 1.0
    c0 = s0["claims"]["inside_bound_at_Ts"]
    assert (c0["k"], c0["n"]) == (8, 8)
    # Sample 3 stops (a joint left its range); its frozen metrics would still look inside.
    data["status"] = data["status"].copy()
    data["status"][3] = ro.JOINT_LIMIT
    s1, per = uub.analyse(scn, data, cfg)
    c1 = s1["claims"]["inside_bound_at_Ts"]
    assert (c1["k"], c1["n"]) == (7, 8)
    assert s1["uub"]["fraction_inside_bound"] == pytest.approx(7 / 8)
    assert not per["inside_bound"][3]
    for name in ("inside_bound_pointwise", "assumption_29_held_throughout", "spec_met",
                 "stayed_on_hemisphere"):
        assert s1["claims"][name]["n"] == 8 and s1["claims"][name]["k"] == 7, name
    assert s1["spec"]["probability"] == pytest.approx(7 / 8)
    # The stopped sample falls in the "(29) failed" group, as a failure.
    assert s1["claims"]["inside_bound_where_29_failed"]["n"] == 1
    assert s1["claims"]["inside_bound_where_29_failed"]["k"] == 0
    # Every claim carries its Clopper-Pearson interval; 8/8 is no certainty.
    assert c0["clopper_pearson_95"] == pytest.approx(list(stats.clopper_pearson(8, 8)))
    assert c0["clopper_pearson_95"][0] < 0.7
    assert c1["clopper_pearson_95"] == pytest.approx(list(stats.clopper_pearson(7, 8)))
    # The scenario bound discards the stopped sample and widens accordingly.
    assert s1["scenario_bound"]["discarded"] == 1
    assert s1["scenario_bound"]["epsilon_at_beta_0.01"] > s0["scenario_bound"][
        "epsilon_at_beta_0.01"]
    assert s1["quantiles_cover"].startswith("the 7 non-stopped")


def test_pointwise_check_fails_where_the_trace_crosses_bound_t_before_Ts(scn, cfg):
    data = make_data(cfg)
    t, bound = uub.bound_curve(scn, data, cfg)
    assert bound.shape == (8, cfg.n_trace)
    # bound(0) = sqrt(lambda2' / lambda1) ||z(0)|| >= ||z(0)||: the start is inside; at T_s
    # bound(t) is the bound of the test at T_s.
    assert np.all(bound[:, 0] >= data["m_z0"])
    k_s = int(np.argmin(np.abs(t - cfg.settle_time)))
    assert t[k_s] == pytest.approx(cfg.settle_time)
    np.testing.assert_allclose(bound[:, k_s], uub.analyse(scn, data, cfg)[1]["bound_Ts"],
                               rtol=1e-12)
    # Sample 5 crosses bound(t) at one trace time before T_s, and is small after T_s.
    j = int(np.flatnonzero(t < cfg.settle_time)[-2])
    data["trace_z"] = data["trace_z"].copy()
    data["trace_z"][5, j] = 1.5 * bound[5, j]
    s, per = uub.analyse(scn, data, cfg)
    assert per["inside_bound"][5]  # the test at T_s does not see it
    assert not per["inside_bound_pointwise"][5]
    assert per["inside_bound_pointwise"].sum() == 7
    assert per["pointwise_ratio_max"][5] == pytest.approx(1.5)
    c = s["claims"]["inside_bound_pointwise"]
    assert (c["k"], c["n"]) == (7, 8) and s["uub"]["fraction_inside_bound"] == 1.0
    assert s["uub"]["pointwise_first_crossing_s"]["max"] == pytest.approx(t[j])


def test_report_text_carries_intervals_and_says_m1_m2_are_estimates(scn, cfg, tmp_path):
    data = make_data(cfg, n=16)
    data["status"] = data["status"].copy()
    data["status"][0] = ro.NONFINITE
    s, _ = uub.analyse(scn, data, cfg)
    s.update(perturbation={"uncertainty": 0.2, "plant_set": "nominal"}, figures={},
             timing={"compile_s": 1.0, "run_s": 1.0, "samples_run": 16})
    text = report.render_report(scn, s, cfg)
    assert "m1 >=" not in text and "estimate" in text
    assert "15/16 = 93.8% (95 % CI [" in text
    assert "stops or exceeds" in text and "the 1 stopped ones count as exceeding" in text
    assert "Holm" in text and "permutation" in text
    json.dumps(s, default=float)  # summary.json-able


def test_sensitivity_says_which_correlations_are_distinguishable(scn, cfg):
    n = 64
    data = make_data(cfg, n=n, seed=3)
    rng = np.random.default_rng(4)
    v = rng.uniform(-0.2, 0.2, (n, 6))
    data["v_mass"] = v
    data["m_z_sup"] = 1e-3 * (1 + 2 * v[:, 1] + 0.05 * rng.normal(size=n))
    rows = {r["parameter"]: r for r in uub.analyse(scn, data, cfg)[0]["sensitivity"]}
    assert rows["mass_L2"]["significant_z_sup"] and rows["mass_L2"]["p_z_sup"] < 1e-3
    lo, hi = rows["mass_L2"]["ci95_z_sup"]
    assert 0 < lo < rows["mass_L2"]["spearman_z_sup"] < hi
    assert sum(r["significant_z_sup"] for r in rows.values()) <= 2
    # Independent noise: a p-value is roughly uniform, the 95 % interval covers zero mostly.
    t = stats.spearman_test(rng.normal(size=(200, 30)), rng.normal(size=30), permutations=500)
    assert 0.02 < np.mean(t["p_value"] < 0.05) < 0.1
    assert np.mean((t["ci95_low"] < 0) & (t["ci95_high"] > 0)) > 0.9


def test_spearman_permutation_p_values_match_exact_enumeration():
    # n = 7: all 5040 reorderings enumerated give the exact permutation p-value. The
    # test's Monte Carlo p-value must agree within its binomial error, for tie-free rows
    # (the shared null statistic) and rows or responses with ties (reordered one by one).
    import itertools
    x = np.array([[3.0, 1, 4, 1.5, 5, 9, 2.6],    # tie-free
                  [1.0, 1, 2, 2, 3, 3, 3],        # ties
                  [0.3, 0.1, 0.2, 0.7, 0.5, 0.6, 0.4]])
    y = np.array([[0.2, 0.1, 0.5, 0.3, 0.6, 0.9, 0.4],  # tie-free
                  [1.0, 0, 1, 0, 1, 1, 0]])              # ties
    perms = np.array(list(itertools.permutations(range(7))))
    t = stats.spearman_test(x, y, permutations=40_000, seed=5)
    for i in range(2):
        for j in range(3):
            rho_all = np.array([stats.spearman(x[j], y[i][p]) for p in perms])
            exact = np.mean(np.abs(rho_all) >= abs(t["rho"][i, j]) * (1 - 1e-12))
            assert t["rho"][i, j] == pytest.approx(stats.spearman(x[j], y[i]), abs=1e-12)
            se = np.sqrt(exact * (1 - exact) / 40_000) + 1e-4
            assert abs(t["p_value"][i, j] - exact) < 5 * se, (i, j, t["p_value"][i, j], exact)
    # The same seed gives the same p-values (per-block seeds: any thread count).
    assert np.array_equal(stats.spearman_test(x, y, permutations=40_000, seed=5)["p_value"],
                          t["p_value"])


def test_scenario_epsilon_with_discarded_samples():
    # k = 0 is the closed form; k discarded: P(Binomial(n, eps) <= k) = beta.
    assert stats.scenario_epsilon(64, 0.01, 0) == pytest.approx(1 - 0.01 ** (1 / 64))
    n, k, beta = 50, 2, 0.01
    eps = stats.scenario_epsilon(n, beta, k)
    from math import comb
    cdf = sum(comb(n, j) * eps**j * (1 - eps) ** (n - j) for j in range(k + 1))
    assert cdf == pytest.approx(beta, rel=1e-6)
    assert stats.scenario_epsilon(5, 0.01, 5) == 1.0


def test_null_space_task_reports_e_N(cfg):
    scn = S.load(overrides=dict(OVERRIDES, controller={"task": "position"}))
    data = make_data(cfg)
    data["m_e_N_max"] = np.full(8, 1e-4)
    data["m_e_N_max"][2] = 10.0  # above the bound and above ||z_q||
    s, _ = uub.analyse(scn, data, cfg)
    assert s["sub_task"]["null_space_dim"] == 3
    assert s["claims"]["e_N_inside_bound_at_Ts"]["k"] == 7
    assert s["claims"]["e_N_below_z_sup"]["k"] == 7
    s.update(perturbation={"uncertainty": 0.2, "plant_set": "nominal"}, figures={},
             timing={"compile_s": 1.0, "run_s": 1.0, "samples_run": 8})
    assert "Sub-task error e_N" in report.render_report(scn, s, cfg)
    # The PUMA pose task has no null space: nothing to report.
    assert "sub_task" not in uub.analyse(S.load(overrides=OVERRIDES), data, cfg)[0]
