"""Figures: Nichols chart with bounds and loop, templates, closed-loop magnitudes
of the family against the spec bounds; the time-response figures (family step
and disturbance responses) are in :mod:`qftsynth.io.timeplots`, imported here too.

Computing and plotting are separate: every function takes results
(Bounds, Templates, Report, response arrays) and an optional matplotlib ``ax``,
draws, and returns the axes. matplotlib is imported here and in timeplots only.

Readability rules every figure follows: one colour scale for ω (a colour bar,
not a legend entry per frequency); at most ``max_shown`` frequencies drawn and
labelled where many were computed; y-ranges chosen from the data near the
limits; a legend entry for every kind of line.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..lti.tf import ZPK
from ..mpl import pyplot
from ..qft.bounds import Bounds
from ..qft.templates import Templates
from .timeplots import plot_disturbance_steps, plot_steps

__all__ = [
    "plot_nichols",
    "plot_templates",
    "plot_closed_loop",
    "plot_steps",
    "plot_disturbance_steps",
    "nominal_loop",
    "pick_frequencies",
    "bound_distance_grid",
    "M_LEVELS_DB",
]

# M-circles drawn on the Nichols chart: |L/(1+L)| in dB
M_LEVELS_DB = (-20.0, -12.0, -6.0, -3.0, -1.0, 0.0, 1.0, 2.0, 3.0, 6.0)
# signed distances beyond this [dB] are flat in the contour field (only its zero matters)
_FIELD_CAP_DB = 20.0


# distinct hues for the drawn frequencies, in ω order (tab10 without its grey and
# olive, too pale where templates or bounds overlap)
_HUES = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
         "tab:pink", "tab:cyan")


def _palette(omega: np.ndarray) -> dict[float, tuple]:
    """One distinct colour per drawn frequency, in the order of ω: distinct hues
    (neighbouring frequencies differ at a glance, where templates or bounds
    overlap) up to their number, viridis beyond."""
    import matplotlib
    from matplotlib.colors import to_rgba

    omega = sorted(float(w) for w in omega)
    if len(omega) <= len(_HUES):
        return {w: to_rgba(c) for w, c in zip(omega, _HUES, strict=False)}
    base = matplotlib.colormaps["viridis"]
    xs = np.linspace(0.0, 0.85, len(omega))
    return {w: base(x) for w, x in zip(omega, xs, strict=True)}


def _omega_colorbar(ax, palette: dict[float, tuple], label: str):
    """A colour bar with one labelled segment per drawn frequency."""
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import BoundaryNorm, ListedColormap

    omega = sorted(palette)
    cmap = ListedColormap([palette[w] for w in omega])
    norm = BoundaryNorm(np.arange(len(omega) + 1), cmap.N)
    sm = ScalarMappable(norm=norm, cmap=cmap)
    sm.set_array([])
    cb = plt.colorbar(sm, ax=ax, pad=0.015, fraction=0.035)
    cb.set_ticks(np.arange(len(omega)) + 0.5)
    cb.set_ticklabels([f"{w:.4g}" for w in omega])
    cb.ax.tick_params(labelsize=7, length=0)
    cb.minorticks_off()
    cb.set_label(label)
    return cb


def nominal_loop(p0: np.ndarray, g: ZPK, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mag_db, unwrapped phase_deg) of L0 = P0·G on ``omega``."""
    l0 = p0 * g.freqresp(omega)
    return 20 * np.log10(np.abs(l0)), np.rad2deg(np.unwrap(np.angle(l0)))


def pick_frequencies(omega: np.ndarray, *, given: Sequence[float] | None = None,
                     margin_db: np.ndarray | None = None, max_shown: int = 8,
                     n_binding: int = 2) -> tuple[np.ndarray, str]:
    """Which of many bound frequencies to draw and label on one chart.

    Parameters
    ----------
    omega : ndarray, shape (n_freq,) [rad/s]
        The bound frequencies.
    given : sequence of float, optional
        The frequencies the user gave (the spec's ``design``): drawn first.
    margin_db : ndarray, shape (n_freq,), optional
        The nominal loop's signed distance from each bound [dB]; the
        ``n_binding`` frequencies where it is smallest are drawn too (the
        bounds that bind).
    max_shown : int
        At most this many frequencies; all of them when there are no more.

    Returns
    -------
    indices : ndarray of int, ascending
    reason : str
        Which ones were drawn, for a caption ("" when all are drawn).
    """
    omega = np.asarray(omega, dtype=float)
    n = omega.size
    if n <= max_shown:
        return np.arange(n), ""
    chosen: list[int] = []
    parts: list[str] = []
    n_bind = n_binding if margin_db is not None else 0
    room = max(1, max_shown - n_bind)
    if given is not None and len(given):
        hits = []
        for w in given:
            d = np.abs(np.log(omega / float(w)))
            if d.min() < 1e-6:
                hits.append(int(np.argmin(d)))
        hits = sorted(set(hits))
        if len(hits) > room:
            hits = [hits[int(round(k))] for k in np.linspace(0, len(hits) - 1, room)]
            parts.append(f"{len(hits)} of those given in the spec, log-spaced")
        elif hits:
            parts.append("those given in the spec" if len(hits) > 1 else
                         "the one given in the spec")
        chosen = hits
    if margin_db is not None and n_bind:
        m = np.where(np.isfinite(margin_db), margin_db, np.inf)
        extra: list[int] = []
        for i in np.argsort(m, kind="stable"):
            # a bound next to one already drawn shows little more
            if len(extra) == n_bind or not np.isfinite(m[i]):
                break
            near = [k for k in chosen + extra if abs(math.log(omega[i] / omega[k])) <
                    math.log(1.5)]
            if not near:
                extra.append(int(i))
        if extra:
            chosen += extra
            parts.append(f"the {len(extra)} where the loop has the least margin from its "
                         "bound" if len(extra) > 1 else "the one where the loop has the least "
                         "margin from its bound")
    want = min(max_shown, max(4, len(chosen)))
    if len(chosen) < want:
        rest = [i for i in range(n) if i not in chosen]
        k = want - len(chosen)
        fill = [rest[int(round(x))] for x in np.linspace(0, len(rest) - 1, k)]
        chosen += sorted(set(fill))
        parts.append("log-spaced others" if parts else "a log-spaced subset")
    idx = np.array(sorted(set(chosen)), dtype=int)
    reason = f"bounds at {idx.size} of {n} design frequencies: " + ", ".join(parts)
    return idx, reason


def bound_distance_grid(table: np.ndarray, mag_db: np.ndarray,
                        cap_db: float = _FIELD_CAP_DB) -> np.ndarray:
    """Signed distance [dB] of each (phase node, magnitude) to one frequency's
    forbidden intervals: > 0 allowed, < 0 forbidden, clipped to ±``cap_db``.

    Its zero contour is the bound: closed contours close where an interval
    shrinks away between two phase nodes, instead of ending in a vertical
    stroke.

    Parameters
    ----------
    table : ndarray, shape (n_phase, k_max, 2) [dB]
        Forbidden intervals (lo, hi) per phase node, NaN-padded (``Bounds.forbidden[j]``).
    mag_db : ndarray, shape (n_mag,) [dB]

    Returns
    -------
    ndarray, shape (n_phase, n_mag)
    """
    lo = table[:, :, 0][:, :, None]
    hi = table[:, :, 1][:, :, None]
    m = np.asarray(mag_db, dtype=float)[None, None, :]
    valid = ~(np.isnan(lo) | np.isnan(hi))
    with np.errstate(invalid="ignore"):
        inside = valid & (m >= lo) & (m <= hi)
        depth = np.where(inside, np.minimum(m - lo, hi - m), -np.inf).max(axis=1)
        gap = np.where(valid & ~inside, np.where(m < lo, lo - m, m - hi), np.inf).min(axis=1)
    d = np.where(np.isfinite(depth), -depth, gap)
    return np.clip(d, -cap_db, cap_db)


def _tile_phase(phase_deg: np.ndarray, ph_min: float, ph_max: float) -> tuple[np.ndarray,
                                                                                 np.ndarray]:
    """Phase axis over [ph_min, ph_max] (whole periods) and the node index of each point."""
    n = phase_deg.size
    shifts = np.arange(ph_min, ph_max - 1e-9, 360.0)
    ph = np.concatenate([phase_deg + 360.0 + s for s in shifts] + [[ph_max]])
    idx = np.concatenate([np.arange(n)] * shifts.size + [[0]])
    return ph, idx


def _loop_at(loop, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The dense loop (omega, mag, phase) interpolated at ``omega`` (log ω); NaN outside."""
    w, mag, ph = (np.asarray(x, dtype=float) for x in loop)
    order = np.argsort(w)
    w, mag, ph = w[order], mag[order], ph[order]
    x = np.log(np.asarray(omega, dtype=float))
    inside = (x >= np.log(w[0]) - 1e-9) & (x <= np.log(w[-1]) + 1e-9)
    m = np.where(inside, np.interp(x, np.log(w), mag), np.nan)
    p = np.where(inside, np.interp(x, np.log(w), ph), np.nan)
    return m, p


def _m_circle_grid(ax, ph_min: float, ph_max: float, lo: float, hi: float
                   ) -> list[tuple[float, float]]:
    """Constant-|T| contours (T = L/(1+L)), dotted, labelled where they do not crowd:
    the closed ones (> 0 dB) at the top of their circle on the −180° line, the open
    ones (< 0 dB) where they cross −90°, 0 dB at (−120°, 0 dB). Returns the label
    positions (phase, dB)."""
    ph = np.arange(ph_min, ph_max + 0.25, 0.5)
    mag = np.linspace(lo - 5.0, hi + 5.0, 500)
    lm = 10.0 ** (mag[:, None] / 20.0) * np.exp(1j * np.deg2rad(ph[None, :]))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_db = 20.0 * np.log10(np.abs(lm / (1.0 + lm)))
    t_db = np.nan_to_num(t_db, nan=60.0, posinf=60.0, neginf=-60.0)
    ax.contour(ph, mag, t_db, levels=list(M_LEVELS_DB), colors="0.55", linestyles=":",
               linewidths=0.7, zorder=1)
    # the labels go on the rightmost period's −180° and −90° lines in view
    def last(phase: float) -> float | None:
        k = math.floor((ph_max - phase) / 360.0)
        x = phase + 360.0 * k
        return x if x >= ph_min else None

    x180, x90, x120 = last(-180.0), last(-90.0), last(-120.0)
    placed = []
    for level in M_LEVELS_DB:
        m = 10.0 ** (level / 20.0)
        if level > 0 and x180 is not None:
            x, y = x180, 20.0 * math.log10(m / (m - 1.0))
        elif level < 0 and x90 is not None:
            x, y = x90, 20.0 * math.log10(m / math.sqrt(1.0 - m * m))
        elif level == 0 and x120 is not None:
            x, y = x120, 0.0
        else:
            continue
        if lo < y < hi:
            ax.text(x, y, f"{level:g} dB", fontsize=6.5, color="0.35", ha="center",
                    va="center", zorder=2,
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none",
                          "alpha": 0.8})
            placed.append((x, y))
    return placed


class _Labels:
    """Greedy placement of short labels on a chart: each goes to the candidate
    point farthest (in inches) from those already placed, the nearest to its
    preferred point among those far enough."""

    def __init__(self, ax, xlim: tuple[float, float], ylim: tuple[float, float],
                 obstacles: list[tuple[float, float]] = ()):
        fig = ax.figure
        box = ax.get_position()
        w_in, h_in = fig.get_size_inches()
        self.sx = box.width * w_in / (xlim[1] - xlim[0])
        self.sy = box.height * h_in / (ylim[1] - ylim[0])
        self.placed = [(float(x), float(y)) for x, y in obstacles]

    def choose(self, xs: np.ndarray, ys: np.ndarray, prefer_x: float,
               enough_in: float = 0.7) -> int:
        """Index of the chosen candidate (xs, ys in data units)."""
        if self.placed:
            px, py = (np.array(v) for v in zip(*self.placed, strict=True))
            # labels are wide: horizontal distance counts half
            d = np.hypot(0.5 * (xs[:, None] - px[None, :]) * self.sx,
                         (ys[:, None] - py[None, :]) * self.sy).min(axis=1)
        else:
            d = np.full(xs.size, np.inf)
        good = np.flatnonzero(d >= min(enough_in, float(d.max())))
        i = int(good[np.argmin(np.abs(xs[good] - prefer_x))])
        self.placed.append((float(xs[i]), float(ys[i])))
        return i


def plot_nichols(bounds: Bounds, *, loop: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                 loop_label: str = "nominal loop L0 = P0·G", spec: str | None = None, ax=None,
                 mag_range: tuple[float, float] | None = None, title: str | None = None,
                 given_omega: Sequence[float] | None = None, max_shown: int = 8,
                 colorbar: bool = True):
    """QFT bounds on a Nichols chart (with M-circles), optionally with the nominal loop.

    With many bound frequencies only ``max_shown`` of them are drawn (those in
    ``given_omega`` first, then those where the loop has the least margin from its
    bound, the bounds that bind);
    each drawn bound is labelled with its ω, the loop's point at each drawn ω
    is marked and labelled in the same colour, and a colour bar maps colour to ω.

    Parameters
    ----------
    bounds : Bounds
    loop : (omega, mag_db, phase_deg), optional
        The nominal loop on a dense grid [rad/s, dB, deg].
    spec : str, optional
        Plot one spec's bound instead of the intersection.
    mag_range : (float, float), optional
        y-range [dB]; default from the bounds and the loop at the bound frequencies.
    given_omega : sequence of float, optional
        The frequencies the user gave: drawn first when there are many.
    max_shown : int
        Most bounds drawn.
    colorbar : bool
        Add the ω colour bar.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    plt = pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(10, 7))
    if spec is None:
        table_all = bounds.forbidden
        active = np.ones(bounds.omega.size, dtype=bool)
    else:
        s_idx = bounds.spec_names.index(spec)
        table_all = bounds.spec_forbidden[s_idx]
        active = bounds.spec_active[s_idx].copy()
    loop_mag = loop_ph = margin = None
    if loop is not None:
        loop_mag, loop_ph, margin = _loop_margins(bounds, loop, active, spec)
    act = np.flatnonzero(active)
    sub, reason = pick_frequencies(bounds.omega[act], given=given_omega,
                                   margin_db=None if margin is None else margin[act],
                                   max_shown=max_shown)
    shown = act[sub]
    palette = _palette(bounds.omega[shown])
    window = _nichols_window(table_all[shown], None if loop is None else loop_mag[shown],
                             None if loop is None else loop_ph[shown], mag_range)
    ph_min, ph_max, lo_plot, hi_plot = window

    ax.set_xlim(ph_min, ph_max)
    ax.set_ylim(lo_plot, hi_plot)
    obstacles = _m_circle_grid(ax, ph_min, ph_max, lo_plot, hi_plot)
    if loop is not None:
        obstacles += _loop_obstacles(loop, loop_mag[shown], loop_ph[shown], window)
    labels = _Labels(ax, (ph_min, ph_max), (lo_plot, hi_plot), obstacles)
    colors = [palette[float(bounds.omega[j])] for j in shown]
    ph_axis, edges = _draw_bounds(ax, table_all[shown], bounds.phase_deg, colors, window)
    _label_bounds(ax, labels, ph_axis, edges, bounds.omega[shown], colors, window)
    handles = [Line2D([], [], color="0.3", lw=1.5, label="QFT bound at the labelled ω"),
               Patch(facecolor="none", edgecolor="0.3", hatch="////", lw=0.0,
                     label="hatched: forbidden (the side of the bound L0 must not enter)"),
               Line2D([], [], color="0.55", ls=":", lw=0.9,
                      label="M-circles: |L/(1+L)| in dB")]
    if loop is not None:
        drawn = _draw_loop(ax, labels, loop, loop_mag, loop_ph, shown, bounds.omega, palette,
                           loop_label, window)
        handles = drawn[:1] + handles + drawn[1:]
    ax.set_xlim(ph_min, ph_max)
    ax.set_ylim(lo_plot, hi_plot)
    span = ph_max - ph_min
    ax.set_xticks(np.arange(ph_min, ph_max + 1, 45.0 if span <= 360 else
                            90.0 if span <= 720 else 180.0))
    ax.set_xlabel("open-loop phase [deg]")
    ax.set_ylabel("open-loop magnitude [dB]")
    head = title or ("QFT bounds" if spec is None else f"QFT bounds: {spec}")
    ax.set_title(head + (f"\n{reason}" if reason else ""), fontsize=10)
    # below the chart: inside, it would hide the loop or a bound somewhere
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3,
              fontsize=7, frameon=False)
    ax.grid(False)
    if colorbar:
        _omega_colorbar(ax, palette, "ω [rad/s] of the drawn bounds")
    return ax


def _loop_margins(bounds: Bounds, loop, active: np.ndarray, spec: str | None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The loop's (mag_db, phase_deg) at each bound frequency, and its signed distance
    from each active bound [dB] (NaN where inactive or outside the loop's grid)."""
    loop_mag, loop_ph = _loop_at(loop, bounds.omega)
    margin = np.array([bounds.margin_db(j, loop_mag[j], loop_ph[j], by_index=True,
                                        spec=spec).item()
                       if np.isfinite(loop_mag[j]) and active[j] else np.nan
                       for j in range(bounds.omega.size)])
    return loop_mag, loop_ph, margin


def _nichols_window(tables: np.ndarray, loop_mag: np.ndarray | None,
                    loop_ph: np.ndarray | None, mag_range: tuple[float, float] | None
                    ) -> tuple[float, float, float, float]:
    """(ph_min, ph_max, lo, hi) [deg, dB] of the chart: the drawn bounds' edges
    (``tables``, shape (n_shown, n_phase, k_max, 2)) and the loop where it meets
    them (``loop_mag``, ``loop_ph`` at the drawn ω), whole periods of phase."""
    finite = tables[np.isfinite(tables)]
    lo_plot, hi_plot = (float(np.percentile(finite, 1)) - 10.0,
                        float(np.percentile(finite, 99)) + 10.0) if finite.size \
        else (-40.0, 60.0)
    if loop_mag is not None:
        at = loop_mag[np.isfinite(loop_mag)]
        if at.size:
            lo_plot = min(lo_plot, float(at.min()) - 5.0)
            hi_plot = max(hi_plot, float(at.max()) + 5.0)
    lo_plot, hi_plot = max(lo_plot, -160.0), min(hi_plot, 220.0)
    if mag_range is not None:
        lo_plot, hi_plot = mag_range
    ph_min, ph_max = -360.0, 0.0
    if loop_ph is not None and np.isfinite(loop_ph).any():
        # the window holds the loop at the drawn bounds' ω (a delay's phase runs away
        # above them)
        p = loop_ph[np.isfinite(loop_ph)]
        ph_min = min(ph_min, 360.0 * math.floor(float(p.min()) / 360.0))
        ph_max = max(ph_max, 360.0 * math.ceil(float(p.max()) / 360.0))
    return ph_min, ph_max, lo_plot, hi_plot


def _loop_obstacles(loop, mag_shown: np.ndarray, ph_shown: np.ndarray, window
                    ) -> list[tuple[float, float]]:
    """Where no label may sit: the loop's points at the drawn ω and its curve in view."""
    ph_min, ph_max, lo_plot, hi_plot = window
    ok = np.isfinite(mag_shown)
    out = list(zip(ph_shown[ok], mag_shown[ok], strict=True))
    lw, lm, lp = (np.asarray(x, dtype=float) for x in loop)
    seen = (lm > lo_plot) & (lm < hi_plot) & (lp > ph_min) & (lp < ph_max)
    step = max(1, int(seen.sum()) // 150)
    return out + list(zip(lp[seen][::step], lm[seen][::step], strict=True))


def _draw_bounds(ax, tables: np.ndarray, phase_deg: np.ndarray, colors: list, window
                 ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Each drawn bound (``tables[r]`` in ``colors[r]``): its forbidden side lightly
    filled and hatched along it, its edge. Returns the tiled phase axis and, per
    bound that forbids anything in view, its top edge on that axis (for its label)."""
    ph_min, ph_max, lo_plot, hi_plot = window
    ph_axis, node = _tile_phase(phase_deg, ph_min, ph_max)
    mag_axis = np.linspace(lo_plot - 10.0, hi_plot + 10.0,
                           int(min(1500, max(300, (hi_plot - lo_plot + 20.0) / 0.15))))
    edges = {}
    # the forbidden side of each bound: hatched in a strip this deep [dB] along it
    strip_db = 0.035 * (hi_plot - lo_plot)
    for r, (table, color) in enumerate(zip(tables, colors, strict=True)):
        d = bound_distance_grid(table, mag_axis)[node]  # (n_ph, n_mag)
        if not (d < 0).any():
            continue
        ax.contourf(ph_axis, mag_axis, d.T, levels=[-_FIELD_CAP_DB - 1.0, 0.0],
                    colors=[color], alpha=0.04, zorder=2)
        hatch = ax.contourf(ph_axis, mag_axis, d.T, levels=[-strip_db, 0.0], colors="none",
                            hatches=["////"], zorder=2.5)
        hatch.set_edgecolor(color)
        hatch.set_linewidth(0.0)
        ax.contour(ph_axis, mag_axis, d.T, levels=[0.0], colors=[color], linewidths=1.5,
                   zorder=3)
        edges[r] = _top_edge(table, lo_plot, hi_plot)[node]
    return ph_axis, edges


def _label_bounds(ax, labels: _Labels, ph_axis: np.ndarray, edges: dict[int, np.ndarray],
                  omega: np.ndarray, colors: list, window) -> None:
    """Each drawn bound's ω on its top edge, the bounds with the least room first,
    each near its own slot of the phase axis."""
    ph_min, ph_max = window[0], window[1]
    slots = np.linspace(ph_min, ph_max, 2 * omega.size + 1)[1::2]
    margin_x = 0.06 * (ph_max - ph_min)
    inner = (ph_axis > ph_min + margin_x) & (ph_axis < ph_max - margin_x)
    for r in sorted(edges, key=lambda r: np.isfinite(edges[r][inner]).sum()):
        cand = np.flatnonzero(np.isfinite(edges[r]) & inner)[::4]
        if cand.size == 0:
            continue
        i = cand[labels.choose(ph_axis[cand], edges[r][cand], slots[r])]
        ax.text(ph_axis[i], edges[r][i], f"ω={omega[r]:.4g}", fontsize=7,
                color=colors[r], ha="center", va="bottom", zorder=7,
                fontweight="bold", bbox={"boxstyle": "round,pad=0.1", "fc": "white",
                                         "ec": "none", "alpha": 0.75})


def _draw_loop(ax, labels: _Labels, loop, loop_mag: np.ndarray, loop_ph: np.ndarray,
               shown: np.ndarray, omega: np.ndarray, palette: dict[float, tuple],
               loop_label: str, window) -> list:
    """The loop's curve, its points at the other bound frequencies (grey) and at the
    drawn ones (in their colour, each labelled with ω on its free side). Returns the
    legend handles: the curve's first."""
    from matplotlib.lines import Line2D

    ph_min, ph_max = window[0], window[1]
    w_loop, mag, ph = loop
    ax.plot(ph, mag, color="k", lw=1.7, zorder=4)
    handles = [Line2D([], [], color="k", lw=1.7, label=loop_label)]
    others = np.setdiff1d(np.arange(omega.size), shown)
    ok = others[np.isfinite(loop_mag[others])]
    if ok.size:
        ax.scatter(loop_ph[ok], loop_mag[ok], s=10, color="0.35", zorder=5,
                   linewidths=0)
        handles.append(Line2D([], [], ls="", marker="o", ms=3.5, color="0.4",
                              label="L0 at the other design frequencies"))
    # each dot's label goes to the free side of it (8 directions, 0.17 in away)
    angles = np.deg2rad(np.arange(0, 360, 45) + 22.5)
    for j in shown:
        if not np.isfinite(loop_mag[j]):
            continue
        color = palette[float(omega[j])]
        ax.plot(loop_ph[j], loop_mag[j], "o", color=color, mec="k", mew=0.8, ms=7,
                zorder=6)
        dx, dy = 0.17 * np.cos(angles), 0.17 * np.sin(angles)
        xs, ys = loop_ph[j] + dx / labels.sx, loop_mag[j] + dy / labels.sy
        keep = (xs > ph_min + 0.04 * (ph_max - ph_min)) & \
            (xs < ph_max - 0.04 * (ph_max - ph_min))
        if not keep.any():
            keep[:] = True
        k = np.flatnonzero(keep)[labels.choose(xs[keep], ys[keep], float(loop_ph[j]),
                                               enough_in=0.3)]
        ax.text(xs[k], ys[k], f"{omega[j]:.4g}", fontsize=7, color=color,
                fontweight="bold", zorder=7, va="center",
                ha="left" if dx[k] > 0 else "right")
    handles.append(Line2D([], [], ls="", marker="o", ms=7, mfc="0.6", mec="k",
                          label="L0 at the labelled ω (must lie outside that bound)"))
    return handles


def _top_edge(table: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Per phase node, the highest finite edge of the forbidden intervals inside
    (lo, hi) [dB] (NaN where there is none): where a bound's label goes."""
    edge = np.concatenate([table[:, :, 1], table[:, :, 0]], axis=1)
    edge = np.where(np.isfinite(edge) & (edge < hi - 2.0) & (edge > lo + 2.0), edge, -np.inf)
    top = edge.max(axis=1)
    return np.where(np.isfinite(top), top, np.nan)


def plot_templates(templates: Templates, *, ax=None, title: str | None = None,
                   given_omega: Sequence[float] | None = None, max_shown: int = 8,
                   colorbar: bool = True):
    """Plant templates on the Nichols plane, each outlined so that overlapping ones
    stay apart: per drawn frequency its points, the region they cover (the
    alpha hull of the points: the union of the Delaunay triangles no wider than
    a fraction of the template) lightly filled and its boundary drawn in the
    frequency's colour, the nominal plant starred and labelled with ω.

    At most ``max_shown`` frequencies (``given_omega`` first); a colour bar maps
    colour to ω.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, PathPatch
    from matplotlib.path import Path

    plt = pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(9, 7))
    shown, reason = pick_frequencies(templates.omega, given=given_omega, max_shown=max_shown)
    palette = _palette(templates.omega[shown])
    mag = templates.mag_db()
    ph = templates.phase_deg()
    k = templates.nominal_index
    finite = np.isfinite(mag[:, shown]) & np.isfinite(ph[:, shown])
    x_all, y_all = ph[:, shown][finite], mag[:, shown][finite]
    span_x = max(float(np.ptp(x_all)), 1.0) if x_all.size else 1.0
    span_y = max(float(np.ptp(y_all)), 1.0) if y_all.size else 1.0
    nominal_pts = []
    for j in shown:
        color = palette[float(templates.omega[j])]
        ok = np.isfinite(mag[:, j]) & np.isfinite(ph[:, j])
        x, y = ph[ok, j], mag[ok, j]
        loops = _alpha_hull(x / span_x, y / span_y)
        if loops:
            loops = [loop * np.array([span_x, span_y]) for loop in loops]
            codes = np.concatenate([[Path.MOVETO] + [Path.LINETO] * (len(loop) - 1)
                                    + [Path.CLOSEPOLY] for loop in loops])
            verts = np.concatenate([np.vstack([loop, loop[:1]]) for loop in loops])
            ax.add_patch(PathPatch(Path(verts, codes), facecolor=color, edgecolor="none",
                                   alpha=0.16, zorder=2))
            ax.add_patch(PathPatch(Path(verts, codes), facecolor="none", edgecolor=color,
                                   lw=1.3, zorder=3))
        elif x.size > 1:  # collinear points: the segment they lie on
            order = np.argsort(x + y * (span_x / span_y))
            ax.plot(x[order], y[order], color=color, lw=3.0, alpha=0.35,
                    solid_capstyle="round", zorder=2)
        ax.plot(x, y, ".", ms=1.6, color=color, alpha=0.55, zorder=3)
        ax.plot(ph[k, j], mag[k, j], "*", color="k", mfc=color, mew=0.8, ms=10, zorder=6)
        nominal_pts.append((float(ph[k, j]), float(mag[k, j])))
    ax.autoscale_view()
    xlim, ylim = ax.get_xlim(), ax.get_ylim()
    labels = _Labels(ax, xlim, ylim, nominal_pts)
    angles = np.deg2rad(np.arange(0, 360, 45) + 22.5)
    for j, (x0, y0) in zip(shown, nominal_pts, strict=True):
        color = palette[float(templates.omega[j])]
        dx, dy = 0.22 * np.cos(angles), 0.22 * np.sin(angles)
        xs, ys = x0 + dx / labels.sx, y0 + dy / labels.sy
        # inside the chart, with room for the label's width on its side
        room = 0.6 / labels.sx
        keep = np.where(dx > 0, xs + room < xlim[1], xs - room > xlim[0]) & \
            (ys > ylim[0]) & (ys < ylim[1])
        if not keep.any():
            keep[:] = True
        cand = np.flatnonzero(keep)
        i = int(cand[labels.choose(xs[cand], ys[cand], x0 + 0.5 / labels.sx,
                                   enough_in=0.35)])
        ax.annotate(f"ω={templates.omega[j]:.4g}", (x0, y0), xytext=(xs[i], ys[i]),
                    fontsize=7.5, color=color, fontweight="bold", zorder=7,
                    ha="left" if dx[i] > 0 else "right", va="center",
                    arrowprops={"arrowstyle": "-", "color": color, "lw": 0.7},
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": color,
                          "lw": 0.6, "alpha": 0.9})
    handles = [Patch(facecolor="0.85", edgecolor="0.3", lw=1.3,
                     label="template: the region its plants cover, outlined; colour = ω"),
               Line2D([], [], ls="", marker=".", ms=5, color="0.4",
                      label=f"plant samples ({templates.n_plants} per ω)"),
               Line2D([], [], ls="", marker="*", ms=10, color="k", mfc="0.7",
                      label="nominal plant, labelled with its ω")]
    ax.set_xlabel("phase [deg]")
    ax.set_ylabel("magnitude [dB]")
    head = title or f"Plant templates ({templates.n_plants} plants; {templates.sampling})"
    ax.set_title(head + (f"\n{reason.replace('bounds', 'templates')}" if reason else ""),
                 fontsize=10)
    ax.legend(handles=handles, fontsize=7, loc="best")
    ax.grid(True, alpha=0.3)
    if colorbar:
        _omega_colorbar(ax, palette, "ω [rad/s]")
    return ax


def _alpha_hull(x: np.ndarray, y: np.ndarray, *, fraction: float = 0.2
                ) -> list[np.ndarray]:
    """The outline of the region a cloud of points covers (an alpha hull), as
    closed loops: outer ones counter-clockwise, holes clockwise (a path of all of
    them fills the region). Empty for fewer than 3 distinct points or collinear
    ones.

    The region is the union of the Delaunay triangles of the points (scaled to
    their own extent in x and y) whose circumradius is at most a limit: first
    ``fraction`` of the diameter (at least three times the typical spacing of
    the points), widened until the region holds every point and is one piece, as
    a template is (the image of the parameter box is connected); at the widest,
    the convex hull.

    Returns
    -------
    list of ndarray, each shape (n_vertices, 2), in the coordinates given
    """
    from scipy.spatial import Delaunay, QhullError, cKDTree

    pts = np.unique(np.column_stack([x, y]), axis=0)
    if pts.shape[0] < 3:
        return []
    lo, span = pts.min(axis=0), np.ptp(pts, axis=0)
    if np.any(span <= 0):
        return []
    unit = (pts - lo) / span
    try:
        tri = Delaunay(unit)
    except QhullError:
        return []
    simp = tri.simplices
    a, b, c = (unit[simp[:, i]] for i in range(3))
    cross = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    la, lb, lc = (np.linalg.norm(u - v, axis=1) for u, v in ((b, c), (c, a), (a, b)))
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.where(cross != 0, la * lb * lc / (2.0 * np.abs(cross)), np.inf)
    simp = np.where((cross < 0)[:, None], simp[:, [0, 2, 1]], simp)  # all counter-clockwise
    spacing = cKDTree(unit).query(unit, k=2)[0][:, 1]
    limit = max(fraction * math.sqrt(2.0), 3.0 * float(np.percentile(spacing, 90)))
    widest = float(np.max(radius[np.isfinite(radius)])) if np.isfinite(radius).any() else 0.0
    while True:
        keep = np.isfinite(radius) & (radius <= limit)
        loops = _boundary_loops(simp[keep]) if keep.any() else []
        covered = keep.any() and np.unique(simp[keep]).size == pts.shape[0]
        outer = sum(_signed_area(pts[loop]) > 0 for loop in loops)
        if (covered and outer == 1) or limit >= widest:
            break
        limit = min(1.4 * limit, widest)
    return [pts[loop] for loop in loops]


def _boundary_loops(simplices: np.ndarray) -> list[list[int]]:
    """The boundary of a union of counter-clockwise triangles as closed loops of
    vertex indices, each in the direction of its triangles' edges."""
    directed = np.concatenate([simplices[:, [0, 1]], simplices[:, [1, 2]],
                               simplices[:, [2, 0]]])
    inner = {(int(i), int(j)) for i, j in directed}
    nxt: dict[int, list[int]] = {}
    for i, j in inner:  # a boundary edge: its reverse belongs to no triangle
        if (j, i) not in inner:
            nxt.setdefault(i, []).append(j)
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop, v = [start], start
        while v in nxt:
            w = nxt[v].pop()
            if not nxt[v]:
                del nxt[v]
            if w == start:
                break
            loop.append(w)
            v = w
        if len(loop) >= 3:
            loops.append(loop)
    return loops


def _signed_area(loop: np.ndarray) -> float:
    """Shoelace area of a closed loop (n, 2): > 0 counter-clockwise."""
    x, y = loop[:, 0], loop[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _db(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return 20.0 * np.log10(np.asarray(x, dtype=float))


def closed_loop_ylim(report, spec: str) -> tuple[float, float]:
    """y-range [dB] of a closed-loop magnitude plot from the data near the limits:
    the bound(s) and the side of the envelope they constrain, inside the band."""
    env = report.envelopes[spec]
    active = env["active"]
    parts = [_db(env["bound"])[active], _db(env["max"])[active]]
    if env.get("lower") is not None:
        parts += [_db(env["lower"])[active], _db(env["min"])[active]]
    vals = np.concatenate(parts)
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        vals = _db(env["max"])
        vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return -60.0, 20.0
    lo, hi = float(vals.min()) - 6.0, float(vals.max()) + 6.0
    # far below the bound the envelope shows nothing about the margins: 30 dB at most
    limits = [_db(env["bound"])[active]]
    if env.get("lower") is not None:
        limits.append(_db(env["lower"])[active])
    limits = np.concatenate(limits)
    limits = limits[np.isfinite(limits)]
    if limits.size:
        lo = max(lo, float(limits.min()) - 30.0)
    # the envelope's peak outside the band, if it is near
    peak = _db(env["max"])
    peak = peak[np.isfinite(peak)]
    if peak.size and hi < peak.max() + 3.0 <= hi + 20.0:
        hi = float(peak.max()) + 3.0
    if hi - lo < 20.0:
        mid = 0.5 * (hi + lo)
        lo, hi = mid - 10.0, mid + 10.0
    return lo, hi


def plot_closed_loop(report, spec: str, *, ax=None, title: str | None = None,
                     excess_ax=None):
    """Constrained closed-loop magnitude of the family (envelope and a few plants)
    against the spec's bound(s), in dB over the check grid.

    The y-range comes from the bounds and the constrained side of the envelope
    inside the spec's band. With ``excess_ax``, a second panel shows the worst
    excess over the plants at each frequency (dB above the bound; ≤ 0 holds):
    there a margin of a hundredth of a dB is visible.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    plt = pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(9, 5))
    env = report.envelopes[spec]
    w = report.omega
    curves = report.curves[spec]
    for c in curves:
        ax.semilogx(w, _db(c), color="0.55", lw=0.5, alpha=0.6)
    ax.fill_between(w, _db(env["min"]), _db(env["max"]), color="tab:blue", alpha=0.25)
    active = env["active"]
    ax.semilogx(w, np.where(active, _db(env["bound"]), np.nan), "r--", lw=1.6)
    lower = env.get("lower") is not None
    if lower:
        ax.semilogx(w, np.where(active, _db(env["lower"]), np.nan), "g--", lw=1.6)
    check = report.check(spec)
    handles = [Patch(color="tab:blue", alpha=0.35,
                     label=f"family envelope, min … max over {report.n_plants} plants"),
               Line2D([], [], color="0.55", lw=0.8,
                      label=f"{len(curves)} of the plants, one line each"),
               Line2D([], [], color="r", ls="--", lw=1.6,
                      label="upper bound" if lower else "bound |W(jω)|")]
    if lower:
        handles.append(Line2D([], [], color="g", ls="--", lw=1.6, label="lower bound"))
    out_band = ~active
    if out_band.any() and active.any():
        for a, b in _runs(out_band):
            ax.axvspan(w[a], w[b], color="0.9", zorder=0)
        handles.append(Patch(color="0.9", label="outside the spec's band"))
    if np.isfinite(check.at_frequency):
        ax.axvline(check.at_frequency, color="k", lw=0.7, ls=":")
        handles.append(Line2D([], [], color="k", ls=":", lw=0.8,
                              label=f"worst excess, ω = {check.at_frequency:.4g} rad/s"))
    if excess_ax is None:
        ax.set_xlabel("ω [rad/s]")
    ax.set_ylabel("magnitude [dB]")
    from ..analysis.certificate import fmt_db

    if title is None and check.margins is not None:
        m, disc = check.margins, check.margins["synthesis_disc"]
        gm, pm = m["worst_gain_margin_db"], m["worst_phase_margin_deg"]
        title = (f"{spec}: worst GM {gm:.3g} dB, PM {pm:.3g} deg; shown: the synthesis "
                 f"disc's |{disc['radius']:.3g}/(L + {-disc['center']:.3g})| <= 1")
    ax.set_title(title or f"{spec}: worst excess {fmt_db(check.worst_excess_db)} dB at "
                 f"ω = {check.at_frequency:.4g} rad/s")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(handles=handles, fontsize=7, loc="best")
    ax.set_ylim(*closed_loop_ylim(report, spec))
    ax.set_xlim(w.min(), w.max())
    if excess_ax is not None:
        exc = np.asarray(check.excess_by_frequency, dtype=float)
        shown = np.where(np.isfinite(exc), exc, np.nan)
        excess_ax.semilogx(w, shown, color="tab:purple", lw=1.2,
                           label="worst excess over the plants")
        excess_ax.axhline(0.0, color="r", ls="--", lw=1.2, label="the bound (0 dB)")
        tol = report_tolerance(report)
        if tol is not None:
            excess_ax.axhline(tol, color="r", ls=":", lw=0.8,
                              label=f"tolerance {tol:g} dB")
        if np.isfinite(check.at_frequency):
            excess_ax.axvline(check.at_frequency, color="k", lw=0.7, ls=":")
            excess_ax.plot(check.at_frequency, check.worst_excess_db, "o", color="k", ms=4)
        fin = shown[np.isfinite(shown)]
        if fin.size:
            top = max(float(fin.max()), 0.0)
            bottom = max(float(fin.min()), min(float(fin.max()), 0.0) - 20.0)
            span = max(top - bottom, 0.5)
            excess_ax.set_ylim(bottom - 0.05 * span, top + 0.15 * span)
        excess_ax.set_xlim(w.min(), w.max())
        excess_ax.set_xlabel("ω [rad/s]")
        excess_ax.set_ylabel("excess [dB]\n(≤ 0 holds)")
        excess_ax.grid(True, which="both", alpha=0.3)
        excess_ax.legend(fontsize=7, loc="lower left")
    return ax


def report_tolerance(report) -> float | None:
    """The tolerance a box search recorded, if any (for the excess panel)."""
    box = getattr(report, "box", None)
    return None if box is None else float(box.tolerance_db)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True in ``mask``."""
    out = []
    start = None
    for i, v in enumerate(mask):
        if v and start is None:
            start = i
        if not v and start is not None:
            out.append((start, i))
            start = None
    if start is not None:
        out.append((start, mask.size - 1))
    return out

