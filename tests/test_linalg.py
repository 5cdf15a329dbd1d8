"""Small dense linear algebra of ``jaxrobust._linalg`` against NumPy's LAPACK."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrobust import _linalg as la


@pytest.mark.parametrize("n", [3, 6, 7])
def test_smallest_eigenvalue_matches_lapack(n, rng):
    # The rollout's sigma_min is la.smallest_eigenvalue_sym (Householder tridiagonalisation,
    # then bisection; LAPACK's batched eigvalsh deadlocked on two host devices): random
    # SPD, graded, nearly singular, already diagonal and repeated-eigenvalue matrices, and
    # the zero matrix, against NumPy's LAPACK, to backward-stable accuracy.
    cases = []
    for _ in range(40):
        X = rng.normal(size=(n, n + 1))
        cases.append(X @ X.T)
        D = np.diag(10.0 ** rng.uniform(-3, 0, n))
        cases.append(D @ X @ X.T @ D)  # graded
    U = np.linalg.qr(rng.normal(size=(n, n)))[0]
    cases.append(U @ np.diag(np.r_[1e-9, np.ones(n - 1)]) @ U.T)  # near-singular
    cases.append(U @ np.diag(np.r_[2.0, 2.0, np.arange(1, n - 1)]) @ U.T)  # repeated
    cases.append(U @ np.diag(np.r_[0.5, 0.5, 0.5, np.arange(1, n - 2)]) @ U.T)
    cases.append(np.diag(rng.uniform(0.5, 2.0, n)))  # nothing to reflect
    cases.append(np.zeros((n, n)))
    A = np.stack(cases)
    lower = lambda A: [[A[i, j] for j in range(i + 1)] for i in range(n)]
    got = np.asarray(jax.jit(jax.vmap(lambda A: la.smallest_eigenvalue_sym(lower(A))))(
        jnp.asarray(A)))
    want = np.linalg.eigvalsh(A)
    scale = np.max(np.abs(want), axis=1)
    assert np.all(np.abs(got - want[:, 0]) <= 4e-16 * n * np.maximum(scale, 1e-300)), \
        float(np.max(np.abs(got - want[:, 0]) / np.maximum(scale, 1e-300)))
    assert abs(got[80] - 1e-9) < 1e-15  # the small one, to absolute round-off
    # Both extremes from one tridiagonal form (Theorem 1's m1, m2): the largest is
    # s - lambda_min(s I - T), s <= 3 lambda_max Gershgorin's bound, so 3x the tolerance.
    lo, hi = np.asarray(jax.jit(jax.vmap(lambda A: la.extreme_eigenvalues_sym(lower(A))))(
        jnp.asarray(A)))
    tol = 4e-16 * n * np.maximum(scale, 1e-300)
    assert np.all(np.abs(lo - want[:, 0]) <= tol)
    assert np.all(np.abs(hi - want[:, -1]) <= 3 * tol), \
        float(np.max(np.abs(hi - want[:, -1]) / np.maximum(scale, 1e-300)))
    # The tridiagonal form holds every eigenvalue.
    d, e = jax.jit(jax.vmap(lambda A: la.tridiagonal_sym(lower(A))))(jnp.asarray(A))
    T = np.zeros_like(A)
    for i in range(n):
        T[:, i, i] = d[i]
        if i < n - 1:
            T[:, i + 1, i] = T[:, i, i + 1] = e[i]
    np.testing.assert_allclose(np.linalg.eigvalsh(T), want, rtol=0,
                               atol=4e-15 * float(np.max(scale)))
    # Derivative: v^T dA v of the unit eigenvector (forward and reverse mode).
    for A0 in A[[0, 1, 80]]:
        dA = rng.normal(size=(n, n))
        dA = dA + dA.T
        f = lambda A: la.smallest_eigenvalue_sym(lower(A))
        _, dlam = jax.jvp(f, (jnp.asarray(A0),), (jnp.asarray(dA),))
        w, V = np.linalg.eigh(A0)
        v = V[:, 0]
        np.testing.assert_allclose(float(dlam), v @ dA @ v, rtol=1e-9, atol=1e-12)
        g = np.asarray(jax.grad(f)(jnp.asarray(A0)))  # reads the lower triangle only
        np.testing.assert_allclose(np.sum(g * np.tril(dA)), v @ dA @ v, rtol=1e-9,
                                   atol=1e-12)


def test_sincos_matches_libm_to_two_ulp_and_differentiates(rng):
    # la.sincos (the hot path's vectorisable sine and cosine, fdlibm's kernels after a
    # Cody-Waite reduction) against NumPy's libm: joint angles, phases f t + p of the
    # disturbance up to 1e5 rad, the quadrant edges k pi/4, and non-finite inputs.
    x = np.concatenate([rng.uniform(-7, 7, 20000), rng.uniform(-1e5, 1e5, 20000),
                        np.arange(-64, 65) * np.pi / 4, [0.0, -0.0, 1e-300, -5e-324]])
    c, s = (np.asarray(v) for v in jax.jit(jax.vmap(la.sincos))(jnp.asarray(x)))
    for got, want in ((c, np.cos(x)), (s, np.sin(x))):
        ulps = np.abs(got - want) / np.spacing(np.maximum(np.abs(want), 2.0**-1022))
        # The result's own ulp, or that of the reduced argument near a zero of the function.
        scale = np.maximum(np.abs(want), np.spacing(np.abs(x)))
        assert np.all((ulps <= 2) | (np.abs(got - want) <= 2 * np.spacing(scale))), \
            float(np.max(ulps))
    bad = np.asarray(jax.jit(la.sincos)(jnp.asarray([np.inf, -np.inf, np.nan])))
    assert np.all(np.isnan(bad))
    # The huge angles of a diverging state: not libm's values, but a unit pair.
    huge = jnp.asarray([1e7, -3e12, 1e20, 1.7e308])
    c, s = (np.asarray(v) for v in jax.jit(jax.vmap(la.sincos))(huge))
    np.testing.assert_allclose(c * c + s * s, 1.0, rtol=1e-15)
    # Derivatives: the custom tangent, first and second order, against cos / -sin.
    x0 = jnp.asarray(0.7)
    dc, ds = jax.jvp(la.sincos, (x0,), (jnp.asarray(1.0),))[1]
    np.testing.assert_allclose([float(dc), float(ds)], [-np.sin(0.7), np.cos(0.7)], rtol=1e-15)
    d2 = jax.grad(jax.grad(lambda v: la.sincos(v)[1]))(x0)
    np.testing.assert_allclose(float(d2), -np.sin(0.7), rtol=1e-15)
    g = jax.grad(lambda v: jnp.sum(jnp.stack(la.sincos(v)) * jnp.asarray([2.0, 3.0])))(x0)
    np.testing.assert_allclose(float(g), -2 * np.sin(0.7) + 3 * np.cos(0.7), rtol=1e-15)


def test_materialize_is_the_identity_and_stays_a_division():
    """``materialize`` returns its input bit for bit (zeros' signs, infinities, NaN, the
    normal extremes), with its own divisor and inside ``runtime_unit``, whose division the
    compiled program keeps (the barrier XLA:CPU does not copy into consumers);
    gradients flow through the value, not through the unit."""
    x = jnp.asarray([1.5, -0.0, 0.0, np.inf, -np.inf, np.nan, 2.3e-308, -3e300])

    def inside(t, v, f=lambda v: v):
        with la.runtime_unit(la.unit_of(t)):
            return la.materialize(f(v))

    bits = lambda a: np.asarray(a).view(np.int64)
    np.testing.assert_array_equal(bits(jax.jit(la.materialize)(x)), bits(x))
    np.testing.assert_array_equal(
        bits(jax.jit(jax.vmap(inside, in_axes=(None, 0)))(0.25, x)), bits(x))
    # Not folded away: the runtime one is not a constant to XLA.
    hlo = jax.jit(jax.vmap(inside, in_axes=(None, 0))).lower(0.25, x).compile().as_text()
    assert " divide(" in hlo, hlo
    g_t, g_v = jax.grad(lambda t, v: inside(t, v, lambda v: v * v), argnums=(0, 1))(0.25, 1.5)
    assert float(g_t) == 0.0 and float(g_v) == 3.0


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_materialize_in_a_small_call_keeps_the_barrier_and_emits_no_division(dtype, tmp_path):
    """Inside a small call, ``materialize`` divides by the region's unit rebuilt from its
    bits: the compiled program still holds the divisions (the fused producers are not
    copied into their consumers: one sine, one cosine), the region's optimised LLVM IR
    holds none, and the values are the region's bit for bit (zeros' signs, infinities,
    NaN), its gradient the region's to round-off (XLA fuses the two differently). Fails
    if XLA starts folding the rebuilt one (the divisions go, the producers are copied),
    or LLVM stops (an ``fdiv`` stays)."""
    x = jnp.asarray([1.5, -0.0, 0.0, np.inf, -np.inf, np.nan, 1e-30, -3e30] * 4, dtype)

    def region_of(v):
        m = la.materialize(jnp.sin(v) * v + v * v)
        w = la.materialize(jnp.cos(v) * m)
        return m * w + m, w * m - v

    def f(t, v):
        with la.runtime_unit(la.unit_of(t)):
            return la.small_call(lambda: region_of(v), name="kept")

    mapped = jax.jit(jax.vmap(f, in_axes=(None, 0)))
    c = mapped.lower(jnp.asarray(0.25, dtype), x).compile(
        compiler_options={"xla_dump_to": str(tmp_path)})
    hlo = c.as_text()
    assert hlo.count(" divide(") >= 2 and hlo.count(" sine(") == 1, hlo
    assert hlo.count(" cosine(") == 1, hlo
    ir = [p for p in tmp_path.iterdir() if "kept" in p.name and p.name.endswith("ir-with-opt.ll")]
    assert ir, sorted(p.name for p in tmp_path.iterdir())
    assert not any(re.search(r"\bfdiv\b", p.read_text()) for p in ir)
    bits = lambda a: np.asarray(a).view(np.int64 if dtype == jnp.float64 else np.int32)
    want = jax.jit(jax.vmap(region_of))(x)
    for got, ref in zip(mapped(jnp.asarray(0.25, dtype), x), want, strict=True):
        np.testing.assert_array_equal(bits(got), bits(ref))
    d = lambda g: jax.grad(lambda v: jnp.sum(g(v)[0] + g(v)[1]))(jnp.asarray([0.3, 1.1], dtype))
    t = jnp.asarray(0.25, dtype)
    np.testing.assert_allclose(d(lambda v: jax.vmap(f, in_axes=(None, 0))(t, v)),
                               d(jax.vmap(region_of)), rtol=8 * float(jnp.finfo(dtype).eps))


def test_cotangent_barrier_is_the_identity_and_keeps_its_cotangent_a_division(tmp_path):
    """``cotangent_barrier`` is the identity bit for bit in the forward pass, in forward
    mode and in reverse mode (zeros' signs, infinities, NaN as values, tangents and
    cotangents), lowers to nothing (the program is the one without it), and in reverse
    mode leaves a division in the compiled program, one that a small call's LLVM code
    folds away. Through the unrolled Cholesky solve, which holds it, the reverse-mode
    derivative is LAPACK's solve's."""
    x = jnp.asarray([1.5, -0.0, 0.0, np.inf, -np.inf, np.nan, 2.3e-308, -3e300])
    bits = lambda a: np.asarray(a).view(np.int64)
    bar = jax.vmap(la.cotangent_barrier)
    np.testing.assert_array_equal(bits(jax.jit(bar)(x)), bits(x))
    _, t = jax.jvp(bar, (jnp.ones_like(x),), (x,))
    np.testing.assert_array_equal(bits(t), bits(x))
    _, back = jax.vjp(jax.jit(bar), jnp.ones_like(x))
    np.testing.assert_array_equal(bits(back(x)[0]), bits(x))
    f = lambda v: jnp.sin(v) * v
    plain = jax.jit(jax.vmap(f)).lower(x).as_text()
    assert jax.jit(jax.vmap(lambda v: f(la.cotangent_barrier(v)))).lower(x).as_text() == plain
    assert jax.jit(jax.vmap(lambda v: jax.jvp(lambda u: f(la.cotangent_barrier(u)), (v,),
                                              (v,)))).lower(x).as_text() == jax.jit(
        jax.vmap(lambda v: jax.jvp(f, (v,), (v,)))).lower(x).as_text()
    g = lambda h: jax.jit(jax.grad(lambda v: jnp.sum(jax.vmap(h)(v)))).lower(x).compile()
    assert " divide(" not in g(lambda v: jnp.cos(v) * v).as_text()
    assert " divide(" in g(lambda v: jnp.cos(la.cotangent_barrier(v)) * v).as_text()

    def region(v):
        w = la.cotangent_barrier(jnp.sin(v) * v)
        return w * w + jnp.cos(w)

    def kept(v):
        with la.runtime_unit(la.unit_of(v[0])):
            return jax.vmap(lambda u: la.small_call(lambda: region(u), name="kept_ct"))(v)

    c = jax.jit(jax.grad(lambda v: jnp.sum(kept(v)))).lower(x).compile(
        compiler_options={"xla_dump_to": str(tmp_path)})
    ir = [p for p in tmp_path.iterdir()
          if "kept_ct" in p.name and p.name.endswith("ir-with-opt.ll")]
    assert ir, sorted(p.name for p in tmp_path.iterdir())
    assert not any(re.search(r"\bfdiv\b", p.read_text()) for p in ir)
    np.testing.assert_array_equal(
        bits(c(x)), bits(jax.grad(lambda u: jnp.sum(jax.vmap(region)(u)))(x)))
    rng = np.random.default_rng(3)
    B = rng.standard_normal((6, 6))
    A = jnp.asarray(B @ B.T + 6 * np.eye(6))
    b = jnp.asarray(rng.standard_normal(6))
    w = jnp.asarray(rng.standard_normal(6))
    ours = jax.grad(lambda A, b: w @ jnp.stack(la.cho_solve_list(la.cholesky(A), list(b))),
                    argnums=(0, 1))(A, b)
    # The factor reads the lower triangle only: LAPACK's solve of the matrix it stands for.
    ref = jax.grad(lambda A, b: w @ jnp.linalg.solve(jnp.tril(A) + jnp.tril(A, -1).T, b),
                   argnums=(0, 1))(A, b)
    for got, want in zip(ours, ref, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-14)


def test_small_call_tags_a_region_once_and_leaves_out_what_its_emitter_lacks():
    """``small_call`` returns ``f()`` (bit for bit, derivatives too) as one call tagged
    ``xla_cpu_small_call`` and kept from inlining, traced once; nothing inside the region
    is tagged (jnp's own jits inline as usual); reverse mode's transpose is one tagged call
    too, except for a region holding a gather (its transpose is a scatter); the concrete
    arrays it closes over are built inside it; a region holding a scatter is left
    untagged; ``name`` names the compiled call. ``sqrt`` must not read as ``qr``, nor
    ``select_n`` as anything."""
    x = jnp.asarray([0.3, 1.7, 2.9])
    traces = []

    def region(v):
        def f():
            traces.append(1)
            return jnp.sqrt(v) * la.sincos(v)[0] + jnp.where(v > 1, v, -v)
        return la.small_call(f)

    lowered = jax.jit(jax.vmap(region)).lower(x)
    assert len(traces) == 1
    # Its call copies the traced equations, not binding them again (this JAX has the inliner).
    assert la._inliner() is not None
    text = lowered.as_text()
    tagged = [line for line in text.splitlines() if 'xla_cpu_small_call = "true"' in line]
    assert len(tagged) == 1 and "call @" in tagged[0] and 'inlineable = "false"' in tagged[0]
    # Reverse mode: the forward call is tagged (its output is used: the value), and so is
    # its transpose (a call of its own); nothing else is.
    back = jax.jit(jax.value_and_grad(lambda v: jnp.sum(jax.vmap(region)(v)))).lower(x)
    back = back.as_text()
    calls = [line for line in back.splitlines() if "call @" in line]
    assert sum('xla_cpu_small_call = "true"' in line and 'inlineable = "false"' in line
               for line in calls) == 2, calls
    assert sum('xla_cpu_small_call' in line for line in back.splitlines()) == 2
    # A region that gathers: its forward call is tagged, its transpose (a scatter) not.
    idx = jnp.asarray([2, 0])
    gathering = lambda v: la.small_call(lambda: jnp.sin(v)[idx] * v[:2])
    back = jax.jit(jax.value_and_grad(lambda v: jnp.sum(gathering(v)))).lower(x).as_text()
    assert sum('xla_cpu_small_call' in line for line in back.splitlines()) == 1
    np.testing.assert_allclose(np.asarray(jax.grad(lambda v: jnp.sum(gathering(v)))(x)),
                               np.asarray(jax.grad(lambda v: jnp.sum(jnp.sin(v)[idx] * v[:2]))(x)),
                               rtol=1e-15, atol=0)
    plain = jax.jit(jax.vmap(lambda v: jnp.sqrt(v) * la.sincos(v)[0]
                             + jnp.where(v > 1, v, -v)))
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(region))(x)), np.asarray(plain(x)),
                               rtol=1e-15, atol=0)
    grad = lambda g: jax.grad(lambda v: jnp.sum(g(v)))(x)
    np.testing.assert_allclose(np.asarray(grad(jax.vmap(region))), np.asarray(grad(plain)),
                               rtol=1e-15, atol=0)
    # reverse=True: a custom_vjp whose backward pass is one tagged call that recomputes
    # the region (under jax.checkpoint, where nothing else would carry the tag); the same
    # values and gradient, and no forward mode.
    fwd_only = lambda v: jnp.sqrt(v) * la.sincos(v)[0]
    rev = lambda v: la.small_call(lambda: fwd_only(v), reverse=True)
    loss = lambda g: (lambda v: jnp.sum(g(v) ** 2))
    for r, n_calls in ((False, 2), (True, 1)):
        # A loss linear in the region: its rematerialised forward feeds only residuals.
        g = lambda v, r=r: la.small_call(lambda: fwd_only(v), reverse=r)
        back = jax.jit(jax.grad(jax.checkpoint(lambda v, g=g: jnp.sum(g(v))))).lower(x)
        calls = [line for line in back.as_text().splitlines() if "call @region" in line]
        assert len(calls) == n_calls, calls  # plain: a residuals-only call, untagged
        assert sum('xla_cpu_small_call = "true"' in line for line in calls) == 1, calls
    np.testing.assert_allclose(np.asarray(jax.grad(loss(rev))(x)),
                               np.asarray(jax.grad(loss(fwd_only))(x)), rtol=1e-15, atol=0)
    np.testing.assert_array_equal(np.asarray(jax.jit(rev)(x)), np.asarray(jax.jit(fwd_only)(x)))
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(rev, (x,), (x,))
    # A concrete table the region closes over is built inside the call, not passed to it
    # as a constant operand (XLA:CPU aborted compiling such calls in reverse mode).
    table = np.linspace(0.5, 1.5, 3)
    closing = jax.jit(lambda v: la.small_call(lambda: jnp.sin(v * table) + table[1]))
    call = [line for line in closing.lower(x).as_text().splitlines()
            if "call @" in line and "xla_cpu_small_call" in line]
    assert len(call) == 1 and "%cst" not in call[0], call
    np.testing.assert_array_equal(np.asarray(closing(x)), np.sin(np.asarray(x) * table) + 1.0)
    scattered = jax.jit(lambda v: la.small_call(lambda: v.at[1].set(5.0)))
    assert "xla_cpu_small_call" not in scattered.lower(x).as_text()
    np.testing.assert_array_equal(np.asarray(scattered(x)), [0.3, 5.0, 2.9])
    # name=: the compiled call is the region's name, its backward call "<name>_transpose".
    named = jax.jit(lambda v: la.small_call(lambda: jnp.sin(v) * v, name="kin") + 1.0)
    assert la.small_call_names(named.lower(x).compile().as_text()) == {"kin": 1}
    named_back = jax.jit(jax.grad(lambda v: jnp.sum(la.small_call(lambda: jnp.sin(v) * v,
                                                                  reverse=True, name="kin"))))
    assert la.small_call_names(named_back.lower(x).compile().as_text()) == {"kin_transpose": 1}


def test_padded_batch_avoids_power_of_two_cache_lines_and_vmap_padded_drops_the_copies():
    """A batch vector of 2^k cache lines (512 or 1024 float64 samples) is extended to an odd
    number of lines; small or already odd batches stay. ``vmap_padded`` is ``vmap`` with
    the shared argument broadcast, bit for bit, on the padded batch."""
    assert [la.padded_batch(b, 8) for b in (100, 127, 128, 512, 694, 1000, 1024, 2048)] == \
        [100, 127, 136, 520, 694, 1000, 1032, 2056]
    assert la.padded_batch(1024, 4) == 1040 and la.padded_batch(200, 4) == 200
    for b in (512, 694):
        lines = -(-la.padded_batch(b, 8) * 8 // la.CACHE_LINE)
        assert lines % 2 == 1
    f = lambda x, s: (jnp.sin(x["a"]) * s + x["b"][0], jnp.cos(x["b"]))
    x = {"a": jnp.linspace(0.0, 1.0, 512), "b": jnp.ones((512, 3)) * jnp.arange(512.0)[:, None]}
    s = jnp.asarray(2.0)
    got = jax.jit(la.vmap_padded(f, 8))(x, s)
    want = jax.jit(jax.vmap(f, in_axes=(0, None)))(x, s)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        assert g.shape == w.shape
        np.testing.assert_array_equal(g, w)
    sizes = {v.aval.shape[0] for e in jax.make_jaxpr(la.vmap_padded(f, 8))(x, s).eqns
             for v in e.outvars if v.aval.ndim}
    assert 520 in sizes
