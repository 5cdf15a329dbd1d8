"""Small dense linear algebra written for ``vmap`` on the CPU.

XLA:CPU turns a batched ``dot_general`` of 3x3 or 7x7 operands into many tiny
matrix products, which is slow; the same product written as broadcast
multiply-and-sum fuses into one loop over the batch. Every helper here is
written that way (no ``jnp.dot``/``einsum``/``linalg``), for one sample, and
follows the dtype of its inputs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def mv(A, x):
    """Matrix-vector product ``A @ x`` for ``A (m, n)``, ``x (n,)``."""
    return jnp.sum(A * x[None, :], axis=-1)


def vm(x, A):
    """Row-vector product ``x @ A`` for ``x (m,)``, ``A (m, n)``."""
    return jnp.sum(x[:, None] * A, axis=0)


def mm(A, B):
    """Matrix product ``A @ B`` for ``A (m, k)``, ``B (k, n)``."""
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def mmT(A, B):
    """``A @ B.T`` for ``A (m, k)``, ``B (n, k)``."""
    return jnp.sum(A[:, None, :] * B[None, :, :], axis=-1)


def dot(x, y):
    return jnp.sum(x * y, axis=-1)


def cross(a, b):
    """Cross product along the last axis (length 3)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def skew(a):
    """``skew(a) @ b == cross(a, b)``; ``a (3,)`` -> ``(3, 3)``; the paper's ``a^x`` of (8)."""
    z = jnp.zeros_like(a[0])
    return jnp.stack(
        [
            jnp.stack([z, -a[2], a[1]]),
            jnp.stack([a[2], z, -a[0]]),
            jnp.stack([-a[1], a[0], z]),
        ]
    )


def safe_norm(x, axis=-1):
    """Euclidean norm whose gradient at ``x = 0`` is 0 instead of NaN."""
    sq = jnp.sum(x * x, axis=axis)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def cholesky(A):
    """Lower Cholesky factor of a small SPD matrix, unrolled over its static size.

    Returns a nested list ``L[i][j]`` (``j <= i``) of scalars: the solves below
    consume it directly, so no array is scattered into.
    """
    n = A.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = jnp.sqrt(s)
        L[j][j] = d
        inv_d = 1.0 / d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s * inv_d
    return L


def cho_solve_factored(L, b):
    """Solve ``L L^T x = b`` with ``L`` from :func:`cholesky`; ``b (n,)``."""
    n = len(L)
    y = [None] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y[i] = s / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s / L[i][i]
    return jnp.stack(x)


def solve_spd(A, b):
    """``A^{-1} b`` for a small symmetric positive-definite ``A (n, n)`` (unrolled Cholesky)."""
    return cho_solve_factored(cholesky(A), b)


def solve(A, b):
    """``A^{-1} b`` for a small general ``A (n, n)``; ``b (n,)`` or ``(n, k)``.

    Gaussian elimination with partial pivoting, unrolled over the static size.
    The pivot choice is a ``where`` on row swaps, so it stays branch-free under
    ``vmap``.
    """
    n = A.shape[-1]
    vec = b.ndim == 1
    B = b[:, None] if vec else b
    Ab = jnp.concatenate([A, B], axis=1)
    for k in range(n):
        # Partial pivoting: bring the largest |entry| of column k (rows >= k) to row k.
        col = jnp.abs(Ab[k:, k])
        p = jnp.argmax(col) + k
        rows = jnp.arange(n)
        perm = jnp.where(rows == k, p, jnp.where(rows == p, k, rows))
        Ab = Ab[perm]
        piv = Ab[k, k]
        factors = Ab[k + 1 :, k] / piv
        Ab = Ab.at[k + 1 :].add(-factors[:, None] * Ab[k][None, :])
    X = [None] * n
    for i in reversed(range(n)):
        s = Ab[i, n:]
        for j in range(i + 1, n):
            s = s - Ab[i, j] * X[j]
        X[i] = s / Ab[i, i]
    X = jnp.stack(X)
    return X[:, 0] if vec else X


def materialize(tree):
    """The identity, but XLA:CPU computes each leaf once and keeps it in memory.

    XLA:CPU fuses elementwise code into single-output loops and copies a cheap
    producer (sin and cos count as cheap) into *every* consumer loop. In the
    unrolled scalar code of the hot path that recomputes whole recursions (the
    forward kinematics, Newton-Euler, the mass matrix) once per consumer: 6x the
    arithmetic of the forward dynamics, measured, and as much more machine code
    to compile. ``lax.optimization_barrier`` does not stop it on CPU; XLA never
    copies an "expensive" op, a division, so each leaf is divided by one. The
    divisor cannot be folded away and the identity is exact for every input:
    ``x == x`` is false only for NaN, and NaN / 2 is NaN. About 0.5 ns per
    element (batch 4096), far less than the recomputation it saves.
    """
    return jax.tree_util.tree_map(lambda x: x / jnp.where(x == x, 1.0, 2.0).astype(x.dtype),
                                  tree)


def eigvalsh_jacobi(A, sweeps: int = 8):
    """Eigenvalues (unsorted) of a small symmetric ``(n, n)`` matrix by cyclic Jacobi
    rotations, without LAPACK.

    XLA:CPU's batched LAPACK ``eigvalsh`` (``lapack_dsyevd_ffi``, which splits the batch
    over a thread pool) deadlocked at random when two host devices ran it at the same
    time (gdb: both device threads waiting on its ``BlockingCounter``); this is plain
    arithmetic. Each sweep zeroes every off-diagonal entry once (the rotation of
    Numerical Recipes 11.1); convergence is quadratic, so 8 sweeps leave the
    off-diagonal at round-off for the 3x3 to 7x7 matrices used here.
    """
    n = A.shape[-1]
    tiny = jnp.finfo(A.dtype).tiny

    def sweep(_, A):
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq, app, aqq = A[p, q], A[p, p], A[q, q]
                nz = jnp.abs(apq) > tiny
                theta = (aqq - app) / (2.0 * jnp.where(nz, apq, 1.0))
                t = jnp.where(theta >= 0, 1.0, -1.0) / (jnp.abs(theta)
                                                       + jnp.sqrt(theta * theta + 1.0))
                t = jnp.where(nz, t, 0.0)
                c = 1.0 / jnp.sqrt(t * t + 1.0)
                s = t * c
                rp, rq = A[p, :], A[q, :]
                A = A.at[p, :].set(c * rp - s * rq).at[q, :].set(s * rp + c * rq)
                cp, cq = A[:, p], A[:, q]
                A = A.at[:, p].set(c * cp - s * cq).at[:, q].set(s * cp + c * cq)
        return A

    return jnp.diagonal(jax.lax.fori_loop(0, sweeps, sweep, A))
