"""Worst-case search: the box, the projected ascent beating its starts, outputs, CLI errors.

One tiny search (3 starts x 3 iterations of a 50-step rollout) compiled once for the module;
its gradient program is tests/test_dgsm.py's (the same scenario, perturbation, metric and
batch), compiled once for both."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrobust import perturb, program_cache, report, worstcase
from jaxrobust import scenario as S

OVERRIDES = {"simulation": {"duration": 0.05, "dt": 1e-3, "settle_time": 0.02}}


@pytest.fixture(scope="module")
def scn():
    return S.load(overrides=OVERRIDES)


@pytest.fixture(scope="module")
def spec():
    return perturb.Spec(uncertainty=0.2)


@pytest.fixture(scope="module")
def result(scn):
    from test_dgsm import METRIC, SPEC, N
    sc = worstcase.SearchConfig(metric=METRIC, starts=N, corners=1, pool=4, iterations=3,
                                lr=0.2)
    return worstcase.search(scn, SPEC, sc, progress=False)


def test_box_is_the_monte_carlo_spec(scn, spec):
    c, h = worstcase.box(spec, scn.model, scn.disturbance.amplitude.shape[1])
    assert float(h["mass"][0]) == 0.0  # the PUMA's link 1 has no mass: no draw, flat box
    np.testing.assert_allclose(np.asarray(h["mass"])[1:], 0.2)
    assert float(c["payload"]) == pytest.approx(0.1) and float(h["payload"]) == pytest.approx(0.1)
    assert float(np.max(np.asarray(h["q0"]))) == 0.0  # fixed by default
    # Every Monte Carlo draw lies in the box, and the box map round-trips it.
    act = perturb.active(spec, scn.model)
    for i in range(20):
        v = perturb.variates(spec, 0, i, 6, 1)
        v = {k: x * act[k] if k in act else x for k, x in v.items() if k in c}
        u = worstcase.to_box(v, c, h)
        assert all(float(jnp.max(jnp.abs(x))) <= 1 + 1e-12 for x in u.values())
        back = worstcase.to_variates(u, c, h)
        for k in c:
            np.testing.assert_allclose(np.asarray(back[k]), np.asarray(v[k]), atol=1e-15)
    sm = worstcase.smooth_max(jnp.array([1.0, 3.0, 2.0]), jnp.array([True, False, True]), 0.05)
    assert 2.0 <= float(sm) <= 2.0 + 0.1 * np.log(2) + 1e-12


def test_search_increases_the_metric_over_its_starts(result):
    sc = result["config"]
    score = result["history"]["score"]
    assert score.shape == (sc["iterations"] + 1, sc["starts"])
    assert np.all(np.isfinite(score))  # none stopped on this tiny horizon
    best = result["best"]
    assert best["score"] == np.max(score) and best["iteration"] > 0
    # RMS ||e_p|| over 50 ms moves little over the box (seen: +0.41 % in 3 steps); a
    # smooth metric, so any rise past round-off is the ascent's.
    assert best["score"] > 1.002 * np.max(score[0])
    # Each start rose (Adam on the surrogate, judged on the true metric).
    assert np.all(np.max(score[1:], axis=0) > score[0])
    # The box is respected.
    assert all(np.max(np.abs(u)) <= 1 + 1e-12 for u in best["u"].values())
    # Starts: the pool's worst random samples first, then the corner.
    assert result["starts"][-1] == "corner all +1"
    pool_best = np.max(result["random"]["score"][:sc["pool"]])
    assert score[0, 0] == pytest.approx(pool_best, rel=1e-10)
    # Random sampling ran the same number of rollouts as the search.
    assert result["random"]["n"] == result["rollouts"] == 4 + 3 * 4


def test_a_rerun_loads_its_programs_from_disk_bit_for_bit(result, scn):
    """The next process's search (here: this one's, its gradient program dropped) loads the
    forward and gradient programs kept on disk (jaxrobust.program_cache) and finds the same
    plant, bit for bit."""
    from test_dgsm import METRIC, SPEC, N
    sc = worstcase.SearchConfig(metric=METRIC, starts=N, corners=1, pool=4, iterations=3,
                                lr=0.2)
    held = dict(worstcase._GRADIENTS)
    worstcase._GRADIENTS.clear()
    before = dict(program_cache.STATS)
    try:
        again = worstcase.search(scn, SPEC, sc, progress=False)
    finally:
        worstcase._GRADIENTS.update(held)
    new = {k: program_cache.STATS[k] - before.get(k, 0) for k in program_cache.STATS}
    assert new.get("hit") == 2 and not new.get("miss") and not new.get("stored"), new
    for k in ("metric", "score", "status"):
        np.testing.assert_array_equal(again["history"][k], result["history"][k], err_msg=k)
    np.testing.assert_array_equal(again["random"]["metric"], result["random"]["metric"])


def test_outputs(result, scn, tmp_path):
    from test_dgsm import SPEC
    s = report.write_worstcase(tmp_path, result, scn, SPEC)
    for f in ("summary.json", "worst_variates.npz", "worst_plant.json", "history.npz",
              "worstcase_history.png", "worst_traces.png"):
        assert (tmp_path / f).is_file(), f
    j = json.loads((tmp_path / "summary.json").read_text())
    assert j["rollouts"] == j["random"]["n"] and j["search_max"] == s["search_max"]
    assert j["theorem"]["bound_at_Ts"] > 0 and "search_beats_random" in j
    assert j["reference"]["value"] == j["theorem"]["bound_at_Ts"]  # e_p_rms: Theorem 1's bound
    assert worstcase.reference("assumption_ratio_max", result["best"], scn)["value"] == 1.0
    v = np.load(tmp_path / "worst_variates.npz")
    assert v["v_mass"].shape == (6,) and v["u_mass"].shape == (6,)


def test_cli_worstcase_validates(capsys, tmp_path):
    from jaxrobust import cli
    for argv, field in ((["--starts", "0"], "--starts"),
                        (["--starts", "2", "--corners", "3"], "--corners"),
                        (["--lr", "-1"], "--lr"), (["--iterations", "0"], "--iterations"),
                        (["--uncertainty", "1.5"], "--uncertainty"),
                        (["--temperature", "nan"], "--temperature"),
                        (["--starts", "4", "--corners", "0", "--pool", "2"], "--pool")):
        assert cli.main(["worstcase", "--out", str(tmp_path / "w"), *argv]) == 2, argv
        err = capsys.readouterr().err
        assert field in err and "Traceback" not in err, (argv, err)
    with pytest.raises(SystemExit) as e:
        cli.main(["worstcase", "--metric", "e_eta"])
    assert e.value.code == 2
    assert not (tmp_path / "w").exists()
    with pytest.raises(S.ConfigError, match="worstcase.metric"):
        worstcase.SearchConfig(metric="nope")
