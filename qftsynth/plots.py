"""Figures: Nichols chart with bounds and loop, templates, closed-loop
magnitudes of the family against the spec bounds, family step responses.

Computing and plotting are separate: every function takes results
(Bounds, Templates, Report, …) and an optional matplotlib ``ax``, draws, and
returns the axes. matplotlib is imported here only.
"""

from __future__ import annotations

import numpy as np

from .bounds import Bounds
from .templates import Templates
from .tf import ZPK

__all__ = [
    "plot_nichols",
    "plot_templates",
    "plot_closed_loop",
    "plot_steps",
    "nominal_loop",
]


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"
                                                 ) and not _interactive():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _interactive() -> bool:
    import sys

    return hasattr(sys, "ps1") or "ipykernel" in sys.modules


def _colors(n: int):
    plt = _plt()
    cmap = plt.get_cmap("viridis")
    return [cmap(x) for x in np.linspace(0.0, 0.9, max(n, 1))]


def nominal_loop(p0: np.ndarray, g: ZPK, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mag_db, unwrapped phase_deg) of L0 = P0·G on ``omega``."""
    l0 = p0 * g.freqresp(omega)
    return 20 * np.log10(np.abs(l0)), np.rad2deg(np.unwrap(np.angle(l0)))


def plot_nichols(bounds: Bounds, *, loop: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                 loop_label: str = "nominal loop L0", spec: str | None = None, ax=None,
                 mag_range: tuple[float, float] | None = None, title: str | None = None):
    """Bounds on a Nichols chart (M-circle grid), optionally with the nominal loop.

    Parameters
    ----------
    bounds : Bounds
    loop : (omega, mag_db, phase_deg), optional
        The nominal loop on a dense grid; design frequencies are marked.
    spec : str, optional
        Plot one spec's bound instead of the intersection.
    """
    import control

    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(9, 7))
    colors = _colors(bounds.omega.size)
    phase = bounds.phase_deg
    table_all = bounds.forbidden if spec is None else \
        bounds.spec_forbidden[bounds.spec_names.index(spec)]
    finite = table_all[np.isfinite(table_all)]
    lo_plot, hi_plot = (np.percentile(finite, 1) - 10, np.percentile(finite, 99) + 10) \
        if finite.size else (-40.0, 60.0)
    if mag_range is not None:
        lo_plot, hi_plot = mag_range
    if loop is not None:
        lo_plot = min(lo_plot, float(np.nanmin(loop[1])) if np.isfinite(loop[1]).any()
                      else lo_plot)
        hi_plot = max(hi_plot, float(np.nanpercentile(loop[1], 90)))
        lo_plot = max(lo_plot, -160.0)
        hi_plot = min(hi_plot, 220.0)
    ph_min, ph_max = -360.0, 0.0
    if loop is not None:
        ph_min = min(ph_min, 360.0 * np.floor(float(np.nanmin(loop[2])) / 360.0))
        ph_max = max(ph_max, 360.0 * np.ceil(float(np.nanmax(loop[2])) / 360.0))
    for j, w in enumerate(bounds.omega):
        table = table_all[j]
        for shift in np.arange(ph_min, ph_max, 360.0):
            ph = phase + 360.0 + shift
            for k in range(table.shape[1]):
                for edge in (0, 1):
                    y = table[:, k, edge].copy()
                    y[~np.isfinite(y)] = np.nan
                    label = f"ω = {w:g}" if (k == 0 and edge == 1 and shift == ph_min) else None
                    ax.plot(ph, y, color=colors[j], lw=1.2, label=label)
    try:
        control.nichols_grid(ax=ax, cl_mags=np.array([-20, -12, -6, -3, -1, 0, 1, 2, 3, 6]),
                             line_style=":")
    except Exception:  # noqa: BLE001 - the grid is decoration; never fail a report on it
        pass
    if loop is not None:
        w_loop, mag, ph = loop
        ax.plot(ph, mag, color="crimson", lw=1.6, label=loop_label)
        for j, w in enumerate(bounds.omega):
            idx = int(np.argmin(np.abs(np.log(w_loop / w))))
            ax.plot(ph[idx], mag[idx], "o", color=colors[j], mec="crimson", ms=7)
    ax.set_xlim(ph_min, ph_max)
    ax.set_ylim(lo_plot, hi_plot)
    ax.set_xlabel("open-loop phase [deg]")
    ax.set_ylabel("open-loop magnitude [dB]")
    ax.set_title(title or ("QFT bounds" if spec is None else f"QFT bounds: {spec}"))
    ax.legend(loc="best", fontsize=7, ncol=2)
    ax.grid(False)
    return ax


def plot_templates(templates: Templates, *, ax=None, title: str | None = None):
    """Plant templates on the Nichols plane, one colour per frequency, nominal marked."""
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(9, 7))
    colors = _colors(templates.omega.size)
    mag = templates.mag_db()
    ph = templates.phase_deg()
    for j, w in enumerate(templates.omega):
        ax.plot(ph[:, j], mag[:, j], ".", ms=2, color=colors[j], label=f"ω = {w:g}")
        ax.plot(ph[templates.nominal_index, j], mag[templates.nominal_index, j], "k*", ms=9)
    ax.plot([], [], "k*", label="nominal plant")
    ax.set_xlabel("phase [deg]")
    ax.set_ylabel("magnitude [dB]")
    ax.set_title(title or f"Plant templates ({templates.n_plants} plants; {templates.sampling})")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, alpha=0.3)
    return ax


def plot_closed_loop(report, spec: str, *, ax=None, title: str | None = None):
    """Constrained closed-loop magnitude of the family (envelope and a few plants)
    against the spec's bound(s), in dB over the check grid."""
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(9, 5))
    env = report.envelopes[spec]
    w = report.omega
    curves = report.curves[spec]
    for c in curves:
        ax.semilogx(w, 20 * np.log10(c), color="0.6", lw=0.5, alpha=0.6)
    ax.fill_between(w, 20 * np.log10(env["min"]), 20 * np.log10(env["max"]), color="tab:blue",
                    alpha=0.25, label=f"family envelope ({report.n_plants} plants)")
    active = env["active"]
    ub = np.where(active, 20 * np.log10(env["bound"]), np.nan)
    ax.semilogx(w, ub, "r--", lw=1.6, label="upper bound")
    if env.get("lower") is not None:
        lb = np.where(active, 20 * np.log10(env["lower"]), np.nan)
        ax.semilogx(w, lb, "g--", lw=1.6, label="lower bound")
    check = report.check(spec)
    if np.isfinite(check.at_frequency):
        ax.axvline(check.at_frequency, color="k", lw=0.6, ls=":")
    ax.set_xlabel("ω [rad/s]")
    ax.set_ylabel("magnitude [dB]")
    from .verify import _fmt_db

    ax.set_title(title or f"{spec}: worst excess {_fmt_db(check.worst_excess_db)} dB at "
                 f"ω = {check.at_frequency:.4g} rad/s")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    finite = np.concatenate([x[np.isfinite(x)] for x in (20 * np.log10(env["max"]), ub)])
    if finite.size:
        ax.set_ylim(max(np.min(20 * np.log10(env["min"][np.isfinite(env["min"]) &
                                                           (env["min"] > 0)]), initial=-120),
                        np.max(finite) - 150), np.max(finite) + 10)
    return ax


def plot_steps(report, *, axes=None, title: str | None = None):
    """Step responses y(t) and control effort u(t) of the family."""
    plt = _plt()
    if axes is None:
        _, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    step = report.step
    t = step.t
    for k, y in enumerate(step.curves_y):
        axes[0].plot(t, y, color="tab:blue" if k else "k", lw=0.6 if k else 1.6, alpha=0.6 if k
                     else 1.0)
    axes[0].axhline(1.2, color="r", ls="--", lw=0.8, label="+20 %")
    axes[0].axhspan(0.95, 1.05, color="g", alpha=0.1, label="±5 %")
    axes[0].set_ylabel("y (unit step)")
    axes[0].legend(fontsize=8)
    axes[0].set_title(title or f"Family step responses ({step.overshoot_pct.size} stable plants;"
                      f" max overshoot {np.nanmax(step.overshoot_pct):.1f} %)")
    if step.curves_u.size:
        for k, u in enumerate(step.curves_u):
            axes[1].plot(t, u, color="tab:orange" if k else "k", lw=0.6 if k else 1.6,
                         alpha=0.6 if k else 1.0)
        axes[1].set_ylabel("u (control effort)")
    else:
        axes[1].text(0.5, 0.5, "control effort unbounded (improper controller)",
                     transform=axes[1].transAxes, ha="center")
    axes[1].set_xlabel("t [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    return axes
