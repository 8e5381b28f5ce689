"""Figures of a multi-loop check, drawn from a :class:`MultiLoopReport` (and each
loop's :class:`~qftsynth.synthesis.mlbounds.LoopBounds`).

* :func:`plot_loop_bounds`: one loop's QFT bounds at the design frequencies with
  every other loop fixed at the design (every spec entry as a bound on that loop,
  :mod:`qftsynth.synthesis.mlbounds`) and its nominal loop q_k0·g_k, on the SISO
  Nichols chart of :func:`qftsynth.io.plots.plot_nichols`;
* :func:`plot_loop_nichols`: one loop's L_i(jω) with the other loops closed, on a
  Nichols chart, the family (the kept plants) and the nominal plant, with the
  contours of the specs that bound that loop's |1/(1 + L_i)| or |L_i/(1 + L_i)|;
* :func:`plot_matrix`: one closed-loop matrix (S, T, S·P, G·S, T·F) as a grid of
  subplots, each entry's magnitude over the plants against its bounds
  (:func:`matrix_envelope`: T·F's as |T_ij|·|f_j|, as the check reads it);
* :func:`plot_step_matrix`: the step responses of the outputs to one kind of
  input (references, output or input disturbances) as a grid of subplots.

Each takes results computed in :mod:`qftsynth.analysis.multiloop` (or
:mod:`qftsynth.synthesis.mlbounds`) and axes (or makes a figure) and returns the
figure.
"""

from __future__ import annotations

import math
import textwrap

import numpy as np

from ..analysis.mimoloop import prefilter_responses
from ..analysis.mlcertificate import MultiLoopReport
from ..model.design import MultiDesign
from ..model.multiloop import MultiLoopProblem
from ..mpl import pyplot
from ..synthesis.mlbounds import LoopBounds
from .plots import plot_nichols

__all__ = ["plot_loop_bounds", "plot_loop_nichols", "plot_matrix", "plot_step_matrix",
           "loop_contours", "matrix_envelope", "MATRIX_TITLES"]

MATRIX_TITLES = {"S": "S = (I + PG)⁻¹", "T": "T = PG(I + PG)⁻¹", "SP": "S·P", "GS": "G·S",
                 "TF": "T·F", "T:outer": "outer |L/(1+L)|, inner closed",
                 "T:inner": "inner |L/(1+L)|, outer closed",
                 "T:outer:open": "outer |L/(1+L)|, inner open",
                 "T:inner:open": "inner |L/(1+L)|, outer open"}


_CASCADE_TITLES = {"S": "y_outer/d (output disturbance)", "SP": "y_outer/d_in (input "
                   "disturbance)", "GS": "u/r (control effort)", "TF": "y_outer/r (tracking)"}


def _title(problem: MultiLoopProblem, key: str) -> str:
    if problem.cascade is not None and key in _CASCADE_TITLES:
        return _CASCADE_TITLES[key]
    return MATRIX_TITLES.get(key, key)


def _db(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return 20.0 * np.log10(np.abs(x))


def loop_contours(problem: MultiLoopProblem, loop: int) -> list[tuple[str, str, float]]:
    """The constant bounds on loop ``loop``'s own closed-loop functions: (label,
    "S" or "T", bound) for |1/(1 + L)| ≤ bound and |L/(1 + L)| ≤ bound."""
    out = []
    for sp in problem.specs:
        w = sp.spec.bound
        if w.zeros.size or w.poles.size or sp.kind == "tracking":
            continue
        if problem.cascade is None:
            if (loop, loop) not in sp.entries or sp.matrix not in ("S", "T"):
                continue
            which = sp.matrix
        else:
            label = problem.loop_labels[loop]
            if sp.matrix == f"T:{label}":
                which = "T"
            elif sp.matrix == "S" and label == "outer":
                which = "S"
            else:
                continue
        out.append((sp.name, which, abs(w.gain)))
    return out


_SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")
# a cascade's loop plants (synthesis.cascade.outer_problem, inner_with_outer_problem)
_CASCADE_LOOPS = {"outer": ("L = g1·q, q = g2·p_o/(1 + g2·p_i)", "the inner loop closed by g2"),
                  "inner": ("L = g2·(p_i + g1·p_o)", "the outer controller g1 in place")}


def plot_loop_bounds(problem: MultiLoopProblem, lb: LoopBounds, omega: np.ndarray, *,
                     design: str = "", ax=None, max_shown: int = 8):
    """Loop ``lb.loop``'s QFT bounds at the design frequencies (every spec entry as a
    bound on g_k with every other loop fixed at the design) and its nominal loop
    q_k0·g_k on the dense grid ``omega`` [rad/s], on the SISO Nichols chart
    (:func:`qftsynth.io.plots.plot_nichols`: each bound labelled with its ω, the
    loop's point at that ω in the same colour, the forbidden side hatched). The
    design meets every entry at a design frequency for the template plants when the
    point lies outside that frequency's bound."""
    plt = pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(10, 7.5))
    w = np.asarray(omega, dtype=float)
    l0 = lb.nominal_loop(w)
    with np.errstate(divide="ignore"):
        mag = 20.0 * np.log10(np.abs(l0))
    ph = np.rad2deg(np.unwrap(np.angle(l0)))
    if problem.cascade is None:
        k = str(lb.loop + 1).translate(_SUB)
        others = [str(j + 1) for j in range(problem.n_loops) if j != lb.loop]
        plural = "s" if len(others) > 1 else ""
        label = (f"nominal loop L{k} = q{k}·g{k} (q{k}: loop {lb.loop + 1}'s plant with "
                 f"loop{plural} {', '.join(others)} closed)")
        closed = "every other loop closed"
    else:
        formula, closed = _CASCADE_LOOPS[lb.label]
        label = f"nominal loop {formula}"
    title = (f"{problem.name}, {lb.label}: QFT bounds of every spec entry with {closed}"
             + (f" ('{design}', khf {lb.khf_db:.2f} dB)" if design else ""))
    plot_nichols(lb.bounds, loop=(w, mag, ph), loop_label=label, ax=ax,
                 given_omega=problem.design_omega, max_shown=max_shown, title=title)
    return ax.figure


def plot_loop_nichols(problem: MultiLoopProblem, report: MultiLoopReport, loop: int, *,
                      ax=None):
    """Nichols chart of loop ``loop``: L_i with the other loops closed for the kept
    plants (grey) and the nominal (black), the design frequencies marked, and the
    contours of its constant |S_ii| and |T_ii| bounds (the region the loop must
    avoid shaded)."""
    plt = pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(8.5, 6.5))
    loops = report.loops.loops[:, :, loop]
    omega = report.omega
    mag = _db(loops)
    phase = np.rad2deg(np.unwrap(np.angle(loops), axis=1))
    # each curve on the branch where its gain crossover lies within (-360, 0) deg, so
    # that the critical point it must avoid is at -180 deg
    cross = [_crossing(m) for m in mag]
    shift = 360.0 * np.round((phase[np.arange(len(cross)), cross] + 180.0) / 360.0)
    phase = phase - np.nan_to_num(shift)[:, None]
    finite = np.isfinite(mag) & np.isfinite(phase)
    lo_db = max(-40.0, float(np.nanmin(np.where(finite, mag, np.nan))) - 3)
    hi_db = min(80.0, float(np.nanmax(np.where(finite, mag, np.nan))) + 3)
    ph_lo = min(-360.0, float(np.nanmin(np.where(finite, phase, np.nan))))
    ph_hi = max(0.0, float(np.nanmax(np.where(finite, phase, np.nan))))
    ph_lo, ph_hi = max(ph_lo, -720.0), min(ph_hi, 180.0)
    for k in range(1, loops.shape[0]):
        ax.plot(phase[k], mag[k], color="0.7", lw=0.7, zorder=1)
    ax.plot(phase[0], mag[0], color="k", lw=1.8, zorder=3,
            label=f"nominal plant ({_params(report, report.loops.plant_rows[0])})")
    if loops.shape[0] > 1:
        ax.plot([], [], color="0.7", lw=0.7, label=f"{loops.shape[0] - 1} more plants")
    for w in problem.design_omega:
        j = int(np.argmin(np.abs(np.log(omega / w))))
        if finite[0, j] and lo_db <= mag[0, j] <= hi_db:
            ax.plot(phase[0, j], mag[0, j], "o", ms=4, color="tab:blue", zorder=4)
            ax.annotate(f"{w:g}", (phase[0, j], mag[0, j]), textcoords="offset points",
                        xytext=(4, 3), fontsize=7, color="tab:blue")
    _draw_contours(ax, loop_contours(problem, loop), ph_lo, ph_hi, lo_db, hi_db)
    for centre in np.arange(-180.0 + 360.0 * math.floor((ph_lo + 180) / 360),
                            ph_hi + 1, 360.0):
        ax.plot(centre, 0.0, "r+", ms=10, mew=1.5, zorder=5)
    ax.set_xlim(ph_lo, ph_hi)
    ax.set_ylim(lo_db, hi_db)
    ax.set_xlabel("phase of L [deg]")
    ax.set_ylabel("|L| [dB]")
    ax.grid(True, alpha=0.3)
    label = problem.loop_labels[loop]
    others = "the inner loop closed" if label == "outer" else (
        "the outer loop closed" if label == "inner" else "every other loop closed")
    ax.set_title(f"{problem.name}: {label}, L with {others} ('{report.design}', "
                 f"khf {report.khf_db[loop]:.2f} dB)", fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    return ax.figure


def _crossing(mag: np.ndarray) -> int:
    """The index of the last 0 dB crossing (downwards), else of the largest |L|."""
    above = mag >= 0.0
    k = np.flatnonzero(above[:-1] & ~above[1:])
    return int(k[-1]) if k.size else int(np.nanargmax(np.where(np.isfinite(mag), mag, -np.inf)))


def _draw_contours(ax, contours, ph_lo, ph_hi, lo_db, hi_db) -> None:
    """|1/(1+L)| = bound and |L/(1+L)| = bound on the Nichols grid, the inside (where
    the bound is exceeded) shaded."""
    ph = np.linspace(ph_lo, ph_hi, 721)
    db = np.linspace(lo_db, hi_db, 400)
    pp, dd = np.meshgrid(np.deg2rad(ph), db)
    loop = 10.0 ** (dd / 20.0) * np.exp(1j * pp)
    colors = ["tab:red", "tab:purple", "tab:orange", "tab:green"]
    with np.errstate(all="ignore"):
        s = np.abs(1.0 / (1.0 + loop))
        t = np.abs(loop / (1.0 + loop))
    for k, (name, which, bound) in enumerate(contours):
        field = s if which == "S" else t
        c = colors[k % len(colors)]
        ax.contourf(ph, db, field, levels=[bound, np.inf], colors=[c], alpha=0.12, zorder=0)
        ax.contour(ph, db, field, levels=[bound], colors=[c], linewidths=1.2, zorder=2)
        text = "|1/(1+L)|" if which == "S" else "|L/(1+L)|"
        ax.plot([], [], color=c, lw=1.2, label=f"{name}: {text} = {bound:g}")


def _params(report: MultiLoopReport, row: int) -> str:
    return ", ".join(f"{k}={v:.4g}" for k, v in zip(report.names, report.parameters[row],
                                                     strict=True)) or "fixed plant"


def matrix_envelope(problem: MultiLoopProblem, report: MultiLoopReport, key: str,
                    design: MultiDesign | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(max, min) over the plants of every entry's magnitude of one closed-loop
    quantity, each (n_freq, rows, columns). T·F, which the check reads as |T_ij|·|f_j|
    (its tracking rows compare |t_ii|·|f_i| with the band), is T's envelope with each
    column scaled by |f_j(jω)| of ``design``'s prefilters (F = 1 without a design)."""
    env = report.matrix_envelopes
    if key in env or key != "TF":
        return env[key]
    hi, lo = env["T:outer" if problem.cascade is not None else "T"]
    n_refs = hi.shape[2]
    f = np.ones((n_refs, report.omega.size))
    if design is not None:
        f = np.abs(prefilter_responses(problem, design, report.omega))
    scale = f.T[:, None, :]
    return hi * scale, lo * scale


def plot_matrix(problem: MultiLoopProblem, report: MultiLoopReport, key: str | list[str],
                *, design: MultiDesign | None = None):
    """One closed-loop matrix as a grid of subplots: in each, the entry's magnitude
    over the plants (the band between its smallest and largest) and the bound of
    every spec on that entry (dashed, inside its band), the worst excess marked. A
    list of keys (a cascade's scalar quantities) gives one subplot per key. T·F's
    entries are |T_ij|·|f_j| with ``design``'s prefilters (:func:`matrix_envelope`)."""
    plt = pyplot()
    keys = [key] if isinstance(key, str) else list(key)
    envelopes = {k: matrix_envelope(problem, report, k, design) for k in keys}
    if len(keys) == 1:
        hi = envelopes[keys[0]][0]
        cells = [(keys[0], i, j) for i in range(hi.shape[1]) for j in range(hi.shape[2])]
        rows, cols = hi.shape[1], hi.shape[2]
    else:
        cells = [(k, 0, 0) for k in keys]
        cols = 2
        rows = math.ceil(len(cells) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols + 0.6, 2.9 * rows + 0.8),
                             squeeze=False, sharex=True)
    omega = report.omega
    specs = {}
    for ref, check in zip(report.refs, report.checks, strict=True):
        sp = problem.specs[ref.spec]
        cell = (sp.matrix, *(ref.entry if ref.entry is not None else (0, 0)))
        specs.setdefault(cell, []).append((sp, check))
    for n, cell in enumerate(cells):
        ax = axes[n // cols, n % cols]
        k, i, j = cell
        hi, lo = envelopes[k]
        ax.fill_between(omega, _db(lo[:, i, j]), _db(hi[:, i, j]), color="tab:blue",
                        alpha=0.25, lw=0, label="over the plants")
        ax.semilogx(omega, _db(hi[:, i, j]), color="tab:blue", lw=0.8)
        for m, (sp, check) in enumerate(specs.get(cell, [])):
            _draw_bound(ax, sp, check, omega, m)
        label = f"({i + 1}, {j + 1})" if problem.cascade is None else ""
        ax.set_title(f"{_title(problem, k)} {label}".strip(), fontsize=9)
        ax.grid(True, which="both", alpha=0.25)
        if n % cols == 0:
            ax.set_ylabel("magnitude [dB]")
        ax.set_xlabel("ω [rad/s]")
        ax.legend(fontsize=6.5, loc="best")
    for n in range(len(cells), rows * cols):
        axes[n // cols, n % cols].set_visible(False)
    what = _title(problem, keys[0]) if len(keys) == 1 else "closed-loop quantities"
    fig.suptitle(f"{problem.name}: {what} of '{report.design}' over {report.n_plants} "
                 "plants", fontsize=11)
    return fig


def _draw_bound(ax, sp, check, omega, k) -> None:
    colors = ["tab:red", "tab:purple", "tab:orange", "tab:green"]
    c = colors[k % len(colors)]
    active = sp.spec.active(omega)
    up = np.where(active, _db(sp.spec.upper_mag(omega)), np.nan)
    if sp.kind == "tracking":
        f_note = " (|t_ii|·|f_i| against the band)"
        ax.semilogx(omega, up, "--", color=c, lw=1.2, label=f"{sp.name} upper{f_note}")
        low = np.where(active, _db(sp.spec.lower_mag(omega)), np.nan)
        ax.semilogx(omega, low, ":", color=c, lw=1.2, label=f"{sp.name} lower")
    else:
        ax.semilogx(omega, up, "--", color=c, lw=1.2,
                    label=f"{sp.name}: worst {check.worst_excess_db:+.2f} dB")
    if math.isfinite(check.at_frequency) and math.isfinite(check.worst_excess_db):
        j = int(np.argmin(np.abs(omega - check.at_frequency)))
        ax.plot(omega[j], up[j] + check.worst_excess_db if sp.kind != "tracking"
                else up[j], "v", color=c, ms=6)


def plot_step_matrix(report: MultiLoopReport, group: str, *, title: str = ""):
    """The step responses of the plant outputs (and controller outputs) to the inputs
    of one ``group``: ``"r"`` (references, through F), ``"d_out"`` (output
    disturbances) or ``"d_in"`` (input disturbances), one subplot per pair, the
    nominal plant in black, the other kept plants in grey."""
    plt = pyplot()
    st = report.steps
    if group != "r" and report.disturbance_steps is not None:
        st = report.disturbance_steps
    ins = [k for k, g in enumerate(st.groups) if g == group]
    outs = list(range(len(st.outputs)))
    fig, axes = plt.subplots(len(outs), len(ins), squeeze=False, sharex=True,
                             figsize=(max(7.0, 3.8 * len(ins) + 0.6), 2.3 * len(outs) + 1.0))
    nominal = st.plant_rows.size and st.plant_rows[0] == report.nominal_index
    for a, o in enumerate(outs):
        for b, i in enumerate(ins):
            ax = axes[a, b]
            for k in range(1, st.plant_rows.size):
                ax.plot(st.t, st.curves[k, o, i], color="0.7", lw=0.6)
            if st.plant_rows.size:
                ax.plot(st.t, st.curves[0, o, i], color="k" if nominal else "0.4", lw=1.4)
            ax.set_title(f"{st.outputs[o]} ← {st.inputs[i]}", fontsize=9)
            ax.grid(True, alpha=0.3)
            if a == len(outs) - 1:
                ax.set_xlabel("t [s]")
    fig.suptitle(textwrap.fill(title or f"step responses to {group}", 100), fontsize=10)
    return fig
