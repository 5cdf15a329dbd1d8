"""Self-motion criteria ``H_i(q)`` of the paper's Section VI and the auxiliary velocity ``g``.

Each criterion is a scalar function ``H(robot, q, params) -> ()`` to be
*maximised*; its gradient comes from ``jax.grad``. The auxiliary joint velocity
of (44) is ``g = k sum_i omega_i grad H_i``, acting only through the null-space
projector ``I - J^+ J`` of the controller. Adding a criterion is one function
plus one entry in :data:`CRITERIA`.

* ``manipulability``: (46), ``sqrt(det(J J^T))`` of the task Jacobian.
* ``joint_limits``: (47), the *product* ``prod_i 4 (q_max,i - q_i)(q_i - q_min,i) /
  (q_max,i - q_min,i)^2`` as printed (the text calls it a sum and (48) garbles it,
  PAPER_NOTES note 3). It is 1 at the centre of every range and 0 at any limit.
* ``obstacles``: a smooth barrier ``-sum_links,obstacles softplus((d_safe - d) / w) w``
  over the clearance ``d`` between each link (the segment between consecutive
  joint axis points / frame origins) and each sphere obstacle; zero far away.

Weights (43)-(45): ``omega (s,)`` with ``sum omega = P`` by construction of the
caller. With ``adaptive_joint_limits`` the joint-limit weight is raised near a
limit, as the paper suggests: ``omega_jl / max(H_jl, h_floor)`` before the
weights are renormalised to the same sum ``P``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrobust import _linalg as la
from jaxrobust import kinematics
from jaxrobust.robots.model import Robot


class Obstacles(NamedTuple):
    """Sphere obstacles: ``centers (k, 3)`` m, world frame; ``radii (k,)`` m."""

    centers: jax.Array
    radii: jax.Array


def manipulability(robot: Robot, q, task_rows: int = 6, obstacles=None):
    """Paper (46) of the first ``task_rows`` rows of the geometric Jacobian."""
    J = kinematics.jacobian(robot, q)[:task_rows]
    return kinematics.manipulability(J)


def joint_limits(robot: Robot, q, task_rows: int = 6, obstacles=None):
    """Paper (47), the product form (1 mid-range, 0 at a limit)."""
    span = robot.q_max - robot.q_min
    return jnp.prod(4.0 * (robot.q_max - q) * (q - robot.q_min) / span**2)


def _segment_distance(p, a, b):
    ab = b - a
    t = jnp.clip(la.dot(p - a, ab) / jnp.maximum(la.dot(ab, ab), 1e-12), 0.0, 1.0)
    return la.safe_norm(p - (a + t * ab))


def link_points(robot: Robot, q):
    """``(n + 2, 3)`` m: base, every frame origin, and the tool point: the link skeleton."""
    f = kinematics.frames(robot, q)
    return jnp.concatenate([robot.base_p[None], f.p, f.ee_p[None]], axis=0)


def obstacle_clearance(robot: Robot, q, obstacles: Obstacles):
    """Clearance ``(n + 1, k)`` m between every link segment and every sphere surface."""
    pts = link_points(robot, q)
    a, b = pts[:-1], pts[1:]
    d = jax.vmap(lambda c: jax.vmap(lambda a_, b_: _segment_distance(c, a_, b_))(a, b))(
        obstacles.centers
    )  # (k, n+1)
    return (d - obstacles.radii[:, None]).T


def obstacles(robot: Robot, q, task_rows: int = 6, obstacles: Obstacles | None = None,
              safe: float = 0.15, width: float = 0.02):
    """Smooth obstacle-avoidance criterion (<= 0, zero when every clearance > ``safe`` m)."""
    if obstacles is None or obstacles.centers.shape[0] == 0:
        return jnp.zeros((), q.dtype)
    d = obstacle_clearance(robot, q, obstacles)
    return -width * jnp.sum(jax.nn.softplus((safe - d) / width))


CRITERIA = {
    "manipulability": manipulability,
    "joint_limits": joint_limits,
    "obstacles": obstacles,
}


def joint_limit_margin(robot: Robot, q):
    """Smallest distance (rad) of any joint to its nearer limit (negative when beyond)."""
    return jnp.min(jnp.minimum(q - robot.q_min, robot.q_max - q))


def auxiliary_velocity(robot: Robot, q, names: tuple[str, ...], weights, k, *,
                       task_rows: int = 6, obstacles: Obstacles | None = None,
                       adaptive_joint_limits: bool = False, h_floor: float = 0.05):
    """``g = k sum_i omega_i grad H_i(q)`` ``(n,)`` (paper (44)); ``names`` static."""
    if not names:
        return jnp.zeros_like(q)
    grads, values = [], []
    for name in names:
        H = CRITERIA[name]
        val, grad = jax.value_and_grad(lambda q_, H=H: H(robot, q_, task_rows, obstacles))(q)
        values.append(val)
        grads.append(grad)
    w = weights
    if adaptive_joint_limits and "joint_limits" in names:
        i = names.index("joint_limits")
        # A select, not ``w.at[i].set``: no scatter in the law, which compiles as one
        # small call (jaxrobust._linalg.small_call).
        raised = jnp.where(jnp.arange(w.shape[0]) == i,
                           w[i] / jnp.maximum(values[i], h_floor), w)
        w = raised * (jnp.sum(w) / jnp.sum(raised))
    return k * sum(w[i] * grads[i] for i in range(len(names)))
