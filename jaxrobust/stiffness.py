"""How stiff the robust term (28) makes the closed loop, against RK4's stability limit.

Near ``r_q = 0`` the robust term acts as a gain ``rho0^2 / eps``; with the feedback
``K_q`` and over the smallest eigenvalue of ``M`` that is the loop's fastest rate
``lambda = (rho0^2 / eps + max K_q) / lambda_min(M)`` (1/s). Classical RK4 is stable
for ``dt * lambda < 2.785``: past it the discretised loop chatters and the simulated
bound is set by ``dt``, not by ``eps``. ``simulate`` reports it; the tuner penalises
it (:func:`robust_rate` is traceable). A sampled servo that holds the torque over its
period ``T`` needs ``T * lambda < 2`` (:data:`ZOH_STABILITY_LIMIT`); the tuner can take a
control rate ``1 / T`` as that constraint (``Objective.control_rate``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxrobust import dynamics
from jaxrobust.xla_setup import FAST_COMPILE

RK4_STABILITY_LIMIT = 2.785  # classical RK4 on the negative real axis: dt * lambda < 2.785
# A gain held over one control period T (zero-order hold): r_(k+1) = (1 - T lambda) r_k,
# stable for T * lambda < 2.
ZOH_STABILITY_LIMIT = 2.0


def min_inertia(scn) -> float:
    """Smallest eigenvalue of the nominal ``M`` at the start of scenario ``scn`` (kg m^2)."""
    return float(np.linalg.eigvalsh(np.asarray(_mass_matrix(scn.model, scn.init.q)))[0])


# One compiled program per robot structure (op by op, the scalar-level mass matrix was
# ~1 s of dispatch per call, four calls per ``tune`` run).
_mass_matrix = jax.jit(dynamics.mass_matrix, compiler_options=FAST_COMPILE)


def robust_rate(gains, lam_min):
    """The loop's fastest rate near ``r_q = 0``, ``(rho0^2 / eps + max K_q) / lam_min``
    (1/s); traceable, so the tuner can penalise it."""
    return (gains.rho[0] ** 2 / gains.eps + jnp.max(gains.K_q)) / lam_min


def stiffness(scn) -> dict:
    """RK4 stability margin of scenario ``scn``'s robust term (module docstring):
    ``robust_rate_per_s``, ``dt_times_rate`` and ``rk4_stable``."""
    rate = float(robust_rate(scn.gains, min_inertia(scn)))
    return {"robust_rate_per_s": rate, "dt_times_rate": rate * scn.rollout.dt,
            "rk4_stable": rate * scn.rollout.dt < RK4_STABILITY_LIMIT}
