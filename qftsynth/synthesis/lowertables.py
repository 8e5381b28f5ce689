"""The lower bound's constraints: per check frequency, cell tables of the |L0| [dB]
surely forbidden at every phase of each phase cell (:mod:`qftsynth.synthesis.lowerbound`).

For one plant (or one ordered plant pair of the tracking spread) each spec is
a quadratic inequality a·l² + 2·B·cos(ψ + θ)·l + c ≥ 0 in l = |L0| at the
loop phase ψ (:mod:`qftsynth.qft.quadratic`). Over a phase cell [ψ0, ψ1] the
magnitudes forbidden at *every* phase of the cell are those of the same
quadratic with cos(ψ + θ) replaced by its largest value on the cell; their
union over the plants is a cell table, a subset of the forbidden set at each
phase of the cell (:func:`cell_tables`). Over a range of cells the
intersection of their tables is read from a sparse table of intersections
(:class:`CellTables`). Any subset of the plants and of the check frequencies
gives valid tables (fewer constraints forbid less), so the plants are chosen
for speed: the template's convex hull and its extremes per row and column of
a grid in Nichols coordinates, spread by farthest-point sampling
(:func:`boundary_subset`); the frequencies are built in a coarse-to-fine
order, so a table cut short by the deadline still spreads over the band.

Takes: Problem, the table settings, frequencies.
Returns: :class:`CellTables` and the nominal plant there (:class:`TableBuilder`).

References
----------
Chait, Y., Yaniv, O. (1993). Multi-input/single-output computer-aided control
design using the quantitative feedback theory. Int. J. Robust Nonlinear
Control 3(1), 47-54 (the quadratic inequalities).
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..analysis.check import verification_samples
from ..model.problem import Problem
from ..qft.intervals import forbidden_convex, quadratic_forbidden, union_nan
from ..qft.quadratic import general_quadratic
from ..qft.raysearch import hull_vertices
from ..qft.templates import templates as compute_templates
from .rootbox import PAD_DB, intersect_keep, union_keep

__all__ = ["CellTables", "TableBuilder", "cell_tables", "counted_specs", "bound_frequencies",
           "boundary_subset", "coarse_to_fine"]


# ---------------------------------------------------------------------------
# which specs and frequencies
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
                if np.all(a[sl] > 0):  # one interval per item: half the union's work
                    lo, hi = forbidden_convex(a[sl][None, :], bm, c[sl][None, :])
                else:
                    lo, hi = quadratic_forbidden(np.broadcast_to(a[sl], bm.shape), bm,
                                                 np.broadcast_to(c[sl], bm.shape), db=False)
                empty = lo == np.inf
                lo = np.where(empty, np.nan, 20.0 * np.log10(lo) + PAD_DB).reshape(n_cells, -1)
                hi = np.where(empty, np.nan, 20.0 * np.log10(hi) - PAD_DB).reshape(n_cells, -1)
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


def _inward32(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Forbidden intervals (…, 2) as float32, each end rounded towards the inside
    (the stored interval within the exact one: it forbids less, never more)."""
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    with np.errstate(invalid="ignore"):
        lo32 = np.where(lo32 < lo, np.nextafter(lo32, np.float32(np.inf)), lo32)
        hi32 = np.where(hi32 > hi, np.nextafter(hi32, np.float32(-np.inf)), hi32)
    return np.stack([lo32, hi32], axis=-1)


class CellTables:
    """Per frequency, the cells' tables and the intersections over runs of 2^j cells
    (a sparse table over the doubled, circular cell axis), so that the intersection
    over any run of cells is that of two entries.

    tables : (n_freq, n_levels, 2·n_cells, keep, 2) [dB of |L0|], float32 with each
    end rounded inwards (half the memory the look-ups walk; a subset of the float64
    intervals). Frequencies join with :meth:`extend` (into spare capacity: the
    tables of a search grow without copying them at every join).
    """

    def __init__(self, cells: np.ndarray, keep: int):
        n_freq, n_cells = cells.shape[:2]
        self.n_cells = n_cells
        self.keep = keep
        levels = int(math.floor(math.log2(n_cells))) + 1
        tab = np.full((n_freq, levels, 2 * n_cells, keep, 2), np.nan, dtype=np.float32)
        prev = np.concatenate([cells, cells], axis=1)
        tab[:, 0] = _inward32(prev[..., 0], prev[..., 1])
        for j in range(1, levels):
            h = 1 << (j - 1)
            m = 2 * n_cells - (1 << j) + 1
            cur = np.full_like(prev, np.nan)
            cur[:, :m] = intersect_keep(prev[:, :m], prev[:, h:h + m], keep)
            tab[:, j] = _inward32(cur[..., 0], cur[..., 1])
            prev = cur
        top = levels - 1
        full = intersect_keep(prev[:, 0], prev[:, n_cells - (1 << top)], keep)
        self._tables = tab
        self._full = _inward32(full[..., 0], full[..., 1])
        self.n_freq = n_freq

    @property
    def tables(self) -> np.ndarray:
        return self._tables[:self.n_freq]

    @property
    def full(self) -> np.ndarray:
        return self._full[:self.n_freq]

    def extend(self, other: CellTables) -> None:
        """Append ``other``'s frequencies after these (every look-up before stays
        valid: it used fewer frequencies)."""
        need = self.n_freq + other.n_freq
        if need > self._tables.shape[0]:
            cap = max(need, 2 * self._tables.shape[0])
            for name in ("_tables", "_full"):
                old = getattr(self, name)
                grown = np.full((cap, *old.shape[1:]), np.nan, dtype=old.dtype)
                grown[:self.n_freq] = old[:self.n_freq]
                setattr(self, name, grown)
        self._tables[self.n_freq:need] = other.tables
        self._full[self.n_freq:need] = other.full
        self.n_freq = need

    def _runs(self, phase_lo: np.ndarray, phase_hi: np.ndarray):
        """The two sparse-table entries whose intersection is that over the cells
        [phase_lo, phase_hi] meets, each (B, n_freq, keep, 2)."""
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
        tab = self.tables
        first = tab[f, lev, ia]
        second = tab[f, lev, ia + length - (1 << lev)]
        if np.any(whole):
            first[whole] = self.full[f[whole]]
            second[whole] = first[whole]
        return first, second

    def query(self, phase_lo: np.ndarray, phase_hi: np.ndarray) -> np.ndarray:
        """|L0| [dB] forbidden at every phase of [phase_lo, phase_hi] (rad, shape
        (B, n_freq)) as far as the tables know: (B, n_freq, keep, 2)."""
        first, second = self._runs(phase_lo, phase_hi)
        return intersect_keep(first.astype(float), second.astype(float), self.keep)

    def forbidden_gains(self, phase_lo: np.ndarray, phase_hi: np.ndarray,
                        mag_lo: np.ndarray, mag_hi: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Open intervals (g_lo, g_hi) [dB] of gains g for which the rectangle
        [g + mag_lo, g + mag_hi] × [phase_lo, phase_hi] lies inside one forbidden
        interval of every cell the phase range meets (inputs (B, n_freq)):
        (B, n) each, NaN = none. The rectangle's magnitude range is connected, so
        it lies in the intersection of two unions of disjoint intervals exactly
        when it lies in one piece of each: the pieces' pairwise intersections, no
        sorting or keeping needed (each pair gives (max lo − mag_lo, min hi − mag_hi))."""
        first, second = self._runs(phase_lo, phase_hi)
        a = np.maximum(first[..., :, None, 0], second[..., None, :, 0])
        b = np.minimum(first[..., :, None, 1], second[..., None, :, 1])
        ml = mag_lo[..., None, None]
        mh = mag_hi[..., None, None]
        with np.errstate(invalid="ignore"):
            full = (a == -np.inf) & (b == np.inf)
            g_lo = np.where(full, -np.inf, a - ml)
            g_hi = np.where(full, np.inf, b - mh)
            ok = g_hi > g_lo
        n_b = phase_lo.shape[0]
        ok = ok.reshape(n_b, -1)
        used = ok.any(axis=0)   # columns empty in every row say nothing
        g_lo = np.where(ok, g_lo.reshape(n_b, -1), np.nan)[:, used]
        g_hi = np.where(ok, g_hi.reshape(n_b, -1), np.nan)[:, used]
        return g_lo, g_hi


def spread_subset(points: np.ndarray, m: int, seed: np.ndarray | None = None) -> np.ndarray:
    """Indices of ``m`` template points spread over the template in Nichols
    coordinates (each scaled to the template's extent): the convex hull's vertices
    (or the indices ``seed``, kept whatever ``m``), then farthest-point sampling.
    Any subset is valid for the bound (fewer plants forbid less); a spread one keeps
    it close to the whole set's."""
    ph = np.unwrap(np.angle(points))
    ph = np.angle(np.exp(1j * (ph - np.median(ph))))
    xy = np.column_stack([ph, np.log(np.abs(points))])
    span = np.ptp(xy, axis=0)
    xy = xy / np.where(span > 1e-12, span, 1.0)
    chosen = list(hull_vertices(xy)[:m]) if seed is None else [int(i) for i in seed]
    if seed is not None:
        m = m + len(chosen)
    if not chosen:
        chosen = [0]
    dist = np.full(xy.shape[0], np.inf)
    for s in range(0, len(chosen), 64):  # the seeds' distances 64 at a time
        c = xy[chosen[s:s + 64]]
        d2 = (xy[:, None, 0] - c[None, :, 0]) ** 2 + (xy[:, None, 1] - c[None, :, 1]) ** 2
        dist = np.minimum(dist, d2.min(axis=1))
    while len(chosen) < m:
        i = int(np.argmax(dist))
        if dist[i] <= 0:
            break
        chosen.append(i)
        dist = np.minimum(dist, np.sum((xy - xy[i]) ** 2, axis=1))
    return np.sort(np.array(chosen, dtype=int))


def boundary_subset(rel: np.ndarray, m: int, bins: int = 24) -> np.ndarray:
    """Indices of at most ``m`` template points near the template's boundary, cheaply:
    in Nichols coordinates (each scaled to the template's extent) the convex hull's
    vertices and, per row and per column of a ``bins`` × ``bins`` grid, the points
    of least and greatest phase (row) and magnitude (column), which follow concave
    edges too; more than ``m`` are spread by farthest-point sampling. Any subset is
    valid for the bound; the template's extremes are where its specs bind."""
    n = rel.size
    if n <= m:
        return np.arange(n)
    ph = np.unwrap(np.angle(rel))
    ph = np.angle(np.exp(1j * (ph - np.median(ph))))
    xy = np.column_stack([ph, np.log(np.abs(rel))])
    lo = xy.min(axis=0)
    span = np.ptp(xy, axis=0)
    xy = (xy - lo) / np.where(span > 1e-12, span, 1.0)
    chosen = [hull_vertices(xy)]
    cell = np.clip(np.floor(xy * bins), 0, bins - 1).astype(int)
    for axis in (0, 1):
        other = 1 - axis
        order = np.lexsort((xy[:, other], cell[:, axis]))
        key = cell[order, axis]
        first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        last = np.r_[first[1:] - 1, key.size - 1]
        chosen += [order[first], order[last]]
    pick = np.unique(np.concatenate(chosen))
    if pick.size > m:
        pick = pick[spread_subset(rel[pick], m)]
    return pick


def coarse_to_fine(n: int) -> np.ndarray:
    """A permutation of range(n) whose every prefix spreads over the range (the ends
    first, then the midpoints of the widest gaps, by bisection)."""
    if n <= 2:
        return np.arange(n)
    order, seen = [0, n - 1], {0, n - 1}
    step = n - 1
    while len(order) < n:
        step = max(1, step // 2)
        for i in range(0, n, step):
            if i not in seen:
                seen.add(i)
                order.append(i)
    return np.array(order)


class TableBuilder:
    """The cell tables of a problem at any check frequencies (the verification set's
    plants sampled once): :meth:`build` returns (P0 there, :class:`CellTables`)."""

    def __init__(self, problem: Problem, *, n_cells: int, keep: int, max_plants: int,
                 pair_plants: int, interior_plants: int = 24):
        self.problem = problem
        self.specs, self.dropped = counted_specs(problem)
        self.values, _, self.how = verification_samples(problem)
        self.n_cells, self.keep = n_cells, keep
        self.max_plants, self.pair_plants = max_plants, pair_plants
        self.interior_plants = interior_plants
        self.kept: dict[float, tuple] = {}   # per frequency built, its plants' data
        self.slack = 10.0 ** (problem.verification.tolerance_db / 20.0)
        self.used = 0

    def build(self, omega: np.ndarray, deadline: float = math.inf
              ) -> tuple[np.ndarray, np.ndarray, CellTables | None]:
        """(the frequencies built, P0 there, their tables); in :func:`coarse_to_fine`
        order, the frequencies not reached by ``deadline`` left out (valid: fewer
        constraints); at least one is built."""
        omega = np.asarray(omega, float)
        if omega.size == 0:
            return omega, np.zeros(0, complex), None
        problem, specs = self.problem, self.specs
        tpl = compute_templates(problem, omega, values=self.values)
        rel_all = tpl.relative()
        p_abs_all = np.abs(tpl.response)
        general = {}
        for sp in specs:
            if sp.is_general:
                a_, b_, c_, d_ = sp.terms.at(problem.plant, tpl.parameters, omega,
                                            tpl.response)
                with np.errstate(divide="ignore", invalid="ignore"):
                    general[sp.name] = (a_, b_ / tpl.nominal[None, :], c_,
                                        d_ / tpl.nominal[None, :])
        done, cells = [], []
        for j in coarse_to_fine(omega.size):
            if done and time.perf_counter() > deadline:
                break
            self.kept[float(omega[j])] = (
                rel_all[:, j].copy(), p_abs_all[:, j].copy(), float(abs(tpl.nominal[j])),
                {k: tuple(t[:, j:j + 1] for t in v) for k, v in general.items()})
            cells.append(self._cells(j, float(omega[j]), rel_all[:, j], p_abs_all[:, j],
                                     abs(tpl.nominal[j]), tpl.nominal_index, general))
            done.append(j)
        idx = np.array(done)
        return omega[idx], tpl.nominal[idx].copy(), CellTables(np.stack(cells), self.keep)

    def _cells(self, j, w, rel, p_abs, p0_abs, nominal_index, general) -> np.ndarray:
        finite = np.flatnonzero(np.isfinite(rel) & (rel != 0))
        if finite.size == 0:
            return np.full((self.n_cells, self.keep, 2), np.nan)
        rows = boundary_subset(rel[finite], self.max_plants)
        # and a few spread over the interior: the boundary alone misses a template
        # that holds the critical point (every boundary plant may meet |T| <= W)
        rows = finite[spread_subset(rel[finite], self.interior_plants, seed=rows)]
        if nominal_index in finite:
            rows = np.union1d(rows, [nominal_index])
        inv = 1.0 / rel[finite]
        far = finite[hull_vertices(np.column_stack([inv.real, inv.imag]))]
        if far.size > self.pair_plants:
            far = far[spread_subset(rel[far], self.pair_plants)]
        near = rows if rows.size <= self.pair_plants else \
            rows[spread_subset(rel[rows], self.pair_plants)]
        self.used = max(self.used, rows.size)
        items = [_quadratics(sp, j, w, rel, p_abs, float(p0_abs),
                             near if sp.kind == "tracking" else rows, far,
                             general.get(sp.name), self.slack)
                 for sp in self.specs if sp.active(w)]
        return cell_tables(items, self.n_cells, self.keep)

    def cuts(self, omega: np.ndarray, l0: np.ndarray, worst: int = 3
             ) -> tuple[np.ndarray, np.ndarray, CellTables | None]:
        """Tables of the plants (tracking: the pair of largest and least |T|) that a
        root set with nominal loop ``l0`` (complex, at the built frequencies
        ``omega``) finds breaking a spec, at most ``worst`` a spec and frequency:
        entries beside the first tables (a gain is forbidden at an entry or not; two
        entries of one frequency forbid a little less than one table of both, and
        never more), where the plants chosen first missed the worst ones."""
        out_w, out_p0, cells = [], [], []
        for w, l in zip(omega, l0, strict=True):
            if float(w) not in self.kept or not np.isfinite(l) or l == 0:
                continue
            rel, p_abs, p0_abs, general = self.kept[float(w)]
            finite = np.flatnonzero(np.isfinite(rel) & (rel != 0))
            if finite.size == 0:
                continue
            big_l = l * rel[finite]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.abs(big_l / (1.0 + big_l))
            items = []
            for sp in self.specs:
                if not sp.active(float(w)):
                    continue
                if sp.kind == "tracking":
                    rows = finite[[int(np.nanargmax(t))]]
                    far = finite[[int(np.nanargmin(t))]]
                else:
                    rows, far = finite, finite[:0]
                a, b, th, c = _quadratics(sp, 0, float(w), rel, p_abs, p0_abs, rows, far,
                                          general.get(sp.name), self.slack)
                mag, psi = abs(l), float(np.angle(l))
                with np.errstate(invalid="ignore", over="ignore"):
                    v = a * mag * mag + 2.0 * b * np.cos(psi + th) * mag + c
                    v = v / (np.abs(a) * mag * mag + 2.0 * np.abs(b) * mag + np.abs(c))
                bad = np.flatnonzero(v < 0)
                if bad.size:
                    bad = bad[np.argsort(v[bad])[:worst]]
                    items.append((a[bad], b[bad], th[bad], c[bad]))
            if items:
                out_w.append(float(w))
                out_p0.append(l)   # placeholder, replaced by the caller's P0
                cells.append(cell_tables(items, self.n_cells, self.keep))
        if not cells:
            return np.zeros(0), np.zeros(0, complex), None
        return np.array(out_w), np.array(out_p0), CellTables(np.stack(cells), self.keep)
