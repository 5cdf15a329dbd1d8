"""Oracle tests: the PUMA 560 (and two random chains) against libraries we did not write.

* Robotics Toolbox for Python's own ``models.DH.Puma560()`` (its C ``rne``,
  ``inertia``, ``gravload``, ``coriolis``, ``fkine``, ``jacob0``, ``friction``,
  ``accel``), built by RTB from its own table, not from our numbers;
* Pinocchio (``rnea``, ``crba``, ``computeGeneralizedGravity``,
  ``nonLinearEffects``, ``aba``, frame kinematics and Jacobians) of the model
  :func:`jaxrobust.interop.to_pinocchio` builds.

Float64, ``N_STATES`` random states with a fixed seed: ``q`` uniform within the
joint limits, ``qd`` and ``qdd`` uniform in ``(-2, 2)``. Tolerance ``"oracle"``
(1e-9 relative, 1e-10 absolute). Both pedestal heights are covered: RTB's model
has ``d1 = 0.67183 m``; for ``base_height=0`` RTB's copy gets ``d1 = 0``.
"""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close

from jaxrobust import dynamics, interop, kinematics, robots
from jaxrobust.robots.puma560 import PEDESTAL_RTB

N_STATES = 64
SEED = 560


@pytest.fixture(scope="module")
def rtb():
    return pytest.importorskip(
        "roboticstoolbox", reason="Robotics Toolbox (pip install roboticstoolbox-python) "
        "is the PUMA 560 oracle"
    )


@pytest.fixture(scope="module")
def pin():
    return pytest.importorskip("pinocchio", reason="Pinocchio (pip install pin) is an oracle")


def _states(robot, n=N_STATES, seed=SEED, qd_min=0.0):
    rng = np.random.default_rng(seed)
    q_min, q_max = np.asarray(robot.q_min), np.asarray(robot.q_max)
    q = rng.uniform(q_min, q_max, (n, robot.dof))
    # |qd| in (qd_min, 2) with a random sign.
    qd = rng.uniform(qd_min, 2.0, (n, robot.dof)) * rng.choice([-1.0, 1.0], (n, robot.dof))
    qdd = rng.uniform(-2.0, 2.0, (n, robot.dof))
    return q, qd, qdd


@jax.jit
def _ours(robot, q, qd, qdd):
    """Every quantity under test, batched over states (one compile for all PUMA variants)."""

    def one(q, qd, qdd):
        p, R = kinematics.forward(robot, q)
        G = dynamics.gravity(robot, q)
        h = dynamics.bias(robot, q, qd)
        return dict(
            p=p,
            R=R,
            J=kinematics.jacobian(robot, q),
            M=dynamics.mass_matrix(robot, q),
            G=G,
            h=h,
            Cqd=h - G,
            tau=dynamics.inverse_dynamics(robot, q, qd, qdd),
        )

    return jax.vmap(one)(q, qd, qdd)


VARIANTS = [
    pytest.param(PEDESTAL_RTB, True, id="pedestal-armature"),
    pytest.param(PEDESTAL_RTB, False, id="pedestal-noarmature"),
    pytest.param(0.0, True, id="d1=0-armature"),
    pytest.param(0.0, False, id="d1=0-noarmature"),
]


def _rtb_puma(rtb, base_height, armature):
    """RTB's own PUMA 560, friction off, optionally without pedestal or rotor inertia."""
    ref = rtb.models.DH.Puma560().nofriction(True, True)
    ref = copy.deepcopy(ref)
    if base_height == 0.0:
        ref.links[0].d = 0.0
    if not armature:
        for link in ref.links:
            link.Jm = 0.0
    return ref


def _check_rtb_reference(ref, base_height, armature):
    # Guard against a silently ignored edit of RTB's copy (a stale C cache, say).
    assert ref.links[0].d == base_height
    assert all(link.B == 0 and np.all(link.Tc == 0) for link in ref.links)
    assert all((link.Jm > 0) == armature for link in ref.links)


@pytest.mark.parametrize("base_height, armature", VARIANTS)
def test_puma_vs_rtb(rtb, base_height, armature):
    robot = robots.puma560(base_height=base_height, armature=armature, friction=False)
    ref = _rtb_puma(rtb, base_height, armature)
    _check_rtb_reference(ref, base_height, armature)
    q, qd, qdd = _states(robot)
    ours = _ours(robot, q, qd, qdd)
    T = np.stack([ref.fkine(qi).A for qi in q])
    want = dict(
        p=T[:, :3, 3],
        R=T[:, :3, :3],
        J=np.stack([ref.jacob0(qi) for qi in q]),
        M=np.stack([ref.inertia(qi) for qi in q]),
        G=np.stack([ref.gravload(qi) for qi in q]),
        Cqd=np.stack([ref.coriolis(qi, qdi) @ qdi for qi, qdi in zip(q, qd, strict=True)]),
        tau=ref.rne(q, qd, qdd),
        h=ref.rne(q, qd, np.zeros_like(qdd)),
    )
    for key, value in want.items():
        assert_close(ours[key], value, "oracle", err_msg=f"{key} vs RTB")


def test_armature_is_what_rtb_adds(rtb):
    """Not a tautology: armature changes M by Jm G^2 on the diagonal and nothing else."""
    q, _, _ = _states(robots.puma560(), n=4)
    with_arm = _rtb_puma(rtb, PEDESTAL_RTB, True)
    without = _rtb_puma(rtb, PEDESTAL_RTB, False)
    diff = np.stack([with_arm.inertia(qi) - without.inertia(qi) for qi in q])
    assert_close(diff, np.broadcast_to(np.diag(robots.puma560().armature), diff.shape), "oracle")


def test_puma_friction_vs_rtb(rtb):
    """Viscous plus asymmetric Coulomb friction, away from ``qd = 0`` where the tanh
    smoothing (``coulomb_vs = 0.01 rad/s``) is within 2 exp(-40) of RTB's sign law."""
    ref = rtb.models.DH.Puma560()
    robot = robots.puma560(base_height=PEDESTAL_RTB)
    _, qd, _ = _states(robot, qd_min=0.2)
    ours = jax.jit(jax.vmap(lambda v: dynamics.friction(robot, v)))(qd)
    # RTB returns the torque the friction applies to the joint, -F(qd).
    want = -np.stack([ref.friction(v) for v in qd])
    assert_close(ours, want, "oracle")


def test_puma_forward_dynamics_with_friction_vs_rtb(rtb):
    """``forward_dynamics`` (rigid body, armature, friction) against RTB's ``accel``."""
    ref = rtb.models.DH.Puma560()
    robot = robots.puma560(base_height=PEDESTAL_RTB)
    q, qd, _ = _states(robot, n=16, qd_min=0.2)
    tau = np.random.default_rng(SEED + 1).uniform(-20.0, 20.0, q.shape)
    ours = jax.jit(jax.vmap(lambda *a: dynamics.forward_dynamics(robot, *a)))(q, qd, tau)
    want = np.stack([ref.accel(*a) for a in zip(q, qd, tau, strict=True)])
    assert_close(ours, want, "oracle")


def _pinocchio_all(pin, model, q, qd, qdd):
    data = model.createData()
    tool = model.getFrameId("tool")
    out = {k: [] for k in ("p", "R", "J", "M", "G", "h", "Cqd", "tau")}
    for qi, qdi, qddi in zip(q, qd, qdd, strict=True):
        pin.forwardKinematics(model, data, qi)
        pin.updateFramePlacements(model, data)
        out["p"].append(data.oMf[tool].translation.copy())
        out["R"].append(data.oMf[tool].rotation.copy())
        out["J"].append(pin.computeFrameJacobian(model, data, qi, tool,
                                                 pin.LOCAL_WORLD_ALIGNED).copy())
        M = pin.crba(model, data, qi).copy()
        out["M"].append(np.triu(M) + np.triu(M, 1).T)  # crba fills the upper triangle
        G = pin.computeGeneralizedGravity(model, data, qi).copy()
        h = pin.nonLinearEffects(model, data, qi, qdi).copy()
        out["G"].append(G)
        out["h"].append(h)
        out["Cqd"].append(h - G)
        out["tau"].append(pin.rnea(model, data, qi, qdi, qddi).copy())
    return {k: np.stack(v) for k, v in out.items()}


@pytest.mark.parametrize("base_height, armature", VARIANTS)
def test_puma_vs_pinocchio(pin, base_height, armature):
    robot = robots.puma560(base_height=base_height, armature=armature, friction=False)
    model = interop.to_pinocchio(robot)
    q, qd, qdd = _states(robot)
    ours = _ours(robot, q, qd, qdd)
    want = _pinocchio_all(pin, model, q, qd, qdd)
    for key, value in want.items():
        assert_close(ours[key], value, "oracle", err_msg=f"{key} vs Pinocchio")


def test_forward_dynamics_vs_aba(pin):
    """``forward_dynamics`` at arbitrary torques (not an RNEA output) against ``aba``."""
    robot = robots.puma560(friction=False)
    model = interop.to_pinocchio(robot)
    data = model.createData()
    q, qd, _ = _states(robot)
    tau = np.random.default_rng(SEED + 2).uniform(-30.0, 30.0, q.shape)
    ours = jax.jit(jax.vmap(lambda *a: dynamics.forward_dynamics(robot, *a)))(q, qd, tau)
    want = np.stack([pin.aba(model, data, *a).copy() for a in zip(q, qd, tau, strict=True)])
    assert_close(ours, want, "oracle")


def _random_rotation(rng):
    Q, Rr = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(Rr))
    return Q * np.linalg.det(Q)


def _random_chain(convention, seed):
    """A 5-joint chain with every feature the converters map: offsets, full inertia
    tensors, armature, a rotated base, a tool frame, a payload and tilted gravity."""
    rng = np.random.default_rng(seed)
    n = 5

    def spd():
        A = rng.normal(size=(3, 3))
        return 0.05 * A @ A.T + 0.01 * np.eye(3)

    return robots.make_robot(
        a=rng.uniform(-0.3, 0.3, n),
        alpha=rng.uniform(-np.pi, np.pi, n),
        d=rng.uniform(-0.3, 0.3, n),
        offset=rng.uniform(-1.0, 1.0, n),
        mass=rng.uniform(0.5, 3.0, n),
        com=rng.uniform(-0.1, 0.1, (n, 3)),
        inertia=np.stack([spd() for _ in range(n)]),
        armature=rng.uniform(0.0, 0.5, n),
        gravity=rng.normal(size=3) * 5.0,
        base_p=rng.normal(size=3),
        base_R=_random_rotation(rng),
        tool_p=rng.normal(size=3) * 0.1,
        tool_R=_random_rotation(rng),
        payload_mass=1.3,
        payload_com=[0.01, 0.02, 0.05],
        payload_inertia=spd(),
        convention=convention,
    )


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_random_chain_vs_pinocchio_and_rtb(pin, rtb, convention):
    """Both DH conventions, through both converters; the two oracles also agree
    with each other, which checks the converters independently of our code."""
    robot = _random_chain(convention, seed=7 if convention == "standard" else 8)
    q, qd, qdd = _states(robot, n=16)
    ours = _ours(robot, q, qd, qdd)
    want = _pinocchio_all(pin, interop.to_pinocchio(robot), q, qd, qdd)
    for key, value in want.items():
        assert_close(ours[key], value, "oracle", err_msg=f"{key} vs Pinocchio ({convention})")
    ref = interop.to_rtb(robot)
    T = np.stack([ref.fkine(qi).A for qi in q])
    assert_close(T[:, :3, 3], want["p"], "oracle")
    assert_close(T[:, :3, :3], want["R"], "oracle")
    assert_close(np.stack([ref.jacob0(qi) for qi in q]), want["J"], "oracle")
    assert_close(ref.rne(q, qd, qdd), want["tau"], "oracle")
    assert_close(np.stack([ref.inertia(qi) for qi in q]), want["M"], "oracle")


def test_to_rtb_friction_maps_viscous_and_coulomb(rtb):
    robot = robots.puma560(coulomb_vs=1e-6)
    ref = interop.to_rtb(robot, friction=True)
    _, qd, _ = _states(robot, n=8, qd_min=0.2)
    ours = jax.vmap(lambda v: dynamics.friction(robot, v))(jnp.asarray(qd))
    assert_close(ours, -np.stack([ref.friction(v) for v in qd]), "oracle")


# Armstrong, Khatib & Burdick 1986 as tabulated in MATLAB RTB mdl_puma560akb.m, typed here
# again from that file (not imported from jaxrobust): RevoluteMDH(d, a, alpha) rows, COM
# r and inertia [Ixx Iyy Izz Ixy Iyz Ixz] in the modified-DH link frames, Jm and G.
AKB_TABLE = [  # d, a, alpha
    (0.0, 0.0, 0.0),
    (0.2435, 0.0, -np.pi / 2),
    (-0.0934, 0.4318, 0.0),
    (0.4331, -0.0203, np.pi / 2),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
]
AKB_M = [0.0, 17.4, 4.8, 0.82, 0.34, 0.09]
AKB_R = [[0, 0, 0], [0.068, 0.006, -0.016], [0, -0.070, 0.014], [0, 0, -0.019], [0, 0, 0],
         [0, 0, 0.032]]
AKB_I = [[0, 0, 0.35, 0, 0, 0], [0.13, 0.524, 0.539, 0, 0, 0], [0.066, 0.0125, 0.066, 0, 0, 0],
         [1.8e-3, 1.8e-3, 1.3e-3, 0, 0, 0], [0.3e-3, 0.3e-3, 0.4e-3, 0, 0, 0],
         [0.15e-3, 0.15e-3, 0.04e-3, 0, 0, 0]]
AKB_JM = [291e-6, 409e-6, 299e-6, 35e-6, 35e-6, 35e-6]
AKB_G = [-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686]


def _rtb_akb(rtb, armature=True):
    links = [rtb.RevoluteMDH(d=d, a=a, alpha=al, m=m, r=r, I=I, Jm=jm if armature else 0.0,
                             G=g)
             for (d, a, al), m, r, I, jm, g in zip(AKB_TABLE, AKB_M, AKB_R, AKB_I, AKB_JM, AKB_G,
                                                   strict=True)]
    return rtb.DHRobot(links, name="puma560akb")


def _akb_geometry(robot):
    """``robot`` on AKB's own kinematics (the standard-DH form of their table)."""
    from jaxrobust.robots.puma560 import AKB_SDH_D
    return robot.replace(d=jnp.asarray(AKB_SDH_D, robot.d.dtype))


def test_akb_frames_are_constant_and_the_end_effectors_agree(rtb):
    """The MDH-to-SDH link transforms of :func:`akb_frames` hold at random ``q`` (our
    kinematics on both chains), and RTB's forward kinematics of AKB's table is ours on
    AKB's geometry up to that constant tool transform; on the consensus geometry the end
    effectors differ by the tables' 0.05 mm and 1.3 mm (up to 2.5 mm)."""
    from jaxrobust.robots.puma560 import AKB_OFFSET, akb_frames
    ours = _akb_geometry(robots.puma560(friction=False))
    mdh = robots.make_robot(a=[r[1] for r in AKB_TABLE], alpha=[r[2] for r in AKB_TABLE],
                            d=[r[0] for r in AKB_TABLE], offset=AKB_OFFSET, mass=AKB_M,
                            com=AKB_R, inertia=AKB_I, convention="modified")
    R, p = akb_frames()
    q, _, _ = _states(ours, n=16)
    fo = jax.vmap(lambda x: kinematics.frames(ours, x))(q)
    fm = jax.vmap(lambda x: kinematics.frames(mdh, x))(q)
    # T_ours_i X_i = T_akb_i for every link and state.
    assert_close(jnp.einsum("sijk,ikl->sijl", fo.R, R), fm.R, "oracle")
    assert_close(fo.p + jnp.einsum("sijk,ik->sij", fo.R, p), fm.p, "oracle")
    ref = _rtb_akb(rtb)
    T = np.stack([ref.fkine(qi + AKB_OFFSET).A for qi in q])
    assert_close(T[:, :3, :3], fo.R[:, -1] @ R[-1], "oracle")
    assert_close(T[:, :3, 3], fo.p[:, -1] + fo.R[:, -1] @ p[-1], "oracle")
    cons = robots.puma560(friction=False)
    fc = jax.vmap(lambda x: kinematics.frames(cons, x))(q)
    gap = np.linalg.norm(T[:, :3, 3] - (fc.p[:, -1] + fc.R[:, -1] @ p[-1]), axis=-1)
    assert 1e-4 < gap.max() < 3e-3


@pytest.mark.parametrize("armature", [True, False], ids=["armature", "noarmature"])
def test_akb_inertials_vs_rtb_mdh(rtb, armature):
    """Our dynamics with :func:`akb_inertials` (our standard-DH frames, AKB's geometry)
    against RTB's ``inertia``, ``gravload`` and ``rne`` of AKB's modified-DH table, at
    ``q_akb = q + AKB_OFFSET``, friction off on both sides."""
    from jaxrobust.robots.puma560 import AKB_OFFSET
    robot = _akb_geometry(robots.puma560(inertials="akb", armature=armature, friction=False))
    ref = _rtb_akb(rtb, armature)
    q, qd, qdd = _states(robot)
    ours = _ours(robot, q, qd, qdd)
    qa = q + AKB_OFFSET
    want = dict(
        M=np.stack([ref.inertia(qi) for qi in qa]),
        G=np.stack([ref.gravload(qi) for qi in qa]),
        tau=ref.rne(qa, qd, qdd),
        h=ref.rne(qa, qd, np.zeros_like(qdd)),
    )
    for key, value in want.items():
        assert_close(ours[key], value, "oracle", err_msg=f"{key} vs RTB (AKB, modified DH)")
    # Not the consensus set by another name: M differs by tens of percent.
    cons = _ours(_akb_geometry(robots.puma560(armature=armature, friction=False)), q, qd, qdd)
    assert np.max(np.abs(cons["M"] - want["M"])) > 0.05
