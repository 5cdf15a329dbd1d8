"""Disturbance and measurement-noise models of the closed loop (paper (5): ``xi_d(t)``).

The true plant of :func:`jaxrobust.rollout.rollout` is driven by ``tau - xi_d(t)``;
``xi_d`` is a :class:`Disturbance`, a sum of sinusoids per joint that is smooth,
bounded and can be evaluated at every RK4 stage. Deterministic sinusoids
(:func:`sinusoidal`, the scenarios' ``[disturbance]``) and band-limited noise
(:func:`band_limited`, a random-phase multisine) are both of that form and add up
with :func:`combine`. :class:`Noise` is the measurement noise on ``q, qd``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Disturbance:
    """``xi_d(t) = bias + sum_k amplitude[:, k] sin(freq[:, k] t + phase[:, k])`` ``(n,)`` N m.

    Deterministic sinusoids and band-limited noise are both sums of sinusoids:
    :func:`band_limited` draws random frequencies and phases from a PRNG key
    (a random-phase multisine), which is smooth, bounded by ``sum |amplitude|``,
    and can be evaluated at every RK4 stage.
    """

    amplitude: jax.Array  # (n, K) N m
    freq: jax.Array  # (n, K) rad/s
    phase: jax.Array  # (n, K) rad
    bias: jax.Array  # (n,) N m

    def __call__(self, t):
        return self.bias + jnp.sum(self.amplitude * jnp.sin(self.freq * t + self.phase), axis=-1)

    def bound(self):
        """``sup_t ||xi_d(t)||_inf`` bound per joint ``(n,)``."""
        return jnp.abs(self.bias) + jnp.sum(jnp.abs(self.amplitude), axis=-1)


def no_disturbance(n: int, dtype=np.float64) -> Disturbance:
    z = jnp.zeros((n, 1), dtype)
    return Disturbance(z, z, z, jnp.zeros(n, dtype))


def sinusoidal(amplitude, freq, phase=None, bias=None, dtype=None) -> Disturbance:
    """One sinusoid per joint: ``amplitude`` N m, ``freq`` rad/s, ``phase`` rad and
    ``bias`` N m, each ``(n,)`` (``phase``, ``bias`` default 0; ``dtype`` default the
    amplitude's)."""
    amplitude = jnp.asarray(amplitude, dtype)
    n, dtype = amplitude.shape[0], amplitude.dtype
    phase = jnp.zeros(n, dtype) if phase is None else jnp.asarray(phase, dtype)
    bias = jnp.zeros(n, dtype) if bias is None else jnp.asarray(bias, dtype)
    return Disturbance(amplitude[:, None], jnp.asarray(freq, dtype)[:, None], phase[:, None],
                       bias)


def band_limited(key, rms, f_max, n_components: int = 16, dtype=np.float64) -> Disturbance:
    """Band-limited noise ``(n,)`` joints as a random-phase multisine.

    ``rms (n,)`` N m per joint, frequencies uniform in ``(0, f_max]`` Hz,
    ``n_components`` equal-amplitude sinusoids (amplitude ``rms sqrt(2 / K)``).
    """
    rms = jnp.asarray(rms, dtype)
    n = rms.shape[0]
    kf, kp = jax.random.split(key)
    freq = 2 * jnp.pi * f_max * jax.random.uniform(kf, (n, n_components), dtype, 1e-3, 1.0)
    phase = jax.random.uniform(kp, (n, n_components), dtype, 0.0, 2 * jnp.pi)
    amp = jnp.broadcast_to(rms[:, None] * jnp.sqrt(2.0 / n_components), (n, n_components))
    return Disturbance(amp, freq, phase, jnp.zeros(n, dtype))


def combine(*ds: Disturbance) -> Disturbance:
    """Sum of disturbances (components concatenated)."""
    return Disturbance(
        jnp.concatenate([d.amplitude for d in ds], axis=1),
        jnp.concatenate([d.freq for d in ds], axis=1),
        jnp.concatenate([d.phase for d in ds], axis=1),
        sum(d.bias for d in ds),
    )


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Noise:
    """Measurement noise standard deviations: ``q (n,)`` rad, ``qd (n,)`` rad/s."""

    q: jax.Array
    qd: jax.Array
