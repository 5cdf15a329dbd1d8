"""Identities between our own algorithms, gradients and numerics, for every shipped arm.

Each check compares two different computations (an RNEA against the Christoffel
form of the composite mass matrix, a geometric Jacobian against automatic
differentiation of the forward kinematics, an integrator against a conserved
quantity, ...), so a bug in either side shows up. Float64 unless stated; the
random states use a fixed seed.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close
from jax.test_util import check_jvp, check_vjp

import jaxrobust.robots
from jaxrobust import dynamics, kinematics

N_STATES = 16
SEED = 2026

# float32 vs float64, relative to the largest entry of the float64 result: torques,
# M, poses and Jacobians lose a few ulps per link (float32 eps = 1.2e-7); qdd
# also pays the conditioning of M (about 1e3 for the PUMA with armature).
F32_RTOL = {"default": 1e-5, "qdd": 1e-3}


def _robots():
    params = [pytest.param(jaxrobust.robots.puma560, id="puma560")]
    if hasattr(jaxrobust.robots, "panda"):
        params.append(pytest.param(jaxrobust.robots.panda, id="panda"))
    else:
        params.append(pytest.param(
            None, id="panda",
            marks=pytest.mark.skip(reason="jaxrobust.robots.panda does not exist yet")))
    return params


@pytest.fixture(scope="module", params=_robots())
def robot(request):
    return request.param()


def _frictionless(robot):
    z = jnp.zeros_like(robot.viscous)
    return robot.replace(viscous=z, coulomb_pos=z, coulomb_neg=z, sigmoid_phi1=z)


def _states(robot, n=N_STATES, seed=SEED):
    """``q`` in the middle 90% of the joint range, ``qd, qdd ~ U(-2, 2)``."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    mid, half = (lo + hi) / 2, 0.45 * (hi - lo)
    q = rng.uniform(mid - half, mid + half, (n, robot.dof))
    qd = rng.uniform(-2.0, 2.0, (n, robot.dof))
    qdd = rng.uniform(-2.0, 2.0, (n, robot.dof))
    return q, qd, qdd


def _batched(fun, robot, *args):
    """``fun`` over a batch of states, evaluated eagerly (op by op, no program compiled).
    These functions have no loops: unrolled over the links, one compiled program of
    ``_both_sides`` took longer to trace and compile than its thousands of operations take
    to run one by one (PUMA: 45 s as a program at the tests' compile flags, 19 s
    eagerly; ``benchmarks/RESULTS.md``, session 16)."""
    return jax.vmap(fun, in_axes=(None,) + (0,) * len(args))(robot, *args)


def _scaled(x, ref):
    """``x`` relative to the largest entry of ``ref`` (per sample)."""
    axes = tuple(range(1, np.ndim(ref)))
    return np.asarray(x) / np.max(np.abs(np.asarray(ref)), axis=axes, keepdims=True)


FD_STEP = 1e-5  # central differences of J along qd


def _both_sides(robot, q, qd, qdd, v):
    """Both sides of every identity below for one state (:func:`_batched` evaluates them
    for all states at once)."""
    _, Mdot = jax.jvp(lambda q_: dynamics.mass_matrix(robot, q_), (q,), (qd,))
    p, R = kinematics.forward(robot, q)
    J = kinematics.jacobian(robot, q)
    tau = dynamics.inverse_dynamics(robot, q, qd, qdd) + dynamics.friction(robot, qd)
    return dict(
        tau=tau,
        p=p,
        M=dynamics.mass_matrix(robot, q),
        T=dynamics.kinetic_energy(robot, q, qd),
        Mdot=Mdot,
        C=dynamics.coriolis_matrix(robot, q, qd),
        Cv=dynamics.coriolis_times(robot, q, qd, v),
        rnea_qd=dynamics.inverse_dynamics(robot, q, qd, jnp.zeros_like(qd)),
        G=dynamics.gravity(robot, q),
        qdd_round_trip=dynamics.forward_dynamics(robot, q, qd, tau),
        R=R,
        J=J,
        dp_dq=jax.jacfwd(lambda q_: kinematics.forward(robot, q_)[0])(q),  # (3, n)
        dR_dq=jax.jacfwd(lambda q_: kinematics.forward(robot, q_)[1])(q),  # (3, 3, n)
        Jdot_qd=kinematics.jacobian_dot_qd(robot, q, qd),
        J_plus=kinematics.jacobian(robot, q + FD_STEP * qd),
        J_minus=kinematics.jacobian(robot, q - FD_STEP * qd),
        manipulability=kinematics.manipulability(J),
    )


@pytest.fixture(scope="module")
def case(robot):
    """``(q, qd, qdd, v)`` at ``N_STATES`` random states and ``_both_sides`` there."""
    q, qd, qdd = _states(robot)
    v = np.random.default_rng(SEED + 3).uniform(-2.0, 2.0, q.shape)
    return (q, qd, qdd, v), _batched(_both_sides, robot, q, qd, qdd, v)


def test_mass_matrix_spd(case):
    M = np.asarray(case[1]["M"])
    assert_close(M, np.swapaxes(M, 1, 2), "exact")
    assert np.all(np.linalg.eigvalsh(M)[:, 0] > 0)


def test_kinetic_energy_is_the_mass_matrix_quadratic_form(case):
    """``kinetic_energy`` sums the links' energies from their velocities (no mass
    matrix): it must be ``qd^T M qd / 2`` of the composite-rigid-body ``M``."""
    (_, qd, _, _), out = case
    M, T = np.asarray(out["M"]), np.asarray(out["T"])
    want = 0.5 * np.einsum("bi,bij,bj->b", qd, M, qd)
    assert_close(T, want, (1e-13, 0.0))
    assert np.all(want > 0)


def test_mdot_minus_2c_is_skew(case):
    """Christoffel ``C``: ``Mdot - 2C`` skew, so ``qd^T (Mdot - 2C) qd = 0``; ``Mdot`` by
    ``jax.jvp`` along ``qd``."""
    (_, qd, _, _), out = case
    Mdot, C = np.asarray(out["Mdot"]), np.asarray(out["C"])
    S = Mdot - 2 * C
    scale = np.max(np.abs(Mdot))
    assert np.max(np.abs(S + np.swapaxes(S, 1, 2))) < 1e-12 * scale
    qSq = np.einsum("bi,bij,bj->b", qd, S, qd)
    assert np.max(np.abs(qSq)) < 1e-12 * scale * np.max(np.sum(qd**2, -1))
    # Not vacuous: C is not Mdot / 2 (whose S would be zero).
    assert np.max(np.abs(S)) > 1e-3 * scale


def test_coriolis_matrix_is_rnea_velocity_product(case):
    """``C(q, qd) qd == inverse_dynamics(q, qd, 0) - G(q)``: the Christoffel ``C`` of the
    composite ``M`` against the Newton-Euler recursion."""
    (_, qd, _, _), out = case
    Cqd = np.einsum("bij,bj->bi", out["C"], qd)
    want = np.asarray(out["rnea_qd"] - out["G"])
    assert_close(_scaled(Cqd, want), _scaled(want, want), "identity")


def test_coriolis_times(case):
    (_, _, _, v), out = case
    want = np.einsum("bij,bj->bi", out["C"], v)
    assert_close(_scaled(out["Cv"], want), _scaled(want, want), "identity")


def test_forward_inverse_round_trip(case):
    """``forward_dynamics(inverse_dynamics(qdd) + F(qd)) == qdd``, friction included."""
    (_, _, qdd, _), out = case
    assert_close(out["qdd_round_trip"], qdd, (1e-8, 1e-9))


def _vee_skew(W):
    """The vector of the skew part of ``W (.., 3, 3)``."""
    S = 0.5 * (W - np.swapaxes(W, -1, -2))
    return np.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], axis=-1)


def test_jacobian_is_derivative_of_forward_kinematics(case):
    """Position rows are ``dp/dq``; angular rows are ``vee(dR/dq_k R^T)``."""
    out = case[1]
    W = np.einsum("zabk,zcb->zkac", out["dR_dq"], out["R"])  # dR/dq_k R^T
    want = np.concatenate([out["dp_dq"], np.swapaxes(_vee_skew(W), 1, 2)], axis=1)
    assert_close(out["J"], want, "identity")


def test_jacobian_dot_qd_vs_finite_differences(case):
    (_, qd, _, _), out = case
    dJ = (np.asarray(out["J_plus"]) - np.asarray(out["J_minus"])) / (2 * FD_STEP)
    assert_close(out["Jdot_qd"], np.einsum("bij,bj->bi", dJ, qd), "fd")


def test_manipulability_vs_numpy(case):
    J = np.asarray(case[1]["J"])
    want = np.sqrt(np.linalg.det(J @ np.swapaxes(J, 1, 2)))
    assert_close(case[1]["manipulability"], want, (1e-10, 1e-14))


def _rk4_energy(robot, q0, qd0, dt, steps):
    """Total and kinetic energy along a fixed-step classical RK4 trajectory of the
    unforced chain. The four stages are an inner ``lax.scan`` over the tableau, so the
    dynamics are compiled once rather than four times."""

    def f(x):
        q, qd = x
        return qd, dynamics.forward_dynamics(robot, q, qd, jnp.zeros_like(q))

    def energy(x):
        return dynamics.kinetic_energy(robot, *x) + dynamics.potential_energy(robot, x[0])

    axpy = lambda a, x, y: jax.tree_util.tree_map(lambda u, v: u + a * v, y, x)
    stage_at = jnp.asarray([0.0, 0.5, 0.5, 1.0], q0.dtype)  # c_i of the tableau
    weight = jnp.asarray([1.0, 2.0, 2.0, 1.0], q0.dtype) / 6.0  # b_i

    def step(x, _):
        def stage(carry, cb):
            acc, k = carry
            c, b = cb
            k = f(axpy(c * dt, k, x))  # k_i = f(x + c_i dt k_{i-1})
            return (axpy(b, k, acc), k), None

        zero = jax.tree_util.tree_map(jnp.zeros_like, x)
        (acc, _), _ = jax.lax.scan(stage, (zero, zero), (stage_at, weight))
        x = axpy(dt, acc, x)
        return x, (energy(x), dynamics.kinetic_energy(robot, *x))

    x0 = (q0, qd0)
    _, (E, T) = jax.lax.scan(step, x0, None, length=steps)
    return energy(x0), E, T


def test_energy_conserved_under_rk4(robot):
    """Unforced frictionless chain under gravity: ``T + V`` constant over 0.5 s with a
    fine RK4 step (0.5 ms; the Panda drifts by 1e-8 at 1 ms), drift relative to the
    largest kinetic energy. Fails if ``G`` is not the gradient of ``V`` or ``C``
    breaks the power balance."""
    robot = _frictionless(robot)
    q, qd, _ = _states(robot, n=4)
    E0, E, T = jax.jit(jax.vmap(lambda q_, qd_: _rk4_energy(robot, q_, qd_, 5e-4, 1000)))(
        q, qd)
    E0, E, T = (np.asarray(a) for a in (E0, E, T))
    T_max = np.max(T, axis=1)
    drift = np.max(np.abs(E - E0[:, None]), axis=1) / T_max
    assert np.all(drift < 1e-8), drift
    # Not vacuous: gravity does work, so T alone changes by far more than the drift.
    assert np.all(np.ptp(T, axis=1) > 0.1 * T_max), np.ptp(T, axis=1) / T_max


def test_vmap_equals_loop(robot, case):
    """The batched evaluation of ``case`` gives each sample what the compiled one-sample
    program gives."""
    (q, qd, _, _), out = case
    one = jax.jit(dynamics.forward_dynamics)
    loop = np.stack([one(robot, *a) for a in zip(q[:4], qd[:4], out["tau"][:4], strict=True)])
    assert_close(out["qdd_round_trip"][:4], loop, (1e-12, 1e-12))


def test_gradients(robot, case):
    """JVP and VJP (order 1, forward and reverse mode) of ``inverse_dynamics`` and
    ``forward_dynamics`` against central differences, w.r.t. ``q`` and the inertial
    parameters (``mass``, ``com``, ``inertia`` leaves) together: one random direction
    in all four per mode.

    These are the two halves of ``jax.test_util.check_grads(f, args, order=1,
    modes=["fwd", "rev"])``, with ``f``, its JVP and its VJP evaluated eagerly (op by op:
    these loop-free functions run faster so than they compile as programs, see
    :func:`_batched`).

    Forward dynamics is taken at the torque that produces ``qdd`` (arbitrary torques
    give the Panda's light wrist accelerations of 1e4 rad/s^2). ``eps = 1e-6``: the
    central-difference error is ``O(eps^2)`` and the Panda's wrist inertias
    (1e-3 kg m^2) are curved enough that 1e-4 is not small (observed: 1e-2 relative
    at 1e-4, 1e-4 at 1e-5)."""
    (q, qd, qdd, _), out = case
    q, qd, qdd, tau = q[0], qd[0], qdd[0], out["tau"][0]

    def f(q, mass, com, inertia):
        r = robot.replace(mass=mass, com=com, inertia=inertia)
        return (dynamics.inverse_dynamics(r, q, qd, qdd),
                dynamics.forward_dynamics(r, q, qd, tau))

    args = (q, robot.mass, robot.com, robot.inertia)
    check_jvp(f, lambda primals, tangents: jax.jvp(f, primals, tangents), args, eps=1e-6)
    check_vjp(f, lambda *a: jax.vjp(f, *a), args, eps=1e-6)


def _f32_terms(robot, q, qd, qdd, tau):
    p, R = kinematics.forward(robot, q)
    return dict(
        p=p,
        R=R,
        J=kinematics.jacobian(robot, q),
        M=dynamics.mass_matrix(robot, q),
        tau=dynamics.inverse_dynamics(robot, q, qd, qdd) + dynamics.friction(robot, qd),
        qdd=dynamics.forward_dynamics(robot, q, qd, tau),
    )


def test_float32_agrees_with_float64(robot, case):
    """The float32 robot at float32 states, against the float64 values of ``case``;
    forward dynamics against the exact ``qdd`` its float64 torque produces."""
    (q, qd, qdd, _), out = case
    f32_in = [jnp.asarray(a, jnp.float32) for a in (q, qd, qdd, out["tau"])]
    got = _batched(_f32_terms, robot.astype(jnp.float32), *f32_in)
    want = dict(p=out["p"], R=out["R"], J=out["J"], M=out["M"], tau=out["tau"], qdd=qdd)
    for key, value in want.items():
        assert got[key].dtype == jnp.float32, key
        rtol = F32_RTOL.get(key, F32_RTOL["default"])
        err = np.max(np.abs(np.asarray(got[key], np.float64) - np.asarray(value)))
        assert err <= rtol * np.max(np.abs(np.asarray(value))), (key, err)


def test_inverse_kinematics_recovers_pose(robot):
    """Damped least squares from a guess 0.1 rad away reaches a reachable pose: to
    its own success threshold (``sqrt(tol)``) everywhere, checked by an independent
    forward-kinematics call, and to 1e-9 where ``J`` is well conditioned (near a
    singularity the damping slows the last digits down)."""
    q_true, _, _ = _states(robot, n=8)
    q0 = q_true + np.random.default_rng(SEED + 1).uniform(-0.1, 0.1, q_true.shape)
    p_d, R_d = _batched(kinematics.forward, robot, q_true)
    tol = 1e-9
    res = jax.jit(jax.vmap(lambda p, R, q: kinematics.inverse(robot, p, R, q, tol=tol)))(
        p_d, R_d, q0)
    assert np.all(np.asarray(res.success)), res
    p, R = _batched(kinematics.forward, robot, res.q)
    err = np.maximum(np.linalg.norm(np.asarray(p - p_d), axis=-1),
                     np.max(np.abs(np.asarray(R - R_d)), axis=(-1, -2)))
    assert np.all(err < np.sqrt(tol)), err
    sigma_min = np.linalg.svd(np.asarray(_batched(kinematics.jacobian, robot, q_true)))[1][:, -1]
    well = sigma_min > 1e-2
    assert np.sum(well) >= 4 and np.all(err[well] < 1e-9), (err, sigma_min)
