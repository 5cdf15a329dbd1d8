"""Figures (PNG) for simulations, self-motion comparisons, Monte Carlo studies and tuning.

Only this module imports matplotlib (with the non-interactive Agg backend).
Every function takes plain NumPy data and a path, and returns the path.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def position_errors(traces, path, title="Position errors (cf. the paper's Fig. 1)"):
    t = traces["t"]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for i, lab in enumerate("xyz"):
        ax.plot(t, 1e3 * traces["e_p_vec"][:, i], label=f"$e_{{p,{lab}}}$")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error [mm]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(ncol=3)
    return _save(fig, path)


def orientation_errors(traces, path, title="Orientation errors (cf. the paper's Fig. 2)"):
    t = traces["t"]
    e = traces["e_phi_vec"]
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(7, 4.8), sharex=True)
    a0.plot(t, e[:, 0], color="k")
    a0.set_ylabel(r"$e_\eta$ (-> 1)")
    a0.grid(alpha=0.3)
    a0.set_title(title)
    for i in range(3):
        a1.plot(t, e[:, 1 + i], label=rf"$e_{{\varepsilon,{i + 1}}}$")
    a1.set_ylabel(r"$e_\varepsilon$ (-> 0)")
    a1.set_xlabel("t [s]")
    a1.grid(alpha=0.3)
    a1.legend(ncol=3)
    return _save(fig, path)


def torques(traces, path, tau_max=None, title="Joint torques (cf. the paper's Fig. 3)"):
    t = traces["t"]
    tau = traces["tau"]
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for i in range(tau.shape[1]):
        line, = ax.plot(t, tau[:, i], label=rf"$\tau_{i + 1}$")
        if tau_max is not None and np.isfinite(tau_max[i]):
            ax.axhline(tau_max[i], color=line.get_color(), ls=":", lw=0.8)
            ax.axhline(-tau_max[i], color=line.get_color(), ls=":", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("torque [N m]")
    ax.set_title(title + ("; dotted: limits" if tau_max is not None else ""))
    ax.grid(alpha=0.3)
    ax.legend(ncol=tau.shape[1])
    return _save(fig, path)


def robustness(traces, path, title="Composite error and assumption (29)"):
    t = traces["t"]
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(7, 4.8), sharex=True)
    a0.semilogy(t, np.maximum(traces["z"], 1e-16), label=r"$\|z_q\|$")
    a0.semilogy(t, np.maximum(traces["r_q"], 1e-16), label=r"$\|r_q\|$")
    a0.semilogy(t, np.maximum(traces["e_N"], 1e-16), label=r"$\|e_N\|$")
    a0.set_title(title)
    a0.grid(alpha=0.3)
    a0.legend()
    a1.plot(t, traces["ratio29"], color="C3")
    a1.axhline(1.0, color="k", ls="--", lw=0.8)
    a1.set_ylabel(r"$\|W\tilde\theta+\xi_{rq}\| / \rho_q$")
    a1.set_xlabel("t [s]")
    a1.grid(alpha=0.3)
    return _save(fig, path)


def self_motion(on, off, path, robot=""):
    """Criteria on vs off: position error, manipulability, joint-limit margin."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for tr, lab, ls in ((on, "self-motion on", "-"), (off, "off (k = 0)", "--")):
        t = tr["t"]
        axes[0].semilogy(t, np.maximum(tr["e_p"], 1e-16), ls=ls, label=lab)
        axes[1].plot(t, tr["manipulability"], ls=ls, label=lab)
        margin = np.min(np.minimum(tr["q"] - tr["q_min"], tr["q_max"] - tr["q"]), axis=1)
        axes[2].plot(t, np.degrees(margin), ls=ls, label=lab)
    axes[0].set_ylabel(r"$\|e_p\|$ [m]")
    axes[1].set_ylabel("manipulability")
    axes[2].set_ylabel("joint-limit margin [deg]")
    axes[2].set_xlabel("t [s]")
    axes[0].set_title(f"Self-motion criteria on vs off {robot}")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend()
    return _save(fig, path)


def _band(ax, t, x, label="", band=True):
    """Median, 5-95 % band (``band``) and (dotted) max over the rows of ``x (n_samples, n_t)``."""
    x = np.where(np.isfinite(x), x, np.nan)
    q05, q50, q95 = np.nanpercentile(x, [5, 50, 95], axis=0)
    pre = f"{label} " if label else ""
    line, = ax.plot(t, np.maximum(q50, 1e-16), label=f"{pre}median")
    if band:
        ax.fill_between(t, np.maximum(q05, 1e-16), np.maximum(q95, 1e-16), alpha=0.3,
                        color=line.get_color(), label=f"{pre}5-95 %")
    ax.plot(t, np.maximum(np.nanmax(x, axis=0), 1e-16), ":", color=line.get_color(), lw=0.8,
            label=f"{pre}max")


def envelopes(t, series: dict, path, title="Error envelopes over samples", groups=None,
              bands=True):
    """``series[name] = (n_samples, n_t)``: median, 5-95 % band and max over samples.

    ``groups = {label: series}`` instead draws several sets (e.g. before / after tuning)
    on the same axes, one colour each; ``bands=False`` leaves out the 5-95 % bands (many
    groups)."""
    groups = {"": series} if groups is None else groups
    names = list(next(iter(groups.values())))
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.6 * len(names)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=True):
        for label, ser in groups.items():
            _band(ax, t, ser[name], label=label, band=bands)
        ax.set_yscale("log")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(ncol=3, fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def histogram(x, path, marks: dict | None = None, xlabel="", title="", log=True):
    x = np.asarray(x)
    x = x[np.isfinite(x)]
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    if x.size:
        bins = (np.logspace(np.log10(max(x.min(), 1e-12)), np.log10(max(x.max(), 1e-11)), 40)
                if log and x.min() > 0 else 40)
        ax.hist(x, bins=bins, color="C0", alpha=0.8)
        if log and x.min() > 0:
            ax.set_xscale("log")
    for i, (lab, v) in enumerate((marks or {}).items()):
        if np.isfinite(v):
            ax.axvline(v, color=f"C{i + 1}", ls="--", label=f"{lab} = {v:.3g}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("samples")
    ax.set_title(title)
    if marks:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def scatter(x, y, path, xlabel="", ylabel="", title="", color=None, clabel="", diagonal=True):
    fig, ax = plt.subplots(figsize=(5.5, 4.6))
    sc = ax.scatter(x, y, c=color, s=8, cmap="viridis")
    if color is not None:
        fig.colorbar(sc, ax=ax, label=clabel)
    if diagonal:
        fin = np.isfinite(x) & np.isfinite(y) & (np.asarray(x) > 0) & (np.asarray(y) > 0)
        if fin.any():
            lo = min(np.min(np.asarray(x)[fin]), np.min(np.asarray(y)[fin]))
            hi = max(np.max(np.asarray(x)[fin]), np.max(np.asarray(y)[fin]))
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="y = x")
            ax.legend()
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def bars(names, values, path, xlabel="", title=""):
    fig, ax = plt.subplots(figsize=(6.5, 0.3 * len(names) + 1.5))
    order = np.argsort(np.abs(values))
    ax.barh(np.asarray(names)[order], np.asarray(values)[order], color="C0")
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="x")
    return _save(fig, path)


def against_bound(t, z, bound, labels, path, title="||z_q(t)|| against Theorem 1's bound(t)"):
    """``z, bound (k, n_t)``: each of ``k`` samples' ``||z_q(t)||`` (solid) with its own
    ``bound(t)`` (dashed, same colour), ``labels`` one per sample; log scale."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for j, lab in enumerate(labels):
        line, = ax.semilogy(t, np.maximum(z[j], 1e-16), lw=1.2, label=lab)
        ax.semilogy(t, np.maximum(bound[j], 1e-16), "--", lw=0.9, color=line.get_color())
    ax.plot([], [], "k--", lw=0.9, label="bound(t), same colour")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$\|z_q(t)\|$")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, path)


def curves(x, ys: dict, path, xlabel="", ylabel="", title="", logx=False, logy=False):
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for lab, y in ys.items():
        ax.plot(x, y, marker="o", label=lab)
    if logx:
        ax.set_xscale("log")
        # label the swept values themselves, not log minor ticks (they overlap)
        ax.set_xticks(np.asarray(x, float))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xticklabels([f"{v:g}" for v in np.asarray(x, float)])
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def search_history(scores, path, random_max=None, random_n=None, reference=None, ylabel="",
                   title="Worst-case search"):
    """``scores (iterations + 1, starts)``: each start's true metric per iteration (thin),
    the best so far over all starts (thick), random sampling's maximum and a reference
    (e.g. Theorem 1's bound) as horizontal lines. A stopped sample (``inf``) is drawn at
    the top edge as a cross."""
    s = np.asarray(scores, float)
    it = np.arange(s.shape[0])
    fin = s[np.isfinite(s)]
    fig, ax = plt.subplots(figsize=(7, 4))
    for j in range(s.shape[1]):
        ax.plot(it, np.where(np.isfinite(s[:, j]), s[:, j], np.nan), color="0.6", lw=0.8,
                label="each start" if j == 0 else None)
    best = np.maximum.accumulate(np.max(np.where(np.isfinite(s), s, np.nan), axis=1))
    ax.plot(it, best, color="C0", lw=2, label="search: best so far")
    if random_max is not None and np.isfinite(random_max):
        ax.axhline(random_max, color="C1", ls="--",
                   label=f"random sampling max ({random_n} rollouts) = {random_max:.3g}")
    if reference is not None and np.isfinite(reference["value"]):
        ax.axhline(reference["value"], color="C3", ls=":",
                   label=f"{reference['name']} = {reference['value']:.3g}")
    if (~np.isfinite(s)).any() and fin.size:
        r, c = np.nonzero(~np.isfinite(s))
        ax.plot(r, np.full(len(r), fin.max()), "rx", label="stopped")
    if fin.size and fin.min() > 0:
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def worst_case_traces(traces, bound_t, path, title="Worst plant found"):
    """Scalar traces of one rollout: ``||z_q||`` with Theorem 1's ``bound(t)``, ``||e_p||``,
    the (29) ratio and the peak torque, against ``traces["t"]``."""
    t = traces["t"]
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    a0, a1, a2 = axes
    a0.semilogy(t, np.maximum(traces["z"], 1e-16), label=r"$\|z_q\|$")
    a0.semilogy(t, np.maximum(bound_t, 1e-16), "k--", lw=0.8, label="Theorem 1 bound(t)")
    a0.semilogy(t, np.maximum(traces["e_p"], 1e-16), label=r"$\|e_p\|$ [m]")
    a0.set_title(title)
    a1.plot(t, traces["ratio29"], label=r"$\|W\tilde\theta + \xi\| / \rho$ (29)")
    a1.axhline(1.0, color="k", ls=":", lw=0.8)
    a2.plot(t, traces["tau_max"], label=r"$\max_i |\tau_i|$ [N m]")
    a2.set_xlabel("t [s]")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    return _save(fig, path)
