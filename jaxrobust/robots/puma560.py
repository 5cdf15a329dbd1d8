"""Unimation PUMA 560: standard DH kinematics and the "consensus" dynamics.

Sources
-------
* Kinematics, inertial parameters, motor inertia, gear ratios, motor friction and
  joint limits: P. Corke and B. Armstrong-Helouvry, "A search for consensus among
  model parameters reported for the PUMA 560 robot", Proc. IEEE ICRA 1994,
  pp. 1608-1613, exactly as tabulated in Robotics Toolbox for Python 1.x,
  ``roboticstoolbox/models/DH/Puma560.py`` (P. Corke, J. Haviland), whose change
  log reads: 2/8/95 D3 changed to 150.05 mm; COG of links 2 and 3 fixed;
  alpha per Paul (righty at zero angles). Joint limits from Wang & Chen, IEEE
  Trans. RA 7(4), 1991, as in RTB.
* The pedestal: RTB-python adds ``d1 = 26.45 in = 0.67183 m`` (mounting surface
  to shoulder axis). The classic model (MATLAB RTB, and the paper's reachable
  workspace, see ``PAPER_NOTES.md`` note 8) has ``d1 = 0``: ``base_height=0`` is
  the default here.

Units: SI (m, rad, kg, kg m^2, N m, N m s/rad). Link frames as in RTB (standard
DH); ``com`` and ``inertia`` in link frames, inertia about the COM, order
``[Ixx, Iyy, Izz, Ixy, Iyz, Ixz]`` (all products are zero in this data set).

Motor-side quantities are referred to the link side here, as RTB's
``Link.friction`` and ``rne`` do: ``armature = Jm G^2``, ``viscous = B G^2``,
Coulomb ``|G| Tc`` (``Tc = [Tc+, Tc-]``, ``Tc- < 0``). Link 1's mass is 0 in the
data (Armstrong found none; it does not enter tau_1), and links 1 and 3 violate
the triangle inequality of principal moments (``PAPER_NOTES.md`` note 12).

Torque and velocity limits are not part of the consensus data. ``tau_max`` holds
the peak joint torques commonly quoted for the PUMA 560 in the trajectory-planning
literature (97.6, 186.4, 89.4, 24.2, 20.1, 21.3 N m); ``qd_max`` is nominal. Both
are used for reporting (torque-limit excess) and optional saturation only.

Named poses (rad): ``QZ`` zero angles ('L' shape), ``QR`` ready (vertical),
``QS`` stretched along x, ``QN`` nominal table-top picking pose, ``Q_PAPER``
the in-limit start of the paper's Section VII trajectory (PAPER_NOTES note 8).

A second published inertial set: Armstrong, Khatib and Burdick
--------------------------------------------------------------
``puma560(inertials="akb")`` (or :func:`akb_inertials`) takes link masses, COMs,
inertias and motor inertias from B. Armstrong, O. Khatib and J. Burdick, "The
explicit dynamic model and inertial parameters of the PUMA 560 arm", Proc. IEEE
ICRA 1986, pp. 510-518, as tabulated in P. Corke's Robotics Toolbox for MATLAB,
``models/mdl_puma560akb.m`` (modified DH, SI units; the numbers are ``_AKB_*``
below). Kinematics, gear ratios, friction and limits stay the consensus ones:
AKB's gear ratios are the same numbers and that source gives no friction.

AKB's link frames are modified-DH frames. Each is fixed to the same body as our
standard-DH frame of that link, so one constant transform per link,
:func:`akb_frames`, carries AKB's COM (``c = R r + p``) and inertia
(``R I R^T``) into our frames. It is exact (1e-15 at random ``q``, tested) for
the standard-DH form of AKB's own geometry, :data:`AKB_SDH_D` (``d3 = 0.1501``,
``d4 = 0.4331`` m, against the consensus ``0.15005`` and ``0.4318``), with AKB's
joint angles ``q_akb = q + AKB_OFFSET = q + (pi, pi, pi, 0, 0, 0)`` (their zero
pose is our ``(-pi, -pi, -pi, 0, 0, 0)``; every joint turns the same way, and
both base frames coincide, z up). Placed on the consensus geometry, each COM
keeps its offset from the link's distal joint axes (the wrist centre for links
4-6): the two kinematic tables differ by 0.05 mm and 1.3 mm, which move AKB's
end effector up to 2.5 mm against ours.

What differs from the consensus set, in our frames: the motor inertias (``Jm``
291, 409, 299, 35, 35, 35 vs 200, 200, 200, 33, 33, 33 x 1e-6 kg m^2, so the
armature ``Jm G^2`` of joints 1-3 is 1.46, 2.05 and 1.5 times larger), link 3's
moment about the elbow axis (0.066 vs 0.086 kg m^2), link 3's COM along the elbow
axis (-0.0140 vs -0.0141 m) and the sign of link 4's COM offset along joint 4's
axis (-0.019 vs +0.019 m). Masses and the other moments agree.
"""

from __future__ import annotations

import numpy as np

from jaxrobust.config import PAPER
from jaxrobust.robots.model import Robot, inertia_matrix, make_robot

DEG = np.pi / 180.0
PEDESTAL_RTB = 26.45 * 0.0254  # 0.67183 m

QZ = np.zeros(6)
QR = np.array([0.0, np.pi / 2, -np.pi / 2, 0.0, 0.0, 0.0])
QS = np.array([0.0, 0.0, -np.pi / 2, 0.0, 0.0, 0.0])
QN = np.array([0.0, np.pi / 4, -np.pi, 0.0, np.pi / 4, 0.0])
Q_PAPER = np.asarray(PAPER["initial"]["q_guess"]) * DEG  # the one definition: jaxrobust.config

_A = [0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0]
_ALPHA = [np.pi / 2, 0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, 0.0]
_D = [0.0, 0.0, 0.15005, 0.4318, 0.0, 0.0]
_MASS = [0.0, 17.4, 4.8, 0.82, 0.34, 0.09]
_COM = [
    [0.0, 0.0, 0.0],
    [-0.3638, 0.006, 0.2275],
    [-0.0203, -0.0141, 0.070],
    [0.0, 0.019, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.032],
]
_INERTIA = [  # Ixx, Iyy, Izz, Ixy, Iyz, Ixz about the COM
    [0.0, 0.35, 0.0, 0, 0, 0],
    [0.13, 0.524, 0.539, 0, 0, 0],
    [0.066, 0.086, 0.0125, 0, 0, 0],
    [1.8e-3, 1.3e-3, 1.8e-3, 0, 0, 0],
    [0.3e-3, 0.4e-3, 0.3e-3, 0, 0, 0],
    [0.15e-3, 0.15e-3, 0.04e-3, 0, 0, 0],
]
_JM = [200e-6, 200e-6, 200e-6, 33e-6, 33e-6, 33e-6]  # motor inertia, kg m^2
_G = [-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686]  # gear ratio
_B = [1.48e-3, 0.817e-3, 1.38e-3, 71.2e-6, 82.6e-6, 36.7e-6]  # motor viscous, N m s/rad
_TC = [  # motor Coulomb [Tc+, Tc-], N m
    [0.395, -0.435],
    [0.126, -0.071],
    [0.132, -0.105],
    [11.2e-3, -16.9e-3],
    [9.26e-3, -14.5e-3],
    [3.96e-3, -10.5e-3],
]
_QLIM = np.array([[-160, 160], [-45, 225], [-225, 45], [-110, 170], [-100, 100], [-266, 266]]) * DEG
_TAU_MAX = [97.6, 186.4, 89.4, 24.2, 20.1, 21.3]
_QD_MAX = [8.0, 10.0, 10.0, 5.0, 5.0, 5.0]

# Armstrong, Khatib & Burdick 1986 as in MATLAB RTB mdl_puma560akb.m: modified DH
# (a_{i-1}, alpha_{i-1}, d_i per row, as Craig's table), link frames modified DH.
_AKB_A = [0.0, 0.0, 0.4318, -0.0203, 0.0, 0.0]
_AKB_ALPHA = [0.0, -np.pi / 2, 0.0, np.pi / 2, -np.pi / 2, np.pi / 2]
_AKB_D = [0.0, 0.2435, -0.0934, 0.4331, 0.0, 0.0]
_AKB_MASS = [0.0, 17.4, 4.8, 0.82, 0.34, 0.09]
_AKB_COM = [  # m, AKB (modified-DH) link frame
    [0.0, 0.0, 0.0],
    [0.068, 0.006, -0.016],
    [0.0, -0.070, 0.014],
    [0.0, 0.0, -0.019],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.032],
]
_AKB_INERTIA = [  # Ixx, Iyy, Izz, Ixy, Iyz, Ixz about the COM, AKB link frame
    [0.0, 0.0, 0.35, 0, 0, 0],
    [0.13, 0.524, 0.539, 0, 0, 0],
    [0.066, 0.0125, 0.066, 0, 0, 0],
    [1.8e-3, 1.8e-3, 1.3e-3, 0, 0, 0],
    [0.3e-3, 0.3e-3, 0.4e-3, 0, 0, 0],
    [0.15e-3, 0.15e-3, 0.04e-3, 0, 0, 0],
]
_AKB_JM = [291e-6, 409e-6, 299e-6, 35e-6, 35e-6, 35e-6]  # motor inertia, kg m^2
# AKB's gear ratios are the consensus _G. AKB's joint angles are q + AKB_OFFSET.
AKB_OFFSET = np.array([np.pi, np.pi, np.pi, 0.0, 0.0, 0.0])
# AKB's geometry as a standard-DH d (a, alpha are the consensus ones), m.
AKB_SDH_D = np.array([0.0, 0.0, 0.2435 - 0.0934, 0.4331, 0.0, 0.0])
INERTIAL_SETS = ("consensus", "akb")


def _chain(convention, a, alpha, d, q):
    """Homogeneous link frames ``(n, 4, 4)`` of a DH chain at ``q`` (NumPy)."""
    def rz(t):
        c, s = np.cos(t), np.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def rx(t):
        c, s = np.cos(t), np.sin(t)
        return np.array([[1.0, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])

    def tr(x, z):
        T = np.eye(4)
        T[0, 3], T[2, 3] = x, z
        return T

    T, out = np.eye(4), []
    for i in range(len(q)):
        if convention == "standard":
            T = T @ rz(q[i]) @ tr(a[i], d[i]) @ rx(alpha[i])
        else:
            T = T @ rx(alpha[i]) @ tr(a[i], 0.0) @ rz(q[i]) @ tr(0.0, d[i])
        out.append(T)
    return np.stack(out)


def akb_frames():
    """AKB's link frames in ours: ``(R (6, 3, 3), p (6, 3) m)`` with ``T_ours_i^-1 T_akb_i
    = [R_i, p_i]``, constant in ``q`` (the transform from both chains at ``q = 0``).

    Ours is the standard-DH chain with AKB's geometry :data:`AKB_SDH_D`, the base frame
    at the shoulder (the pedestal ``d1`` moves both base frames alike)."""
    q = np.zeros(6)
    ours = _chain("standard", _A, _ALPHA, AKB_SDH_D, q)
    akb = _chain("modified", _AKB_A, _AKB_ALPHA, _AKB_D, q + AKB_OFFSET)
    X = np.linalg.solve(ours, akb)
    return X[:, :3, :3], X[:, :3, 3]


def akb_inertials(*, armature: bool = True) -> dict:
    """The AKB set in our standard-DH link frames: ``mass (6,)`` kg, ``com (6, 3)`` m,
    ``inertia (6, 3, 3)`` kg m^2 about the COM, ``armature (6,)`` kg m^2 (``Jm G^2``,
    zero if ``armature=False``), all float64 NumPy."""
    R, p = akb_frames()
    # The rotations are signed permutations up to round-off (cos(pi/2) = 6e-17): clean
    # them, so zero products of inertia stay exactly zero.
    R = np.round(R, 12)
    com = np.einsum("iab,ib->ia", R, np.asarray(_AKB_COM)) + p
    inertia = np.einsum("iab,ibc,idc->iad", R, inertia_matrix(_AKB_INERTIA), R)
    G = np.abs(np.asarray(_G))
    arm = np.asarray(_AKB_JM) * G**2 if armature else np.zeros(6)
    return dict(mass=np.array(_AKB_MASS), com=com, inertia=inertia, armature=arm)


def puma560(
    *,
    base_height: float = 0.0,
    armature: bool = True,
    friction: bool = True,
    coulomb_vs: float = 0.01,
    inertials: str = "consensus",
    dtype=np.float64,
) -> Robot:
    """The PUMA 560 (see the module docstring for sources and units).

    ``base_height``: pedestal ``d1`` in m (0: classic model, the default; 0.67183: RTB-python).
    ``armature``: include the reflected rotor inertia ``Jm G^2`` (on by default:
    without it ``M(q)`` has condition numbers near 1e5, PAPER_NOTES note 11).
    ``friction``: include viscous and Coulomb joint friction.
    ``coulomb_vs``: velocity scale (rad/s) of the smoothed Coulomb law.
    ``inertials``: ``"consensus"`` (Corke & Armstrong-Helouvry 1994) or ``"akb"``
    (Armstrong, Khatib & Burdick 1986: masses, COMs, inertias, motor inertias; the
    kinematics and friction stay the consensus ones, see the module docstring).
    """
    if inertials not in INERTIAL_SETS:
        raise ValueError(f"inertials must be one of {INERTIAL_SETS}, got {inertials!r}")
    G = np.abs(np.asarray(_G))
    on = 1.0 if friction else 0.0
    tc = np.asarray(_TC)
    d = np.array(_D)
    d[0] = base_height
    if inertials == "akb":
        x = akb_inertials(armature=armature)
    else:
        x = dict(mass=_MASS, com=_COM, inertia=_INERTIA,
                 armature=np.asarray(_JM) * G**2 if armature else np.zeros(6))
    return make_robot(
        a=_A,
        alpha=_ALPHA,
        d=d,
        mass=x["mass"],
        com=x["com"],
        inertia=x["inertia"],
        armature=x["armature"],
        viscous=on * np.asarray(_B) * G**2,
        coulomb_pos=on * G * tc[:, 0],
        coulomb_neg=on * G * tc[:, 1],
        coulomb_vs=coulomb_vs,
        q_min=_QLIM[:, 0],
        q_max=_QLIM[:, 1],
        qd_max=_QD_MAX,
        tau_max=_TAU_MAX,
        convention="standard",
        name="puma560",
        dtype=dtype,
    )
