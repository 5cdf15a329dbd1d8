"""Rigid-body dynamics ``M(q) qdd + C(q, qd) qd + G(q) + F(qd) = tau`` of a :class:`Robot`.

Algorithms, for one sample, unrolled over the static number of links in the
world frame (every vector below is expressed in world coordinates), written at
scalar level (3-tuples, see :mod:`jaxrobust._linalg`) so that under ``vmap``
each quantity is one contiguous batch array; each recursion's state is
materialised once per link (:func:`jaxrobust._linalg.materialize`):

* :func:`inverse_dynamics` is the recursive Newton-Euler algorithm (RNEA):
  velocities and accelerations outward, forces and moments inward, moments
  taken about each joint's axis point. Gravity enters as a base acceleration.
* :func:`gravity_terms` is ``G(q)`` from the subtrees' first moments (no pass).
* :func:`mass_matrix` is the composite-rigid-body form (one column per joint:
  the force and moment that a unit acceleration of that joint alone needs),
  plus the reflected rotor inertia on the diagonal.
* :func:`reference_torque` and :func:`coriolis_times` are one *bilinear*
  Newton-Euler pass (:func:`newton_euler`) for the Christoffel product
  ``C(q, x) y``.
* :func:`forward_dynamics` solves ``M qdd = tau - h`` by an unrolled Cholesky
  factorisation; nothing is inverted.
* :func:`coriolis_matrix` is the Christoffel form, so ``Mdot - 2C`` is skew;
  :func:`coriolis_times` gives ``C(q, qd) v`` for any ``v`` without forming ``C``.

Armature (``Jm G^2``) contributes ``armature * qdd`` to the torque: it is part of
``M`` and of :func:`inverse_dynamics`, as in Robotics Toolbox's ``rne``/``inertia``.
Friction is kept apart (:func:`friction`), as is any external disturbance.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrobust import _linalg as la
from jaxrobust import kinematics
from jaxrobust.robots.model import Robot, link_inertials


class DynParams(NamedTuple):
    """A robot's inertial and friction parameters at scalar level, prepared once outside
    a loop (payload merged into the last link, :func:`~jaxrobust.robots.model.link_inertials`):
    per link ``mass[i]`` kg, ``com[i]`` (3-tuple, m, link frame), ``inertia[i]`` (symmetric
    6-tuple ``(xx, yy, zz, xy, yz, xz)``, kg m^2 about the COM, link frame),
    ``armature[i]`` kg m^2; the friction law's coefficients per joint; ``gravity`` (3-tuple,
    m/s^2, world frame)."""

    mass: list
    com: list
    inertia: list
    armature: list
    viscous: list
    coulomb_pos: list
    coulomb_neg: list
    coulomb_vs: list
    phi1: list
    phi2: list
    phi3: list
    gravity: tuple


def dyn_params(robot: Robot) -> DynParams:
    """:class:`DynParams` of ``robot``."""
    n = robot.dof
    mass, com, inertia = link_inertials(robot)
    per = la.entries
    return DynParams(per(mass), [la.vec3(com[i]) for i in range(n)],
                     [la.sym3(inertia[i]) for i in range(n)], per(robot.armature),
                     per(robot.viscous), per(robot.coulomb_pos), per(robot.coulomb_neg),
                     per(robot.coulomb_vs), per(robot.sigmoid_phi1), per(robot.sigmoid_phi2),
                     per(robot.sigmoid_phi3), la.vec3(robot.gravity))


class Inertials(NamedTuple):
    """World-frame inertial data of every link (scalar level): ``mass[i]``, the COM
    ``c[i]`` (3-tuple, m) and ``I[i]`` (symmetric 6-tuple, kg m^2 about the COM)."""

    mass: list
    c: list
    I: list


def inertials(dp: DynParams, ch: kinematics.Chain) -> Inertials:
    """The links' masses, COMs and inertia tensors in the world frame
    (materialised: every Newton-Euler and mass-matrix term reads them)."""
    c, I = [], []
    for i in range(len(dp.mass)):
        c.append(la.add3(ch.p[i], la.rotate3(ch.R[i], dp.com[i])))
        I.append(la.congruence3(ch.R[i], dp.inertia[i]))
    return Inertials(list(dp.mass), *la.materialize((c, I)))


def _sym_product(op, x, y, same):
    """The symmetric bilinear form of a quadratic ``op``: ``op(x, x)`` when ``same``,
    else ``(op(x, y) + op(y, x)) / 2``."""
    if same:
        return op(x, x)
    return la.scale3(0.5, la.add3(op(x, y), op(y, x)))


def newton_euler(ch: kinematics.Chain, inert: Inertials, x, y, ydd, gravity):
    """Newton-Euler over precomputed frames and inertials, no armature: ``n`` scalars

        ``M(q) ydd + Gamma(x, y) + G(q)``  (``G`` only if ``gravity`` (3 scalars) is not None),

    with ``Gamma(x, y) = C(q, x) y`` the Christoffel velocity product, a symmetric
    bilinear form whose diagonal ``Gamma(x, x) = C(q, x) x`` is what the classical
    RNEA computes. Each velocity product of the classical pass (``w x (w x r)``,
    ``w x I w``, ``w x z qd_i``) is replaced by its symmetrised bilinear form in the
    angular velocities of ``x`` and of ``y``: this equals the polarisation
    ``[RNEA(x + y) - RNEA(x) - RNEA(y)] / 2``, in one pass (Niemeyer & Slotine's
    modified Newton-Euler for the Slotine-Li law). Passing the same object for ``x``
    and ``y`` gives the classical RNEA.

    Velocities and accelerations go outward, forces and moments inward; moments
    are taken about each joint's axis point, gravity enters as the base
    acceleration ``-gravity``.
    """
    n = len(ch.axis)
    same = y is x
    z, s = ch.axis, ch.axis_point
    zero = jnp.zeros_like(x[0])
    # Acceleration of the previous body's reference point; every base point moves
    # at -gravity.
    a = (zero, zero, zero) if gravity is None else la.scale3(-1.0, la.vec3(gravity))
    ref = s[0]
    forces, moments = [], []

    def transport(a, wd, wx, wy, r):  # a + wd x r + Sym[wx x (wy x r)]
        centripetal = _sym_product(lambda u, v: la.cross3(u, la.cross3(v, r)), wx, wy, same)
        return la.add3(a, la.add3(la.cross3(wd, r), centripetal))

    for i in range(n):
        zx, zy = la.scale3(x[i], z[i]), la.scale3(y[i], z[i])
        if i == 0:  # the base is at rest: no velocity terms (the same values, fewer ops)
            wd, wx = la.scale3(ydd[0], z[0]), zx
            wy = wx if same else zy
        else:
            # Acceleration of joint i's axis point, a point of the previous body.
            a = transport(a, wd, wx, wy, la.sub3(s[i], ref))
            # wd + z ydd_i + Sym[w x z qd_i]
            spin = la.cross3(wx, zx) if same else la.scale3(
                0.5, la.add3(la.cross3(wx, zy), la.cross3(wy, zx)))
            wd = la.add3(la.add3(wd, la.scale3(ydd[i], z[i])), spin)
            wx = la.add3(wx, zx)
            wy = wx if same else la.add3(wy, zy)
        r = la.sub3(inert.c[i], s[i])
        a = transport(a, wd, wx, wy, r)  # now the COM's
        ref = inert.c[i]
        # The recursion's state feeds every later link: computed once.
        wx, wy, wd, a = la.materialize((wx, wy, wd, a))
        if same:
            wy = wx
        Ii = inert.I[i]
        gyro = _sym_product(lambda u, v, Ii=Ii: la.cross3(u, la.sym_mv3(Ii, v)), wx, wy, same)
        forces.append(la.scale3(inert.mass[i], a))
        moments.append(la.add3(la.sym_mv3(Ii, wd), gyro))
    tau = [None] * n
    f_next = n_next = None
    for i in reversed(range(n)):
        n_i = la.add3(moments[i], la.cross3(la.sub3(inert.c[i], s[i]), forces[i]))
        f_i = forces[i]
        if f_next is not None:
            f_i = la.add3(f_i, f_next)
            n_i = la.add3(la.add3(n_i, n_next), la.cross3(la.sub3(s[i + 1], s[i]), f_next))
        f_i, n_i = la.materialize((f_i, n_i))
        tau[i] = la.dot3(z[i], n_i)
        f_next, n_next = f_i, n_i
    return tau


def _setup(robot: Robot, q):
    ch = kinematics.chain(robot, q)
    dp = dyn_params(robot)
    return ch, dp, inertials(dp, ch)


def _vector(xs):
    """Scalars -> ``(n,)`` array; materialised first, so that XLA never evaluates
    ``n`` expression trees inside one concatenation."""
    return jnp.stack(la.materialize(xs))



def inverse_dynamics(robot: Robot, q, qd, qdd):
    """Joint torques ``M qdd + C qd + G`` ``(n,)`` N m (friction excluded) by RNEA."""
    ch, dp, inert = _setup(robot, q)
    qd, qdd = la.entries(qd), la.entries(qdd)
    tau = newton_euler(ch, inert, qd, qd, qdd, dp.gravity)
    return _vector([t + a * x for t, a, x in zip(tau, dp.armature, qdd, strict=True)])


def reference_torque(robot: Robot, q, qd, qd_r, qdd_r):
    """``M(q) qdd_r + C(q, qd) qd_r + G(q)`` ``(n,)`` N m, friction excluded.

    This is the Slotine-Li product ``W theta`` that the paper's (26) needs, with
    the Christoffel ``C``. Its velocity product ``Gamma(qd, qd_r) = C(q, qd) qd_r``
    is a symmetric bilinear form, and ``Gamma(x, x) = C(q, x) x`` is what a
    gravity-free RNEA returns, so by polarisation

        W theta = [RNEA(qd + qd_r, 2 qdd_r) - RNEA(qd, 0) - RNEA(qd_r, 0)] / 2 + G(q),

    which :func:`newton_euler` evaluates in one pass (no ``C`` is formed).
    """
    ch, dp, inert = _setup(robot, q)
    return _vector(reference_torque_terms(dp, ch, inert, la.entries(qd), la.entries(qd_r),
                                          la.entries(qdd_r)))


def reference_torque_terms(dp: DynParams, ch, inert: Inertials, qd, qd_r, qdd_r):
    """:func:`reference_torque` from the robot's frames ``ch`` and inertials, ``n`` scalars."""
    W = newton_euler(ch, inert, qd, qd_r, qdd_r, dp.gravity)
    return [W[i] + dp.armature[i] * qdd_r[i] for i in range(len(W))]


def bias(robot: Robot, q, qd):
    """``C(q, qd) qd + G(q)`` ``(n,)`` N m."""
    return inverse_dynamics(robot, q, qd, jnp.zeros_like(qd))


def gravity(robot: Robot, q):
    """Gravity torque ``G(q)`` ``(n,)`` N m."""
    z = jnp.zeros_like(q)
    return inverse_dynamics(robot, q, z, z)


def gravity_terms(dp: DynParams, ch: kinematics.Chain, inert: Inertials):
    """``G(q)`` as ``n`` scalars from the frames and inertials, without a Newton-Euler pass:
    joint ``j`` holds the weight of links ``j..n-1``, ``G_j = z_j . (h_j x (-g))`` with the
    subtree's first moment about the axis point ``h_j = sum_{i >= j} m_i c_i - (sum m_i) s_j``
    (accumulated from the tip)."""
    n = len(ch.axis)
    minus_g = la.scale3(-1.0, la.vec3(dp.gravity))
    tau = [None] * n
    m_c = mc_c = None
    for j in reversed(range(n)):
        m_j, mc_j = inert.mass[j], la.scale3(inert.mass[j], inert.c[j])
        if m_c is not None:
            m_j, mc_j = m_j + m_c, la.add3(mc_j, mc_c)
        m_c, mc_c = la.materialize((m_j, mc_j))
        h = la.sub3(mc_c, la.scale3(m_c, ch.axis_point[j]))
        tau[j] = la.dot3(ch.axis[j], la.cross3(h, minus_g))
    return tau


def composite_mass_matrix(dp: DynParams, ch: kinematics.Chain, inert: Inertials):
    """``M(q)`` as a nested list of scalars (both triangles), armature included.

    Composite rigid bodies (CRBA), accumulated from the tip inward: subtree ``k``
    (links ``k..n-1``) has mass ``m_k``, first moment ``h_k = sum m_i (c_i - s_k)`` and
    inertia ``I_k`` about joint ``k``'s axis point ``s_k``; the subtree ``k + 1`` is
    carried from ``s_{k+1}`` to ``s_k`` (``d = s_{k+1} - s_k``) by the parallel-axis
    shift ``I += (2 h.d + m |d|^2) E - (h d^T + d h^T) - m d d^T``, ``h += m d``. A unit
    acceleration of joint ``k`` alone turns the subtree rigidly about axis ``k``, which
    takes the force ``F_k = z_k x h_k`` and the moment ``N_k = I_k z_k`` about ``s_k``;
    joint ``j <= k`` carries ``M_jk = z_j . (N_k + (s_k - s_j) x F_k)``.
    """
    n = len(ch.axis)
    z, s = ch.axis, ch.axis_point
    M = [[None] * n for _ in range(n)]
    m_c = h_c = I_c = None
    for k in reversed(range(n)):
        r = la.sub3(inert.c[k], s[k])
        mk = inert.mass[k]
        rr = la.dot3(r, r)
        xx, yy, zz, xy, yz, xz = inert.I[k]
        # The link about s_k: I_com + m (|r|^2 E - r r^T).
        I = (xx + mk * (rr - r[0] * r[0]), yy + mk * (rr - r[1] * r[1]),
             zz + mk * (rr - r[2] * r[2]), xy - mk * r[0] * r[1], yz - mk * r[1] * r[2],
             xz - mk * r[0] * r[2])
        h = la.scale3(mk, r)
        m = mk
        if m_c is not None:  # the subtree k + 1, from s_{k+1} to s_k
            d = la.sub3(s[k + 1], s[k])
            e = 2.0 * la.dot3(h_c, d) + m_c * la.dot3(d, d)

            def hd(a, b, h_c=h_c, d=d, m_c=m_c):
                return h_c[a] * d[b] + d[a] * h_c[b] + m_c * d[a] * d[b]

            I = tuple(x + y for x, y in zip(I, (
                I_c[0] + e - hd(0, 0), I_c[1] + e - hd(1, 1), I_c[2] + e - hd(2, 2),
                I_c[3] - hd(0, 1), I_c[4] - hd(1, 2), I_c[5] - hd(0, 2)), strict=True))
            h = la.add3(h, la.add3(h_c, la.scale3(m_c, d)))
            m = m + m_c
        m_c, h_c, I_c = la.materialize((m, h, I))  # the next subtree reads them
        F = la.cross3(z[k], h_c)
        N = la.sym_mv3(I_c, z[k])
        F, N = la.materialize((F, N))  # read by every entry of column k
        for j in range(k + 1):
            moment = N if j == k else la.add3(N, la.cross3(la.sub3(s[k], s[j]), F))
            M[j][k] = M[k][j] = la.dot3(z[j], moment)
        M[k][k] = M[k][k] + dp.armature[k]
    return M


def mass_matrix(robot: Robot, q):
    """Joint-space inertia ``M(q)`` ``(n, n)`` kg m^2, armature included."""
    ch, dp, inert = _setup(robot, q)
    M = la.materialize(composite_mass_matrix(dp, ch, inert))
    return jnp.stack([jnp.stack(row) for row in M])


def friction(robot: Robot, qd):
    """Friction torque ``F(qd)`` ``(n,)`` N m (smoothed asymmetric Coulomb, viscous, sigmoid)."""
    return _vector(friction_terms(dyn_params(robot), la.entries(qd)))


def friction_terms(dp: DynParams, qd):
    """:func:`friction` as ``n`` scalars, one joint at a time."""
    out = []
    for i in range(len(dp.mass)):
        v = qd[i]
        s = 0.5 * (1.0 + jnp.tanh(v / dp.coulomb_vs[i]))
        coulomb = dp.coulomb_pos[i] * s + dp.coulomb_neg[i] * (1.0 - s)
        phi1, phi2, phi3 = dp.phi1[i], dp.phi2[i], dp.phi3[i]
        sigmoid = phi1 * (jax.nn.sigmoid(phi2 * (v + phi3)) - jax.nn.sigmoid(phi2 * phi3))
        out.append(dp.viscous[i] * v + coulomb + sigmoid)
    return out


def forward_dynamics(robot: Robot, q, qd, tau):
    """Joint accelerations ``qdd (n,)`` rad/s^2 from ``tau (n,)`` N m, friction included."""
    ch, dp, inert = _setup(robot, q)
    qd = la.entries(qd)
    F = friction_terms(dp, qd)
    return _vector(forward_dynamics_terms(dp, ch, inert, qd,
                                          [tau[i] - F[i] for i in range(robot.dof)]))


def forward_dynamics_terms(dp: DynParams, ch, inert, qd, tau):
    """``M^{-1} (tau - C qd - G)`` as ``n`` scalars (friction not included), by an
    unrolled Cholesky solve: :func:`bias_terms`, then :func:`mass_solve`."""
    h = bias_terms(dp, ch, inert, qd)
    return mass_solve(dp, ch, inert, [tau[i] - h[i] for i in range(len(h))])


def bias_terms(dp: DynParams, ch, inert, qd):
    """``C(q, qd) qd + G(q)`` as ``n`` scalars: one Newton-Euler pass at ``qdd = 0``."""
    return newton_euler(ch, inert, qd, qd, [jnp.zeros_like(x) for x in qd], dp.gravity)


def mass_solve(dp: DynParams, ch, inert, rhs):
    """``M(q)^{-1} rhs`` as ``n`` scalars: the composite-rigid-body mass matrix and an
    unrolled Cholesky solve."""
    return la.cho_solve_list(la.cholesky(composite_mass_matrix(dp, ch, inert)), list(rhs))


def coriolis_matrix(robot: Robot, q, qd):
    """Christoffel-form ``C(q, qd)`` ``(n, n)``: ``C_ij = sum_k c_ijk qd_k`` with
    ``c_ijk = (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) / 2``."""
    dM = jax.jacfwd(lambda q_: mass_matrix(robot, q_))(q)  # [i, j, k] = dM_ij / dq_k
    gamma = 0.5 * (dM + jnp.swapaxes(dM, 1, 2) - jnp.transpose(dM, (2, 0, 1)))
    return jnp.sum(gamma * qd[None, None, :], axis=-1)


def coriolis_times(robot: Robot, q, qd, v):
    """``C(q, qd) v`` ``(n,)`` for the Christoffel ``C``, without forming it: the
    bilinear Newton-Euler pass of :func:`newton_euler`, gravity- and acceleration-free."""
    ch, _, inert = _setup(robot, q)
    zero = [jnp.zeros_like(qd[0])] * len(qd)
    return _vector(newton_euler(ch, inert, la.entries(qd), la.entries(v), zero, None))


def plant_terms(robot: Robot, q, qd):
    """``(M(q) (n, n), C(q, qd) qd + G(q) (n,))`` from one set of frames: what a
    forward-dynamics step needs."""
    ch, dp, inert = _setup(robot, q)
    M = la.materialize(composite_mass_matrix(dp, ch, inert))
    qd = la.entries(qd)
    return jnp.stack([jnp.stack(row) for row in M]), _vector(bias_terms(dp, ch, inert, qd))


def kinetic_energy(robot: Robot, q, qd):
    """``qd^T M(q) qd / 2`` J."""
    ch, dp, inert = _setup(robot, q)
    return kinetic_energy_terms(dp, ch, inert, la.entries(qd))


def kinetic_energy_terms(dp: DynParams, ch: kinematics.Chain, inert: Inertials, v):
    """``v^T M(q) v / 2`` (armature included) from the frames and inertials, by the links'
    velocities under joint rates ``v`` (``n`` scalars), without the mass matrix:
    ``sum_i (m_i |v_ci|^2 + w_i^T I_i w_i + armature_i v_i^2) / 2`` with ``w_i`` the link's
    angular velocity and ``v_ci`` its COM's velocity. A few hundred operations, one fused
    loop under ``vmap``; :func:`composite_mass_matrix` is ~2,000."""
    z, s = ch.axis, ch.axis_point
    zero = jnp.zeros_like(v[0])
    w = vs = (zero, zero, zero)  # link i-1's angular velocity, joint i's axis point's velocity
    twice = zero
    for i in range(len(z)):
        if i:
            vs = la.add3(vs, la.cross3(w, la.sub3(s[i], s[i - 1])))
        w = la.add3(w, la.scale3(v[i], z[i]))
        vc = la.add3(vs, la.cross3(w, la.sub3(inert.c[i], s[i])))
        twice = (twice + inert.mass[i] * la.dot3(vc, vc) + la.dot3(w, la.sym_mv3(inert.I[i], w))
                 + dp.armature[i] * v[i] * v[i])
    return 0.5 * twice


def potential_energy(robot: Robot, q):
    """Gravitational potential ``-sum_i m_i g . c_i`` J (zero at the world origin)."""
    _, dp, inert = _setup(robot, q)
    g = dp.gravity
    return -sum(m * la.dot3(g, c) for m, c in zip(inert.mass, inert.c, strict=True))
