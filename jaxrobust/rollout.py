"""The closed loop: true plant + the paper's controller on the nominal model, stepped by RK4.

This is the one rollout that ``simulate``, the Monte Carlo, the tuner, the
sweeps and the benchmarks all call. :func:`rollout` runs one sample; batch it
with ``jax.vmap`` at the call site.

* State ``(q, qd, phi_d)``: the plant's joints and the desired orientation,
  integrated together from (5) and (15) by fixed-step classical RK4 under
  ``lax.scan`` (an outer scan over trace points, an inner one over ``trace_every``
  steps, so only decimated values are stored).
* Control: ``control="continuous"`` (default, the paper's continuous-time law)
  evaluates (28) at every RK4 stage; ``control="zoh"`` evaluates it once per
  step and holds it (digital control at rate ``1/dt``).
* Plant: the *true* robot ``plant`` (may differ from the controller's ``model``),
  its friction, the additive disturbance ``xi_d(t)`` of (5) (:class:`Disturbance`),
  optional torque saturation at ``plant.tau_max`` and measurement noise on
  ``q, qd`` (one draw per step from the sample's PRNG key).
* Failure is data: a non-finite state, a joint beyond its limit or ``sigma_min(J)
  < sigma_min`` sets a bit of ``status``; bits in ``stop_on`` also freeze the state
  at its last good value, so nothing non-finite reaches the metrics and no
  exception is raised inside ``jit``.

Per-sample metrics are accumulated in the scan carry (constant memory); see
:class:`Metrics`. Errors after the transient are those at ``t >= settle_time``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrobust import _linalg as la
from jaxrobust import controller as ctl
from jaxrobust import dynamics, kinematics, subtasks
from jaxrobust import quaternion as quat
from jaxrobust.robots.model import Robot

# Status bits.
NONFINITE = 1
JOINT_LIMIT = 2
SINGULAR = 4
TORQUE_LIMIT = 8  # informational: the commanded torque exceeded tau_max
UNWINDING = 16  # informational: e_eta < 0 at some time (V_o's far side, PAPER_NOTES note 9)
STATUS_BITS = {"nonfinite": NONFINITE, "joint_limit": JOINT_LIMIT, "singular": SINGULAR,
               "torque_limit": TORQUE_LIMIT, "unwinding": UNWINDING}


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


def sinusoidal(amplitude, freq, phase=None, bias=None) -> Disturbance:
    """One sinusoid per joint: ``amplitude, freq, phase`` each ``(n,)``."""
    amplitude = jnp.asarray(amplitude)
    n = amplitude.shape[0]
    phase = jnp.zeros(n, amplitude.dtype) if phase is None else jnp.asarray(phase)
    bias = jnp.zeros(n, amplitude.dtype) if bias is None else jnp.asarray(bias)
    return Disturbance(amplitude[:, None], jnp.asarray(freq)[:, None], phase[:, None], bias)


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


class Initial(NamedTuple):
    """Initial plant state and the sign reference of the error quaternion.

    ``e_ref [w, x, y, z]``: the branch of ``e_phi(0)`` (default ``[1, 0, 0, 0]``, i.e.
    ``e_eta(0) >= 0``; pass ``[-1, 0, 0, 0]`` to start on the far side of ``V_o``).
    """

    q: jax.Array
    qd: jax.Array
    e_ref: jax.Array


def initial(q0, qd0=None, e_ref=None) -> Initial:
    q0 = jnp.asarray(q0)
    qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, q0.dtype)
    e_ref = jnp.asarray([1.0, 0.0, 0.0, 0.0], q0.dtype) if e_ref is None else jnp.asarray(e_ref)
    return Initial(q0, qd0, e_ref)


@dataclass(frozen=True)
class RolloutConfig:
    """Static structure of a rollout (changing a field recompiles).

    ``dt`` s, ``duration`` s (rounded down to whole trace intervals),
    ``settle_time`` s (``T_s``: metrics "after the transient" use ``t >= T_s``),
    ``trace_every`` steps between stored trace points, ``traces``: ``"none"``,
    ``"scalars"`` (norms only: the Monte Carlo envelopes) or ``"full"`` (vectors
    too), ``control``: ``"continuous"`` or ``"zoh"``, ``saturate``: clip the applied
    torque to ``+-plant.tau_max``, ``check_assumption``: measure (29) along the
    trajectory, ``sigma_min``: the singularity threshold ``delta``, ``stop_on``:
    status names that end (freeze) a rollout; ``checkpoint``: wrap each RK4 step
    in ``jax.checkpoint``, so reverse-mode gradients store one state per step and
    recompute the step's internals (memory bounded for long horizons).
    """

    dt: float = 1e-3
    duration: float = 20.0
    settle_time: float = 5.0
    trace_every: int = 10
    traces: str = "scalars"
    control: str = "continuous"
    saturate: bool = False
    check_assumption: bool = True
    sigma_min: float = 1e-3
    stop_on: tuple[str, ...] = ("nonfinite", "joint_limit", "singular")
    checkpoint: bool = False

    def __post_init__(self):
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise ValueError(f"dt must be > 0 s, got {self.dt}")
        if not (self.duration >= self.dt * self.trace_every):
            raise ValueError("duration must cover at least one trace interval (dt * trace_every)")
        if self.trace_every < 1:
            raise ValueError("trace_every must be >= 1")
        if self.traces not in ("none", "scalars", "full"):
            raise ValueError("traces must be 'none', 'scalars' or 'full'")
        if self.control not in ("continuous", "zoh"):
            raise ValueError("control must be 'continuous' or 'zoh'")
        for s in self.stop_on:
            if s not in STATUS_BITS:
                raise ValueError(f"stop_on: unknown status {s!r}; choose from {tuple(STATUS_BITS)}")

    @property
    def n_trace(self) -> int:
        return int(round(self.duration / self.dt)) // self.trace_every

    @property
    def n_steps(self) -> int:
        return self.n_trace * self.trace_every

    @property
    def stop_mask(self) -> int:
        return sum(STATUS_BITS[s] for s in self.stop_on)


class Metrics(NamedTuple):
    """Per-sample summaries (all ``()``): ``*_rms``/``*_max`` after ``T_s``, ``*_final`` at
    the end; ``z_sup`` = empirical ultimate bound ``sup_{t >= T_s} ||z_q||``;
    ``assumption_*`` measure (29), ``||W theta~ + xi_rq|| <= rho_q``, over all steps."""

    e_p_rms: jax.Array
    e_p_max: jax.Array
    e_p_final: jax.Array
    e_eps_rms: jax.Array
    e_eps_max: jax.Array
    e_eps_final: jax.Array
    one_minus_eta_max: jax.Array
    one_minus_eta_final: jax.Array
    e_N_rms: jax.Array
    e_N_max: jax.Array
    z_sup: jax.Array
    z0: jax.Array  # ||z_q(0)||
    V0: jax.Array
    phi0: jax.Array  # (1 - e_eta(0))^2
    tau_peak: jax.Array  # max_t max_i |tau_i|, N m
    tau_excess: jax.Array  # max_t max_i (|tau_i| - tau_max_i)_+, N m
    tracking_cost: jax.Array  # int ||e_p||^2 dt and int ||e_eps||^2 dt, weighted later
    tracking_cost_o: jax.Array
    torque_cost: jax.Array  # int ||tau||^2 dt
    manipulability_min: jax.Array
    manipulability_final: jax.Array  # at the last trace point
    sigma_min: jax.Array
    joint_margin_min: jax.Array  # rad
    joint_margin_final: jax.Array  # rad, at the end
    e_eta_min: jax.Array
    assumption_frac: jax.Array  # fraction of steps where (29) held
    assumption_ratio_max: jax.Array  # max ||W theta~ + xi_rq|| / rho_q
    t_fail: jax.Array  # time of the first stop_on event (inf if none), s


# Classical RK4: stage i is evaluated at t + RK4_NODES[i] dt on x + RK4_NODES[i] dt k_{i-1},
# and weighted RK4_WEIGHTS[i] / 6.
RK4_NODES = (0.0, 0.5, 0.5, 1.0)
RK4_WEIGHTS = (1.0, 2.0, 2.0, 1.0)


class Result(NamedTuple):
    metrics: Metrics
    status: jax.Array  # () int32 bitmask
    traces: dict  # name -> (n_trace, ...) arrays; empty for traces="none"


def _finite(tree):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]))


def _batch_anchor(dtype, *trees):
    """A scalar ``0`` of ``dtype`` that depends on every numeric input leaf.

    Under ``vmap`` it is batched as soon as any input is, and so is every loop carry
    initialised from it. Otherwise each ``scan``'s batching rule finds carries that
    start unbatched and turn batched, and re-batches its body until they agree; the
    nested loops (trace points, steps, RK4 stages) multiply those passes, which cost
    most of the tracing time of a batched rollout. The value is a ``select`` of
    zeros, so non-finite inputs do not leak into it."""
    s = jnp.zeros((), dtype)
    for leaf in jax.tree_util.tree_leaves(trees):
        if not hasattr(leaf, "dtype") or not jnp.issubdtype(leaf.dtype, jnp.number):
            continue
        if np.size(leaf) == 0:
            continue
        s = s + jnp.ravel(jnp.asarray(leaf))[0].astype(dtype)
    return jnp.where(s == s, jnp.zeros((), dtype), jnp.zeros((), dtype))


def _zero_control(n: int, m: int, dtype, anchor) -> ctl.Control:
    """A :class:`~jaxrobust.controller.Control` of zeros (the RK4 loop's initial carry)."""
    z = lambda *shape: jnp.zeros(shape, dtype) + anchor
    return ctl.Control(tau=z(n), e_p=z(3), e_phi=z(4), r_q=z(n), e_N=z(n), z=z(n + m),
                       rho_q=z(), W_hat=z(n), qd_r=z(n), qdd_r=z(n), J=z(m, n))


def rollout(plant: Robot, model: Robot, gains: ctl.Gains, traj, disturbance: Disturbance,
            init: Initial, cfg: RolloutConfig, ctrl: ctl.ControllerConfig, *,
            key=None, noise: Noise | None = None, obstacles=None) -> Result:
    """One closed-loop rollout; ``plant`` is the true robot, ``model`` the nominal one."""
    dtype = init.q.dtype
    dt = jnp.asarray(cfg.dt, dtype)
    n = plant.dof
    if key is None:
        key = jax.random.PRNGKey(0)
    anchor = _batch_anchor(dtype, plant, model, gains, traj, disturbance, init, key, noise,
                           obstacles)

    def law(t, q, qd, phi_d, e_ref, meas):
        if meas is not None:
            q, qd = q + meas[0], qd + meas[1]
        return ctl.control(model, gains, ctrl, traj, t, q, qd, phi_d, e_ref, obstacles)

    def applied(tau):
        return jnp.clip(tau, -plant.tau_max, plant.tau_max) if cfg.saturate else tau

    def vector_field(t, x, tau):
        q, qd, phi_d = x
        qdd = dynamics.forward_dynamics(plant, q, qd, applied(tau) - disturbance(t))
        return (qd, qdd, quat.derivative(phi_d, traj.angular_velocity(t)))

    def rk4(t, x, control_at, keep_first=True):
        """One classical RK4 step from ``x`` at ``t``; also returns the control at stage 1.

        The four stages run as a loop over the tableau, so the program holds one copy
        of the law and the dynamics instead of four (XLA compile time scales with it);
        ``k_sum = k1 + 2 k2 + 2 k3 + k4``, summed in that order. ``control_at(t, x)``
        returns a :class:`~jaxrobust.controller.Control` (``keep_first``: its stage-1 value
        is returned too) or, with ``keep_first=False``, just a torque.
        """
        nodes = jnp.asarray(RK4_NODES, dtype)
        weights = jnp.asarray(RK4_WEIGHTS, dtype)
        axpy = lambda h, k_, y: jax.tree_util.tree_map(lambda a, b: a + h * b, y, k_)

        def stage(i, carry):
            x_i, k_sum, c_first = carry
            t_i = t + nodes[i] * dt
            c = control_at(t_i, x_i)
            k_i = vector_field(t_i, x_i, c.tau if keep_first else c)
            k_sum = axpy(weights[i], k_i, k_sum)
            x_next = axpy(nodes[jnp.minimum(i + 1, 3)] * dt, k_i, x)
            c_first = jax.tree_util.tree_map(lambda a, b: jnp.where(i == 0, a, b), c, c_first)
            return x_next, k_sum, c_first

        zeros = lambda tree: jax.tree_util.tree_map(lambda a: jnp.zeros_like(a) + anchor, tree)
        c0 = _zero_control(n, ctrl.m, dtype, anchor) if keep_first else zeros(x[0])
        _, k_sum, c_first = jax.lax.fori_loop(0, 4, stage, (x, zeros(x), c0))
        x_new = jax.tree_util.tree_map(lambda a, b: a + dt / 6.0 * b, x, k_sum)
        return (x_new[0], x_new[1], quat.normalize(x_new[2])), c_first

    def step(state, k):
        x, e_ref, acc, status, t_fail, first = state
        t = k.astype(dtype) * dt
        if noise is not None:
            kq, kqd = jax.random.split(jax.random.fold_in(key, k))
            meas = (noise.q * jax.random.normal(kq, (n,), dtype),
                    noise.qd * jax.random.normal(kqd, (n,), dtype))
        else:
            meas = None
        if cfg.control == "zoh":
            c1 = law(t, *x, e_ref, meas)
            x_new, _ = rk4(t, x, lambda t_, x_: c1.tau, keep_first=False)
        else:
            x_new, c1 = rk4(t, x, lambda t_, x_: law(t_, *x_, e_ref, meas))

        # Metrics of the state at t (stage 1 of this step).
        q, qd, _ = x
        after = t >= cfg.settle_time
        e_p_n = la.safe_norm(c1.e_p)
        e_eps_n = la.safe_norm(c1.e_phi[1:]) if ctrl.m == 6 else jnp.zeros_like(e_p_n)
        one_m_eta = 1.0 - c1.e_phi[0] if ctrl.m == 6 else jnp.zeros_like(e_p_n)
        z_n = la.safe_norm(c1.z)
        e_N_n = la.safe_norm(c1.e_N)
        tau_abs = jnp.max(jnp.abs(c1.tau))
        excess = jnp.max(jnp.maximum(jnp.abs(c1.tau) - plant.tau_max, 0.0))
        margin = subtasks.joint_limit_margin(plant, q)
        if cfg.check_assumption:
            true_w = (dynamics.reference_torque(plant, q, qd, c1.qd_r, c1.qdd_r)
                      + dynamics.friction(plant, qd) + disturbance(t))
            ratio = la.safe_norm(true_w - c1.W_hat) / c1.rho_q
        else:
            ratio = jnp.zeros_like(z_n)
        w_after = after.astype(dtype)
        acc = dict(
            n_after=acc["n_after"] + w_after,
            e_p_sq=acc["e_p_sq"] + w_after * e_p_n**2,
            e_p_max=jnp.maximum(acc["e_p_max"], jnp.where(after, e_p_n, 0.0)),
            e_eps_sq=acc["e_eps_sq"] + w_after * e_eps_n**2,
            e_eps_max=jnp.maximum(acc["e_eps_max"], jnp.where(after, e_eps_n, 0.0)),
            ome_max=jnp.maximum(acc["ome_max"], jnp.where(after, one_m_eta, 0.0)),
            e_N_sq=acc["e_N_sq"] + w_after * e_N_n**2,
            e_N_max=jnp.maximum(acc["e_N_max"], jnp.where(after, e_N_n, 0.0)),
            z_sup=jnp.maximum(acc["z_sup"], jnp.where(after, z_n, 0.0)),
            tau_peak=jnp.maximum(acc["tau_peak"], tau_abs),
            tau_excess=jnp.maximum(acc["tau_excess"], excess),
            cost_p=acc["cost_p"] + dt * e_p_n**2,
            cost_o=acc["cost_o"] + dt * e_eps_n**2,
            cost_tau=acc["cost_tau"] + dt * la.dot(c1.tau, c1.tau),
            margin=jnp.minimum(acc["margin"], margin),
            e_eta_min=jnp.minimum(acc["e_eta_min"], c1.e_phi[0]),
            a_held=acc["a_held"] + (ratio <= 1.0).astype(dtype),
            a_ratio=jnp.maximum(acc["a_ratio"], ratio),
            last=(e_p_n, e_eps_n, one_m_eta),
        )

        # Status: judge the new state; freeze on a stop_on event.
        bad = jnp.int32(0)
        bad = bad | jnp.where(_finite(x_new), 0, NONFINITE).astype(jnp.int32)
        q_new = x_new[0]
        out = jnp.any((q_new < plant.q_min) | (q_new > plant.q_max))
        bad = bad | jnp.where(out, JOINT_LIMIT, 0).astype(jnp.int32)
        info = jnp.where(excess > 0, TORQUE_LIMIT, 0) | jnp.where(c1.e_phi[0] < 0, UNWINDING, 0)
        running = (status & cfg.stop_mask) == 0
        new_status = jnp.where(running, status | bad | info.astype(jnp.int32), status)
        stopped_now = running & ((new_status & cfg.stop_mask) != 0)
        t_fail = jnp.where(stopped_now, t + dt, t_fail)
        keep = (new_status & cfg.stop_mask) == 0
        x_out = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), x_new, x)
        e_ref_out = jnp.where(keep & running, c1.e_phi, e_ref)
        # A metric update that is not finite is dropped (an overflowing torque at the step
        # that ends NONFINITE, or an integral that overflows on the way there), so the
        # metrics stay finite and the status says why. The last good state still counts.
        acc = jax.tree_util.tree_map(lambda a, b: jnp.where(running & jnp.isfinite(a), a, b),
                                     acc, state[2])
        # cost_*: the running integrals of the metrics' tracking_cost, tracking_cost_o and
        # torque_cost over [0, t + dt] (the tuner's gradient-vs-horizon diagnostic).
        row = dict(t=t, e_p=e_p_n, e_eps=e_eps_n, one_minus_eta=one_m_eta, z=z_n,
                   r_q=la.safe_norm(c1.r_q), e_N=e_N_n, tau_max=tau_abs, ratio29=ratio,
                   cost_p=acc["cost_p"], cost_o=acc["cost_o"], cost_tau=acc["cost_tau"])
        if cfg.traces == "full":
            row.update(q=q, qd=qd, tau=c1.tau, e_p_vec=c1.e_p, e_phi_vec=c1.e_phi,
                       V=ctl.lyapunov(model, ctrl, q, c1.r_q, c1.e_p, c1.e_phi))
        if noise is None:  # the control at t = 0 (z0, V0, phi0), from the first step
            first = jax.tree_util.tree_map(lambda a, b: jnp.where(k == 0, a, b),
                                           (c1.z, c1.r_q, c1.e_p, c1.e_phi), first)
        return (x_out, e_ref_out, acc, new_status, t_fail, first), row

    def outer(state, j):
        ks = j * cfg.trace_every + jnp.arange(cfg.trace_every)
        state, rows = jax.lax.scan(jax.checkpoint(step) if cfg.checkpoint else step, state, ks)
        row = jax.tree_util.tree_map(lambda r: r[0], rows)  # the value at the trace time
        # Kinematic health at trace points only (an eigen-decomposition per step is costly).
        q = state[0][0]
        J = kinematics.jacobian(plant, q)[: ctrl.m]
        sig = jnp.sqrt(jnp.maximum(jnp.min(la.eigvalsh_jacobi(la.mmT(J, J))), 0.0))
        manip = kinematics.manipulability(J)
        status = state[3]
        running = (status & cfg.stop_mask) == 0
        sing = jnp.where(running & (sig < cfg.sigma_min), SINGULAR, 0).astype(jnp.int32)
        new_status = status | sing
        t_fail = jnp.where(running & ((new_status & cfg.stop_mask) != 0),
                           (j + 1) * cfg.trace_every * dt, state[4])
        state = (state[0], state[1], state[2], new_status, t_fail, state[5])
        return state, (row, sig, manip)

    q0, qd0 = init.q + anchor, init.qd + anchor
    x0 = (q0, qd0, traj.phi_d0.astype(dtype) + anchor)
    e_ref0 = init.e_ref + anchor
    if noise is None:
        # Without measurement noise the law at t = 0 is the first step's stage 1: take it
        # from there rather than compile another copy of the law.
        z = lambda *shape: jnp.zeros(shape, dtype) + anchor
        first0 = (z(n + ctrl.m), z(n), z(3), z(4))
    else:
        first0 = ()
    zero = anchor
    acc0 = dict(n_after=zero, e_p_sq=zero, e_p_max=zero, e_eps_sq=zero, e_eps_max=zero,
                ome_max=zero, e_N_sq=zero, e_N_max=zero, z_sup=zero, tau_peak=zero,
                tau_excess=zero, cost_p=zero, cost_o=zero, cost_tau=zero,
                margin=jnp.asarray(jnp.inf, dtype) + anchor,
                e_eta_min=jnp.asarray(jnp.inf, dtype) + anchor,
                a_held=zero, a_ratio=zero, last=(zero, zero, zero))
    state0 = (x0, e_ref0, acc0, anchor.astype(jnp.int32), jnp.asarray(jnp.inf, dtype) + anchor,
              first0)
    state, (rows, sig, manip) = jax.lax.scan(outer, state0, jnp.arange(cfg.n_trace))
    _, _, acc, status, t_fail, first = state
    if noise is None:
        z_c0, r_q_c0, e_p_c0, e_phi_c0 = first
    else:
        c0 = law(jnp.zeros((), dtype), *x0, e_ref0, None)
        z_c0, r_q_c0, e_p_c0, e_phi_c0 = c0.z, c0.r_q, c0.e_p, c0.e_phi
    n_after = jnp.maximum(acc["n_after"], 1.0)
    phi0 = (1.0 - e_phi_c0[0]) ** 2 if ctrl.m == 6 else zero
    metrics = Metrics(
        e_p_rms=jnp.sqrt(acc["e_p_sq"] / n_after), e_p_max=acc["e_p_max"],
        e_p_final=acc["last"][0],
        e_eps_rms=jnp.sqrt(acc["e_eps_sq"] / n_after), e_eps_max=acc["e_eps_max"],
        e_eps_final=acc["last"][1],
        one_minus_eta_max=acc["ome_max"], one_minus_eta_final=acc["last"][2],
        e_N_rms=jnp.sqrt(acc["e_N_sq"] / n_after), e_N_max=acc["e_N_max"],
        z_sup=acc["z_sup"], z0=la.safe_norm(z_c0),
        V0=ctl.lyapunov(model, ctrl, q0, r_q_c0, e_p_c0, e_phi_c0), phi0=phi0,
        tau_peak=acc["tau_peak"], tau_excess=acc["tau_excess"],
        tracking_cost=acc["cost_p"], tracking_cost_o=acc["cost_o"], torque_cost=acc["cost_tau"],
        manipulability_min=jnp.min(manip), manipulability_final=manip[-1],
        sigma_min=jnp.min(sig), joint_margin_min=acc["margin"],
        joint_margin_final=subtasks.joint_limit_margin(plant, state[0][0]),
        e_eta_min=acc["e_eta_min"],
        assumption_frac=acc["a_held"] / cfg.n_steps, assumption_ratio_max=acc["a_ratio"],
        t_fail=t_fail,
    )
    traces = {}
    if cfg.traces != "none":
        traces = dict(rows)
        traces["sigma_min"] = sig
        traces["manipulability"] = manip
    return Result(metrics, status, traces)
