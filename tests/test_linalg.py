"""Small dense linear algebra of ``jaxrobust._linalg`` against NumPy's LAPACK."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrobust import _linalg as la


@pytest.mark.parametrize("n", [3, 6, 7])
def test_jacobi_eigenvalues_match_lapack(n, rng):
    # The rollout's sigma_min uses la.eigvalsh_jacobi (LAPACK's batched eigvalsh
    # deadlocked on two host devices): random SPD, nearly singular, already diagonal and
    # repeated-eigenvalue matrices against NumPy's LAPACK.
    cases = []
    for _ in range(20):
        X = rng.normal(size=(n, n + 1))
        cases.append(X @ X.T)
    U = np.linalg.qr(rng.normal(size=(n, n)))[0]
    cases.append(U @ np.diag(np.r_[1e-9, np.ones(n - 1)]) @ U.T)  # near-singular
    cases.append(U @ np.diag(np.r_[2.0, 2.0, np.arange(1, n - 1)]) @ U.T)  # repeated
    cases.append(np.diag(rng.uniform(0.5, 2.0, n)))  # nothing to rotate
    A = np.stack(cases)
    got = np.sort(np.asarray(jax.jit(jax.vmap(la.eigvalsh_jacobi))(jnp.asarray(A))), axis=1)
    want = np.linalg.eigvalsh(A)
    scale = np.max(np.abs(want), axis=1, keepdims=True)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * float(np.max(scale)))
    assert abs(got[20, 0] - 1e-9) < 1e-13  # the small one, to absolute round-off
