"""Franka Emika Panda: Franka's modified-DH kinematics and the Gaz et al. (2019) dynamics.

The project's 7-joint redundant arm (``PAPER_NOTES.md`` note 7).

Sources
-------
* Kinematics, joint limits: Franka Control Interface documentation, "Robot and
  interface specifications" (``frankaemika.github.io/docs/control_parameters.html``;
  repository ``frankaemika/docs``, file ``control_parameters.html``), section
  "Denavit-Hartenberg parameters" (Craig's convention: ``a``, ``d``, ``alpha`` of
  joints 1-7 and the fixed "Flange" row ``d = 0.107 m``) and section "Limits for
  Panda" (``q_min``/``q_max``, ``qd_max`` 2.175/2.61 rad/s, ``tau_max`` 87/12 N m;
  the same page also lists ``qdd_max = [15, 7.5, 10, 12.5, 15, 20, 20] rad/s^2``,
  jerk and torque-rate limits, which :class:`Robot` does not hold).
* Inertial parameters (mass, COM, inertia tensor of links 1-7): C. Gaz,
  M. Cognetti, A. Oliva, P. Robuffo Giordano, A. De Luca, "Dynamic Identification of
  the Franka Emika Panda Robot With Retrieval of Feasible Parameters Using
  Penalty-Based Optimization", IEEE RA-L 4(4):4147-4154, 2019, Supplementary
  Material Tables VIII and IX, as typed by the authors in
  ``marcocognetti/FrankaEmikaPandaDynModel``, ``matlab/ConvertDynPars2VREP/
  DynPars2VREP.m`` (arrays ``m``, ``CoM_l``, ``Il``; ``Il`` rows are
  ``[Ixx, Ixy, Ixz, Iyy, Iyz, Izz]``). Robotics Toolbox for Python 1.x,
  ``roboticstoolbox/models/DH/Panda.py``, carries the same numbers (typed
  independently; ``tests/test_panda.py`` compares the two).
* Friction: same paper, the sigmoid model ``tau_f = phi1 / (1 + exp(-phi2 (qd +
  phi3))) - phi1 / (1 + exp(-phi2 phi3))`` (see :mod:`jaxrobust.robots.model`),
  values from ``matlab/dyn_model_panda/get_FrictionTorque.m`` of the same
  repository (rows 1, 4, 3 of ``fp`` are ``phi1``, ``phi2``, ``phi3``; row 2 is
  unused zeros), identical to ``FI_1i``, ``FI_2i``, ``FI_3i`` in
  ``cpp/panda_dyn_model_example/include/franka_model.h``. The published model uses
  the sigmoid alone (the linear Coulomb/viscous/offset terms ``fc, fv, fo`` appear
  only in the identification regressor, ``matlab/parameters_retrieval/
  get_Panda_coefficients_expanded.m``), so ``viscous`` and ``coulomb_*`` are zero.
* Gravity ``g0 = 9.80665 m/s^2``, the value in the authors' ``get_GravityVector.m``.
* Franka Hand (``hand=True``): ``frankaemika/franka_description``,
  ``end_effectors/franka_hand/franka_hand_arguments.xacro`` (hand frame = flange
  rotated ``-pi/4`` about z; TCP ``0.1034 m`` along the hand's z) and
  ``robots/fer/inertials.yaml`` entry ``hand`` (0.73 kg, COM ``(-0.01, 0, 0.03) m``
  and inertia ``diag(0.001, 0.0025, 0.0017) kg m^2`` in the hand frame; the fingers'
  2 x 0.015 kg are left out).

Frames and units
----------------
SI (m, rad, kg, kg m^2, N m). Link ``i``'s frame is Craig's frame ``i``: joint ``i``
turns about its z axis, and link 7's frame sits on joint 7's axis, 0.107 m below
the flange. ``com`` and ``inertia`` are in these link frames, the inertia about the
COM (barycentric, axes parallel to the link frame), tensor elements (``Ixy`` is
``-int x y dm``). Evidence: ``DynPars2VREP.m`` shifts ``Il`` to the link origin by
Steiner's theorem with the ``CoM_l`` offset, and
``matlab/parameters_retrieval/get_Panda_coefficients_expanded.m`` forms the base
coefficients as e.g. ``I7zz + m7 (c7x^2 + c7y^2)`` and ``I7xy - c7x c7y m7``.
Robotics Toolbox's ``Panda`` folds the flange into link 7 (``d7 = 0.107``) and so
lists ``c7z = 0.061597 - 0.107 = -0.045403``; here ``d7 = 0`` and the flange is the
tool transform. ``com[0, 2]`` (link 1, along joint 1's axis) does not enter the
dynamics of a fixed base and is not identifiable; it is 0 as in ``DynPars2VREP.m``
(other copies have -0.175 or -0.04762). Only ``Izz + m (cx^2 + cy^2)`` of link 1
matters, so its large ``Ixx``, ``Iyy`` are harmless.

How well the parameter set reproduces the authors' published closed-form model
(checked when this file was written, not in the test suite): gravity torques agree
with ``get_GravityVector.m`` to at most 0.19 N m (RMS 0.07 N m against RMS torques of
27 N m on joint 2) over 2000 random in-limit configurations. The closed form
(``g_li_hat``, ``Bstack_hat``) appears to be built from the identified base
coefficients, which the feasible set only approximates: the residual is the
retrieval's, not a frame error (flipping the sign of link 4's COM gives 5 N m RMS).
For ``M(q)`` only a few entries of ``get_MassMatrix.m`` were compared: the smallest
terms differ more, e.g. ``M77 = I7zz + m7 (c7x^2 + c7y^2) = 4.91e-3 kg m^2`` here
against ``1.27e-3`` there, and the ``sin q7`` term of ``M67`` has the opposite sign
(``-1.67e-3`` here, ``+1.76e-3`` there; the ``cos q7`` terms agree, ``-5.5e-4`` and
``-6.0e-4``). A plausible cause for ``M77``: with this set's ``Ixx7``, ``Iyy7`` the
triangle inequality forces ``Izz7 >= |Ixx7 - Iyy7| = 2.5e-3``.

Armature: the Gaz et al. model is link-side and has no rotor inertia term, so
``armature`` is 0 unless given.

The Franka Hand (``hand=True``) moves the tool frame to the hand's TCP and merges
the hand's rigid body into the payload. Whether the hand was mounted during the
identification is not stated in the sources read here; link 7's COM lies below
the flange, which suggests it was not.

Change notes
------------
* First version: Franka's DH table and limits; Gaz et al. feasible parameters and
  sigmoid friction; optional Franka Hand TCP and inertia; named poses.

Named poses (rad)
-----------------
``Q_READY`` Franka's ready pose ``[0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4]``
(``q_goal`` of libfranka's examples, ``q_start`` of franka_ros's example
controllers); the flange is then at ``(0.30689, 0, 0.59028) m`` with its z axis
pointing down, the hand's TCP at ``(0.30689, 0, 0.48688) m``. ``QZ`` zero angles:
the DH reference (arm straight up), outside joint 4's range ``[-3.0718, -0.0698]``,
so not a reachable pose.
"""

from __future__ import annotations

import numpy as np

from jaxrobust.robots.model import Robot, inertia_matrix, make_robot, merge_bodies

G0 = 9.80665  # m/s^2

Q_READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
QZ = np.zeros(7)

# Craig's modified DH, joints 1-7 (the flange row is the tool transform).
_A = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088]
_D = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0]
_ALPHA = [0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2]
FLANGE_D = 0.107  # m, along link 7's z

_QMIN = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
_QMAX = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
_QD_MAX = [2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100]
_TAU_MAX = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]

_MASS = [4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 7.35522e-01]
_COM = [
    [3.875e-03, 2.081e-03, 0.0],
    [-3.141e-03, -2.872e-02, 3.495e-03],
    [2.7518e-02, 3.9252e-02, -6.6502e-02],
    [-5.317e-02, 1.04419e-01, 2.7454e-02],
    [-1.1953e-02, 4.1065e-02, -3.8437e-02],
    [6.0149e-02, -1.4117e-02, -1.0517e-02],
    [1.0517e-02, -4.252e-03, 6.1597e-02],
]
_IL = [  # Ixx, Ixy, Ixz, Iyy, Iyz, Izz about the COM (the source's order)
    [7.0337e-01, -1.3900e-04, 6.7720e-03, 7.0661e-01, 1.9169e-02, 9.1170e-03],
    [7.9620e-03, -3.9250e-03, 1.0254e-02, 2.8110e-02, 7.0400e-04, 2.5995e-02],
    [3.7242e-02, -4.7610e-03, -1.1396e-02, 3.6155e-02, -1.2805e-02, 1.0830e-02],
    [2.5853e-02, 7.7960e-03, -1.3320e-03, 1.9552e-02, 8.6410e-03, 2.8323e-02],
    [3.5549e-02, -2.1170e-03, -4.0370e-03, 2.9474e-02, 2.2900e-04, 8.6270e-03],
    [1.9640e-03, 1.0900e-04, -1.1580e-03, 4.3540e-03, 3.4100e-04, 5.4330e-03],
    [1.2516e-02, -4.2800e-04, -1.1960e-03, 1.0027e-02, -7.4100e-04, 4.8150e-03],
]
_PHI1 = [0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489]  # N m
_PHI2 = [5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336]  # s/rad
_PHI3 = [0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047, 0.0035526]  # rad/s

# Franka Hand: hand frame in the flange frame, TCP in the hand frame, hand body in the hand frame.
_C, _S = np.cos(-np.pi / 4), np.sin(-np.pi / 4)
HAND_R = np.array([[_C, -_S, 0.0], [_S, _C, 0.0], [0.0, 0.0, 1.0]])  # Rz(-pi/4)
HAND_TCP_D = 0.1034  # m
HAND_MASS = 0.73  # kg
HAND_COM = np.array([-0.01, 0.0, 0.03])  # m, hand frame
HAND_INERTIA = np.diag([0.001, 0.0025, 0.0017])  # kg m^2 about the COM, hand frame


# _IL rows are [Ixx, Ixy, Ixz, Iyy, Iyz, Izz] (Gaz et al.'s order).
_IL_ORDER = ("xx", "xy", "xz", "yy", "yz", "zz")


def panda(
    *,
    friction: bool = True,
    armature=None,
    hand: bool = False,
    payload_mass: float = 0.0,
    payload_com=(0.0, 0.0, 0.0),
    payload_inertia=None,
    dtype=np.float64,
) -> Robot:
    """The Franka Emika Panda (see the module docstring for sources, frames and units).

    ``friction``: include the Gaz et al. sigmoid joint friction (viscous and Coulomb
    stay 0). ``armature``: ``(7,)`` kg m^2 reflected rotor inertia, 0 by default (the
    identified model has none). ``hand``: put the tool frame at the Franka Hand's TCP
    (flange ``Rz(-pi/4) Tz(0.1034)``) and add the hand's mass; default the flange.
    ``payload_mass`` (kg), ``payload_com`` ``(3,)`` m and ``payload_inertia``
    ``(3, 3)`` kg m^2 about its COM: a load in the tool frame (flange, or TCP with
    ``hand=True``), merged with the hand if both are present.
    """
    payload_com = np.asarray(payload_com, np.float64).reshape(3)
    payload_inertia = (
        np.zeros((3, 3))
        if payload_inertia is None
        else np.asarray(payload_inertia, np.float64).reshape(3, 3)
    )
    if payload_mass < 0:
        raise ValueError(f"payload_mass must be >= 0, got {payload_mass}")
    tool_p = np.array([0.0, 0.0, FLANGE_D])
    tool_R = np.eye(3)
    if hand:
        tool_p = tool_p + HAND_R @ np.array([0.0, 0.0, HAND_TCP_D])
        tool_R = HAND_R
        # The hand frame and the TCP frame are parallel: only the origin moves.
        hand_com = HAND_COM - np.array([0.0, 0.0, HAND_TCP_D])
        payload_mass, payload_com, payload_inertia = merge_bodies(
            HAND_MASS, hand_com, HAND_INERTIA, payload_mass, payload_com, payload_inertia, xp=np
        )
    on = 1.0 if friction else 0.0
    return make_robot(
        a=_A,
        alpha=_ALPHA,
        d=_D,
        mass=_MASS,
        com=_COM,
        inertia=inertia_matrix(_IL, order=_IL_ORDER),
        armature=armature,
        sigmoid_phi1=on * np.asarray(_PHI1),
        sigmoid_phi2=_PHI2,
        sigmoid_phi3=_PHI3,
        q_min=_QMIN,
        q_max=_QMAX,
        qd_max=_QD_MAX,
        tau_max=_TAU_MAX,
        gravity=(0.0, 0.0, -G0),
        tool_p=tool_p,
        tool_R=tool_R,
        payload_mass=payload_mass,
        payload_com=payload_com,
        payload_inertia=payload_inertia,
        convention="modified",
        name="panda",
        dtype=dtype,
    )
