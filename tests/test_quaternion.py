"""Unit quaternions ``[w, x, y, z]`` (scalar first): conversions, products, kinematics.

Every check compares two different computations: a quaternion formula against a
matrix product, a closed-form derivative against a finite difference of a path
whose angular velocity comes from ``R_dot R^T``, Shepperd's branches against the
forward formula. Float64, fixed seed.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close

from jaxrobust import _linalg as la
from jaxrobust import quaternion as quat

SEED = 7
N = 64


def _random_quats(rng, n=N):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _near_half_turns(rng):
    """Rotations at and near 180 deg (where ``1 + tr`` is the smallest candidate)
    and at the boundaries where Shepperd's dominant candidate changes."""
    out = []
    for axis in [np.eye(3)[0], np.eye(3)[1], np.eye(3)[2], *rng.normal(size=(8, 3))]:
        axis = axis / np.linalg.norm(axis)
        for ang in [np.pi, np.pi - 1e-7, np.pi - 1e-3, np.pi - 0.3, 2 * np.pi / 3, 1e-8]:
            out.append(np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * axis]))
    # Ties between candidates: |w| = |x|, |x| = |y|, all four equal.
    out += [np.array([1, 1, 0, 0]) / np.sqrt(2), np.array([0, 1, 1, 0]) / np.sqrt(2),
            np.array([0.5, 0.5, 0.5, 0.5]), np.array([-0.5, 0.5, 0.5, 0.5]),
            np.array([0, 0, 1, -1]) / np.sqrt(2)]
    return np.array(out)


def _vee(S):
    return jnp.stack([S[2, 1], S[0, 2], S[1, 0]])


def _omega_world(R_fn, t):
    """World-frame angular velocity ``vee(R_dot R^T)`` of a rotation path, by ``jvp``."""
    R, Rd = jax.jvp(R_fn, (t,), (jnp.ones_like(t),))
    return _vee(Rd @ R.T)


def _path(c, t):
    """A smooth unit-quaternion path: a normalised quadratic-plus-sine in ``t``; ``c (4, 4)``."""
    return quat.normalize(c[0] + c[1] * t + c[2] * t**2 + 0.3 * c[3] * jnp.sin(2 * t))


def _R_path(c):
    return lambda t: quat.to_matrix(_path(c, t))


H_FD = 1e-5


@jax.jit
def _derivative_check(c, t):
    """``(B(phi) omega / 2, central difference of phi, the same with a body-frame omega)``."""
    omega = _omega_world(_R_path(c), t)
    phi = _path(c, t)
    fd = (_path(c, t + H_FD) - _path(c, t - H_FD)) / (2 * H_FD)
    body = quat.to_matrix(phi).T @ omega
    return quat.derivative(phi, omega), fd, quat.derivative(phi, body)


@jax.jit
def _error_rate_check(c1, c2, t):
    """(19) from (14) vs a central difference of ``quaternion.error(R(t), R_d(t))``."""
    R_fn, Rd_fn = _R_path(c1), _R_path(c2)
    R, R_d = R_fn(t), Rd_fn(t)
    e = quat.error(R, R_d)
    err = lambda s: quat.error(R_fn(s), Rd_fn(s), e)  # sign kept continuous along the path
    fd = (err(t + H_FD) - err(t - H_FD)) / (2 * H_FD)
    w, w_d = _omega_world(R_fn, t), _omega_world(Rd_fn, t)
    w_tilde = w - (R @ R_d.T) @ w_d
    e_eta, e_eps = e[0], e[1:]
    d_eta = -0.5 * e_eps @ w_tilde
    d_eps = 0.5 * (e_eta * jnp.eye(3) - la.skew(e_eps)) @ w_tilde
    # The (7)-convention rate, with R~^T w_d, for contrast.
    w_bad = w - (R @ R_d.T).T @ w_d
    return e, jnp.concatenate([d_eta[None], d_eps]), fd, 0.5 * quat.B(e) @ w_bad


_to_matrix = jax.jit(quat.to_matrix)
_from_matrix = jax.jit(quat.from_matrix)


@pytest.fixture(scope="module")
def quats():
    rng = np.random.default_rng(SEED)
    return np.concatenate([_random_quats(rng), _near_half_turns(rng)])


def test_to_matrix_is_a_rotation(quats):
    for q in quats:
        R = np.asarray(_to_matrix(jnp.asarray(q)))
        assert_close(R.T @ R, np.eye(3), "exact")
        assert abs(np.linalg.det(R) - 1.0) < 1e-12


def test_to_matrix_rotates_like_the_hamilton_product(quats):
    """``R(phi) v = phi (x) [0, v] (x) conj(phi)``: the active, standard convention."""
    rng = np.random.default_rng(SEED + 1)
    for q in quats[:N]:
        q = jnp.asarray(q)
        v = jnp.asarray(rng.normal(size=3))
        rotated = quat.multiply(quat.multiply(q, jnp.concatenate([jnp.zeros(1), v])),
                                quat.conjugate(q))
        assert_close(rotated[0], 0.0, "exact")
        assert_close(rotated[1:], quat.to_matrix(q) @ v, "exact")


def test_round_trip_matrix_quaternion_matrix(quats):
    for q in quats:
        R = _to_matrix(jnp.asarray(q))
        q2 = np.asarray(_from_matrix(R))
        assert abs(np.linalg.norm(q2) - 1.0) < 1e-12
        assert q2[0] >= 0.0  # default reference [1, 0, 0, 0]
        # Same rotation, and the same quaternion up to sign.
        assert_close(quat.to_matrix(jnp.asarray(q2)), R, "exact")
        s = np.sign(np.dot(q, q2)) or 1.0
        assert_close(q2, s * q, (1e-12, 1e-12), err_msg=f"q = {q}")


def test_from_matrix_is_accurate_near_180_degrees():
    """At pi - 1e-7 rad the w-branch would divide by ~1e-7; Shepperd must not lose digits."""
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    for ang in [np.pi, np.pi - 1e-7, np.pi - 1e-10]:
        q = np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * axis])
        q2 = np.asarray(quat.from_matrix(_to_matrix(jnp.asarray(q))))
        assert_close(q2, q, (0, 1e-14))


def test_sign_of_q_does_not_change_the_matrix(quats):
    for q in quats[:N]:
        q = jnp.asarray(q)
        assert_close(quat.to_matrix(-q), quat.to_matrix(q), "exact")


def test_from_matrix_reference_picks_the_sign(quats):
    rng = np.random.default_rng(SEED + 2)
    for q in quats[:N]:
        R = _to_matrix(jnp.asarray(q))
        ref = jnp.asarray(rng.normal(size=4))
        out = np.asarray(quat.from_matrix(R, ref))
        assert np.dot(out, np.asarray(ref)) >= 0.0
        assert_close(np.abs(np.dot(out, q)), 1.0, "exact")
        # The reference q itself gives q back exactly (continuity along a path).
        assert_close(quat.from_matrix(R, jnp.asarray(q)), q, (1e-12, 1e-12))
        assert_close(quat.from_matrix(R, -jnp.asarray(q)), -q, (1e-12, 1e-12))


def test_180_degree_error():
    rng = np.random.default_rng(SEED + 3)
    R_d = quat.to_matrix(jnp.asarray(_random_quats(rng, 1)[0]))
    for axis in [np.array([0.0, 0.0, 1.0]), np.array([1.0, 2.0, -2.0]) / 3.0]:
        flip = quat.to_matrix(quat.from_axis_angle(jnp.asarray(axis), jnp.asarray(np.pi)))
        R = flip @ R_d  # R~ = R R_d^T = flip
        e = np.asarray(quat.error(R, R_d))
        assert abs(e[0]) < 1e-12
        assert_close(np.abs(e[1:] @ axis), 1.0, "exact")
        assert_close(quat.angle(jnp.asarray(e)), np.pi, (1e-12, 1e-12))
        assert_close(quat.to_matrix(jnp.asarray(e)), R @ R_d.T, "exact")
        # Either sign of the axis is the same 180-degree rotation; the reference decides.
        e_m = np.asarray(quat.error(R, R_d, jnp.asarray(-e)))
        assert_close(e_m, -e, "exact")


def test_B_has_orthonormal_columns_and_annihilates_phi(quats):
    for q in quats[:N]:
        Bq = np.asarray(quat.B(jnp.asarray(q)))
        assert Bq.shape == (4, 3)
        assert_close(Bq.T @ Bq, np.eye(3), "exact")
        assert_close(Bq.T @ q, np.zeros(3), "exact")  # d|phi|^2/dt = 0


def test_multiply_matches_matrix_product(quats):
    rng = np.random.default_rng(SEED + 4)
    b_all = _random_quats(rng)
    for a, b in zip(quats[:N], b_all, strict=True):
        a, b = jnp.asarray(a), jnp.asarray(b)
        ab = quat.multiply(a, b)
        assert_close(quat.to_matrix(ab), quat.to_matrix(a) @ quat.to_matrix(b), "exact")
        assert_close(quat.multiply(a, quat.conjugate(a)), np.array([1.0, 0.0, 0.0, 0.0]), "exact")
    # Hamilton's i j = k (not -k): the product is not the other-handed one.
    i, j = jnp.asarray([0.0, 1.0, 0.0, 0.0]), jnp.asarray([0.0, 0.0, 1.0, 0.0])
    assert_close(quat.multiply(i, j), np.array([0.0, 0.0, 0.0, 1.0]), "exact")


def test_to_matrix_paper_is_the_transpose_and_formula_7(quats):
    for q in quats[:N]:
        eta, eps = q[0], q[1:]
        S = np.array([[0, -eps[2], eps[1]], [eps[2], 0, -eps[0]], [-eps[1], eps[0], 0]])
        R7 = (eta**2 - eps @ eps) * np.eye(3) + 2 * np.outer(eps, eps) - 2 * eta * S
        Rp = np.asarray(quat.to_matrix_paper(jnp.asarray(q)))
        assert_close(Rp, R7, "exact")
        assert_close(Rp, np.asarray(_to_matrix(jnp.asarray(q))).T, "exact")
    # (7) of phi is the standard matrix of conj(phi).
    q = jnp.asarray(quats[0])
    assert_close(quat.to_matrix_paper(q), quat.to_matrix(quat.conjugate(q)), "exact")
    # And it is not symmetric in general, so the transpose is a real difference.
    asym = [np.max(np.abs(np.asarray(_to_matrix(jnp.asarray(q)) - quat.to_matrix_paper(
        jnp.asarray(q))))) for q in quats[:N]]
    assert max(asym) > 0.5


def test_derivative_matches_finite_differences():
    """``d phi/dt = B(phi) omega / 2`` (10), (15) with ``omega = vee(R_dot R^T)`` (world)."""
    rng = np.random.default_rng(SEED + 5)
    for _ in range(8):
        c = jnp.asarray(rng.normal(size=(4, 4)))
        for t in rng.uniform(0.0, 2.0, 3):
            analytic, fd, wrong = _derivative_check(c, jnp.asarray(t))
            assert_close(analytic, fd, "fd")
            # A body-frame omega does not fit: the frame of omega matters.
            assert np.max(np.abs(np.asarray(wrong - fd))) > 1e-4


def test_error_kinematics_19():
    """(19) with (14): ``de_eta/dt = -e_eps^T w~/2``, ``de_eps/dt = (e_eta I - e_eps^x) w~/2``,
    ``w~ = w - R~ w_d``, checked on ``quaternion.error(R(t), R_d(t))`` by central differences."""
    rng = np.random.default_rng(SEED + 6)
    n_checked = 0
    for _ in range(10):
        c1 = jnp.asarray(rng.normal(size=(4, 4)))
        c2 = jnp.asarray(rng.normal(size=(4, 4)))
        for t in rng.uniform(0.0, 2.0, 3):
            e, analytic, fd, bad = _error_rate_check(c1, c2, jnp.asarray(t))
            if abs(float(e[0])) < 1e-2:
                continue  # too close to the sign flip of the default reference
            assert_close(analytic, fd, "fd")
            # The paper's (7)-convention w~ (with R~^T w_d) does not fit the standard one.
            assert np.max(np.abs(np.asarray(bad - fd))) > 1e-4
            n_checked += 1
    assert n_checked >= 20

