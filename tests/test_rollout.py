"""Closed-loop numerics of :func:`jaxrobust.rollout.rollout`: RK4 order, vmap vs loop,
exact tracking, RK4 stability of the robust term, the eps-ball, failure as data.

A compile of the closed loop costs tens of seconds here, so the tests share three
compiled configurations (module-scoped fixtures; everything a test varies is an
array leaf, passed at run time):

* ``A``: ``dt = 0.25 ms``, 0.25 s, continuous control (single and ``vmap``-ed);
* ``B``: ``dt = 1 ms``, 0.5 s: exactly ``jaxrobust simulate --duration 0.5 --dt 0.001``;
* ``Z``: ``B`` with zero-order-hold control and measurement noise: exactly the
  scenario file of ``test_scenario_cli``.

RK4's order is measured without compiling one program per step size: the closed
loop is invariant under a change of time scale ``t = c s`` when inertias scale by
``1/c^2``, gravity by ``c^2``, rates (``K_p, K_o``, trajectory frequencies) by ``c``,
``K_q`` by ``1/c`` and ``eps`` by ``c``; stepping the scaled system with ``dt`` is
stepping the original with ``c dt``, in exact arithmetic.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close

from jaxrobust import controller as ctl
from jaxrobust import dynamics, robots
from jaxrobust import rollout as ro
from jaxrobust import scenario as S
from jaxrobust import trajectory as trajectory_mod

DT_A, DURATION_A, EVERY_A = 2.5e-4, 0.25, 25
A = {"simulation": {"duration": DURATION_A, "dt": DT_A, "trace_every": EVERY_A}}
B = {"simulation": {"duration": 0.5, "dt": 1e-3}}
Z = {"simulation": {"duration": 0.5, "dt": 1e-3, "control": "zoh"}, "gains": {"eps": 1.0},
     "noise": {"q": 1e-5, "qd": 1e-4}, "trajectory": {"amplitude": [0.05, 0.05, 0.0]}}
RK4_STABLE = 2.785  # |R(z)| <= 1 on the negative real axis of classical RK4


def f64(x):
    """A float64 array that is not weakly typed (a weak leaf would recompile the rollout)."""
    return jnp.asarray(np.asarray(x, np.float64))


def with_gains(gains, **changes):
    return ctl.Gains(**{**gains.__dict__, **{k: f64(v) for k, v in changes.items()}})


def zero_disturbance(d):
    return jax.tree_util.tree_map(jnp.zeros_like, d)


def _finite_metrics(res):
    """Every metric but ``t_fail`` (``inf`` by definition when nothing stopped the run)."""
    m = res.metrics._asdict()
    return all(np.all(np.isfinite(np.asarray(v))) for k, v in m.items() if k != "t_fail")


@pytest.fixture(scope="module")
def scn_a():
    return S.load(overrides=A)


@pytest.fixture(scope="module")
def scn_b():
    return S.load(overrides=B)


@pytest.fixture(scope="module")
def clean_a(scn_a):
    """Plant = model, no disturbance, the start exactly on the desired pose."""
    return scn_a.run(plant=scn_a.model, disturbance=zero_disturbance(scn_a.disturbance))


def test_exact_model_tracks_to_roundoff(scn_a, clean_a):
    res = clean_a
    assert int(res.status) == 0
    assert np.max(res.traces["e_p"]) < 1e-8
    assert np.max(res.traces["e_eps"]) < 1e-8
    assert np.max(res.traces["r_q"]) < 1e-6
    st = S.stiffness(scn_a)
    assert st["rk4_stable"] and st["dt_times_rate"] < RK4_STABLE


def test_paper_gains_at_1ms_are_past_rk4_stability(scn_a, scn_b, clean_a):
    """rho = 8, eps = 0.05: the robust term's gain rho^2/eps over the wrist's inertia is
    ~1e4 1/s; at dt = 1 ms RK4 is unstable there and the exact-model loop chatters, at
    0.25 ms it does not. With eps = 1 (gain 64) the same 1 ms loop is clean again."""
    st_b, st_a = S.stiffness(scn_b), S.stiffness(scn_a)
    assert not st_b["rk4_stable"] and st_b["dt_times_rate"] > 3 * RK4_STABLE
    assert_close(st_b["robust_rate_per_s"], st_a["robust_rate_per_s"], "identity")
    assert 5e3 < st_a["robust_rate_per_s"] < 2e4
    M = np.asarray(dynamics.mass_matrix(scn_b.model, scn_b.init.q))
    lam = np.linalg.eigvalsh(M)[0]
    assert 1e-3 * 8.0**2 / 0.05 / lam > RK4_STABLE  # the robust term alone is past the limit

    args = dict(plant=scn_b.model, disturbance=zero_disturbance(scn_b.disturbance))
    chatter = scn_b.run(**args)
    calm = scn_b.run(gains=with_gains(scn_b.gains, eps=1.0), **args)
    assert int(chatter.status) & ro.NONFINITE == 0  # bounded: the term saturates at rho
    r_chatter = np.max(chatter.traces["r_q"][1:])
    print(f"1 ms, eps 0.05: max ||r_q|| {r_chatter:.3g} rad/s, max ||e_p|| "
          f"{np.max(chatter.traces['e_p']):.3g} m; 0.25 ms: {np.max(clean_a.traces['r_q']):.3g}, "
          f"{np.max(clean_a.traces['e_p']):.3g}; 1 ms, eps 1: {np.max(calm.traces['r_q']):.3g}, "
          f"{np.max(calm.traces['e_p']):.3g}; dt*rate {st_b['dt_times_rate']:.3g} vs "
          f"{st_a['dt_times_rate']:.3g}")
    assert r_chatter > 1e3 * np.max(clean_a.traces["r_q"]) and r_chatter > 1e-4
    assert np.max(chatter.traces["e_p"]) > 1e2 * np.max(clean_a.traces["e_p"])
    assert np.max(calm.traces["e_p"]) < 1e-8 and np.max(calm.traces["r_q"]) < 1e-6


# ---------------------------------------------------------------------------------------
# RK4 convergence order by time scaling (one compiled program).

SCALES = (8.0, 4.0, 2.0)  # effective steps 2, 1, 0.5 ms
REFERENCE_SCALE = 0.5  # effective step 0.125 ms
T_ORDER = 0.1  # s, the physical time at which the states are compared


def _time_scaled(scn, c):
    """The smooth closed loop (frictionless, robust term negligible, initial velocity error)
    with time scaled by ``c``: its rollout at ``dt`` is RK4 at ``c dt`` on the original."""
    r = robots.puma560(friction=False)
    c2 = c * c
    robot = r.replace(mass=r.mass / c2, inertia=r.inertia / c2, armature=r.armature / c2,
                      payload_mass=r.payload_mass / c2, payload_inertia=r.payload_inertia / c2,
                      gravity=r.gravity * c2)
    tr = scn.trajectory
    traj = trajectory_mod.RampedSinusoid(
        center=tr.center, amplitude=tr.amplitude, freq=tr.freq * c, ramp_rate=tr.ramp_rate * c**3,
        w_cos=tr.w_cos * c, w_sin=tr.w_sin * c, phi_d0=tr.phi_d0)
    g = scn.gains
    gains = with_gains(g, K_p=g.K_p * c, K_o=g.K_o * c, K_q=g.K_q / c, rho=[1e-3, 0.0, 0.0],
                       eps=1.0 * c, k=g.k * c)
    qd0 = c * np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.5])
    init = ro.Initial(scn.init.q, f64(qd0), scn.init.e_ref)
    return dict(plant=robot, model=robot, traj=traj, gains=gains, init=init,
                disturbance=zero_disturbance(scn.disturbance))


@pytest.fixture(scope="module")
def rk4_states(scn_a):
    out = {}
    for c in (*SCALES, REFERENCE_SCALE):
        res = scn_a.run(**_time_scaled(scn_a, c))
        assert int(res.status) == 0
        k = int(round(T_ORDER / (c * EVERY_A * DT_A)))
        assert_close(res.traces["t"][k] * c, T_ORDER, "exact")
        out[c] = (np.asarray(res.traces["q"][k]), np.asarray(res.traces["qd"][k]) / c)
    out["q0"] = np.asarray(scn_a.init.q)
    return out


def test_time_scaled_runs_are_one_motion(rk4_states):
    """Every scale is the same physical motion: the runs agree far better than they move."""
    ref_q = rk4_states[REFERENCE_SCALE][0]
    moved = np.max(np.abs(ref_q - rk4_states["q0"]))
    assert moved > 1e-3
    for c in SCALES:
        assert np.max(np.abs(rk4_states[c][0] - ref_q)) < 1e-4 * moved, c


def test_rk4_is_fourth_order_on_the_closed_loop(rk4_states):
    ref_q, ref_qd = rk4_states[REFERENCE_SCALE]
    err = np.array([max(np.max(np.abs(rk4_states[c][0] - ref_q)),
                        np.max(np.abs(rk4_states[c][1] - ref_qd))) for c in SCALES])
    slopes = np.log2(err[:-1] / err[1:])
    print(f"RK4 errors at dt = 2, 1, 0.5 ms: {err}, slopes {slopes}")
    assert np.all((slopes > 3.6) & (slopes < 4.4)), (err, slopes)


# ---------------------------------------------------------------------------------------
# One batch under vmap vs the same samples one by one.

BATCH = ("eps_0.5", "eps_0.05", "absurd_rho", "runaway", "joint_limit")


def _batch_args(scn):
    base = dict(plant=scn.plant, model=scn.model, gains=scn.gains, traj=scn.trajectory,
                disturbance=scn.disturbance, init=scn.init)
    q0 = np.asarray(scn.init.q)
    narrow_lo, narrow_hi = np.asarray(scn.plant.q_min).copy(), np.asarray(scn.plant.q_max).copy()
    narrow_lo[5], narrow_hi[5] = q0[5] - 1e-5, q0[5] + 1e-5  # joint 6 moves ~5e-4 rad
    unlimited = scn.plant.replace(q_min=f64(np.full(6, -1e300)), q_max=f64(np.full(6, 1e300)))
    return [
        dict(base, gains=with_gains(scn.gains, eps=0.5)),
        dict(base, gains=with_gains(scn.gains, eps=0.05)),
        # rho^2 = inf: the torque overflows at the first step.
        dict(base, gains=with_gains(scn.gains, rho=[1e200, 0.0, 0.0])),
        # K_q x 1e6 is far past RK4's limit: the state grows by many orders of magnitude
        # per step (joint limits lifted so they do not stop it first), then overflows.
        dict(base, plant=unlimited, gains=with_gains(scn.gains, K_q=scn.gains.K_q * 1e6)),
        dict(base, plant=scn.plant.replace(q_min=f64(narrow_lo), q_max=f64(narrow_hi))),
    ]


@pytest.fixture(scope="module")
def batch(scn_a):
    samples = _batch_args(scn_a)
    loop = [scn_a.run(**s) for s in samples]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *samples)
    key = jax.random.PRNGKey(0)  # Scenario.run's key

    def one(a):
        return ro.rollout(a["plant"], a["model"], a["gains"], a["traj"], a["disturbance"],
                          a["init"], scn_a.rollout, scn_a.controller, key=key)

    batched = jax.jit(jax.vmap(one))(stacked)
    return samples, loop, batched


def test_vmap_equals_loop(batch):
    _, loop, batched = batch
    for i, res in enumerate(loop):
        one = jax.tree_util.tree_map(lambda x, i=i: x[i], batched)
        if BATCH[i] == "runaway":
            # Its state grows by orders of magnitude per step, so the last-bit differences
            # between the two programs (XLA rounds some expressions differently in the
            # batched one) grow to O(1) before the overflow stops it: the same step, the
            # same flags, both non-finite or huge. The unwinding flag (e_eta < 0 once) is
            # the sign of an O(1)-perturbed quaternion there, so it is not compared.
            keep = ~ro.UNWINDING
            assert int(one.status) & keep == int(res.status) & keep, BATCH[i]
            assert float(one.metrics.t_fail) == float(res.metrics.t_fail)
            assert float(one.metrics.assumption_ratio_max) > 1e50
            assert float(res.metrics.assumption_ratio_max) > 1e50
            continue
        assert int(one.status) == int(res.status), BATCH[i]
        assert_close(one.metrics, res.metrics, (1e-9, 1e-12), err_msg=BATCH[i])
        got, want = dict(one.traces), dict(res.traces)  # copies: the fixture is shared
        if BATCH[i] == "absurd_rho":
            # tau = ... + r_q rho^2 / (...) is +-inf at the first step, its sign that of
            # r_q at t = 0, where r_q is round-off (the arm starts on the path, at rest):
            # the two programs agree on where the trace is infinite, not on that sign.
            for k in got:
                a, b = np.asarray(got[k]), np.asarray(want[k])
                np.testing.assert_array_equal(np.isinf(a), np.isinf(b), err_msg=k)
                got[k], want[k] = (np.where(np.isinf(x), np.abs(x), x) for x in (a, b))
        assert_close(got, want, (1e-9, 1e-12), err_msg=BATCH[i])


def test_eps_shrinks_the_ultimate_ball(scn_a, batch):
    """Plant != model and a disturbance: the robust term's ball shrinks with eps at a fixed
    rho = 8 (both eps keep ``dt rho^2 / (eps lambda_min(M)) < 2.5``: RK4-stable)."""
    samples, loop, _ = batch
    big, small = loop[0], loop[1]
    for s in samples[:2]:
        lam = np.linalg.eigvalsh(np.asarray(dynamics.mass_matrix(s["plant"], scn_a.init.q)))[0]
        assert DT_A * float(s["gains"].rho[0]) ** 2 / (float(s["gains"].eps) * lam) < 2.5
    assert int(big.status) == 0 and int(small.status) == 0
    m_big, m_small = big.metrics, small.metrics
    print(f"z_sup {float(m_big.z_sup):.4g} -> {float(m_small.z_sup):.4g}, e_p_max "
          f"{float(m_big.e_p_max):.4g} -> {float(m_small.e_p_max):.4g} m, e_eps_max "
          f"{float(m_big.e_eps_max):.4g} -> {float(m_small.e_eps_max):.4g}")
    assert float(m_big.z_sup) > 1e-3  # the mismatch is felt
    assert float(m_small.z_sup) < 0.7 * float(m_big.z_sup)
    assert float(m_small.e_p_max) < 0.7 * float(m_big.e_p_max)
    assert float(m_small.e_eps_max) < 0.7 * float(m_big.e_eps_max)


@pytest.mark.parametrize("i", [2, 3], ids=["overflow_at_once", "runaway"])
def test_divergence_is_data(batch, i):
    """A diverging sample ends NONFINITE, its metrics stay finite, nothing raises, its
    traces hold the last good state, and its neighbours in the batch are untouched
    (vmap == loop above)."""
    _, loop, batched = batch
    bad = loop[i]
    assert int(bad.status) & ro.NONFINITE
    assert _finite_metrics(bad), {k: float(v) for k, v in bad.metrics._asdict().items()}
    t_fail = float(bad.metrics.t_fail)
    assert np.isfinite(t_fail) and 0 < t_fail < DURATION_A
    if i == 3:  # it ran a few good steps before overflowing, and the metrics saw it grow
        assert t_fail >= 2 * DT_A and float(bad.metrics.tau_peak) > 1e6, bad.metrics
    assert np.all(np.isfinite(np.asarray(bad.traces["q"])))
    st = np.asarray(batched.status)
    assert st[i] & ro.NONFINITE and st[0] == 0 and st[1] == 0


def test_joint_limit_crossing_sets_the_flag_and_freezes(batch):
    _, loop, _ = batch
    res = loop[4]
    assert int(res.status) & ro.JOINT_LIMIT and not int(res.status) & ro.NONFINITE
    t_fail = float(res.metrics.t_fail)
    assert 0 < t_fail < DURATION_A
    t, q = np.asarray(res.traces["t"]), np.asarray(res.traces["q"])
    after = t > t_fail
    assert after.sum() >= 2 and np.all(q[after] == q[after][0])  # frozen
    assert float(res.metrics.joint_margin_min) >= -1e-4
    assert _finite_metrics(res)


# ---------------------------------------------------------------------------------------
# Zero-order hold and measurement noise (one compiled program, Z).

@pytest.fixture(scope="module")
def zoh(scn_b):
    scn = S.load(overrides=Z)
    assert scn.rollout.control == "zoh" and scn.noise is not None

    def run(key, noise):
        return S.run_rollout(dict(plant=scn.plant, model=scn.model, gains=scn.gains,
                                  traj=scn.trajectory, disturbance=scn.disturbance,
                                  init=scn.init), scn.rollout, scn.controller, noise,
                             scn.obstacles, key=key)

    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    quiet = ro.Noise(scn.noise.q * 0.0, scn.noise.qd * 0.0)
    # The same scenario with continuous control (B's program: same dt and duration).
    cont = scn_b.run(gains=scn.gains, traj=scn.trajectory)
    return dict(a=run(k1, scn.noise), a_again=run(k1, scn.noise), b=run(k2, scn.noise),
                quiet=run(k1, quiet), continuous=cont)


def test_zoh_runs_and_is_close_to_continuous(zoh):
    quiet, cont = zoh["quiet"], zoh["continuous"]
    assert int(quiet.status) == 0 and int(cont.status) == 0
    assert _finite_metrics(quiet)
    e_z, e_c = np.asarray(quiet.traces["e_p"]), np.asarray(cont.traces["e_p"])
    assert np.max(e_c) > 1e-5  # the disturbance is felt
    assert np.max(np.abs(e_z - e_c)) > 1e-12  # holding the torque is not the same law
    assert np.max(np.abs(e_z - e_c)) < 0.2 * np.max(e_c)  # ... but O(dt) away from it


def test_measurement_noise_is_reproducible_with_the_key(zoh):
    a, a2, b, quiet = zoh["a"], zoh["a_again"], zoh["b"], zoh["quiet"]
    assert_close(a.traces, a2.traces, "exact")
    assert_close(a.metrics, a2.metrics, "exact")
    d_key = np.max(np.abs(np.asarray(a.traces["tau"]) - np.asarray(b.traces["tau"])))
    d_noise = np.max(np.abs(np.asarray(a.traces["tau"]) - np.asarray(quiet.traces["tau"])))
    assert d_key > 1e-6 and d_noise > 1e-6
    # Small noise, small effect: the tracking error barely moves.
    assert abs(float(a.metrics.e_p_max) - float(quiet.metrics.e_p_max)) < 0.2 * float(
        quiet.metrics.e_p_max)


def test_no_gradient_stops_the_derivatives_of_the_checks():
    """``RolloutConfig.no_gradient``: the (29) check and the kinematic-health check pass no
    derivative, while the tracking metrics keep theirs. Read off the program of a jvp along a
    scaling of the plant's link masses (20 steps), traced, not compiled: a frozen metric's
    tangent is JAX's symbolic zero, a literal 0 among the program's outputs, so exactly 0 for
    every input; without ``no_gradient`` the loops compute the same tangents.
    ``jaxrobust.worstcase`` differentiates so, and ``tests/test_dgsm.py`` holds its
    gradients to central differences and its values to the forward program's."""
    from jax.extend import core as jcore

    scn = S.load(overrides={"simulation": {"duration": 0.02, "dt": 1e-3, "trace_every": 5}})

    def tangents(no_gradient):
        cfg = dataclasses.replace(scn.rollout, traces="none", no_gradient=no_gradient)

        def metrics(s):
            plant = scn.model.replace(mass=scn.model.mass * s)
            return ro.rollout(plant, scn.model, scn.gains, scn.trajectory, scn.disturbance,
                              scn.init, cfg, scn.controller).metrics

        jvp = lambda s: jax.jvp(metrics, (s,), (jnp.ones_like(s),))[1]
        program = jax.make_jaxpr(jvp)(f64(1.1)).jaxpr
        producer = {v: e for e in program.eqns for v in e.outvars}

        def constant_zero(v):  # a literal 0, or a broadcast of one
            copies = ("broadcast_in_dim", "convert_element_type")
            while not isinstance(v, jcore.Literal) and v in producer and (
                    producer[v].primitive.name in copies):
                v = producer[v].invars[0]
            return isinstance(v, jcore.Literal) and float(v.val) == 0.0

        return {k: constant_zero(v)
                for k, v in zip(ro.Metrics._fields, program.outvars, strict=True)}

    frozen, free = tangents(ro.NO_GRADIENT), tangents(())
    for name in ("assumption_ratio_max", "assumption_frac", "sigma_min",
                 "manipulability_min", "manipulability_final"):
        assert frozen[name] and not free[name], name
    for name in ("e_p_rms", "e_p_max", "tau_peak", "tracking_cost", "z_sup"):
        assert not frozen[name] and not free[name], name
    with pytest.raises(ValueError, match="no_gradient"):
        dataclasses.replace(scn.rollout, no_gradient=("metrics",))


def test_reverse_mode_compiles_at_the_commands_flags():
    """A reverse-mode gradient through the rollout compiles and runs at the flags the
    commands use, not the tests', with its regions as small calls: with
    ``checkpoint=True`` (as worstcase, dgsm and the reverse tuner gradient build it) and
    a user's plain ``jax.grad`` without it. XLA:CPU aborted the process compiling
    small calls there, transposed or with constants among their operands (the tests'
    optimisation level 0 compiled them)."""
    import os
    import subprocess
    import sys
    import textwrap

    from jaxrobust import xla_setup
    code = textwrap.dedent("""
        import dataclasses
        import jax
        jax.config.update("jax_enable_x64", True)
        from jaxrobust import _linalg as la, rollout, scenario
        step = {"task_terms", "solved", "effort", "plant_rhs", "mass_solve", "stage1", "judge"}
        scn = scenario.load(overrides={"simulation": {"duration": 0.04, "dt": 1e-3}})
        for checkpoint in (True, False):
            cfg = dataclasses.replace(scn.rollout, checkpoint=checkpoint, traces="none")
            def cost(s):
                g = dataclasses.replace(scn.gains, K_p=scn.gains.K_p * s)
                return rollout.rollout(scn.plant, scn.model, g, scn.trajectory,
                                       scn.disturbance, scn.init, cfg,
                                       scn.controller).metrics.tracking_cost
            prog = jax.jit(jax.grad(cost)).lower(1.0).compile()
            names = set(la.small_call_names(prog.as_text()))
            # The per-step regions, with the plant's backward calls under checkpoint (not
            # the trace-point health: its outputs feed nothing the cost depends on).
            want = step | ({"plant_rhs_transpose", "mass_solve_transpose"}
                           if checkpoint else set())
            assert want <= names, (checkpoint, sorted(names))
            g = float(prog(1.0))
            assert g == g and g != 0.0, g
    """)
    flags = xla_setup.configure_host(devices=1, environ={})
    env = dict(os.environ, XLA_FLAGS=flags)
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=600)
