"""Figures: Nichols chart with bounds and loop, templates, closed-loop magnitudes
of the family against the spec bounds, family step and disturbance responses.

Computing and plotting are separate: every function takes results
(Bounds, Templates, Report, response arrays) and an optional matplotlib ``ax``,
draws, and returns the axes. matplotlib is imported here only.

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
    phase = bounds.phase_deg
    if spec is None:
        table_all = bounds.forbidden
        active = np.ones(bounds.omega.size, dtype=bool)
    else:
        s_idx = bounds.spec_names.index(spec)
        table_all = bounds.spec_forbidden[s_idx]
        active = bounds.spec_active[s_idx].copy()
    loop_mag = loop_ph = margin = None
    if loop is not None:
        loop_mag, loop_ph = _loop_at(loop, bounds.omega)
        margin = np.array([bounds.margin_db(j, loop_mag[j], loop_ph[j], by_index=True,
                                            spec=spec).item()
                           if np.isfinite(loop_mag[j]) and active[j] else np.nan
                           for j in range(bounds.omega.size)])
    act = np.flatnonzero(active)
    sub, reason = pick_frequencies(bounds.omega[act], given=given_omega,
                                   margin_db=None if margin is None else margin[act],
                                   max_shown=max_shown)
    shown = act[sub]
    palette = _palette(bounds.omega[shown])

    # y-range: the drawn bounds' edges and the loop where it meets them
    finite = table_all[shown][np.isfinite(table_all[shown])]
    lo_plot, hi_plot = (float(np.percentile(finite, 1)) - 10.0,
                        float(np.percentile(finite, 99)) + 10.0) if finite.size \
        else (-40.0, 60.0)
    if loop_mag is not None:
        at = loop_mag[shown][np.isfinite(loop_mag[shown])]
        if at.size:
            lo_plot = min(lo_plot, float(at.min()) - 5.0)
            hi_plot = max(hi_plot, float(at.max()) + 5.0)
    lo_plot, hi_plot = max(lo_plot, -160.0), min(hi_plot, 220.0)
    if mag_range is not None:
        lo_plot, hi_plot = mag_range
    ph_min, ph_max = -360.0, 0.0
    if loop_ph is not None and np.isfinite(loop_ph[shown]).any():
        # the window holds the loop at the drawn bounds' ω (a delay's phase runs away
        # above them)
        p = loop_ph[shown][np.isfinite(loop_ph[shown])]
        ph_min = min(ph_min, 360.0 * math.floor(float(p.min()) / 360.0))
        ph_max = max(ph_max, 360.0 * math.ceil(float(p.max()) / 360.0))

    ax.set_xlim(ph_min, ph_max)
    ax.set_ylim(lo_plot, hi_plot)
    obstacles = _m_circle_grid(ax, ph_min, ph_max, lo_plot, hi_plot)
    if loop_mag is not None:
        ok = np.isfinite(loop_mag[shown])
        obstacles += list(zip(loop_ph[shown][ok], loop_mag[shown][ok], strict=True))
        # and the loop's curve, so that no label sits on it
        lw, lm, lp = (np.asarray(x, dtype=float) for x in loop)
        seen = (lm > lo_plot) & (lm < hi_plot) & (lp > ph_min) & (lp < ph_max)
        step = max(1, int(seen.sum()) // 150)
        obstacles += list(zip(lp[seen][::step], lm[seen][::step], strict=True))
    labels = _Labels(ax, (ph_min, ph_max), (lo_plot, hi_plot), obstacles)
    ph_axis, node = _tile_phase(phase, ph_min, ph_max)
    mag_axis = np.linspace(lo_plot - 10.0, hi_plot + 10.0,
                           int(min(1500, max(300, (hi_plot - lo_plot + 20.0) / 0.15))))
    slots = np.linspace(ph_min, ph_max, 2 * shown.size + 1)[1::2]
    edges = {}
    # the forbidden side of each bound: hatched in a strip this deep [dB] along it
    strip_db = 0.035 * (hi_plot - lo_plot)
    for r, j in enumerate(shown):
        color = palette[float(bounds.omega[j])]
        d = bound_distance_grid(table_all[j], mag_axis)[node]  # (n_ph, n_mag)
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
        edges[r] = _top_edge(table_all[j], lo_plot, hi_plot)[node]
    # the labels of the bounds with the least room to place first
    margin_x = 0.06 * (ph_max - ph_min)
    inner = (ph_axis > ph_min + margin_x) & (ph_axis < ph_max - margin_x)
    for r in sorted(edges, key=lambda r: np.isfinite(edges[r][inner]).sum()):
        cand = np.flatnonzero(np.isfinite(edges[r]) & inner)[::4]
        if cand.size == 0:
            continue
        j = shown[r]
        i = cand[labels.choose(ph_axis[cand], edges[r][cand], slots[r])]
        ax.text(ph_axis[i], edges[r][i], f"ω={bounds.omega[j]:.4g}", fontsize=7,
                color=palette[float(bounds.omega[j])], ha="center", va="bottom", zorder=7,
                fontweight="bold", bbox={"boxstyle": "round,pad=0.1", "fc": "white",
                                         "ec": "none", "alpha": 0.75})
    handles = [Line2D([], [], color="0.3", lw=1.5, label="QFT bound at the labelled ω"),
               Patch(facecolor="none", edgecolor="0.3", hatch="////", lw=0.0,
                     label="hatched: forbidden (the side of the bound L0 must not enter)"),
               Line2D([], [], color="0.55", ls=":", lw=0.9,
                      label="M-circles: |L/(1+L)| in dB")]
    if loop is not None:
        w_loop, mag, ph = loop
        ax.plot(ph, mag, color="k", lw=1.7, zorder=4)
        handles.insert(0, Line2D([], [], color="k", lw=1.7, label=loop_label))
        others = np.setdiff1d(np.arange(bounds.omega.size), shown)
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
            color = palette[float(bounds.omega[j])]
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
            ax.text(xs[k], ys[k], f"{bounds.omega[j]:.4g}", fontsize=7, color=color,
                    fontweight="bold", zorder=7, va="center",
                    ha="left" if dx[k] > 0 else "right")
        handles.append(Line2D([], [], ls="", marker="o", ms=7, mfc="0.6", mec="k",
                              label="L0 at the labelled ω (must lie outside that bound)"))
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

    plt = pyplot()
    step = report.step
    checks = {c.kind: c for c in getattr(report, "step_checks", ())}
    worst = _worst_steps(report)
    deadline = checks["step_settling_time"].target if "step_settling_time" in checks else None
    zoom_at = _zoom_window(step, worst, deadline)
    if axes is None:
        fig = plt.figure(figsize=(9, 10.5) if zoom_at else (9, 7))
        gs = fig.add_gridspec(3 if zoom_at else 2, 1,
                              height_ratios=[2.3, 1.6, 1.2] if zoom_at else [2.2, 1.2])
        ax_y = fig.add_subplot(gs[0])
        ax_u = fig.add_subplot(gs[-1], sharex=ax_y)
        axes = [ax_y, ax_u]
        if zoom_at:
            zoom_ax = fig.add_subplot(gs[1])
    elif zoom_at and zoom_ax is None and axes[0].get_subplotspec() is not None:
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
