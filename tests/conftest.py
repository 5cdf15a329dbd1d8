"""Test-wide settings: float64 and strict rank promotion, set once here (the
library itself never touches ``jax.config``)."""

import os

# XLA:CPU's older loop emitters compile the closed loop about 1.5-2x faster here (see
# benchmarks/RESULTS.md); the tests check numerics, not speed. Set before the CPU backend
# starts, and inherited by the tests' subprocesses.
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_use_fusion_emitters=false").strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Named tolerances (relative, absolute) used by assert_close.
TOL = {
    "exact": (1e-12, 1e-12),
    "oracle": (1e-9, 1e-10),
    "identity": (1e-9, 1e-9),
    "fd": (1e-5, 1e-7),
    "float32": (2e-4, 2e-4),
}


def assert_close(actual, desired, tol="identity", err_msg=""):
    """Tree-aware ``assert_allclose`` with a named tolerance from ``TOL``."""
    rtol, atol = TOL[tol] if isinstance(tol, str) else tol
    a_leaves, a_def = jax.tree_util.tree_flatten(actual)
    d_leaves, d_def = jax.tree_util.tree_flatten(desired)
    assert a_def == d_def, f"tree structures differ: {a_def} vs {d_def}"
    for a, d in zip(a_leaves, d_leaves, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(d), rtol=rtol, atol=atol,
                                   err_msg=err_msg)


# Test programs that run a handful of times compile for speed of compilation: XLA:CPU's
# fusion emitters and LLVM's expensive passes take most of the compile time of the
# unrolled chain (minutes for the derivative programs).
FAST_COMPILE = dict(
    xla_cpu_use_fusion_emitters=False,
    xla_backend_optimization_level=0,
    xla_llvm_disable_expensive_passes=True,
)


def fast_compiler_options():
    """:data:`FAST_COMPILE` on the CPU (other backends do not take these options)."""
    return FAST_COMPILE if jax.default_backend() == "cpu" else None


def fast_jit(fun):
    """``jax.jit`` with :func:`fast_compiler_options`."""
    return jax.jit(fun, compiler_options=fast_compiler_options())


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)

# Compiled XLA programs are cached on disk for the session: the Monte Carlo and
# CLI tests compile the same closed loop in several places (and subprocesses).
_CACHE_DIR = __import__("tempfile").mkdtemp(prefix="jaxrobust-xla-cache-")
jax.config.update("jax_compilation_cache_dir", _CACHE_DIR)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
__import__("os").environ.setdefault("JAXROBUST_TEST_XLA_CACHE", _CACHE_DIR)
