"""The baseline laws (``ControllerConfig.law``) and ``jaxrobust compare``.

Each law's torque at random states is checked against its formula assembled from
the array-level dynamics (``mass_matrix`` by CRBA, ``coriolis_matrix`` by
differentiating ``M``, ``gravity`` and ``friction`` by RNEA), not the scalar-level
terms the law uses (``gravity_terms``, the classical Newton-Euler pass); the
no-robust law equals (28) minus its robust term; computed torque makes the nominal
plant's ``d r_q/dt = -Lambda r_q`` exactly. A tiny comparison (4 samples, 0.05 s, two
laws) writes its files on identical samples.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close
from test_controller import _case, _states

from jaxrobust import cli, dynamics
from jaxrobust import controller as ctl

N_STATES = 3


@pytest.fixture(scope="module", params=["puma_position", "panda"])
def laws_at_states(request):
    """Every law at ``N_STATES`` random states, evaluated eagerly (op by op: these loop-free
    laws took longer to trace and compile as one program, Panda 35.5 s against 23.6 s
    eagerly, ``benchmarks/RESULTS.md``, session 16), and the states: the cases and states
    of ``test_controller``
    (PUMA position task and Panda pose task, self-motion criteria on, ``rho_q``
    state-dependent)."""
    model, traj, cfg, gains = _case(request.param)
    q, qd, phi, t, _ = _states(model, cfg, np.random.default_rng(7), N_STATES)
    e_ref = jnp.asarray([[1.0, 0, 0, 0]] * N_STATES)

    def every_law(t_, q_, qd_, p_, e_):
        return {law: ctl.control(model, gains, dataclasses.replace(cfg, law=law), traj, t_, q_,
                                 qd_, p_, e_) for law in ctl.LAWS}

    out = jax.vmap(every_law)(t, q, qd, phi, e_ref)
    return model, cfg, gains, (q, qd), out


def _arrays(model, q, qd):
    return (dynamics.mass_matrix(model, q), dynamics.coriolis_matrix(model, q, qd),
            dynamics.gravity(model, q), dynamics.friction(model, qd))


def _feedback(cfg, gains, c, i):
    """``K_q r_q + J_ex^T [e_p; e_eps]`` of state ``i``."""
    err = c.e_p[i] if cfg.m == 3 else jnp.concatenate([c.e_p[i], -c.e_phi[i, 1:]])
    return gains.K_q * c.r_q[i] + c.J[i].T @ err


def test_the_laws_share_the_reference_and_errors(laws_at_states):
    _, _, _, _, out = laws_at_states
    ref = out["robust"]
    for law, c in out.items():
        for f in ("e_p", "e_phi", "r_q", "qd_r", "qdd_r", "W_hat", "rho_q", "J"):
            assert_close(getattr(c, f), getattr(ref, f), "identity", err_msg=f"{law}.{f}")


def test_no_robust_is_the_law_minus_its_robust_term(laws_at_states):
    model, cfg, gains, (q, qd), out = laws_at_states
    c, c0 = out["robust"], out["no_robust"]
    rn = jnp.linalg.norm(c.r_q, axis=1)
    robust = c.r_q * (c.rho_q**2 / (rn * c.rho_q + gains.eps))[:, None]
    assert_close(c0.tau, c.tau - robust, "identity")  # round-off apart
    assert float(jnp.max(jnp.abs(robust))) > 1e-3  # the term is there to remove
    for i in range(N_STATES):
        M, C, G, F = _arrays(model, q[i], qd[i])
        W = M @ c.qdd_r[i] + C @ c.qd_r[i] + G + F
        assert_close(c0.tau[i], W + _feedback(cfg, gains, c, i), "oracle")


def test_pd_gravity_torque(laws_at_states):
    model, cfg, gains, (q, _), out = laws_at_states
    c = out["pd_gravity"]
    for i in range(N_STATES):
        G = dynamics.gravity(model, q[i])
        assert_close(c.tau[i], G + _feedback(cfg, gains, c, i), "oracle")


def test_computed_torque_torque_and_its_nominal_loop(laws_at_states):
    model, _, gains, (q, qd), out = laws_at_states
    c = out["computed_torque"]
    for i in range(N_STATES):
        M, C, G, F = _arrays(model, q[i], qd[i])
        lam_r = gains.K_q * c.r_q[i] / jnp.diag(M)
        assert_close(c.tau[i], M @ (c.qdd_r[i] + lam_r) + C @ qd[i] + G + F, "oracle")
        # On the nominal plant: qdd = qdd_r + Lambda r_q, i.e. d r_q/dt = -Lambda r_q.
        qdd = dynamics.forward_dynamics(model, q[i], qd[i], c.tau[i])
        assert_close(qdd, c.qdd_r[i] + lam_r, "oracle")


def test_law_names_are_checked():
    with pytest.raises(ValueError, match="law must be one of"):
        ctl.ControllerConfig(law="pid")
    assert ctl.ControllerConfig().robust and not ctl.ControllerConfig(law="no_robust").robust


def test_compare_writes_its_files_on_identical_samples(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", "--laws", "robust,computed_torque", "--samples", "4", "--duration",
            "0.05", "--dt", "1e-3", "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 0
    for f in ("comparison.md", "comparison.csv", "comparison.json",
              "comparison_envelopes.png"):
        assert (out / f).is_file(), f
    doc = json.loads((out / "comparison.json").read_text())
    assert doc["settings"]["same_samples"]["identical"] is True, doc["settings"]["same_samples"]
    assert [r["law"] for r in doc["rows"]] == ["robust", "computed_torque"]
    da, db = (dict(np.load(out / law / "samples.npz")) for law in ("robust", "computed_torque"))
    v = [k for k in da if k.startswith("v_")]
    assert len(v) > 5 and np.array_equal(da["index"], db["index"])
    for k in v + ["plant_mass", "plant_inertia", "payload"]:  # each law's program builds them
        np.testing.assert_allclose(da[k], db[k], rtol=1e-13, atol=0, err_msg=k)
    assert not np.array_equal(da["m_tau_peak"], db["m_tau_peak"])  # the laws differ
    md = (out / "comparison.md").read_text()
    assert "| robust |" in md and "| computed_torque |" in md
    assert "computed_torque" in capsys.readouterr().out


@pytest.mark.parametrize("laws, word", [("robust,pid", "pid"), ("robust,robust", "distinct"),
                                        (",", "(none)")])
def test_compare_refuses_bad_laws(laws, word, capsys, tmp_path, monkeypatch):
    def trap(*a, **k):
        raise AssertionError("built before the input was refused")
    monkeypatch.setattr(cli, "_build", trap)
    assert cli.main(["compare", "--laws", laws, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("error: --laws = ") and word in err, err


def test_scenario_law_key():
    from jaxrobust import config
    assert config.resolve({"controller": {"law": "pd_gravity"}})["controller"]["law"] == \
        "pd_gravity"
    with pytest.raises(config.ConfigError, match="controller.law = 'pid' is not allowed"):
        config.resolve({"controller": {"law": "pid"}})
    with pytest.raises(config.ConfigError, match="robust = false is law = \"no_robust\""):
        config.resolve({"controller": {"robust": False}})
