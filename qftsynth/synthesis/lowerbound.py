"""A proven lower bound on khf for the spec's controller structure and root box.

Every certified design meets each counted spec, within the verification
tolerance, at every frequency of the check grid for every plant of the
verification set (CONTRACT §2). With the controller's roots in a box B of
root coordinates (log10 root magnitudes, log10 ωn and ζ of complex pairs),
the loop L0(jω) = khf·R(jω) has R = P0·G/khf, which depends on the roots only;
at each chosen check frequency, R(jω) lies in a Nichols rectangle (an
interval of phase and one of magnitude) computed exactly from the
monotonicity of every factor in its own coordinates (:func:`enclosure`).

For one plant (or one ordered plant pair of the tracking spread) each spec is
a quadratic inequality a·l² + 2·B·cos(ψ + θ)·l + c ≥ 0 in l = |L0| at the
loop phase ψ (:mod:`qftsynth.qft.quadratic`). Over a phase cell
[ψ0, ψ1] the magnitudes forbidden at *every* phase of the cell are those of
the same quadratic with cos(ψ + θ) replaced by its largest value on the cell;
their union over the plants is a cell table, a subset of the forbidden set at
each phase of the cell (:func:`cell_tables`). Over a range of cells the
intersection of their tables is read from a sparse table of intersections
(:class:`CellTables`). A gain is then surely forbidden for the whole box at
ω when the rectangle it puts L0 in lies inside one forbidden interval of
every cell the phase interval meets; the lowest gain not surely forbidden at
any frequency is the box's bound (:func:`box_bounds`). Branch and bound over
the boxes (best first, the widest coordinate split, boxes above the best
point of the relaxation or the incumbent design pruned) gives a global bound,
the least over the boxes still open, valid whenever the search stops.

What it drops, which only lowers the bound: nominal and family stability
(only the controller sign that :func:`controller_signs` allows by a
necessary condition of nominal stability is kept), every frequency and
plant not chosen, step-response targets and the tracking band derived from
them (a means of the tool, not the user's spec), the margins specs (their
check is on the crossings, not a per-frequency region), the prefilter
(tracking enters as the spread max|T_i|/min|T_i| <= upper/lower, what any
prefilter needs). Each spec limit is loosened by the verification tolerance.

Takes: Problem, the root box, optionally the certified khf of a design.
Returns: :class:`KhfLowerBound`.

References
----------
Chait, Y., Yaniv, O. (1993). Multi-input/single-output computer-aided control
design using the quantitative feedback theory. Int. J. Robust Nonlinear
Control 3(1), 47-54 (the quadratic inequalities).
Nataraj, P. S. V., Deshpande, S. G. (2007). Interval analysis based synthesis
of QFT controllers. (Interval branch and bound for the design-frequency
problem, real roots.)
Moore, R. E., Kearfott, R. B., Cloud, M. J. (2009). Introduction to Interval
Analysis. SIAM.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..analysis.check import verification_samples
from ..lti.nyquist import NyquistPlant
from ..model.problem import ControllerStructure, Problem
from ..qft.boundary import template_boundary
from ..qft.intervals import quadratic_forbidden, union_nan
from ..qft.quadratic import general_quadratic
from ..qft.raysearch import hull_vertices
from ..qft.templates import templates as compute_templates
from .fixed import absorb_fixed
from .lowerstability import NominalStability
from .parametrization import Parametrization
from .rootbox import PAD_DB, enclosure, intersect_keep, union_keep
from .structure import controller_signs, stability_poly

__all__ = ["LowerBoundOptions", "KhfLowerBound", "CellTables", "khf_lower_bound",
           "design_lower_bound", "lower_bound_entries",
           "constraint_tables", "cell_tables", "box_bounds", "counted_specs",
           "bound_frequencies", "LOWER_BOUND_SECONDS"]

# the default time of the lower bound after a synthesis [s] (qftsynth synth --lower-bound)
LOWER_BOUND_SECONDS = 20.0

_FLOOR_DB = -1.0e6   # the bound's start: below any khf a design can have


@dataclass(frozen=True)
class LowerBoundOptions:
    """Settings of the lower bound.

    seconds : wall time of the whole computation (tables and search) [s].
    per_decade : check-grid frequencies per decade used (log-spaced targets, each
        replaced by the nearest check frequency), besides the spec's design ones.
    n_cells : phase cells over 360°.
    k_keep : forbidden intervals kept per cell table (dropping one only relaxes).
    max_plants : per frequency at most this many template boundary points enter the
        per-plant quadratics.
    pair_plants : the tracking pairs (i, k): i among this many boundary points, k among
        this many vertices of the inverse template's convex hull (the farthest point
        from any −L0 is one: min|T|).
    batch : boxes split per step (their children are evaluated in one call).
    tol_db : the search stops when the bound is this close to the best point found.
    min_width : boxes narrower than this in every coordinate [decades, ζ] are not split.
    zeta : ζ range of complex pairs (the synthesizer's is (0.1, 1.5); this covers it
        and every lightly damped pair).
    incumbent_db : khf of a certified design of the structure [dB]: boxes whose bound
        passes it are pruned (the bound stays valid; it only saves time).
    """

    seconds: float = LOWER_BOUND_SECONDS
    per_decade: float = 8.0
    n_cells: int = 1024
    k_keep: int = 4
    max_plants: int = 120
    pair_plants: int = 40
    batch: int = 256
    tol_db: float = 0.01
    min_width: float = 1e-5
    zeta: tuple[float, float] = (0.0, 1.5)
    incumbent_db: float | None = None


@dataclass(frozen=True)
class KhfLowerBound:
    """The proven lower bound and how it was found.

    db : no controller of the structure with its roots in ``root_range`` (ζ of
        complex pairs in ``zeta``) has 20·log10 khf below this [dB]; None when not
        computed (``note`` says why) or when the specs do not bound khf from below.
    boxes : boxes evaluated; seconds : wall time; finished : the search closed (the
        bound is within ``tol_db`` of the best point of its relaxation, or every box
        was pruned or is at the resolution): a longer run would not raise it.
    relaxed_db : the lowest khf of a root set found that meets every constraint the
        bound uses (an upper bound on what the bound can reach; a gap between it and
        a design is the search's or the relaxation's, not the bound's).
    """

    db: float | None
    boxes: int = 0
    seconds: float = 0.0
    finished: bool = False
    relaxed_db: float | None = None
    relaxed_point: dict | None = None
    root_range: tuple[float, float] | None = None
    zeta: tuple[float, float] | None = None
    n_frequencies: int = 0
    n_plants: int = 0
    signs: tuple[int, ...] = ()
    note: str = ""
    table_seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """design.json's ``khf_lower_bound`` details (CONTRACT §10)."""
        out = {"boxes_explored": self.boxes, "seconds": round(self.seconds, 3),
               "finished": self.finished,
               "root_range": list(self.root_range) if self.root_range else None,
               "zeta": list(self.zeta) if self.zeta else None,
               "frequencies": self.n_frequencies, "plants": self.n_plants,
               "signs": list(self.signs), "relaxed_optimum_db": self.relaxed_db,
               "relaxed_optimum": self.relaxed_point, "table_seconds":
               round(self.table_seconds, 3)}
        if self.note:
            out["note"] = self.note
        out.update(self.extra)
        return out

    def sentence(self, khf_db: float | None) -> str:
        """report.md's line."""
        if self.db is None:
            return f"lower bound on khf: not computed ({self.note or 'no bound'})"
        lo, hi = self.root_range or (math.nan, math.nan)
        text = f"no controller of this structure in the box has khf below {self.db:.2f} dB (proved)"
        if khf_db is not None and math.isfinite(khf_db):
            text += f"; this design is {khf_db - self.db:.2f} dB above"
        how = "finished" if self.finished else "stopped at the time limit"
        text += f" (roots in [{lo:.4g}, {hi:.4g}] rad/s"
        return text + f"; {self.boxes} boxes, {self.seconds:.1f} s, {how})"


# ---------------------------------------------------------------------------
# the constraints: cell tables of surely forbidden |L0| per frequency
# ---------------------------------------------------------------------------

def bound_frequencies(problem: Problem, per_decade: float, specs: list) -> np.ndarray:
    """Frequencies of the check grid (the spec's check and design frequencies, as
    verify checks them) where some counted spec applies: the spec's design
    frequencies and, ``per_decade`` to a decade, the check frequencies nearest to
    log-spaced targets."""
    if problem.plant.measured_omega() is not None:
        grid = np.asarray(problem.check_omega, float)
    else:
        grid = np.union1d(problem.check_omega, problem.design_omega)
    grid = grid[grid > 0]
    if not specs:
        return grid[:0]
    on = np.zeros(grid.size, dtype=bool)
    for sp in specs:
        on |= sp.active(grid)
    grid = grid[on]
    if grid.size == 0:
        return grid
    chosen = set(np.flatnonzero(np.isin(grid, problem.design_omega)).tolist())
    if per_decade > 0 and grid.size > 1:
        n = max(2, int(round(per_decade * math.log10(grid.max() / grid.min()))) + 1)
        targets = np.logspace(math.log10(grid.min()), math.log10(grid.max()), n)
        lg = np.log(grid)
        chosen |= set(np.abs(lg[None, :] - np.log(targets)[:, None]).argmin(axis=1).tolist())
    return grid[sorted(chosen)]


def counted_specs(problem: Problem) -> tuple[list, list[str]]:
    """The specs every certified design meets on the check grid, and what is dropped."""
    keep, dropped = [], []
    for sp in problem.specs:
        if sp.kind == "margins":
            dropped.append(f"{sp.name} (margins: checked at the crossings)")
        elif sp.derived_band:
            dropped.append(f"{sp.name} (a band derived from step targets)")
        else:
            keep.append(sp)
    return keep, dropped


def _quadratics(sp, j: int, omega: float, rel: np.ndarray, p_abs: np.ndarray, p0_abs: float,
                rows: np.ndarray, far: np.ndarray, general, slack: float):
    """(a, B, θ, c) per plant (or per ordered pair for tracking): allowed where
    a·l² + 2·B·cos(ψ + θ)·l + c >= 0."""
    if sp.kind == "tracking":
        delta2 = (float(sp.upper_mag(omega)) / float(sp.lower_mag(omega)) * slack ** 2) ** 2
        ti, tk = rel[rows][:, None], rel[far][None, :]
        ai, ak = np.abs(ti) ** 2, np.abs(tk) ** 2
        q = delta2 * ak * ti - ai * tk
        a = ai * ak * (delta2 - 1.0)
        c = delta2 * ak - ai
        a, q, c = np.broadcast_arrays(a, q, c)
        return a.ravel(), np.abs(q).ravel(), np.angle(q).ravel(), c.ravel()
    w = float(sp.upper_mag(omega)) * slack
    if sp.is_general:
        terms = tuple(t[rows, j] for t in general)
        qa, k, qc = general_quadratic(terms, w)
        return qa, np.abs(k), np.angle(k), qc
    tau, theta = np.abs(rel[rows]), np.angle(rel[rows])
    w2 = w * w
    if sp.kind == "stability":
        return tau * tau * (w2 - 1.0), w2 * tau, theta, np.full(tau.size, w2)
    if sp.kind == "output_disturbance":
        return tau * tau, tau, theta, np.full(tau.size, 1.0 - 1.0 / w2)
    if sp.kind == "input_disturbance":
        return w2 * tau * tau, w2 * tau, theta, w2 - p_abs[rows] ** 2
    if sp.kind == "control_effort":
        return w2 * tau * tau - 1.0 / p0_abs ** 2, w2 * tau, theta, np.full(tau.size, w2)
    raise ValueError(f"no quadratic for a {sp.kind} spec")


def _max_cos(theta: np.ndarray, n_cells: int) -> np.ndarray:
    """max of cos(ψ + θ) over each phase cell ψ ∈ [−2π + 2πc/N, −2π + 2π(c+1)/N]:
    shape (N, n). At the cell's ends (cos by the angle-sum formula), or 1 in the
    cell that holds ψ = −θ (mod 2π)."""
    edges = 2.0 * np.pi * np.arange(n_cells + 1) / n_cells  # (−2π shifts nothing)
    ends = np.cos(edges)[:, None] * np.cos(theta)[None, :] - \
        np.sin(edges)[:, None] * np.sin(theta)[None, :]
    out = np.maximum(ends[:-1], ends[1:])
    top = np.floor(np.mod(-theta, 2.0 * np.pi) / (2.0 * np.pi / n_cells)).astype(int)
    out[np.clip(top, 0, n_cells - 1), np.arange(theta.size)] = 1.0
    return np.minimum(out, 1.0)


def cell_tables(items: list[tuple[np.ndarray, ...]], n_cells: int, keep: int,
                chunk: int = 512) -> np.ndarray:
    """The |L0| [dB] forbidden at every phase of each cell by some item (a, B, θ, c),
    shape (n_cells, keep, 2): per item the quadratic with cos(ψ + θ) at its largest
    over the cell (a·l² + 2·B·cos·l + c, B >= 0, is then largest over the cell, and
    negative there only if negative at every phase of it), united over the items."""
    table = np.full((n_cells, keep, 2), np.nan)
    for a, b, th, c in items:
        good = np.isfinite(a) & np.isfinite(b) & np.isfinite(th) & np.isfinite(c)
        a, b, th, c = a[good], np.maximum(b[good], 0.0), th[good], c[good]
        for s in range(0, a.size, chunk):
            sl = slice(s, s + chunk)
            bm = b[sl][None, :] * _max_cos(th[sl], n_cells)
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                lo, hi = quadratic_forbidden(np.broadcast_to(a[sl], bm.shape), bm,
                                             np.broadcast_to(c[sl], bm.shape), db=True)
            lo = np.where(lo == np.inf, np.nan, lo + PAD_DB).reshape(n_cells, -1)
            hi = np.where(np.isnan(lo.reshape(hi.shape)), np.nan, hi - PAD_DB
                          ).reshape(n_cells, -1)
            both = np.concatenate([table, np.stack([lo, hi], axis=-1)], axis=1)
            table = _union_fast(both[..., 0], both[..., 1], keep)
    return table


def _union_fast(lo: np.ndarray, hi: np.ndarray, keep: int) -> np.ndarray:
    """:func:`union_keep`, through :func:`union_nan` where that is exact: a row with
    fewer than ``_UNION_WIDE`` pieces (union_nan fills gaps only beyond its k_max);
    the other rows by the exact sort."""
    lo, hi = lo.copy(), hi.copy()
    bad = ~(hi > lo)
    lo[bad] = np.nan
    hi[bad] = np.nan
    wide = union_nan(lo.copy(), hi.copy(), _UNION_WIDE)
    full = ~np.isnan(wide[:, -1, 0])
    out = np.full((lo.shape[0], keep, 2), np.nan)
    if np.any(~full):
        part = wide[~full]
        if _UNION_WIDE > keep:  # keep the widest
            width = np.where(np.isnan(part[..., 0]), -1.0, part[..., 1] - part[..., 0])
            idx = np.sort(np.argsort(-width, axis=1, kind="stable")[:, :keep], axis=1)
            part = np.take_along_axis(part, idx[..., None], axis=1)
            ok = np.take_along_axis(width, idx, axis=1) >= 0
            part = np.where(ok[..., None], part, np.nan)
            order = np.argsort(~ok, axis=1, kind="stable")
            part = np.take_along_axis(part, order[..., None], axis=1)
        out[~full] = part[:, :keep]
    if np.any(full):
        out[full] = union_keep(lo[full], hi[full], keep)
    return out


_UNION_WIDE = 8


class CellTables:
    """Per frequency, the cells' tables and the intersections over runs of 2^j cells
    (a sparse table over the doubled, circular cell axis), so that the intersection
    over any run of cells is that of two entries.

    tables : (n_freq, n_levels, 2·n_cells, keep, 2) [dB of |L0|].
    """

    def __init__(self, cells: np.ndarray, keep: int):
        n_freq, n_cells = cells.shape[:2]
        self.n_cells = n_cells
        self.keep = keep
        levels = int(math.floor(math.log2(n_cells))) + 1
        tab = np.full((n_freq, levels, 2 * n_cells, keep, 2), np.nan)
        tab[:, 0] = np.concatenate([cells, cells], axis=1)
        for j in range(1, levels):
            h = 1 << (j - 1)
            m = 2 * n_cells - (1 << j) + 1
            tab[:, j, :m] = intersect_keep(tab[:, j - 1, :m], tab[:, j - 1, h:h + m], keep)
        self.tables = tab
        top = levels - 1
        self.full = intersect_keep(tab[:, top, 0], tab[:, top, n_cells - (1 << top)], keep)

    def query(self, phase_lo: np.ndarray, phase_hi: np.ndarray) -> np.ndarray:
        """|L0| [dB] forbidden at every phase of [phase_lo, phase_hi] (rad, shape
        (B, n_freq)) as far as the tables know: (B, n_freq, keep, 2)."""
        n = self.n_cells
        step = 2.0 * np.pi / n
        k = np.floor(phase_lo / (2.0 * np.pi))
        lo = phase_lo - 2.0 * np.pi * k  # in [0, 2π): cell c covers [c·step, (c+1)·step]
        hi = phase_hi - 2.0 * np.pi * k
        ia = np.clip(np.floor(lo / step), 0, n - 1).astype(np.int64)
        span = np.floor(hi / step).astype(np.float64) - ia + 1
        bad = ~np.isfinite(span)
        whole = bad | (span >= n)
        length = np.where(whole, 1, np.clip(span, 1, n)).astype(np.int64)
        lev = np.floor(np.log2(length)).astype(np.int64)
        f = np.broadcast_to(np.arange(phase_lo.shape[1])[None, :], phase_lo.shape)
        first = self.tables[f, lev, ia]
        second = self.tables[f, lev, ia + length - (1 << lev)]
        out = intersect_keep(first, second, self.keep)
        if np.any(whole):
            out[whole] = self.full[f[whole]]
        return out


def _spread_subset(points: np.ndarray, m: int) -> np.ndarray:
    """Indices of ``m`` template points spread over the template in Nichols
    coordinates (each scaled to the template's extent): the convex hull's vertices,
    then farthest-point sampling. Any subset is valid for the bound (fewer plants
    forbid less); a spread one keeps it close to the whole set's."""
    ph = np.unwrap(np.angle(points))
    ph = np.angle(np.exp(1j * (ph - np.median(ph))))
    xy = np.column_stack([ph, np.log(np.abs(points))])
    span = np.ptp(xy, axis=0)
    xy = xy / np.where(span > 1e-12, span, 1.0)
    chosen = list(hull_vertices(xy)[:m])
    if not chosen:
        chosen = [0]
    dist = np.full(xy.shape[0], np.inf)
    for i in chosen:
        dist = np.minimum(dist, np.sum((xy - xy[i]) ** 2, axis=1))
    while len(chosen) < m:
        i = int(np.argmax(dist))
        if dist[i] <= 0:
            break
        chosen.append(i)
        dist = np.minimum(dist, np.sum((xy - xy[i]) ** 2, axis=1))
    return np.sort(np.array(chosen, dtype=int))


def constraint_tables(problem: Problem, opts: LowerBoundOptions, extra: np.ndarray = ()
                      ) -> tuple[np.ndarray, np.ndarray, CellTables | None, dict]:
    """(frequencies [rad/s], P0 there, the cell tables, what was used); ``extra``:
    check frequencies to use besides :func:`bound_frequencies`."""
    specs, dropped = counted_specs(problem)
    omega = np.union1d(bound_frequencies(problem, opts.per_decade, specs),
                       np.asarray(extra, float))
    values, _, how = verification_samples(problem)
    info = {"dropped_specs": dropped, "plants": int(values.shape[0]), "sampling": how}
    if omega.size == 0:
        return omega, np.zeros(0, complex), None, info
    tpl = compute_templates(problem, omega, values=values)
    rel_all = tpl.relative()
    p_abs_all = np.abs(tpl.response)
    p0 = tpl.nominal.copy()
    slack = 10.0 ** (problem.verification.tolerance_db / 20.0)
    general = {}
    for sp in specs:
        if sp.is_general:
            a_, b_, c_, d_ = sp.terms.at(problem.plant, tpl.parameters, omega, tpl.response)
            with np.errstate(divide="ignore", invalid="ignore"):
                general[sp.name] = (a_, b_ / tpl.nominal[None, :], c_, d_ / tpl.nominal[None, :])
    cells = np.full((omega.size, opts.n_cells, opts.k_keep, 2), np.nan)
    used = 0
    for j, w in enumerate(omega):
        rel = rel_all[:, j]
        finite = np.flatnonzero(np.isfinite(rel) & (rel != 0))
        if finite.size == 0:
            continue
        rows = finite[template_boundary(rel[finite])]
        rows = np.union1d(rows, [tpl.nominal_index]) if tpl.nominal_index in finite else rows
        if rows.size > opts.max_plants:
            rows = rows[_spread_subset(rel[rows], opts.max_plants)]
        inv = 1.0 / rel[finite]
        far = finite[hull_vertices(np.column_stack([inv.real, inv.imag]))]
        if far.size > opts.pair_plants:
            far = far[_spread_subset(rel[far], opts.pair_plants)]
        near = rows if rows.size <= opts.pair_plants else \
            rows[_spread_subset(rel[rows], opts.pair_plants)]
        used = max(used, rows.size)
        items = [_quadratics(sp, j, float(w), rel, p_abs_all[:, j], float(abs(p0[j])),
                             near if sp.kind == "tracking" else rows, far,
                             general.get(sp.name), slack)
                 for sp in specs if sp.active(w)]
        cells[j] = cell_tables(items, opts.n_cells, opts.k_keep)
    info["plants_per_frequency"] = used
    return omega, p0, CellTables(cells, opts.k_keep), info


# ---------------------------------------------------------------------------
# the loop over a box of roots
# ---------------------------------------------------------------------------

def box_bounds(tables: CellTables, structure: ControllerStructure, omega: np.ndarray,
               p0: np.ndarray, signs: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               stability: NominalStability | None = None) -> np.ndarray:
    """Per box (rows of lo, hi with its sign), the lowest khf [dB] not surely
    forbidden at some frequency nor by the nominal closed loop's stability
    (+inf: every gain is; ``_FLOOR_DB``: no bound)."""
    p_lo, p_hi, m_lo, m_hi = enclosure(structure, omega, lo, hi)
    shift = np.angle(p0)[None, :] + np.where(signs < 0, np.pi, 0.0)[:, None]
    with np.errstate(divide="ignore"):
        gain0 = 20.0 * np.log10(np.abs(p0))[None, :]
    forb = tables.query(p_lo + shift, p_hi + shift)  # (B, F, K, 2) of |L0|
    a, b = forb[..., 0], forb[..., 1]
    ml = (m_lo + gain0)[..., None]
    mh = (m_hi + gain0)[..., None]
    with np.errstate(invalid="ignore"):
        g_lo = a - ml
        g_hi = b - mh
        full = (a == -np.inf) & (b == np.inf)
        g_lo = np.where(full, -np.inf, g_lo)
        g_hi = np.where(full, np.inf, g_hi)
        ok = g_hi > g_lo
    g_lo = np.where(ok, g_lo, np.nan).reshape(lo.shape[0], -1)
    g_hi = np.where(ok, g_hi, np.nan).reshape(lo.shape[0], -1)
    if stability is not None:
        unstable = stability.forbidden(signs, lo, hi)
        g_lo = np.concatenate([g_lo, unstable[..., 0]], axis=1)
        g_hi = np.concatenate([g_hi, unstable[..., 1]], axis=1)
    return _lowest_allowed(g_lo, g_hi)


def _lowest_allowed(g_lo: np.ndarray, g_hi: np.ndarray) -> np.ndarray:
    """The least gain >= the floor inside none of the open intervals (g_lo, g_hi) of
    its row (NaN: none): jump past every interval holding it until none does."""
    g = np.full(g_lo.shape[0], _FLOOR_DB)
    with np.errstate(invalid="ignore"):
        for _ in range(g_lo.shape[1] + 1):
            inside = (g_lo < g[:, None]) & (g[:, None] < g_hi)
            new = np.where(inside, g_hi, -np.inf).max(axis=1)
            up = new > g
            if not up.any():
                break
            g = np.where(up, new, g)
    return g


# ---------------------------------------------------------------------------
# branch and bound
# ---------------------------------------------------------------------------

def _root_box(structure: ControllerStructure, root_range: tuple[float, float],
              zeta: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = Parametrization(structure, 1).bounds(root_range[0], root_range[1], zeta)
    return lo[1:], hi[1:]


def _order_groups(structure: ControllerStructure) -> list[tuple[int, int]]:
    """Pairs of coordinates (k, k') of interchangeable roots kept ordered (x_k <= x_k'):
    real roots of one kind, and complex pairs of one kind by log10 ωn."""
    sl = Parametrization(structure, 1).slices()
    out = []
    for name, step in (("rz", 1), ("rp", 1), ("cz", 2), ("cp", 2)):
        idx = list(range(sl[name].start - 1, sl[name].stop - 1, step))
        out += list(zip(idx[:-1], idx[1:], strict=True))
    return out


@dataclass
class _Search:
    """The open boxes of the branch and bound and what it has found."""

    lo: np.ndarray
    hi: np.ndarray
    sign: np.ndarray
    bound: np.ndarray
    best_db: float = math.inf     # the lowest relaxed point found
    best_x: np.ndarray | None = None
    best_sign: int = 1
    closed_min: float = math.inf  # least bound of the boxes pruned or at the resolution
    boxes: int = 0

    def lower(self) -> float:
        return float(min(self.closed_min, self.bound.min() if self.bound.size else math.inf))


def _evaluate(search: _Search, ev, lo: np.ndarray, hi: np.ndarray, sign: np.ndarray,
              cut: float, tol: float) -> None:
    """Bound the boxes and their centres, keep those that can still matter."""
    mid = 0.5 * (lo + hi)
    both = ev(np.concatenate([sign, sign]), np.concatenate([lo, mid]),
              np.concatenate([hi, mid]))
    bound, point = both[:lo.shape[0]], both[lo.shape[0]:]
    search.boxes += lo.shape[0]
    i = int(np.argmin(point))
    if point[i] < search.best_db:
        search.best_db = float(point[i])
        search.best_x = mid[i].copy()
        search.best_sign = int(sign[i])
    cut = min(cut, search.best_db)
    keep = bound < cut - tol
    if np.any(~keep):
        search.closed_min = min(search.closed_min, float(bound[~keep].min()))
    search.lo = np.concatenate([search.lo, lo[keep]])
    search.hi = np.concatenate([search.hi, hi[keep]])
    search.sign = np.concatenate([search.sign, sign[keep]])
    search.bound = np.concatenate([search.bound, bound[keep]])


def _branch(search: _Search, ev, opts: LowerBoundOptions, scale: np.ndarray,
            pairs: list[tuple[int, int]], deadline: float, cut: float) -> bool:
    """Best first until the deadline; True when no box is left open."""
    tol = opts.tol_db
    while search.bound.size:
        if time.perf_counter() > deadline:
            return False
        c = min(cut, search.best_db) - tol
        drop = search.bound >= c
        if drop.any():
            search.closed_min = min(search.closed_min, float(search.bound[drop].min()))
            for name in ("lo", "hi", "sign", "bound"):
                setattr(search, name, getattr(search, name)[~drop])
            if not search.bound.size:
                break
        n = min(opts.batch, search.bound.size)
        pick = np.argpartition(search.bound, n - 1)[:n] if n < search.bound.size else \
            np.arange(search.bound.size)
        rest = np.ones(search.bound.size, dtype=bool)
        rest[pick] = False
        lo, hi, sign, bound = search.lo[pick], search.hi[pick], search.sign[pick], \
            search.bound[pick]
        for name in ("lo", "hi", "sign", "bound"):
            setattr(search, name, getattr(search, name)[rest])
        width = (hi - lo) * scale[None, :]
        k = np.argmax(width, axis=1)
        fine = width[np.arange(n), k] < opts.min_width
        if fine.any():
            search.closed_min = min(search.closed_min, float(bound[fine].min()))
        lo, hi, sign, k = lo[~fine], hi[~fine], sign[~fine], k[~fine]
        if lo.shape[0] == 0:
            continue
        r = np.arange(lo.shape[0])
        mid = 0.5 * (lo[r, k] + hi[r, k])
        lo2, hi2 = lo.copy(), hi.copy()
        hi[r, k] = mid
        lo2[r, k] = mid
        lo = np.concatenate([lo, lo2])
        hi = np.concatenate([hi, hi2])
        sign = np.concatenate([sign, sign])
        ordered = np.ones(lo.shape[0], dtype=bool)
        for a, b in pairs:  # a box wholly with x_a > x_b holds only reorderings
            ordered &= lo[:, a] <= hi[:, b]
        _evaluate(search, ev, lo[ordered], hi[ordered], sign[ordered], cut, tol)
    return True


def _stability(problem: Problem, structure: ControllerStructure, box, zeta
               ) -> NominalStability | None:
    """The nominal loop's stability test, or None for a plant without polynomials
    (measured, or a callable family): then only the sign is kept."""
    try:
        plant = stability_poly(problem, problem.plant.nominal_values(), structure)
    except NotImplementedError:
        return None
    if isinstance(plant, NyquistPlant):
        return None
    return NominalStability(structure, plant, box, zeta)


_REFINE_ROUNDS = 6


def _search(ev, structure: ControllerStructure, lo0: np.ndarray, hi0: np.ndarray,
            signs: list[int], opts: LowerBoundOptions, cut: float, deadline: float
            ) -> tuple[_Search, bool]:
    """One branch and bound from the whole root box."""
    d = lo0.size
    s = np.array(signs, float)
    search = _Search(np.zeros((0, d)), np.zeros((0, d)), np.zeros(0), np.zeros(0))
    _evaluate(search, ev, np.repeat(lo0[None, :], s.size, axis=0),
              np.repeat(hi0[None, :], s.size, axis=0), s, cut, opts.tol_db)
    if d == 0:
        search.closed_min = min(search.closed_min, search.lower())
        search.bound = np.zeros(0)
        return search, True
    return search, _branch(search, ev, opts, np.ones(d), _order_groups(structure),
                           deadline, cut)


def _worst_frequencies(problem: Problem, structure: ControllerStructure, sign: int,
                       x: np.ndarray, omega: np.ndarray, count: int = 4) -> np.ndarray:
    """The check frequencies, not yet used, where the relaxation's best root set
    (x with its gain) breaks a counted spec worst (the tracking spread for
    tracking): where the constraints between the used frequencies are loosest."""
    from ..analysis.check import verify_continuous
    from ..model.design import Design

    g = Parametrization(structure, sign).to_zpk(x)
    rep = verify_continuous(problem, Design(g, None, problem=problem.name),
                            time_domain=False, box_search=False)
    specs, _ = counted_specs(problem)
    names = {sp.name for sp in specs if sp.kind != "tracking"}
    worst = np.full(rep.omega.size, -np.inf)
    for c in rep.checks:
        if c.spec in names and np.size(c.excess_by_frequency) == rep.omega.size:
            worst = np.maximum(worst, c.excess_by_frequency)
    if rep.spread is not None and any(sp.kind == "tracking" for sp in specs):
        t = problem.tracking_spec
        ex = np.where(t.active(rep.omega), rep.spread.family_db - rep.spread.allowed_db,
                      -np.inf)
        worst = np.maximum(worst, np.nan_to_num(ex, nan=-np.inf))
    grid = np.union1d(problem.check_omega, problem.design_omega)
    ok = np.isin(rep.omega, grid) & ~np.isin(rep.omega, omega) & \
        (worst > problem.verification.tolerance_db)
    picked: list[float] = []
    for i in np.flatnonzero(ok)[np.argsort(-worst[ok])]:  # worst first, a peak each
        if all(abs(math.log10(rep.omega[i] / w)) > 0.05 for w in picked):
            picked.append(float(rep.omega[i]))
        if len(picked) >= count:
            break
    return np.array(picked)


def khf_lower_bound(problem: Problem, *, root_range: tuple[float, float] | None = None,
                    options: LowerBoundOptions | None = None) -> KhfLowerBound:
    """A proven lower bound on khf for ``problem``'s controller structure.

    Parameters
    ----------
    problem : Problem
        A SISO problem (continuous; a sampled-data problem returns None with a note;
        fixed controller elements are absorbed into the plant and their khf added).
    root_range : (ω_lo, ω_hi) [rad/s], optional
        The box of every root magnitude (default ``problem.root_range``; the
        synthesizer's design.json ``root_range`` when it searched a wider one).
    options : LowerBoundOptions

    Returns
    -------
    KhfLowerBound
    """
    opts = options or LowerBoundOptions()
    t0 = time.perf_counter()
    box = tuple(float(v) for v in (root_range or problem.root_range))
    if problem.digital is not None:
        return KhfLowerBound(None, root_range=box, note="not computed for sampled-data "
                             "problems (the structure's roots are z-plane roots)")
    fixed_db = 0.0
    if problem.controller.fixed is not None:
        fixed_db = 20.0 * math.log10(abs(problem.controller.fixed.gain))
        problem = absorb_fixed(problem)
    structure = problem.controller
    try:
        signs, _ = controller_signs(problem, structure)
    except NotImplementedError:
        signs = [1, -1]
    omega, p0, tables, info = constraint_tables(problem, opts)
    t_tab = time.perf_counter() - t0
    common = dict(root_range=box, zeta=opts.zeta, n_frequencies=int(omega.size),
                  n_plants=info["plants"], signs=tuple(signs), table_seconds=t_tab,
                  extra={k: v for k, v in info.items() if k != "plants"})
    if tables is None:
        return KhfLowerBound(None, seconds=t_tab, note="no spec applies on the check grid",
                             **common)

    stability = _stability(problem, structure, box, opts.zeta)

    def ev(sign, lo, hi):
        return box_bounds(tables, structure, omega, p0, sign, lo, hi, stability)

    lo0, hi0 = _root_box(structure, box, opts.zeta)
    cut = math.inf if opts.incumbent_db is None else opts.incumbent_db - fixed_db
    deadline = t0 + opts.seconds
    extra, rounds, boxes, low = np.zeros(0), 0, 0, -math.inf
    while True:
        search, finished = _search(ev, structure, lo0, hi0, signs, opts, cut, deadline)
        boxes += search.boxes
        low = max(low, search.lower())  # every round's bound is valid: the highest
        # a finished search whose best root set breaks a spec between the frequencies
        # used: those frequencies join, and the search runs again
        left = deadline - time.perf_counter()
        if not (finished and search.best_x is not None and math.isfinite(search.best_db)
                and rounds < _REFINE_ROUNDS and left > 1.2 * t_tab
                and low < cut - opts.tol_db):
            break
        x = np.concatenate([[search.best_db / 20.0], search.best_x])
        more = _worst_frequencies(problem, structure, search.best_sign, x, omega)
        if more.size == 0:
            break
        extra = np.union1d(extra, more)
        t1 = time.perf_counter()
        omega, p0, tables, _ = constraint_tables(problem, opts, extra)
        t_tab = time.perf_counter() - t1
        rounds += 1
    common["n_frequencies"] = int(omega.size)
    common["extra"]["refinement_rounds"] = rounds
    common["extra"]["added_frequencies"] = [float(w) for w in extra]
    point = None
    if search.best_x is not None and math.isfinite(search.best_db):
        x = np.concatenate([[search.best_db / 20.0], search.best_x])
        g = Parametrization(structure, search.best_sign).to_zpk(x)
        point = {"controller": g.describe(), "x": [float(v) for v in x],
                 "sign": search.best_sign}
    relaxed = search.best_db + fixed_db if math.isfinite(search.best_db) else None
    seconds = time.perf_counter() - t0
    if low == math.inf:
        return KhfLowerBound(None, boxes, seconds, finished, relaxed, point,
                             note="no root set of the box meets the constraints: no "
                             "controller of this structure meets the specs", **common)
    if low <= _FLOOR_DB + 1.0:
        return KhfLowerBound(None, boxes, seconds, finished, relaxed, point,
                             note="the specs at these frequencies do not bound khf from "
                             "below in this box", **common)
    return KhfLowerBound(low + fixed_db, boxes, seconds, finished, relaxed, point,
                         **common)


def design_lower_bound(problem: Problem, design, certified: bool, seconds: float,
                       say=None) -> KhfLowerBound:
    """:func:`khf_lower_bound` for the box a synthesis searched (design.json's
    ``root_range``), pruned against the design's khf when it is certified."""
    box = design.extra.get("root_range") or problem.root_range
    inc = design.khf_db if certified and math.isfinite(design.khf_db) else None
    if say:
        say(f"lower bound on khf: branch and bound over the root box [{box[0]:.4g}, "
            f"{box[1]:.4g}] rad/s for {seconds:g} s …")
    got = khf_lower_bound(problem, root_range=(float(box[0]), float(box[1])),
                          options=LowerBoundOptions(seconds=seconds, incumbent_db=inc))
    if say:
        say(got.sentence(design.khf_db))
    return got


def lower_bound_entries(bound: KhfLowerBound | None, khf_db: float | None) -> dict:
    """design.json's ``khf_lower_bound_db`` and ``khf_lower_bound`` (CONTRACT §10);
    ``bound`` None: not computed (``--lower-bound 0``)."""
    if bound is None:
        return {"khf_lower_bound_db": None,
                "khf_lower_bound": {"boxes_explored": 0, "seconds": 0.0, "finished": False,
                                    "note": "not computed (lower bound time 0)"}}
    details = bound.to_dict()
    details["statement"] = bound.sentence(khf_db)
    if bound.db is not None and khf_db is not None and math.isfinite(khf_db):
        details["gap_db"] = khf_db - bound.db
    return {"khf_lower_bound_db": bound.db, "khf_lower_bound": details}
