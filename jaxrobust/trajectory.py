"""Desired end-effector trajectories ``p_d(t)``, ``omega_d(t)`` and the start orientation.

A trajectory gives the desired position ``p_d(t) (3,)`` m and angular velocity
``omega_d(t) (3,)`` rad/s (world frame) as smooth functions of time, and the
initial desired orientation ``phi_d0 = [w, x, y, z]``. The desired orientation
``phi_d(t)`` is integrated from (15), ``d phi_d/dt = B(phi_d) omega_d / 2``, by the
same RK4 as the plant (it is part of the closed-loop state; see
:mod:`jaxrobust.rollout`); for the paper's fixed axis this is exact up to
RK4's O(dt^4) error, which the tests bound. Derivatives ``dp_d/dt`` and
``d omega_d/dt`` are taken by ``jax.jvp`` in time, never by hand.

Shipped:

* :class:`RampedSinusoid`, which contains the paper's (49)-(50):
  ``p_d = c + A sin(w t) (1 - exp(-k t^3))``,
  ``omega_d = (a_cos cos(w t) + a_sin sin(w t)) (1 - exp(-k t^3))``.
  :func:`paper` returns it with the paper's numbers (:data:`jaxrobust.config.PAPER`):
  ``c = (0.17, -0.62, 0.014)``,
  ``A = (0.1, 0.1, 0)``, ``w = 0.5``, ``k = 0.1``, ``a_cos = 0.02 (1, 1, 1)``,
  ``a_sin = 0.01 (1, 1, 1)`` (``t deg`` read as ``t^3``, PAPER_NOTES note 5), and
  ``phi_d(0) = [-0.5, 0.5, 0.5, 0.5]`` read through the paper's (7) (note 8),
  i.e. ``R_d(0) = to_matrix_paper(phi) = to_matrix(conjugate(phi))``.
* :class:`FunctionTrajectory` for any user trajectory given as Python callables
  (position and angular velocity, or position and orientation quaternion).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from jaxrobust import quaternion as quat
from jaxrobust.config import PAPER


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RampedSinusoid:
    """``p_d(t) = center + amplitude sin(freq t) ramp(t)``,
    ``omega_d(t) = (w_cos cos(freq t) + w_sin sin(freq t)) ramp(t)``,
    ``ramp(t) = 1 - exp(-ramp_rate t^3)``. Lengths m, angles rad, time s."""

    center: jax.Array  # (3,) m
    amplitude: jax.Array  # (3,) m
    freq: jax.Array  # () rad/s
    ramp_rate: jax.Array  # () 1/s^3
    w_cos: jax.Array  # (3,) rad/s
    w_sin: jax.Array  # (3,) rad/s
    phi_d0: jax.Array  # (4,) [w, x, y, z]

    def _ramp(self, t):
        return 1.0 - jnp.exp(-self.ramp_rate * t**3)

    def position(self, t):
        return self.center + self.amplitude * jnp.sin(self.freq * t) * self._ramp(t)

    def angular_velocity(self, t):
        wt = self.freq * t
        return (self.w_cos * jnp.cos(wt) + self.w_sin * jnp.sin(wt)) * self._ramp(t)


@dataclass(frozen=True)
class FunctionTrajectory:
    """A user trajectory from callables of ``t`` (JAX-traceable).

    Give ``position(t) -> (3,)`` and either ``angular_velocity(t) -> (3,)`` with
    ``phi_d0``, or ``orientation(t) -> (4,)`` (``[w, x, y, z]``), from which
    ``omega_d = 2 B(phi_d)^T dphi_d/dt`` is derived by ``jvp``. The callables
    are static (hashed by identity), so a new function recompiles.
    """

    position_fn: Callable = field(metadata=dict(static=True))
    angular_velocity_fn: Callable | None = field(default=None, metadata=dict(static=True))
    orientation_fn: Callable | None = field(default=None, metadata=dict(static=True))
    phi_d0: jax.Array | None = None

    def __post_init__(self):
        if (self.angular_velocity_fn is None) == (self.orientation_fn is None):
            raise ValueError("give exactly one of angular_velocity_fn and orientation_fn")
        if self.orientation_fn is None and self.phi_d0 is None:
            raise ValueError("phi_d0 is required with angular_velocity_fn")
        if self.orientation_fn is not None and self.phi_d0 is None:
            object.__setattr__(self, "phi_d0", quat.normalize(self.orientation_fn(0.0)))

    def position(self, t):
        return self.position_fn(t)

    def angular_velocity(self, t):
        if self.angular_velocity_fn is not None:
            return self.angular_velocity_fn(t)
        phi, dphi = jax.jvp(self.orientation_fn, (t,), (jnp.ones_like(t),))
        phi_n = quat.normalize(phi)
        return 2.0 * jnp.sum(quat.B(phi_n) * dphi[:, None], axis=0)


jax.tree_util.register_dataclass(
    FunctionTrajectory, data_fields=["phi_d0"],
    meta_fields=["position_fn", "angular_velocity_fn", "orientation_fn"],
)


def velocity(traj, t):
    """``(p_d, dp_d/dt)`` at ``t``, by ``jvp`` in time."""
    t = jnp.asarray(t)
    return jax.jvp(traj.position, (t,), (jnp.ones_like(t),))


def angular_acceleration(traj, t):
    """``(omega_d, d omega_d/dt)`` at ``t``, by ``jvp`` in time."""
    t = jnp.asarray(t)
    return jax.jvp(traj.angular_velocity, (t,), (jnp.ones_like(t),))


PAPER_PHI_D0 = np.asarray(PAPER["trajectory"]["phi_d0"])


def standard_quaternion(phi, convention: str = "standard") -> np.ndarray:
    """``phi (4,)`` ``[w, x, y, z]`` normalised, read in the standard convention:
    ``convention="paper"`` reads it through the paper's (7), ``R_paper(phi) =
    R(conj(phi))`` (PAPER_NOTES note 8), so its vector part changes sign."""
    phi = np.asarray(phi, np.float64)
    phi = phi / np.linalg.norm(phi)
    if convention == "paper":
        phi = phi * np.array([1.0, -1.0, -1.0, -1.0])
    return phi


def from_table(tc: dict, dtype=np.float64) -> RampedSinusoid:
    """The ``[trajectory]`` table of a scenario (:data:`jaxrobust.config.SCHEMA`; ``center``
    and ``phi_d0`` given) as a :class:`RampedSinusoid`."""
    a = lambda x: jnp.asarray(x, dtype)
    return RampedSinusoid(
        center=a(tc["center"]), amplitude=a(tc["amplitude"]), freq=a(tc["freq"]),
        ramp_rate=a(tc["ramp_rate"]), w_cos=a(tc["w_cos"]), w_sin=a(tc["w_sin"]),
        phi_d0=a(standard_quaternion(tc["phi_d0"], tc["phi_d0_convention"])))


def paper(dtype=np.float64) -> RampedSinusoid:
    """The paper's Section VII trajectory (49)-(50) with ``phi_d(0)`` read through (7):
    the defaults of :data:`jaxrobust.config.PAPER`."""
    return from_table(PAPER["trajectory"], dtype)
