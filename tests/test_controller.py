"""The error system of the controller: the paper's identities (22), (24), (37) at random states.

Each identity compares two computations that share no code path: a time
derivative by ``jax.jvp`` of a Lyapunov function along the closed-loop vector
field against the closed-form right-hand side the paper derives (with this
package's convention ``J_ex = diag(I, -I) J``, see ``controller.py``); a null-space
projector from ``numpy.linalg.pinv`` against the controller's Cholesky solve; the
exact ``qdd_r`` against a central difference in time, and the closed-form derivatives it
is built from against one ``jvp`` of the kinematics; the polarised
RNEA ``W theta_hat`` against ``M qdd_r + C qd_r + G + F`` assembled in numpy.

Cases: the PUMA 560 pose task (the paper's, ``I - J^+ J = 0``), the PUMA position
task (m = 3, redundant) and the Panda pose task (n = 7), both with the self-motion
criteria on (``k > 0``). Float64, ``N_STATES`` random states and times each.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close

from jaxrobust import _linalg as la
from jaxrobust import controller as ctl
from jaxrobust import dynamics, kinematics, robots
from jaxrobust import quaternion as quat
from jaxrobust import trajectory as trajectory_mod

N_STATES = 20
SEED = 31
H_FD = 1e-5
H_M = 1e-5  # central differences of M(q): truncation ~1e-10, rounding ~1e-11
CRITERIA = ("manipulability", "joint_limits")


def _case(name):
    if name == "puma_pose":
        model = robots.puma560()
        traj = trajectory_mod.paper()
        cfg = ctl.ControllerConfig(task="pose")
        gains = ctl.paper_gains(6)
    elif name == "puma_position":
        model = robots.puma560()
        traj = trajectory_mod.paper()
        cfg = ctl.ControllerConfig(task="position", criteria=CRITERIA)
        gains = ctl.paper_gains(6, k=2.0, weights=(0.6, 0.4))
    else:
        model = robots.panda()
        p0, R0 = kinematics.forward(model, jnp.asarray(robots.PANDA_Q_READY))
        base = trajectory_mod.paper()
        traj = trajectory_mod.RampedSinusoid(
            center=p0, amplitude=jnp.asarray([0.1, 0.1, 0.05]), freq=base.freq,
            ramp_rate=base.ramp_rate, w_cos=base.w_cos, w_sin=base.w_sin,
            phi_d0=quat.from_matrix(R0))
        cfg = ctl.ControllerConfig(task="pose", criteria=CRITERIA)
        gains = ctl.paper_gains(7, k=2.0, weights=(0.6, 0.4))
        gains = ctl.Gains(**{**gains.__dict__,
                             "K_q": jnp.asarray([40.0, 40, 40, 40, 10, 10, 5])})
    # A state-dependent bound rho_q(||z||), so the robust term is not a constant gain.
    gains = ctl.Gains(**{**gains.__dict__, "rho": jnp.asarray([8.0, 0.5, 0.1])})
    return model, traj, cfg, gains


def _states(model, cfg, rng, n=N_STATES):
    """``q`` in the middle 80% of the range with ``sigma_min(J) > 0.05``; ``qd ~ U(-1, 1)``;
    random unit ``phi_d``; ``t ~ U(0, 20)`` s; the sign branch of ``e_phi`` alternating."""
    lo, hi = np.asarray(model.q_min), np.asarray(model.q_max)
    mid, half = (lo + hi) / 2, 0.4 * (hi - lo)
    jac = jax.jit(lambda q: kinematics.jacobian(model, q)[: cfg.m])
    qs = []
    while len(qs) < n:
        q = rng.uniform(mid - half, mid + half)
        if np.linalg.svd(np.asarray(jac(jnp.asarray(q))), compute_uv=False)[-1] > 0.05:
            qs.append(q)
    phi = rng.normal(size=(n, 4))
    phi /= np.linalg.norm(phi, axis=1, keepdims=True)
    branch = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    return (jnp.asarray(np.array(qs)), jnp.asarray(rng.uniform(-1, 1, (n, model.dof))),
            jnp.asarray(phi), jnp.asarray(rng.uniform(0.0, 20.0, n)), jnp.asarray(branch))


def _identities(model, traj, cfg, gains):
    """A function of one ``(q, qd, phi_d, t)`` returning both sides of (22) and (37) and the
    controller's outputs, for the numpy side of the test.

    ``V_o`` is rebuilt here from the forward kinematics, the trajectory and
    ``quaternion.error`` (not from the controller's ``Reference``), so its ``jvp`` is an
    independent time derivative. ``dV/dt`` of (35) along the closed loop is assembled by
    the product rule, ``r^T M (qdd_r - qdd) + r^T Mdot r / 2 + dV_o/dt``, with ``qdd`` from
    ``forward_dynamics`` under the law, ``M`` and ``Mdot`` (central difference along ``qd``)
    from ``mass_matrix`` in numpy, and ``qdd_r`` checked against a central difference in its
    own test; ``controller.lyapunov`` is checked for its value. (A ``jvp`` of ``M`` or of
    the whole ``lyapunov`` costs more to compile than everything else here.)
    """
    m = cfg.m
    sign = jnp.asarray([1.0, 1, 1, -1, -1, -1])[:m]

    def one(q, qd, phi_d, t, branch):
        _, R = kinematics.forward(model, q)
        # The sign reference of e_phi: this state's w >= 0 branch, or (branch = -1) the other.
        e_ref = branch * quat.error(R, quat.to_matrix(phi_d))
        c = ctl.control(model, gains, cfg, traj, t, q, qd, phi_d, e_ref)
        dphi_d = quat.derivative(phi_d, traj.angular_velocity(t))

        def V_o(q_, phi_, t_):
            p_, R_ = kinematics.forward(model, q_)
            e_p_ = traj.position(t_) - p_
            v = 0.5 * e_p_ @ e_p_
            if m == 6:
                e = quat.error(R_, quat.to_matrix(phi_), e_ref)
                v = v + (1.0 - e[0]) ** 2 + e[1:] @ e[1:]
            return v

        e_p, e_eps, r_q = c.e_p, c.e_phi[1:], c.r_q
        err = jnp.concatenate([e_p, e_eps]) if m == 6 else e_p
        J_ex = c.J * sign[:, None]
        quad_p = e_p @ (gains.K_p * e_p)
        quad_o = e_eps @ (gains.K_o * e_eps) if m == 6 else jnp.zeros_like(t)

        # (22): any qd, the kinematic error system alone.
        V_o0, dVo = jax.jvp(V_o, (q, phi_d, t), (qd, dphi_d, jnp.ones_like(t)))
        rhs22 = -quad_p - quad_o + err @ (J_ex @ r_q)
        rhs22_plain_J = -quad_p - quad_o + err @ (c.J @ r_q)
        scale22 = jnp.abs(quad_p) + jnp.abs(quad_o) + jnp.abs(err @ (J_ex @ r_q))

        # (37): plant = model, no disturbance, along qdd of the closed loop; dV/dt is
        # assembled in numpy (see the docstring), the right-hand side here.
        qdd = dynamics.forward_dynamics(model, q, qd, c.tau)
        z = jnp.concatenate([r_q, err])
        rho = gains.rho[0] + gains.rho[1] * jnp.linalg.norm(z) + gains.rho[2] * (z @ z)
        r_n = jnp.linalg.norm(r_q)
        robust = rho**2 * r_n**2 / (r_n * rho + gains.eps)  # r_q^T (robust term of (28))
        quad_q = r_q @ (gains.K_q * r_q)
        rhs37 = -quad_p - quad_o - quad_q - robust
        scale37 = quad_p + quad_o + quad_q + robust
        return dict(dVo=dVo, V_o=V_o0, rhs22=rhs22, rhs22_plain_J=rhs22_plain_J,
                    scale22=scale22, qdd=qdd, rhs37=rhs37, scale37=scale37,
                    lyapunov=ctl.lyapunov(model, cfg, q, r_q, c.e_p, c.e_phi),
                    qdd_r=c.qdd_r, qd_r=c.qd_r, W_hat=c.W_hat, e_N=c.e_N, J=c.J, r_q=r_q,
                    rho_q=c.rho_q, rho=rho, e_eta=c.e_phi[0], e_ref=e_ref, dphi_d=dphi_d,
                    G=dynamics.gravity(model, q), F=dynamics.friction(model, qd))

    return one


def _christoffel(mass_matrix, q, qd, h=H_M):
    """``C(q, qd)`` of the Christoffel symbols, from central differences of ``M`` (numpy)."""
    n = q.shape[0]
    dM = np.stack([(mass_matrix(q + h * e) - mass_matrix(q - h * e)) / (2 * h)
                   for e in np.eye(n)], axis=-1)  # [i, j, k] = dM_ij / dq_k
    gamma = 0.5 * (dM + dM.transpose(0, 2, 1) - dM.transpose(2, 0, 1))
    return gamma @ qd


@pytest.fixture(scope="module", params=["puma_pose", "puma_position", "panda_pose"])
def case(request):
    model, traj, cfg, gains = _case(request.param)
    states = _states(model, cfg, np.random.default_rng(SEED))
    # One compiled function per case, looped over the states (cheaper to compile than a vmap).
    f = jax.jit(_identities(model, traj, cfg, gains))
    rows = [f(*x) for x in zip(*states, strict=True)]
    out = {k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]}
    mass = jax.jit(lambda q: dynamics.mass_matrix(model, q))
    M_np = lambda q: np.asarray(mass(jnp.asarray(q)))
    q_all, qd_all = np.asarray(states[0]), np.asarray(states[1])
    out["M"] = np.stack([M_np(q) for q in q_all])
    out["Mdot"] = np.stack([(M_np(q + H_M * qd) - M_np(q - H_M * qd)) / (2 * H_M)
                            for q, qd in zip(q_all, qd_all, strict=True)])
    out["C"] = np.stack([_christoffel(M_np, q, qd) for q, qd in zip(q_all, qd_all, strict=True)])
    r, mv = out["r_q"], lambda A, x: np.einsum("sij,sj->si", A, x)
    out["V"] = 0.5 * np.einsum("si,si->s", r, mv(out["M"], r)) + out["V_o"]
    out["dV"] = (np.einsum("si,si->s", r, mv(out["M"], out["qdd_r"] - out["qdd"]))
                 + 0.5 * np.einsum("si,si->s", r, mv(out["Mdot"], r)) + out["dVo"])
    return request.param, model, traj, cfg, gains, states, out


def test_states_are_generic(case):
    """The identities below are not trivially satisfied: every term is O(1)."""
    _, _, _, cfg, _, _, out = case
    assert np.all(out["scale22"] > 1e-2) and np.all(out["scale37"] > 1e-1)
    assert np.all(np.linalg.norm(out["r_q"], axis=1) > 1e-2)
    if cfg.m == 6:
        # Both branches of the error quaternion are visited.
        assert np.min(out["e_eta"]) < -1e-2 and np.max(out["e_eta"]) > 1e-2


def test_rho_q_is_the_bound_of_the_docstring(case):
    _, _, _, _, _, _, out = case
    assert_close(out["rho_q"], out["rho"], "identity")


def test_22_lyapunov_rate_of_the_kinematic_errors(case):
    """(22): ``dV_o/dt = -e_p^T K_p e_p - e_eps^T K_o e_eps + [e_p; e_eps]^T J_ex r_q``."""
    _, _, _, _, _, _, out = case
    res = np.abs(out["dVo"] - out["rhs22"]) / out["scale22"]
    print(f"(22) {case[0]}: max relative residual {np.max(res):.2e}")
    assert np.max(res) < 1e-9, f"max relative residual of (22): {np.max(res):.3g}"


def test_22_needs_the_minus_block_of_J_ex(case):
    """With ``J_ex = J`` (no ``-I`` block; the paper's ``-R_d^T`` read literally would be
    neither) the right-hand side of (22) does not fit: the identity can tell the sign."""
    _, _, _, cfg, _, _, out = case
    if cfg.m != 6:
        pytest.skip("position task: J_ex = J_p has no orientation block")
    res = np.abs(out["dVo"] - out["rhs22_plain_J"]) / out["scale22"]
    assert np.min(res) > 1e-6


def test_24_sub_task_error_is_the_projected_filtered_error(case):
    """(24): ``e_N = (I - J^+ J) r_q``, projector from ``numpy.linalg.pinv``."""
    _, model, _, cfg, _, _, out = case
    n = model.dof
    proj = np.stack([np.eye(n) - np.linalg.pinv(J) @ J for J in out["J"]])
    want = np.einsum("sij,sj->si", proj, out["r_q"])
    print(f"(24) {case[0]}: max |e_N - (I - J+J) r_q| {np.max(np.abs(out['e_N'] - want)):.2e}")
    assert_close(out["e_N"], want, "identity")
    if n > cfg.m:  # redundant: the projector is rank n - m and e_N is not zero
        assert np.min(np.linalg.norm(want, axis=1)) > 1e-3
    else:  # the paper's PUMA pose task: I - J^+ J = 0 (PAPER_NOTES note 7)
        assert np.max(np.abs(out["e_N"])) < 1e-9


def test_37_lyapunov_rate_of_the_closed_loop(case):
    """(37) with the plant equal to the model and no disturbance (``W theta~ = 0``,
    ``xi_rq = 0``): ``dV/dt = -e_p K_p e_p - e_eps K_o e_eps - r_q K_q r_q - r_q^T robust``."""
    _, _, _, _, _, _, out = case
    res = np.abs(out["dV"] - out["rhs37"]) / out["scale37"]
    print(f"(37) {case[0]}: max relative residual {np.max(res):.2e}")
    assert np.max(res) < 1e-9, f"max relative residual of (37): {np.max(res):.3g}"
    assert np.all(out["dV"] < 0)  # the paper's point: V decreases when (29) holds with 0


def test_37_lyapunov_function_is_controller_lyapunov(case):
    _, _, _, _, _, _, out = case
    assert_close(out["lyapunov"], out["V"], "identity")


def test_qdd_r_is_the_time_derivative_of_qd_r(case):
    """``Control.qdd_r`` (exact) against a central difference of ``qd_r(q, phi_d, t)``
    along the motion: ``q +- h qd``, ``phi_d +- h dphi_d/dt`` (renormalised), ``t +- h``."""
    _, model, traj, cfg, gains, states, out = case

    @jax.jit
    def qd_r(q, phi_d, t, e_ref):
        return ctl.reference(model, gains, cfg, traj, q, phi_d, t, e_ref).qd_r

    for s, (q, qd, phi_d, t, _) in enumerate(zip(*states, strict=True)):
        e_ref, dphi = out["e_ref"][s], out["dphi_d"][s]
        fwd = qd_r(q + H_FD * qd, quat.normalize(phi_d + H_FD * dphi), t + H_FD, e_ref)
        bwd = qd_r(q - H_FD * qd, quat.normalize(phi_d - H_FD * dphi), t - H_FD, e_ref)
        fd = np.asarray(fwd - bwd) / (2 * H_FD)
        scale = np.max(np.abs(out["qdd_r"][s]))
        assert_close(out["qdd_r"][s] / scale, fd / scale, (0, 1e-7), err_msg=f"state {s}")


def test_task_terms_derivatives_are_the_jvp_of_the_kinematics(case):
    """``task_terms``' closed-form ``Jd, vd, gd`` (the links' velocities, ``dR~ = [w] R~ -
    R~ [omega_d]``) against JAX's forward mode through the whole kinematics: one ``jax.jvp``
    of ``J, v, g`` along ``(qd, dphi_d/dt, 1)``, with ``phi_d`` also off the unit sphere (as
    inside an RK4 step)."""
    _, model, traj, cfg, gains, states, out = case
    prep = ctl.prepare(model)

    @jax.jit
    def both(q, qd, phi_d, t, e_ref):
        q, qd, phi_d, e_ref = (la.entries(x) for x in (q, qd, phi_d, e_ref))
        k = ctl.task_terms(model, prep, gains, cfg, traj, t, q, qd, phi_d, e_ref)
        dphi = quat.derivative_entries(phi_d, traj.angular_velocity(t))
        primal, tangent = jax.jvp(
            lambda q_, phi_, t_: (*ctl._kinematic_terms(model, prep, gains, cfg, traj, q_, phi_,
                                                        t_, e_ref, None)[0],
                                  ctl._auxiliary(model, gains, cfg, q_, None)),
            (q, phi_d, t), (qd, list(dphi), jnp.ones_like(t)))
        return (k.cols, k.v, k.g, k.dcols, k.dv, k.dg), (*primal, *tangent)

    for s, (q, qd, phi_d, t, _) in enumerate(zip(*states, strict=True)):
        phi_d = phi_d * (1.0 + 2e-3 * (s % 3))
        got, want = both(q, qd, phi_d, t, out["e_ref"][s])
        for name, a, b in zip(("J", "v", "g", "Jd", "vd", "gd"), got, want, strict=True):
            a, b = np.asarray(jax.tree.leaves(a)), np.asarray(jax.tree.leaves(b))
            scale = max(np.max(np.abs(b)), 1e-300)
            assert_close(a / scale, b / scale, (0, 1e-12), err_msg=f"state {s}: {name}")


def test_nominal_term_is_M_qdd_r_plus_C_qd_r_plus_G_plus_F(case):
    """``W theta_hat`` (polarised RNEA) against ``M qdd_r + C qd_r + G + F`` in numpy, with the
    Christoffel ``C`` from central differences of ``dynamics.mass_matrix`` (the definition
    of ``dynamics.coriolis_matrix``, which ``test_dynamics_identities`` checks; its
    ``jacfwd`` costs more to compile than this whole test)."""
    _, _, _, _, _, _, out = case
    mv = lambda A, x: np.einsum("sij,sj->si", A, x)
    want = mv(out["M"], out["qdd_r"]) + mv(out["C"], out["qd_r"]) + out["G"] + out["F"]
    scale = np.max(np.abs(want), axis=1, keepdims=True)
    assert_close(out["W_hat"] / scale, want / scale, (0, 1e-8))
    # The velocity product matters: without C the check fails.
    assert np.max(np.abs(out["W_hat"] - (want - mv(out["C"], out["qd_r"]))) / scale) > 1e-3
