"""Unit quaternions, scalar first: ``phi = [eta, eps] = [w, x, y, z]`` everywhere.

Convention: Hamilton product, *active* rotations, angular velocity in the world
(base) frame. The rotation matrix of ``phi`` is the standard one

    R(phi) = (eta^2 - eps^T eps) I + 2 eps eps^T + 2 eta eps^x,

the transpose of the paper's (7) (see ``PAPER_NOTES.md`` note 1);
:func:`to_matrix_paper` implements (7) as printed, for reading the paper's
initial quaternion. With world-frame ``omega``, ``d phi/dt = B(phi) omega / 2``
with the paper's ``B`` of (10).
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxrobust import _linalg as la


def multiply(a, b):
    """Hamilton product ``a (x) b`` of ``[w, x, y, z]`` quaternions ``(4,)``."""
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    w = aw * bw - la.dot(av, bv)
    v = aw * bv + bw * av + la.cross(av, bv)
    return jnp.concatenate([w[None], v])


def conjugate(phi):
    """``[w, -x, -y, -z]``: the inverse of a unit quaternion ``[w, x, y, z]``."""
    return phi * jnp.array([1.0, -1.0, -1.0, -1.0], phi.dtype)


def normalize(phi):
    """``phi / ||phi||`` for ``[w, x, y, z]``."""
    return phi / la.safe_norm(phi)


def to_matrix(phi):
    """Rotation matrix ``(3, 3)`` of the unit quaternion ``phi = [w, x, y, z]`` (active)."""
    return jnp.stack([jnp.stack(row) for row in to_matrix_entries(phi)])


def to_matrix_entries(phi):
    """:func:`to_matrix` as a nested list ``R[i][j]`` of scalars."""
    w, x, y, z = phi[0], phi[1], phi[2], phi[3]
    d = w * w - (x * x + y * y + z * z)
    return [[d + 2.0 * x * x, 2.0 * x * y - 2.0 * w * z, 2.0 * x * z + 2.0 * w * y],
            [2.0 * y * x + 2.0 * w * z, d + 2.0 * y * y, 2.0 * y * z - 2.0 * w * x],
            [2.0 * z * x - 2.0 * w * y, 2.0 * z * y + 2.0 * w * x, d + 2.0 * z * z]]


def to_matrix_paper(phi):
    """The paper's formula (7) for ``phi = [eta, eps]``: the transpose of :func:`to_matrix`."""
    return to_matrix(phi).T


def from_matrix(R, reference=None):
    """Unit quaternion ``[w, x, y, z]`` of a rotation matrix ``R (3, 3)``.

    Shepperd's method: of the four algebraically equivalent formulas, the one
    with the largest square root is used, so no branch divides by a small
    number (180-degree rotations included). The sign is chosen so that
    ``dot(result, reference) >= 0`` (default reference ``[1, 0, 0, 0]``, i.e.
    ``w >= 0``), which keeps a trajectory's quaternion continuous when the
    previous value is passed as the reference.
    """
    ref = None if reference is None else [reference[i] for i in range(4)]
    return jnp.stack(from_matrix_entries([[R[i, j] for j in range(3)] for i in range(3)], ref))


def from_matrix_entries(R, reference=None):
    """:func:`from_matrix` of a nested list ``R[i][j]`` of scalars; ``reference`` a
    sequence of 4 scalars (or None); returns 4 scalars."""
    tr = R[0][0] + R[1][1] + R[2][2]
    # Four candidates, each scaled by 4*(its dominant component).
    cands = [
        (1.0 + tr, R[2][1] - R[1][2], R[0][2] - R[2][0], R[1][0] - R[0][1]),
        (R[2][1] - R[1][2], 1.0 + R[0][0] - R[1][1] - R[2][2], R[0][1] + R[1][0],
         R[0][2] + R[2][0]),
        (R[0][2] - R[2][0], R[0][1] + R[1][0], 1.0 - R[0][0] + R[1][1] - R[2][2],
         R[1][2] + R[2][1]),
        (R[1][0] - R[0][1], R[0][2] + R[2][0], R[1][2] + R[2][1],
         1.0 - R[0][0] - R[1][1] + R[2][2]),
    ]
    dom = [cands[k][k] for k in range(4)]
    # The first largest dominant component (argmax's choice), as selects.
    best, c = dom[0], cands[0]
    for k in range(1, 4):
        take = dom[k] > best
        best = jnp.where(take, dom[k], best)
        c = tuple(jnp.where(take, a, b) for a, b in zip(cands[k], c, strict=True))
    scale = 2.0 * jnp.sqrt(jnp.maximum(best, 1e-300))
    q = tuple(x / scale for x in c)
    s = q[0] if reference is None else la.dotn(q, reference)
    flip = s < 0
    return tuple(jnp.where(flip, -x, x) for x in q)


def B(phi):
    """The paper's ``B(eta, eps) = [-eps^T; eta I - eps^x]`` ``(4, 3)`` of (10); ``B^T B = I``."""
    eta, eps = phi[0], phi[1:]
    return jnp.concatenate([-eps[None, :], eta * jnp.eye(3, dtype=phi.dtype) - la.skew(eps)])


def derivative(phi, omega):
    """``d phi / dt = B(phi) omega / 2`` (paper (10), (15)); ``omega (3,)`` rad/s, world frame."""
    return jnp.stack(derivative_entries([phi[i] for i in range(4)], la.vec3(omega)))


def derivative_entries(phi, omega):
    """:func:`derivative` of 4 + 3 scalars -> 4 scalars: ``[-eps . w, eta w - eps x w] / 2``."""
    eta, eps = phi[0], tuple(phi[1:])
    v = la.sub3(la.scale3(eta, omega), la.cross3(eps, omega))
    return (-0.5 * la.dot3(eps, omega), 0.5 * v[0], 0.5 * v[1], 0.5 * v[2])


def error(R, R_d, reference=None):
    """Error quaternion ``e_phi = [e_eta, e_eps]`` of ``R~ = R R_d^T`` (paper (13)-(14));
    sign as in :func:`from_matrix`."""
    return from_matrix(la.mmT(R, R_d), reference)


def from_axis_angle(axis, angle):
    """``[cos(angle/2), axis sin(angle/2)]`` for a unit ``axis (3,)``."""
    half = 0.5 * angle
    return jnp.concatenate([jnp.cos(half)[None], axis * jnp.sin(half)])


def angle(phi):
    """Rotation angle in ``[0, pi]`` rad of ``[w, x, y, z]`` (either sign)."""
    return 2.0 * jnp.arctan2(la.safe_norm(phi[1:]), jnp.abs(phi[0]))
