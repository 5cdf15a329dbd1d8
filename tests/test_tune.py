"""Gain tuning: gradients through the rollout vs finite differences, freezing, progress."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrobust import perturb, report, stiffness, tune
from jaxrobust import scenario as S

# A short, smooth problem: 0.1 s at dt = 2.5e-4 with an initial position error so
# the gains matter from the first step. The README's Python API examples use the same
# scenario (tests/test_docs.py checks it): their tuner compiles the same programs.
OVERRIDES = {"simulation": {"duration": 0.1, "dt": 2.5e-4, "settle_time": 0.05},
             "initial": {"position_offset": [0.01, -0.01, 0.005]}}


def _cfg(scn):
    """The rollout the tuner runs."""
    return dataclasses.replace(scn.rollout, traces="none")


def _program(kind, scn, batch):
    """The tuner's own shared program (:func:`jaxrobust.tune.program`)."""
    return tune.program(kind, scn, tune.Objective(), _cfg(scn), batch)


@pytest.fixture(scope="module")
def lanes_grad(setup):
    """The tuner's ``((loss, aux), grad)`` at gains (51) (forward mode, one lane per sample
    and tuned gain), compiled once (and reused by the tuner's own run below)."""
    scn, _, mask, _, batch = setup
    return _program("gradient", scn, batch)(tune.from_gains(scn.gains), scn.gains, mask, batch)


@pytest.fixture(scope="module")
def setup():
    scn = S.load(overrides=OVERRIDES)
    spec = perturb.Spec(uncertainty=0.2)
    mask = tune.masks(scn.gains)
    loss = tune.loss_function(scn, scn.gains, mask, tune.Objective(), _cfg(scn))
    batch = tune.make_batch(scn, spec, 0, 2)
    return scn, spec, mask, loss, batch


def test_log_map_round_trip_and_freezing(setup):
    scn, _, mask, _, _ = setup
    g = tune.to_gains(tune.from_gains(scn.gains), scn.gains, mask)
    for f in tune.FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(g, f)), np.asarray(getattr(scn.gains, f)),
                                   rtol=1e-14)
    # A frozen entry keeps the base value whatever the log-parameter says.
    p = tune.from_gains(scn.gains)._replace(rho=jnp.asarray([0.0, 5.0, 5.0]))
    g = tune.to_gains(p, scn.gains, mask)
    assert float(g.rho[1]) == 0.0 and float(g.rho[0]) == 1.0
    with pytest.raises(S.ConfigError, match="unknown parameter"):
        tune.masks(scn.gains, ("K_x",))


def test_gradient_matches_central_finite_differences(setup, lanes_grad):
    scn, _, mask, loss, batch = setup
    p = tune.from_gains(scn.gains)
    prog = _program("loss", scn, batch)
    f = lambda p: prog(p, scn.gains, mask, batch)[0]
    (value, (J, _, status, _)), g = lanes_grad
    # The gradient program's loss and per-sample costs are the loss program's.
    v0, (J0, _, status0) = prog(p, scn.gains, mask, batch)
    assert float(value) == pytest.approx(float(v0), rel=1e-13)
    np.testing.assert_allclose(np.asarray(J), np.asarray(J0), rtol=1e-13)
    np.testing.assert_array_equal(np.asarray(status), np.asarray(status0))
    # Its lanes are its mask's: another mask is refused, not silently mis-differentiated.
    with pytest.raises(ValueError, match="another mask"):
        _program("gradient", scn, batch)(p, scn.gains, tune.masks(scn.gains, ("K_p",)), batch)
    # Frozen parameters get no gradient through the mask of to_gains.
    assert float(jnp.abs(g.rho[1])) == 0.0 and float(jnp.abs(g.k)) == 0.0
    h = 1e-5
    for field, idx in (("K_p", 0), ("K_o", 2), ("K_q", 1), ("K_q", 5), ("rho", 0), ("eps", None)):
        leaf = getattr(p, field)
        e = jnp.zeros_like(leaf).at[idx].set(h) if idx is not None else jnp.asarray(h)
        up = f(p._replace(**{field: leaf + e}))
        dn = f(p._replace(**{field: leaf - e}))
        fd = (float(up) - float(dn)) / (2 * h)
        ad = float(getattr(g, field)[idx] if idx is not None else getattr(g, field))
        assert ad == pytest.approx(fd, rel=2e-4, abs=1e-8 * max(1.0, abs(fd))), field


def test_sensitivities_lanes_equal_the_jacobian_of_each_sample():
    """``tune.sensitivities`` (one lane per sample and tuned entry) against ``jax.jacfwd``
    of each sample's own function, on a smooth vector-valued per-sample function of every
    gain field; frozen entries get exactly 0 back through ``along_basis``, the aux and the
    primal come from the samples' own values, and ``tuned_count`` is the lane count."""
    scn = S.load()
    base = scn.gains
    freeze = ("rho1", "k", "weights")
    mask = tune.masks(base, freeze)
    basis = tune.tangent_basis(mask)
    dim = tune.tuned_count(base, freeze)
    assert jax.tree_util.tree_leaves(basis)[0].shape[0] == dim == 15
    rng = np.random.default_rng(1)
    x, y = jnp.asarray(rng.normal(size=(3, 6))), jnp.asarray(rng.normal(size=(3, 3)))

    def per_sample(p, base_, x, y):
        g = tune.to_gains(p, base_, mask)
        out = jnp.stack([jnp.sum(g.K_p * y**2) + jnp.sum(g.K_q * jnp.sin(x)),
                         jnp.sum(jnp.log(g.K_o) * y) * g.eps + jnp.sum(g.rho * y) ** 2])
        return out, {"s": jnp.sum(x)}

    p = tune.from_gains(base)
    out, dout, aux = jax.jit(tune.sensitivities(per_sample, basis))(p, base, x, y)
    assert dout.shape == (3, dim, 2)
    for i in range(3):
        want, a = per_sample(p, base, x[i], y[i])
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(want), rtol=1e-14)
        assert float(aux["s"][i]) == float(a["s"])
        jac = jax.jacfwd(lambda q, i=i: per_sample(q, base, x[i], y[i])[0])(p)  # (2, *leaf)
        got = tune.along_basis(dout[i], basis)  # leaves (*leaf, 2)
        for f in tune.FIELDS:
            want_f = np.moveaxis(np.asarray(getattr(jac, f)), 0, -1) * np.asarray(
                getattr(mask, f))[..., None]
            np.testing.assert_allclose(np.asarray(getattr(got, f)), want_f, rtol=1e-13,
                                       atol=1e-14, err_msg=f)
        assert float(got.rho[1, 0]) == 0.0 and float(jnp.abs(got.k).sum()) == 0.0


def test_gradient_vs_horizon_matches_finite_differences(setup, lanes_grad):
    # The diagnostic's forward-mode d J(h) / d log K_p1 at every horizon h against central
    # differences of J(h) itself, which the same program returns at the shifted gains. The
    # program is the tuner's gradient program of the tests above (the same scenario, mask
    # and batch): the diagnostic compiles nothing of its own.
    scn, spec, mask, _, _ = setup
    before = set(tune._PROGRAMS)
    h = 1e-5
    K_p = scn.gains.K_p
    shifted = lambda s: dataclasses.replace(scn.gains, K_p=K_p.at[0].multiply(np.exp(s * h)))
    diag = tune.gradient_vs_horizon(scn, spec, {"paper": scn.gains, "up": shifted(1),
                                                "dn": shifted(-1)}, size=2)
    assert set(tune._PROGRAMS) == before
    d = diag["paper"]
    fd = (np.asarray(diag["up"]["cost"]) - np.asarray(diag["dn"]["cost"])) / (2 * h)
    ad = np.asarray(d["grad"]["K_p"])[0]
    np.testing.assert_allclose(ad, fd, rtol=2e-4, atol=1e-8 * np.max(np.abs(fd)))
    assert np.all(np.abs(fd[len(fd) // 2:]) > 0)
    assert np.all(np.asarray(d["grad_norm"]) >= np.abs(ad) * (1 - 1e-12))
    for k in tune.FIELDS:  # frozen entries: exactly 0 (no tangent)
        frozen = np.asarray(getattr(mask, k)) == 0
        assert not np.any(np.asarray(d["grad"][k])[frozen]), k
    assert len(d["horizon_s"]) == scn.rollout.n_trace and d["horizon_s"][-1] <= 0.1 + 1e-12


def test_batch_split_over_two_devices_gives_the_same_loss_and_gradient():
    """The tuner's programs map their per-sample rollouts with ``tune.over_samples``, which
    splits the batch over the host devices (``tune.batch_mesh``) with the gains replicated.
    On two forced host devices (a subprocess) it gives the one-device loss, per-sample
    values and status, and the gradient: the gains' cotangents summed over the devices.
    Checked on a smooth per-sample cost of every gain field (the rollout inside the tuner's
    loss is per sample, the same on any device, and is checked above)."""
    import json
    import os
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import json
        import jax
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp
        import numpy as np
        from jaxrobust import tune, scenario as S
        assert len(jax.local_devices()) == 2, jax.local_devices()
        mesh = tune.batch_mesh(4)
        assert mesh.devices.size == 2 and tune.batch_mesh(3) is None
        scn = S.load()
        base, mask = scn.gains, tune.masks(scn.gains)
        rng = np.random.default_rng(0)
        x, y = jnp.asarray(rng.normal(size=(4, 6))), jnp.asarray(rng.normal(size=(4, 3)))
        status = jnp.asarray([0, 2, 0, 5], jnp.int32)

        def per_sample(g, x, y, s):  # every tuned field, nonlinear in the gains and the sample
            c = (jnp.sum(g.K_p * y**2) + jnp.sum(jnp.log(g.K_o) * y) + jnp.sum(g.K_q * jnp.sin(x))
                 + jnp.sum(g.rho * y) ** 2 + g.eps * jnp.sum(x**2))
            return c, {"c2": c * c}, s

        def loss(p, mesh):
            J, aux, st = tune.over_samples(per_sample, mesh)(tune.to_gains(p, base, mask),
                                                             x, y, status)
            return jnp.mean(J) + 0.1 * jnp.max(aux["c2"]), (J, st)

        def lane_sample(p, base_, x, y, s):  # the same cost, as tune.sensitivities maps it
            c, aux, st = per_sample(tune.to_gains(p, base_, mask), x, y, s)
            return c, (aux, st)

        basis = tune.tangent_basis(mask)
        out = {}
        for name, m in (("one", None), ("two", mesh)):
            (v, (J, st)), g = jax.jit(jax.value_and_grad(lambda p: loss(p, m), has_aux=True))(
                tune.from_gains(base))
            c, dc, (_, st2) = jax.jit(tune.sensitivities(lane_sample, basis, m))(
                tune.from_gains(base), base, x, y, status)
            out[name] = dict(loss=float(v), J=np.asarray(J).tolist(),
                             status=np.asarray(st).tolist(), devices=len(J.sharding.device_set),
                             grad={k: np.asarray(getattr(g, k)).tolist() for k in tune.FIELDS},
                             lanes_c=np.asarray(c).tolist(), lanes_dc=np.asarray(dc).tolist(),
                             lanes_status=np.asarray(st2).tolist())
        print(json.dumps(out))
    """)
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
               + " --xla_force_host_platform_device_count=2")
    proc = subprocess.run([sys.executable, "-c", code], env=env, text=True,
                          capture_output=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    one, two = res["one"], res["two"]
    assert (one["devices"], two["devices"]) == (1, 2)
    assert two["loss"] == pytest.approx(one["loss"], rel=1e-14)
    np.testing.assert_allclose(two["J"], one["J"], rtol=1e-14)
    assert two["status"] == one["status"] == [0, 2, 0, 5]
    for k in tune.FIELDS:
        np.testing.assert_allclose(two["grad"][k], one["grad"][k], rtol=1e-13, atol=1e-15,
                                   err_msg=k)
    # The lanes (one per sample and tuned entry) split over the devices as the samples do.
    np.testing.assert_allclose(two["lanes_c"], one["J"], rtol=1e-14)
    np.testing.assert_allclose(two["lanes_dc"], one["lanes_dc"], rtol=1e-13, atol=1e-15)
    assert two["lanes_status"] == one["lanes_status"] == [0, 2, 0, 5]
    # The tuned fields get a gradient (a missing sum over devices would halve it).
    assert all(np.any(np.asarray(one["grad"][k]) != 0) for k in ("K_p", "K_o", "K_q", "eps"))


def test_tuner_lowers_validation_loss_and_keeps_frozen(setup):
    scn, spec, _, _, batch = setup
    # The tuner runs the shared programs: those of the gradient tests (the same scenario,
    # rollout, objective and batch size), so it compiles nothing of its own but
    # the optimiser's update.
    _program("gradient", scn, batch), _program("loss", scn, batch)
    before = set(tune._PROGRAMS)
    res = tune.tune(scn, spec, iterations=4, batch=2, seed=0, lr=0.1, progress=False)
    assert set(tune._PROGRAMS) == before
    h = res.history
    assert min(h["val"]) < h["val0"]
    assert float(res.gains.rho[1]) == 0.0 and float(res.gains.k) == float(scn.gains.k)
    np.testing.assert_array_equal(np.asarray(res.gains.weights), np.asarray(scn.gains.weights))
    # The written gains file is accepted by the scenario loader.
    toml = report.gains_toml(res.gains)
    import tomllib
    g = tomllib.loads(toml)["gains"]
    S.load(overrides={**OVERRIDES, "gains": g})
    # Every step was projected inside RK4's region: dt x rate <= s_lim after each.
    lam = stiffness.min_inertia(scn)
    for gd in h["gains"]:
        gi = dataclasses.replace(scn.gains, **{k: jnp.asarray(v) for k, v in gd.items()})
        assert scn.rollout.dt * float(stiffness.robust_rate(gi, lam)) <= 2.6 * (1 + 1e-12)


def test_projection_puts_the_rate_on_the_limit_through_the_tuned_entries_only():
    scn = S.load()  # the paper's gains at dt = 2.5e-4: dt * rate = 2.52, inside
    lam, dt = stiffness.min_inertia(scn), scn.rollout.dt
    obj = tune.Objective()
    limit = tune.rate_limit(dt, obj)
    assert limit == obj.stiff_limit / dt
    servo = dataclasses.replace(obj, control_rate=1e3)
    assert tune.rate_limit(dt, servo) == 1e3 * obj.zoh_limit
    rate = lambda p, mask: float(stiffness.robust_rate(tune.to_gains(p, scn.gains, mask), lam))
    p0 = tune.from_gains(scn.gains)
    # Inside: not a bit changes.
    mask = tune.masks(scn.gains)
    same = tune.project(p0, scn.gains, mask, lam, limit)
    for a, b in zip(same, p0, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Outside (rho0 x 3, K_q x 2): back on the limit, through the tuned entries only.
    out = p0._replace(rho=p0.rho.at[0].add(np.log(3.0)), K_q=p0.K_q + np.log(2.0))
    assert rate(out, mask) > 5 * limit
    g_out = tune.to_gains(out, scn.gains, mask)
    A, B = float(g_out.rho[0] ** 2 / g_out.eps), float(jnp.max(g_out.K_q))
    for freeze, moved in ((tune.DEFAULT_FROZEN, ("rho", "eps", "K_q")),
                          (tune.DEFAULT_FROZEN + ("eps",), ("rho", "K_q")),
                          (tune.DEFAULT_FROZEN + ("rho0", "eps"), ("K_q",))):
        m = tune.masks(scn.gains, freeze)
        q = tune.project(out, scn.gains, m, lam, limit)
        for f in tune.FIELDS:
            a, b = np.asarray(getattr(q, f)), np.asarray(getattr(out, f))
            frozen = np.asarray(getattr(m, f)) == 0
            np.testing.assert_array_equal(a[frozen], b[frozen], err_msg=f"{freeze}: {f}")
            assert np.any(a != b) == (f in moved), f"{freeze}: {f}"
        # On the limit (here every case can reach it: rho0^2 / eps alone is inside).
        assert rate(q, m) == pytest.approx(limit, rel=1e-12), freeze
        # Along the boundary's normal in log space, (2A, -A, B) / (A + B) over
        # (log rho0, log eps, log max K_q), restricted to the tuned entries.
        d_rho = float(q.rho[0] - out.rho[0])
        d_eps = float(q.eps - out.eps)
        d_kq = float(np.max(np.asarray(q.K_q)) - np.max(np.asarray(out.K_q)))
        if "eps" in moved:
            assert d_rho / d_eps == pytest.approx(-2.0, rel=1e-12)
            assert d_kq / d_eps == pytest.approx(-B / A, rel=1e-12)
        elif "rho" in moved:
            assert d_kq / d_rho == pytest.approx(B / (2 * A), rel=1e-12)
        # K_q: the entries above the new maximum clipped to it, the others untouched.
        kq_q, kq_out = np.asarray(q.K_q), np.asarray(out.K_q)
        below = kq_out < kq_q.max()
        np.testing.assert_array_equal(kq_q[below], kq_out[below])
        assert np.all(kq_q[~below] == kq_q.max())
    # Out of reach (the frozen rho0^2 / eps alone is past the limit): nothing moves.
    stiff = dataclasses.replace(scn.gains, rho=scn.gains.rho * 3.0)
    m = tune.masks(stiff, tune.DEFAULT_FROZEN + ("rho0", "eps"))
    ps = tune.from_gains(stiff)
    assert float(stiff.rho[0] ** 2 / stiff.eps) > limit * lam
    for a, b in zip(tune.project(ps, stiff, m, lam, limit), ps, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_stiffness_penalty_zero_inside_rk4_region_and_pushes_rho_down():
    from dataclasses import replace as dc_replace

    scn = S.load()  # the paper's gains at dt = 2.5e-4: dt * rate = 2.52, inside RK4's region
    lam = stiffness.min_inertia(scn)
    obj = tune.Objective()
    st = stiffness.stiffness(scn)
    rate = float(stiffness.robust_rate(scn.gains, lam))
    assert abs(st["dt_times_rate"] - scn.rollout.dt * rate) < 1e-9
    assert float(tune.stiffness_penalty(scn.gains, lam, scn.rollout.dt, obj)) == 0.0
    stiff = dc_replace(scn.gains, rho=scn.gains.rho * 3.0)  # dt * rate ~ 22: past 2.785
    pen = float(tune.stiffness_penalty(stiff, lam, scn.rollout.dt, obj))
    assert pen > 1.0
    g = jax.grad(lambda r: tune.stiffness_penalty(dc_replace(stiff, rho=r), lam,
                                                  scn.rollout.dt, obj))(stiff.rho)
    assert float(g[0]) > 0  # descent lowers rho0
    # A control rate: the paper's gains (rate ~1e4 1/s) are inside a 10 kHz servo's
    # zero-order-hold region (period x rate < 1.8) and outside a 1 kHz one's.
    assert rate / 1e4 < 1.8 < rate / 1e3
    for f_c, inside in ((1e4, True), (1e3, False)):
        servo = dc_replace(obj, control_rate=f_c)
        pen = float(tune.stiffness_penalty(scn.gains, lam, scn.rollout.dt, servo))
        assert (pen == 0.0) == inside, (f_c, pen)
        want = 0.0 if inside else obj.w_stiff * (rate / (f_c * obj.zoh_limit) - 1) ** 2
        assert pen == pytest.approx(want, rel=1e-12)
    g = jax.grad(lambda e: tune.stiffness_penalty(dc_replace(scn.gains, eps=e), lam,
                                                  scn.rollout.dt,
                                                  dc_replace(obj, control_rate=1e3)))(
        scn.gains.eps)
    assert float(g) < 0  # descent raises eps (the robust gain rho^2 / eps falls)


def test_random_candidates_stay_in_the_stiffness_region():
    # The baseline's proposals from the gains (51) (3 % inside the region at dt 2.5e-4):
    # each inside the region the tuner keeps to, and where the log-normal draw itself is
    # inside, that draw unchanged; about half of the draws lie outside.
    scn = S.load()
    base, mask = scn.gains, tune.masks(scn.gains)
    lam, limit = stiffness.min_inertia(scn), tune.rate_limit(scn.rollout.dt, tune.Objective())
    p = tune.from_gains(base)
    keys = jax.random.split(jax.random.PRNGKey(3), 256)

    def one(key):
        c = tune.random_candidate(key, p, base, mask, lam, limit)
        raw = tune.random_candidate(key, p, base, mask, lam, jnp.inf)
        rate = lambda q: stiffness.robust_rate(tune.to_gains(q, base, mask), lam)
        return c, raw, rate(c), rate(raw)

    c, raw, rate, rate_raw = jax.jit(jax.vmap(one))(keys)
    assert np.all(np.asarray(rate) <= limit * (1 + 1e-9))
    inside = np.asarray(rate_raw) <= limit
    assert 0.2 < inside.mean() < 0.8, inside.mean()
    for f in tune.FIELDS:
        a, b = np.asarray(getattr(c, f)), np.asarray(getattr(raw, f))
        np.testing.assert_array_equal(a[inside], b[inside], err_msg=f)
        m = np.asarray(getattr(mask, f)) == 0  # frozen entries: never moved
        np.testing.assert_array_equal(a[:, m], np.broadcast_to(np.asarray(getattr(p, f))[m],
                                                               a[:, m].shape), err_msg=f)


def test_random_search_baseline_and_evaluate_run(setup):
    # The gradient-free baseline builds its loss inside a jit (constants must stay
    # constants there), keeps the best point, and its gains evaluate on another batch.
    scn, spec, _, _, _ = setup
    gains, hist = tune.random_search(scn, spec, 6, batch=2, seed=0)
    assert len(hist) == 3 and all(b <= a for a, b in zip(hist, hist[1:], strict=False))
    ev = tune.evaluate(scn, spec, gains, 2, 2)
    # Other gains, everything frozen: the same loss program (base and mask are arguments).
    key = S.content_key(scn)
    assert sum(k[0] == "loss" and k[1] == key for k in tune._PROGRAMS) == 1
    assert np.isfinite(ev["loss"]) and ev["stopped"] == 0 and ev["dt_times_rate"] > 0
