"""Figures of the family's time responses: step responses y(t) and u(t) against
the step targets, with the worst plant of each target and a zoom near the
settling deadline; responses to a unit step disturbance.

Takes a Report (``report.step``, from :func:`qftsynth.verify` with
``time_domain=True``) or response arrays, and optional matplotlib axes; draws,
and returns the axes. :mod:`qftsynth.io.plots` re-exports both figures.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..mpl import pyplot

__all__ = ["plot_steps", "plot_disturbance_steps"]


# the worst plant of each step target: (colour, what, marker)
_WORST_STYLE = {"step_overshoot": ("tab:red", "overshoot", "v"),
                "step_settling_time": ("darkviolet", "settling time", "o"),
                "step_rise_time": ("darkorange", "10–90 % rise time", "D")}


def plot_steps(report, *, axes=None, title: str | None = None,
               targets: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
               zoom_ax=None):
    """Step responses y(t) and control effort u(t) of the family, with the step
    targets and the worst plant of each.

    The worst plant of each figure (overshoot, settling time, and rise time when
    there is a rise-time target) is drawn in a colour of its own, its figure
    marked on its curve; the settling band is shaded from the settling deadline
    on (over the whole window without a deadline), the region above the
    overshoot limit as forbidden; a zoom on y/y(∞) near the deadline shows the
    band and a miss of a few per cent of the deadline.

    Parameters
    ----------
    report : Report
        With ``report.step`` (a tracking problem verified with ``time_domain=True``).
    axes : two matplotlib axes (y, u), optional
        Default: a new figure with the zoom between them.
    targets : dict label -> (t [s], y), optional
        Reference step responses to draw dashed (e.g. the tracking models').
    zoom_ax : matplotlib axes, optional
        Where the zoom goes; with ``axes`` given and no ``zoom_ax``, it is
        appended below ``axes[0]`` and the figure grows by half its height to
        make room. Without a settling deadline or a finite settling time there
        is no zoom.

    Returns
    -------
    list of axes: y, u, and the zoom when drawn.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    step = report.step
    checks = {c.kind: c for c in getattr(report, "step_checks", ())}
    worst = _worst_steps(report)
    deadline = checks["step_settling_time"].target if "step_settling_time" in checks else None
    zoom_at = _zoom_window(step, worst, deadline)
    axes, zoom_ax = _step_axes(axes, zoom_ax, zoom_at is not None)
    ax = axes[0]
    t = step.t
    n_shown = step.curves_y.shape[0]
    # row 0 is the nominal plant when its closed loop is stable (verify puts it first)
    nominal = math.isfinite(step.nominal_overshoot_pct)
    final = float(np.nanmedian(step.final)) if step.final.size else 1.0
    if not math.isfinite(final) or final == 0:
        final = 1.0
    band = step.settling_band
    for y in step.curves_y[1 if nominal else 0:]:
        ax.plot(t, y, color="tab:blue", lw=0.6, alpha=0.5)
    if n_shown and nominal:
        ax.plot(t, step.curves_y[0], color="k", lw=1.6)
    handles = [Line2D([], [], color="k", lw=1.6, label="nominal plant")] if nominal else []
    handles += [Line2D([], [], color="tab:blue", lw=0.8,
                       label=f"{n_shown - int(nominal)} {'more ' if nominal else ''}of the "
                       f"{step.overshoot_pct.size} stable plants")]
    t0 = deadline if deadline is not None and deadline < t[-1] else None
    lo_b, hi_b = sorted(((1 - band) * final, (1 + band) * final))
    if t0 is not None:
        ax.fill_between([t0, t[-1]], lo_b, hi_b, color="g", alpha=0.18, lw=0, zorder=0)
        for edge in (lo_b, hi_b):
            ax.plot([t[0], t0], [edge, edge], color="g", lw=0.6, ls=":", alpha=0.8)
        handles.append(Patch(color="g", alpha=0.25,
                             label=f"±{100 * band:g} % of the final value (settling band), "
                             f"required from the settling deadline {t0:.4g} s on"))
    else:
        ax.axhspan(lo_b, hi_b, color="g", alpha=0.12, lw=0, zorder=0)
        handles.append(Patch(color="g", alpha=0.15,
                             label=f"±{100 * band:g} % of the final value (settling band)"))
    if deadline is not None:
        ax.axvline(deadline, color="darkviolet", ls="-.", lw=1.0)
        handles.append(Line2D([], [], color="darkviolet", ls="-.", lw=1.0,
                              label=f"settling deadline (target) {deadline:.4g} s"))
    limit = None
    if "step_overshoot" in checks:
        limit = (1 + checks["step_overshoot"].target) * final
        ax.axhline(limit, color="tab:red", ls=":", lw=1.0)
        handles.append(Patch(facecolor="tab:red", alpha=0.12, edgecolor="tab:red", ls=":",
                             label=f"above the overshoot limit "
                             f"{100 * checks['step_overshoot'].target:g} %: forbidden"))
    styles = iter([("r", "--"), ("darkgreen", "--"), ("m", "-.")])
    for label, (tt, yy) in (targets or {}).items():
        c, ls = next(styles, ("0.3", "--"))
        ax.plot(tt, yy, color=c, ls=ls, lw=1.1, alpha=0.9)
        handles.append(Line2D([], [], color=c, ls=ls, lw=1.1, label=label))
    drawn: list[int] = []
    for kind, w in worst.items():
        color, what, marker = _WORST_STYLE[kind]
        _worst_curve(ax, t, w["y"], color, w["position"] in drawn)
        drawn.append(w["position"])
        _mark_figure(ax, kind, t, w["y"], w["final"], w["position"], step, color, marker)
        handles.append(Line2D([], [], color=color, lw=1.9, marker=marker, ms=5,
                              label=_worst_label(report, checks.get(kind), kind, w)))
    ax.set_ylabel("y (unit step of r)")
    ax.set_xlim(t[0], t[-1])
    if limit is not None:
        top = max(ax.get_ylim()[1], limit + 0.08 * abs(final))
        ax.axhspan(limit, top, color="tab:red", alpha=0.08, lw=0, zorder=0)
        ax.set_ylim(top=top)
    ax.legend(handles=handles, fontsize=6.5, loc="lower right", framealpha=0.9)
    ax.set_title(title or f"Family step responses ({step.overshoot_pct.size} stable plants;"
                 f" max overshoot {np.nanmax(step.overshoot_pct):.1f} %)", fontsize=10)
    if zoom_at and zoom_ax is not None:
        _plot_step_zoom(zoom_ax, report, worst, deadline, zoom_at, nominal)
    u_ax = axes[1]
    if step.curves_u.size:
        for u in step.curves_u[1 if nominal else 0:]:
            u_ax.plot(t, u, color="tab:orange", lw=0.6, alpha=0.6)
        if nominal:
            u_ax.plot(t, step.curves_u[0], color="k", lw=1.6)
        u_ax.legend(handles=([Line2D([], [], color="k", lw=1.6, label="nominal plant")]
                             if nominal else []) +
                    [Line2D([], [], color="tab:orange", lw=0.8,
                            label="the same plants as above")], fontsize=7, loc="best")
        u_ax.set_ylabel("u (control effort)")
    else:
        u_ax.text(0.5, 0.5, "control effort unbounded (improper controller)",
                  transform=u_ax.transAxes, ha="center")
    u_ax.set_xlabel("t [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    return list(axes) + ([zoom_ax] if zoom_at and zoom_ax is not None else [])


def _step_axes(axes, zoom_ax, zoom: bool) -> tuple[list, object]:
    """The (y, u) axes and the zoom's: without ``axes`` a new figure (y, the zoom, u);
    with ``axes`` and no ``zoom_ax``, the zoom's room taken from ``axes[0]``'s cell."""
    plt = pyplot()
    if axes is None:
        fig = plt.figure(figsize=(9, 10.5) if zoom else (9, 7))
        gs = fig.add_gridspec(3 if zoom else 2, 1,
                              height_ratios=[2.3, 1.6, 1.2] if zoom else [2.2, 1.2])
        ax_y = fig.add_subplot(gs[0])
        ax_u = fig.add_subplot(gs[-1], sharex=ax_y)
        axes = [ax_y, ax_u]
        if zoom:
            zoom_ax = fig.add_subplot(gs[1])
    elif zoom and zoom_ax is None and axes[0].get_subplotspec() is not None:
        # the zoom takes its room from axes[0]'s cell: the figure grows by about its height
        fig = axes[0].figure
        w_in, h_in = fig.get_size_inches()
        fig.set_size_inches(w_in, h_in * 1.5)
        grid = axes[0].get_subplotspec().get_gridspec()
        if grid.get_geometry() == (2, 1) and axes[1].get_subplotspec() is not None and \
                axes[1].get_subplotspec().get_gridspec() is grid:
            # y, u one above the other (plt.subplots(2, 1)): y, the zoom, u
            rows = fig.add_gridspec(3, 1, height_ratios=[2.3, 1.6, 1.2])
            axes[0].set_subplotspec(rows[0])
            axes[1].set_subplotspec(rows[2])
            zoom_ax = fig.add_subplot(rows[1])
        else:
            cell = axes[0].get_subplotspec().subgridspec(2, 1, height_ratios=[1.5, 1.0],
                                                         hspace=0.35)
            axes[0].set_subplotspec(cell[0])
            zoom_ax = fig.add_subplot(cell[1])
    return axes, zoom_ax


def _worst_curve(ax, t, y, color, again: bool, lw: float = 1.9) -> None:
    """A worst plant's curve; dashed over the first when the same plant is the worst
    of two figures, so that both colours show."""
    ax.plot(t, y, color=color, lw=lw, zorder=5.5 if again else 5,
            ls=(0, (4, 4)) if again else "-")


def _worst_steps(report) -> dict[str, dict]:
    """The worst plant of each figure (overshoot, settling time, and rise time where
    it was computed): {kind: {"row", "y", "position", "final", "drawn_only"}}.

    From ``StepSummary.worst_curves`` when verify kept them; else the worst of the
    drawn curves (``drawn_only``: the family's worst may be another plant)."""
    step = report.step
    figures = {"step_overshoot": step.overshoot_pct, "step_settling_time": step.settling_time,
               "step_rise_time": step.rise_time}
    kinds = ["step_overshoot", "step_settling_time"]
    if step.rise_time is not None and any(c.kind == "step_rise_time"
                                          for c in getattr(report, "step_checks", ())):
        kinds.append("step_rise_time")
    rows = None if step.plant_rows is None else np.asarray(step.plant_rows)
    kept = getattr(step, "worst_curves", None) or {}
    out = {}
    for kind in kinds:
        fig = figures[kind]
        if fig is None or fig.size == 0:
            continue
        fig = np.where(np.isnan(fig), np.inf, fig)
        if kind in kept and rows is not None:
            row, y = kept[kind]
            hit = np.flatnonzero(rows == row)
            pos = int(hit[0]) if hit.size else int(np.argmax(fig))
            drawn_only = False
        else:
            n = step.curves_y.shape[0]
            if n == 0:
                continue
            pos = int(np.argmax(fig[:n]))
            y = step.curves_y[pos]
            row = int(rows[pos]) if rows is not None else None
            drawn_only = bool(fig[pos] < np.max(fig))
        f = float(step.final[pos]) if pos < step.final.size else math.nan
        if not math.isfinite(f) or f == 0:
            f = float(y[-1]) if y[-1] != 0 else 1.0
        out[kind] = {"row": row, "y": np.asarray(y, dtype=float), "position": pos,
                     "final": f, "drawn_only": drawn_only, "value": float(fig[pos]),
                     "family_worst": float(np.max(fig))}
    return out


def _figure_text(kind: str, x: float, t_end: float) -> str:
    if not math.isfinite(x):
        return (f"not risen to 90 % within the 0 … {t_end:.4g} s window"
                if kind == "step_rise_time" else
                f"not settled within the 0 … {t_end:.4g} s window"
                if kind == "step_settling_time" else "unbounded")
    if kind == "step_overshoot":
        return f"{100 * x:.3g} %" if abs(x) < 10 else f"{100 * x:.0f} %"
    return f"{1e3 * x:.4g} ms" if x < 1.0 else f"{x:.4g} s"


def _worst_label(report, check, kind: str, w: dict) -> str:
    """Legend text of a worst plant: its figure against the target, and where."""
    _, what, _ = _WORST_STYLE[kind]
    t_end = float(report.step.t[-1])
    value = w["value"] / (100.0 if kind == "step_overshoot" else 1.0)
    text = f"worst {what}: {_figure_text(kind, value, t_end)}"
    if check is not None:
        text += f" (target {_figure_text(kind, check.target, t_end)})"
    where = _plant_text(report, w["row"])
    if where:
        text += f", at {where}"
    if w["drawn_only"]:
        worst = w["family_worst"] / (100.0 if kind == "step_overshoot" else 1.0)
        text += f"; of the drawn plants (the family's worst: {_figure_text(kind, worst, t_end)})"
    return text


def _plant_text(report, row: int | None) -> str:
    """The uncertain parameters of a row of ``report.parameters`` (those that vary)."""
    if row is None:
        return ""
    values = np.asarray(report.parameters)
    vary = np.ptp(values, axis=0) > 0
    return ", ".join(f"{n}={v:.4g}" for n, v, k in zip(report.names, values[row], vary,
                                                         strict=True) if k)


def _crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    """First time y reaches ``level`` (linear between samples); NaN if never."""
    above = np.flatnonzero(y >= level)
    if above.size == 0:
        return math.nan
    i = int(above[0])
    if i == 0:
        return float(t[0])
    return float(np.interp(level, [y[i - 1], y[i]], [t[i - 1], t[i]]))


def _mark_figure(ax, kind: str, t, y, final: float, pos: int, step, color, marker,
                 scale: float = 1.0) -> None:
    """Mark a worst plant's figure on its curve: the peak (overshoot), the last exit
    from the band (settling), the 10 % and 90 % crossings (rise); ``scale`` divides
    y (the zoom's y/y(∞))."""
    sign = 1.0 if final >= 0 else -1.0
    if kind == "step_overshoot":
        i = int(np.argmax(sign * y))
        ax.plot(t[i], y[i] / scale, marker, color=color, ms=7, mec="k", mew=0.6, zorder=7)
    elif kind == "step_settling_time":
        ts = float(step.settling_time[pos]) if pos < step.settling_time.size else math.nan
        if math.isfinite(ts) and t[0] <= ts <= t[-1]:
            ax.plot(ts, np.interp(ts, t, y) / scale, marker, color=color, ms=7, mec="k",
                    mew=0.6, zorder=7)
            ax.axvline(ts, color=color, lw=0.8, ls="--", alpha=0.8)
    elif kind == "step_rise_time":
        yy = sign * y / abs(final)
        for level in (0.1, 0.9):
            tc = _crossing(t, yy, level)
            if math.isfinite(tc):
                ax.plot(tc, level * final / scale, marker, color=color, ms=5, mec="k",
                        mew=0.5, zorder=7)


def _zoom_window(step, worst: dict, deadline: float | None) -> tuple[float, float] | None:
    """[t0, t1] [s] of the zoom: around the settling deadline and the worst settling
    time; None with neither."""
    t_end = float(step.t[-1])
    ts = worst.get("step_settling_time", {}).get("value", math.nan)
    ref = [x for x in (deadline, ts) if x is not None and math.isfinite(x) and x <= t_end]
    if not ref:
        if deadline is None or not (ts == math.inf):
            return None
        ref = [min(deadline, t_end)]
    lo, hi = min(ref), max(ref)
    pad = 0.35 * max(hi, 1e-12)
    if not math.isfinite(ts):
        hi = t_end
    return max(float(step.t[0]), lo - pad), min(t_end, hi + pad)


def _plot_step_zoom(ax, report, worst: dict, deadline: float | None,
                    window: tuple[float, float], nominal: bool) -> None:
    """y/y(∞) of the drawn plants and the worst ones near the settling deadline: the
    band, what lies outside it after the deadline (forbidden), the worst settling
    time against the deadline."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    step = report.step
    t = step.t
    band = step.settling_band
    t0, t1 = window
    sel = (t >= t0) & (t <= t1)
    n = step.curves_y.shape[0]
    finals = np.asarray(step.final[:n], dtype=float)
    ok = np.isfinite(finals) & (finals != 0)
    for k in range(n):
        if not ok[k]:
            continue
        color, lw = ("k", 1.4) if nominal and k == 0 else ("tab:blue", 0.6)
        ax.plot(t[sel], step.curves_y[k, sel] / finals[k], color=color, lw=lw,
                alpha=1.0 if color == "k" else 0.5)
    half = 2.5 * band
    # the y-range holds the worst curves from the deadline (or the worst settling) on
    ts = worst.get("step_settling_time", {}).get("value", math.nan)
    t_from = deadline if deadline is not None else ts if math.isfinite(ts) else t0
    drawn: list[int] = []
    for kind, w in worst.items():
        color, _, marker = _WORST_STYLE[kind]
        yz = w["y"] / w["final"]
        _worst_curve(ax, t[sel], yz[sel], color, w["position"] in drawn)
        drawn.append(w["position"])
        _mark_figure(ax, kind, t, w["y"], w["final"], w["position"], step, color, marker,
                     scale=w["final"])
        after = sel & (t >= t_from)
        if after.any():
            half = max(half, 1.5 * float(np.max(np.abs(yz[after] - 1.0))))
    half = min(half, 8.0 * band)
    lo, hi = 1.0 - half, 1.0 + half
    handles = []
    if deadline is not None:
        ax.fill_between([max(deadline, t0), t1], 1 - band, 1 + band, color="g", alpha=0.2,
                        lw=0, zorder=0)
        for y0, y1 in ((1 + band, hi), (lo, 1 - band)):
            ax.fill_between([max(deadline, t0), t1], y0, y1, color="tab:red", alpha=0.1,
                            lw=0, zorder=0)
        ax.axvline(deadline, color="darkviolet", ls="-.", lw=1.0)
        handles += [Patch(color="g", alpha=0.25, label=f"±{100 * band:g} % band"),
                    Patch(color="tab:red", alpha=0.15,
                          label=f"outside the band after {deadline:.4g} s: forbidden")]
    else:
        ax.axhspan(1 - band, 1 + band, color="g", alpha=0.15, lw=0, zorder=0)
        handles.append(Patch(color="g", alpha=0.2, label=f"±{100 * band:g} % band"))
    for edge in (1 - band, 1 + band):
        ax.axhline(edge, color="g", lw=0.7)
    checks = {c.kind: c for c in getattr(report, "step_checks", ())}
    if "step_overshoot" in checks and 1 + checks["step_overshoot"].target < hi:
        ax.axhline(1 + checks["step_overshoot"].target, color="tab:red", ls=":", lw=1.0)
    head = f"zoom: y / its final value, t = {t0:.4g} … {t1:.4g} s"
    w = worst.get("step_settling_time")
    if w is not None and deadline is not None:
        ts = w["value"]
        if math.isfinite(ts):
            d = ts - deadline
            head += (f"; the worst plant settles {_figure_text('step_settling_time', abs(d), 0)}"
                     + (" after the deadline (a miss)" if d > 0 else " before the deadline"))
        else:
            head += (f"; the worst plant does not settle within the 0 … {float(t[-1]):.4g} s "
                     "window")
    ax.set_title(head, fontsize=9)
    if "step_settling_time" in worst and math.isfinite(worst["step_settling_time"]["value"]):
        handles.append(Line2D([], [], color="darkviolet", ls="--", lw=0.8,
                              label="the worst plant's settling time"))
    # the legend on the side of the band the worst settling plant leaves free
    side = "lower right"
    if w is not None:
        end = (w["y"] / w["final"])[sel][-max(1, int(sel.sum()) // 4):]
        side = "upper right" if float(np.mean(end)) < 1.0 else "lower right"
    ax.legend(handles=handles, fontsize=6.5, loc=side, framealpha=0.9)
    ax.set_xlim(t0, t1)
    ax.set_ylim(lo, hi)
    ax.set_ylabel("y / y(∞)")
    ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)


def plot_disturbance_steps(responses: Sequence[dict], *, axes=None, title: str | None = None):
    """Responses of the plant output y to a unit step disturbance, one panel each.

    Parameters
    ----------
    responses : sequence of dict
        Each with ``t`` (n_t,) [s], ``y`` (n_curves, n_t) (row 0 the nominal
        plant), ``label`` (what enters where, e.g. "output disturbance:
        y/d = 1/(1+L)") and ``n_stable`` (stable plants of the family).
    axes : one matplotlib axes per response, optional
    """
    from matplotlib.lines import Line2D

    plt = pyplot()
    if axes is None:
        _, axes = plt.subplots(len(responses), 1, figsize=(9, 3.4 * len(responses) + 0.6),
                               squeeze=False)
        axes = list(axes[:, 0])
    for ax, r in zip(axes, responses, strict=True):
        t, y = r["t"], np.asarray(r["y"])
        for row in y[1:]:
            ax.plot(t, row, color="tab:blue", lw=0.6, alpha=0.6)
        ax.plot(t, y[0], color="k", lw=1.6)
        ax.axhline(0.0, color="0.3", lw=0.6)
        ax.set_ylabel("y")
        ax.set_title(r["label"], fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(handles=[Line2D([], [], color="k", lw=1.6, label="nominal plant"),
                           Line2D([], [], color="tab:blue", lw=0.8,
                                  label=f"{y.shape[0] - 1} more of the {r['n_stable']} "
                                  "stable plants")], fontsize=7, loc="best")
    axes[-1].set_xlabel("t [s]")
    if title:
        axes[0].figure.suptitle(title, fontsize=10)
    return axes
