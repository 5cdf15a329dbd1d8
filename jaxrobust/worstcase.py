"""Worst-case search: maximise a metric over the Monte Carlo's perturbation box by projected
gradient ascent through the rollout.

The set searched is the box of the Monte Carlo spec (:mod:`jaxrobust.perturb`): every
variate ``x`` of a ``"uniform"`` field lies in ``[-level, level]``, ``payload`` in
``[0, level]``, a ``"normal"`` field in ``[-NORMAL_BOX level, NORMAL_BOX level]``, a
``"fixed"`` field (or a draw on a parameter the plant lacks, :func:`perturb.active`)
at 0. The search works in box units ``u in [-1, 1]`` (``x = c + h u``), so one
learning rate fits every field, and projects onto the box by clipping ``u``. The
random directions of the inertia tilts and the initial orientation error, and the
measurement-noise key, are not box coordinates: each start keeps its own.

Algorithm (:func:`search`):

1. Random sampling: ``R`` samples ``i = 0 .. R-1`` of ``(seed, i)``, drawn exactly as
   ``jaxrobust montecarlo`` draws them, with ``R`` the search's own rollout count
   (equal rollouts). The first ``pool`` of them are the search's pool.
2. Starts, one ``vmap``-ed batch: the ``starts - corners`` worst samples of the pool,
   and ``corners`` corners of the box (all ``+1``, all ``-1``, then random signs).
3. ``iterations`` steps of Adam on ``-surrogate(u)`` per start (elementwise, so the starts
   are independent), each followed by the projection; a last forward pass evaluates
   the final points. Non-finite gradient entries (a start whose loop stopped) are
   zeroed.
4. The surrogate of a max-over-time metric is a log-sum-exp over the decimated trace,
   ``T log sum_t exp(y_t / T)`` with ``T = temperature * max_t y_t`` (held constant in
   the gradient), over ``t >= T_s`` where the metric is "after the transient"; or
   (``surrogate="metric"``) the metric itself, whose gradient is that of its argmax
   step. A smooth metric (:data:`SMOOTH`: RMS ``||e_p||`` after ``T_s``, the tracking
   cost ``int ||e_p||^2 dt``) is its own surrogate. Progress is always judged on the
   true metric. A stopped sample scores ``+inf``: a plant in the box for which the loop
   stops is the worst case.

Rollouts: ``pool + starts * (iterations + 1)``; a gradient step costs several forward
passes (reverse mode with ``jax.checkpoint``), which the timing reports.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxrobust import montecarlo, perturb, program_cache, stats, uub
from jaxrobust import rollout as ro
from jaxrobust.config import ConfigError
from jaxrobust.scenario import content_key

if TYPE_CHECKING:
    from jaxrobust.scenario import Scenario

# metric -> (trace of it at the trace times, "after the transient" only)
METRICS = {"z_sup": ("z", True), "e_p_max": ("e_p", True), "tau_peak": ("tau_max", False),
           "assumption_ratio_max": ("ratio29", False)}
SMOOTH = ("e_p_rms", "tracking_cost")  # smooth already: the surrogate is the metric itself
SURROGATES = ("lse", "metric")
NORMAL_BOX = 3.0  # a "normal" field's box half-width, in standard deviations
NOT_BOX = ("inertia_axis", "orientation_axis", "noise_key")
TRACES = ("t", "z", "e_p", "e_eps", "e_N", "tau_max", "ratio29")


@dataclass(frozen=True)
class SearchConfig:
    """What to maximise and how (see the module docstring)."""

    metric: str = "z_sup"
    starts: int = 8
    corners: int = 2
    pool: int = 16
    iterations: int = 10
    lr: float = 0.1  # Adam step, box units (u in [-1, 1])
    surrogate: str = "lse"
    temperature: float = 0.05
    seed: int = 0
    random_comparison: bool = True

    def __post_init__(self):
        checks = (
            ("metric", self.metric in (*METRICS, *SMOOTH),
             f"one of {', '.join((*METRICS, *SMOOTH))}"),
            ("surrogate", self.surrogate in SURROGATES, f"one of {', '.join(SURROGATES)}"),
            ("starts", _int(self.starts) and self.starts >= 1, "an integer >= 1"),
            ("corners", _int(self.corners) and 0 <= self.corners <= self.starts,
             "an integer in [0, starts]"),
            ("pool", _int(self.pool) and self.pool >= self.starts - self.corners,
             "an integer >= starts - corners"),
            ("iterations", _int(self.iterations) and self.iterations >= 1, "an integer >= 1"),
            ("lr", _pos(self.lr), "a finite number > 0"),
            ("temperature", _pos(self.temperature), "a finite number > 0"),
            ("seed", _int(self.seed) and self.seed >= 0, "an integer >= 0"),
        )
        for name, ok, allowed in checks:
            if not ok:
                raise ConfigError(f"worstcase.{name} = {getattr(self, name)!r} is not "
                                    f"allowed; expected {allowed}")

    @property
    def rollouts(self) -> int:
        return self.pool + self.starts * (self.iterations + 1)


def _int(x):
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _pos(x):
    return isinstance(x, (int, float)) and np.isfinite(x) and x > 0


def box(spec: perturb.Spec, model, n_dist: int, dtype=jnp.float64) -> tuple[dict, dict]:
    """``(centre, half_width)``: ``name -> array`` (the variate's shape) of the search box."""
    n = model.dof
    shapes = jax.eval_shape(lambda: perturb.variates(spec, 0, 0, n, n_dist, dtype))
    act = perturb.active(spec, model, dtype)
    c, h = {}, {}
    for k, sd in shapes.items():
        if k in NOT_BOX:
            continue
        field = "inertia" if k == "inertia_tilt" else k
        lvl = spec.level(field)
        a = jnp.broadcast_to(act.get(k, jnp.ones((), dtype)), sd.shape).astype(dtype)
        if k == "payload":
            c[k], h[k] = a * lvl / 2, a * lvl / 2
        else:
            w = NORMAL_BOX * lvl if getattr(spec, field).kind == "normal" else lvl
            c[k], h[k] = jnp.zeros(sd.shape, dtype), a * w
    return c, h


def to_variates(u: dict, c: dict, h: dict) -> dict:
    return {k: c[k] + h[k] * u[k] for k in c}


def to_box(v: dict, c: dict, h: dict) -> dict:
    """``u`` of variates ``v`` (0 where the box is flat)."""
    return {k: jnp.where(h[k] > 0, (v[k] - c[k]) / jnp.where(h[k] > 0, h[k], 1.0), 0.0)
            for k in c}


def smooth_max(y, mask, temperature):
    """``T log sum exp(y / T)`` over ``mask``, ``T = temperature * max y`` (constant in the
    gradient): an upper bound on ``max y`` within ``T log(#mask)``."""
    y = jnp.where(mask, y, -jnp.inf)
    m = jax.lax.stop_gradient(jnp.max(y))
    T = temperature * jnp.maximum(jnp.abs(m), 1e-30)
    return m + T * jax.scipy.special.logsumexp((y - m) / T, where=mask)


def evaluate_function(scn: Scenario, spec: perturb.Spec, sc: SearchConfig,
                      checkpoint: bool = False):
    """``f(v, fixed, arrays) -> (surrogate, aux)`` for one sample: ``v`` the box variates,
    ``fixed`` the directions and noise key, ``arrays`` :func:`montecarlo.scenario_arrays`.
    ``aux``: the true metric, a score (``+inf`` if stopped), status, metrics, traces."""
    # The reverse pass (checkpoint) differentiates sc.metric alone: the kinematic-health
    # check and, unless it is the metric, the (29) check keep their values (the aux metrics)
    # but pass no derivative, so the backward pass skips them.
    no_grad = ()
    if checkpoint:
        no_grad = ("health",) + (() if sc.metric == "assumption_ratio_max" else ("assumption",))
    cfg = replace(montecarlo.mc_rollout_config(scn), checkpoint=checkpoint, no_gradient=no_grad)
    trace_name, after = METRICS.get(sc.metric, (None, False))

    def f(v, fixed, a):
        model = ro.with_geometry(a["model"], scn.model)
        plant, dist, init = perturb.apply(spec, {**v, **fixed}, model, a["disturbance"],
                                          a["init"])
        res = ro.rollout(plant, model, a["gains"], a["traj"], dist, init, cfg, scn.controller,
                         key=fixed["noise_key"], noise=a["noise"], obstacles=a["obstacles"])
        true = getattr(res.metrics, sc.metric)
        if sc.surrogate == "metric" or sc.metric in SMOOTH:
            sur = true
        else:
            y = res.traces[trace_name]
            mask = (res.traces["t"] >= cfg.settle_time) if after else jnp.ones(y.shape, bool)
            sur = smooth_max(y, mask, sc.temperature)
        stopped = (res.status & cfg.stop_mask) != 0
        score = jnp.where(stopped, jnp.inf, true)
        aux = dict(metric=true, score=score, status=res.status, z0=res.metrics.z0,
                   metrics=res.metrics._asdict(),
                   traces={k: res.traces[k] for k in TRACES})
        return sur, aux

    return f, cfg


def box_gradient(f, c: dict, h: dict):
    """``g(u, fixed, arrays) -> (surrogate (B,), aux, d surrogate / d u)`` of a batch of
    box points ``u`` (``name -> (B, ...)``, box units: ``x = c + h u``): each point's
    gradient of its own surrogate, by one reverse pass over the batch's sum (the points
    are independent). ``f``: :func:`evaluate_function` (``checkpoint=True``)."""

    def total(u, fixed, a):
        sur, aux = jax.vmap(lambda u_, fx: f(to_variates(u_, c, h), fx, a))(u, fixed)
        return jnp.sum(sur), (sur, aux)

    def g(u, fixed, a):
        (_, (sur, aux)), grad = jax.value_and_grad(total, has_aux=True)(u, fixed, a)
        return sur, aux, grad

    return g


_GRADIENTS: dict = {}


def gradient_program(scn: Scenario, spec: perturb.Spec, sc: SearchConfig, u, fixed, arrays):
    """The compiled :func:`box_gradient` of :func:`evaluate_function` (RK4 step
    checkpointed) for a batch shaped as ``u, fixed`` (``arrays``: the scenario's, a
    run-time argument). One per scenario content, perturbation, metric and surrogate, and
    batch shape: :func:`search` and :func:`jaxrobust.dgsm.gradients` share it."""
    key = (content_key(scn), spec, sc.metric, sc.surrogate, sc.temperature,
           program_cache.signature((u, fixed, arrays)))
    if key not in _GRADIENTS:
        c, h = box(spec, scn.model, scn.disturbance.amplitude.shape[1], scn.init.q.dtype)
        f, _ = evaluate_function(scn, spec, sc, checkpoint=True)
        # kept on disk for the next run (its trace alone is ~24 s: reverse mode)
        _GRADIENTS[key] = program_cache.compiled("worstcase-gradient", key, box_gradient(f, c, h),
                                                 (u, fixed, arrays), jax.local_devices()[:1])
    return _GRADIENTS[key]


def split(v: dict):
    """``(box variates, fixed)``: the variates split into box coordinates and the
    directions and noise key (:data:`NOT_BOX`)."""
    return ({k: x for k, x in v.items() if k not in NOT_BOX},
            {k: x for k, x in v.items() if k in NOT_BOX})


def _index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def search(scn: Scenario, spec: perturb.Spec, sc: SearchConfig = SearchConfig(), *,
           progress: bool = True) -> dict:
    """Run the worst-case search (module docstring). Returns a dict of NumPy results:
    ``history`` (``(iterations + 1, starts)`` true metric, score and status per start and
    iteration; row ``k`` is the point after ``k`` steps), ``starts`` (labels), ``random``
    (the ``R`` random samples' metric and score), ``best`` (the worst plant found: its
    box point, variates, metric, status, traces, start and iteration), ``timing``."""
    try:
        perturb.check(spec, scn.model)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    arrays = montecarlo.scenario_arrays(scn)
    dtype = scn.init.q.dtype
    n_dist = scn.disturbance.amplitude.shape[1]
    c, h = box(spec, scn.model, n_dist, dtype)
    S_ = sc.starts
    R = sc.rollouts if sc.random_comparison else sc.pool
    f_eval, cfg = evaluate_function(scn, spec, sc, checkpoint=False)

    draws_b = lambda idx: montecarlo.draws(scn, spec, sc.seed, idx)  # the Monte Carlo's draws
    forward = jax.vmap(lambda v, fx, a: f_eval(v, fx, a)[1], in_axes=(0, 0, None))
    opt = optax.adam(sc.lr)

    @jax.jit
    def update(u, state, g):  # ascent: minimise -surrogate; projected onto the box
        g = jax.tree_util.tree_map(lambda x: jnp.where(jnp.isfinite(x), -x, 0.0), g)
        upd, state = opt.update(g, state, u)
        u = jax.tree_util.tree_map(lambda x: jnp.clip(x, -1.0, 1.0), optax.apply_updates(u, upd))
        return u, state
    timing = {"compile_s": 0.0}

    # 1. Random samples (the first `pool` are the search's pool), in batches of `starts`.
    t0 = time.perf_counter()
    n_batches = -(-R // S_)
    idx = np.minimum(np.arange(n_batches * S_), R - 1).reshape(n_batches, S_)
    rand_metric, rand_score, rand_status = [], [], []
    compiled_fwd = None
    for b in range(n_batches):
        v_all = draws_b(idx[b])
        v, fixed = split(v_all)
        if compiled_fwd is None:
            tc = time.perf_counter()
            compiled_fwd = program_cache.compiled(
                "worstcase-forward",  # evaluate_function reads these of sc
                (content_key(scn), spec, sc.metric, sc.surrogate, sc.temperature), forward,
                (v, fixed, arrays), jax.local_devices()[:1])
            timing["compile_s"] += time.perf_counter() - tc
            if progress:
                print(f"compiled the forward batch ({S_} samples) in "
                      f"{time.perf_counter() - tc:.1f} s", flush=True)
        aux = compiled_fwd(v, fixed, arrays)
        rand_metric.append(np.asarray(aux["metric"]))
        rand_score.append(np.asarray(aux["score"]))
        rand_status.append(np.asarray(aux["status"]))
        if progress and (b + 1) % max(1, n_batches // 5) == 0:
            print(f"  random samples: {min((b + 1) * S_, R)}/{R}", flush=True)
    rand_metric = np.concatenate(rand_metric)[:R]
    rand_score = np.concatenate(rand_score)[:R]
    rand_status = np.concatenate(rand_status)[:R]
    timing["random_s"] = time.perf_counter() - t0 - timing["compile_s"]

    # 2. Starts: the pool's worst samples and some box corners.
    n_rand = S_ - sc.corners
    order = np.argsort(-rand_score[:sc.pool], kind="stable")[:n_rand]
    v_pool = draws_b(order) if n_rand else None
    v_corner = draws_b(np.arange(R, R + sc.corners)) if sc.corners else None
    u_parts, fixed_parts, labels = [], [], []
    if n_rand:
        vp, fp = split(v_pool)
        u_parts.append(jax.vmap(lambda v_: to_box(v_, c, h))(vp))
        fixed_parts.append(fp)
        labels += [f"random sample {int(i)}" for i in order]
    if sc.corners:
        _, fc = split(v_corner)
        key = jax.random.PRNGKey(sc.seed + 104729)
        signs = {}
        for j, (k, x) in enumerate(c.items()):
            s = jnp.where(jax.random.bernoulli(jax.random.fold_in(key, j), 0.5,
                                               (sc.corners, *x.shape)), 1.0, -1.0).astype(dtype)
            s = s.at[0].set(1.0)
            if sc.corners > 1:
                s = s.at[1].set(-1.0)
            signs[k] = s * (h[k][None] > 0)
        u_parts.append(signs)
        fixed_parts.append(fc)
        labels += ["corner all +1", "corner all -1"][:sc.corners] + [
            f"random corner {j}" for j in range(2, sc.corners)]
    cat = lambda parts: jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *parts)
    u, fixed = cat(u_parts), cat(fixed_parts)
    state = opt.init(u)

    # 3. Projected gradient ascent, all starts in one batch.
    tc = time.perf_counter()
    gradient = gradient_program(scn, spec, sc, u, fixed, arrays)
    timing["compile_s"] += time.perf_counter() - tc
    if progress:
        print(f"compiled the gradient step ({S_} starts) in {time.perf_counter() - tc:.1f} s",
              flush=True)
    hist = {"metric": [], "score": [], "status": [], "surrogate": []}
    points, auxes = [], []
    t0 = time.perf_counter()
    for it in range(sc.iterations + 1):
        points.append(jax.device_get(u))
        if it < sc.iterations:
            sur, aux, g = gradient(u, fixed, arrays)
            u, state = update(u, state, g)
            hist["surrogate"].append(np.asarray(sur))
        else:  # the final points: forward only
            aux = compiled_fwd(jax.vmap(lambda u_: to_variates(u_, c, h))(u), fixed, arrays)
        aux = jax.device_get(aux)
        auxes.append(aux)
        for k in ("metric", "score", "status"):
            hist[k].append(np.asarray(aux[k]))
        if progress:
            print(f"  iteration {it}: max {sc.metric} {np.max(hist['score'][-1]):.6g} "
                  f"(best so far {np.max(hist['score']):.6g})", flush=True)
    timing["search_s"] = time.perf_counter() - t0
    hist = {k: np.stack(v) for k, v in hist.items()}

    # The worst plant found (score: stopped ranks first).
    it_b, s_b = np.unravel_index(np.argmax(hist["score"]), hist["score"].shape)
    u_b = _index(points[it_b], s_b)
    v_b = {**{k: np.asarray(x) for k, x in to_variates(u_b, c, h).items()},
           **{k: np.asarray(x[s_b]) for k, x in fixed.items()}}
    aux_b = _index(auxes[it_b], s_b)
    best = {"start": int(s_b), "start_label": labels[s_b], "iteration": int(it_b),
            "metric": float(aux_b["metric"]), "score": float(aux_b["score"]),
            "status": int(aux_b["status"]), "u": {k: np.asarray(x) for k, x in u_b.items()},
            "variates": v_b, "metrics": {k: float(x) for k, x in aux_b["metrics"].items()},
            "traces": {k: np.asarray(x) for k, x in aux_b["traces"].items()}}
    best["plant"], best["m1"], best["m2"] = _plant_and_eigen_bounds(scn, spec, v_b, sc.seed)
    best["theorem"] = uub.sample_theorem(scn, cfg, best["m1"], best["m2"],
                                         best["metrics"]["z0"], best["traces"]["z"])
    return {"config": dataclasses.asdict(sc), "rollouts": sc.rollouts, "starts": labels,
            "history": hist, "random": {"metric": rand_metric, "score": rand_score,
                                        "status": rand_status, "n": R},
            "best": best, "timing": timing, "cfg": cfg,
            "box": {"centre": {k: np.asarray(x) for k, x in c.items()},
                    "half_width": {k: np.asarray(x) for k, x in h.items()}}}


def _plant_and_eigen_bounds(scn, spec, v, seed):
    """The worst plant's parameters and its ``m1, m2`` estimated as the Monte Carlo does
    (:func:`jaxrobust.uub.mass_bounds`)."""
    vv = {k: jnp.asarray(x) for k, x in v.items()}
    plant, _, init = perturb.apply(spec, vv, scn.model, scn.disturbance, scn.init)
    m1, m2 = jax.jit(lambda p, q0: uub.mass_bounds(p, scn.model, q0, seed))(plant, init.q)
    params = {"mass": np.asarray(plant.mass), "com": np.asarray(plant.com),
              "inertia": np.asarray(plant.inertia), "armature": np.asarray(plant.armature),
              "payload_mass": np.asarray(plant.payload_mass)}
    return params, float(m1), float(m2)


def reference(metric: str, best: dict, scn) -> dict:
    """What the metric is compared against: Theorem 1's bound (``z_sup``, ``e_p_max``),
    (29)'s threshold 1 (``assumption_ratio_max``) or the largest torque limit."""
    if metric in ("z_sup", "e_p_max", "e_p_rms"):
        return {"name": "Theorem 1 bound at T_s (worst plant)",
                "value": best["theorem"]["bound_at_Ts"]}
    if metric == "assumption_ratio_max":
        return {"name": "(29) holds while the ratio <= 1", "value": 1.0}
    if metric == "tracking_cost":
        return {"name": "none (int ||e_p||^2 dt has no bound of its own)", "value": float("nan")}
    return {"name": "largest torque limit", "value": float(np.max(np.asarray(scn.plant.tau_max)))}


def summarise(res: dict, scn, spec) -> dict:
    """``summary.json``: the worst plant against random sampling at equal rollouts and the
    theorem's bound."""
    sc = res["config"]
    hist, rnd, best = res["history"], res["random"], res["best"]
    start_scores = hist["score"][0]
    rs = rnd["score"]
    out = {
        "metric": sc["metric"], "config": sc, "perturbation": spec.describe(),
        "robot": scn.model.name, "task": scn.controller.task,
        "rollout": {"dt": res["cfg"].dt, "duration": res["cfg"].duration,
                    "settle_time": res["cfg"].settle_time},
        "rollouts": res["rollouts"],
        "starts": [{"label": lab, "start": float(hist["score"][0, j]),
                    "best": float(np.max(hist["score"][:, j])),
                    "final": float(hist["score"][-1, j])}
                   for j, lab in enumerate(res["starts"])],
        "search_max": best["score"], "search_max_metric": best["metric"],
        "start_max": float(np.max(start_scores)),
        "worst": {k: best[k] for k in ("start_label", "iteration", "metric", "status")},
        "random": {"n": int(rnd["n"]), "max": float(np.max(rs)),
                   "argmax_sample": int(np.argmax(rs)),
                   "stopped": int(np.sum(~np.isfinite(rs))),
                   "quantiles": stats.quantiles(rnd["metric"][np.isfinite(rs)])},
        "theorem": {k: v for k, v in best["theorem"].items() if k != "bound_t"},
        "reference": reference(sc["metric"], best, scn),
        "timing": res["timing"],
    }
    if sc["random_comparison"]:
        out["search_beats_random"] = bool(best["score"] > np.max(rs))
        out["search_over_random"] = best["score"] / float(np.max(rs))
    out["search_over_reference"] = best["score"] / out["reference"]["value"]
    return out
