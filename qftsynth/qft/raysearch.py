"""Tracking and stability bounds by a search along each phase's ray, linear in the
template size.

Tracking and stability depend on the template only through the distances from
c = −L0 to the inverse template points w_i = 1/t_i = P0/P_i: |1 + L_i| =
|t_i|·|w_i − c|, so |T_i| = l / |c − w_i| with l = |L0|. Tracking bounds the
spread, the ratio of the farthest to the nearest distance (:func:`tracking_spread`);
stability the nearest one (:func:`stability_nearest`). Along the ray of each phase
the search needs, at each trial l, the farthest convex-hull vertex and the nearest
point (a k-d tree), so its cost is linear in the template size (the pair
quadratics of :mod:`qftsynth.qft.quadratic` are quadratic in it). Between scan
nodes the chords of the two distance functions enclose every forbidden point,
however narrow (:func:`_search_rays`); undecided cells are split, and the last
few are settled exactly from their candidate points, so the scan density matters
for speed only.

Takes: a template at one frequency relative to the nominal, t_i = P_i/P0, the
phase grid ψ [rad] and the allowed spread δ (tracking) or bound W > 1 (stability).
Returns: the forbidden intervals of |L0|, shape (n_phase, k_max, 2), linear
magnitude, NaN-padded; exact up to rounding.

References
----------
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT). QFT Publications.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import intervals
from .intervals import union_nan

__all__ = ["tracking_spread", "stability_nearest", "hull_vertices"]

_SEARCH_TOL_DB = 1e-4  # cells undecided at this width are settled from their candidates
_SEARCH_SCAN_DB = 10.0  # spacing of the first scan; only speed depends on it (fip_paper:
# 2 dB 478k node evaluations, 3 dB 331k, 6 dB 199k, 10 dB 145k, 20 dB 116k but more rounds)
_SEARCH_FLOOR = 1e-6  # lowest scan node, relative to the nearest inverse template point
_SEARCH_COVER_RTOL = 1e-12  # rounding slack when a cell's enclosure meets node intervals
_SEARCH_ZERO_RTOL = 1e-9  # a chord bound this close to 0 (relative to h) is undecided


def _inverse_template(rel: np.ndarray, what: str) -> tuple[np.ndarray, bool]:
    """Distinct inverse template points w = 1/t (t = inf -> 0; t = 0 dropped), and
    whether some t was 0. NaN is an error: a NaN plant has no |T| to bound."""
    rel = np.asarray(rel, dtype=complex)
    bad = np.flatnonzero(np.isnan(rel))
    if bad.size:
        raise ValueError(f"{what} bound: template point {int(bad[0])} is NaN")
    zero = rel == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(np.isinf(rel), 0.0, 1.0 / np.where(zero, 1.0, rel))
    return np.unique(w[~zero]), bool(np.any(zero))


def _everything(n_phase: int, k_max: int) -> np.ndarray:
    """Every magnitude forbidden at every phase: (0, inf) in each row."""
    out = np.full((n_phase, k_max, 2), np.nan)
    out[:, 0, 0] = 0.0
    out[:, 0, 1] = np.inf
    return out


def tracking_spread(rel: np.ndarray, psi: np.ndarray, delta: float, k_max: int, *,
                     tol_db: float | None = None) -> np.ndarray:
    """Forbidden |L0| where max_i |T_i| / min_i |T_i| > δ, in time linear in the template.

    Parameters
    ----------
    rel : ndarray of complex, shape (n,)
        Template relative to the nominal, t_i = P_i/P0 (``inf``: a plant pole on
        the jω axis, T_i = 1 for every loop; 0: a plant zero there, T_i = 0).
    psi : ndarray, shape (n_phase,) [rad]
        Nominal-loop phases.
    delta : float
        Allowed spread |upper(jω)| / |lower(jω)|.
    k_max : int
    tol_db : float [dB], optional
        Width below which an undecided cell is no longer split but settled
        exactly from its few candidate points (:func:`_search_rays`); default
        ``_SEARCH_TOL_DB`` (1e-4 dB).

    Returns
    -------
    ndarray, shape (n_phase, k_max, 2)
        Forbidden intervals of l = |L0| (linear; 0 and inf allowed), NaN-padded.

    Raises
    ------
    ValueError
        If a template point is NaN.

    Notes
    -----
    *Geometry.* With w_i = 1/t_i = P0/P_i and c = −L0, |1 + L_i| = |t_i|·|w_i − c|, so
    |T_i| = l / |c − w_i|: the spread is the ratio of the FARTHEST to the NEAREST
    distance from c to the point set {w_i}, and the bound at phase ψ is where the
    ray c = l·e, e = −e^{jψ}, l > 0, has that ratio above δ. Along the ray
    |c − w_i|² = l² + λ_i(l) with the LINE λ_i(l) = |w_i|² − 2l·(w_i·e), so

        forbidden  ⇔  g(l) = (δ² − 1) l² + δ² B(l) − A(l) < 0,
        A = max_i λ_i (convex, piecewise linear),  B = min_i λ_i (concave).

    *Which points.* The farthest point of a finite set from any c is a vertex of
    its convex hull (a convex function is largest at a vertex), so A needs only
    the hull vertices of {w_i}: exact, not an approximation. The nearest point can
    be any point (each w_i is nearest to c = w_i), so B uses all of them, through
    a k-d tree (O(log n) a query). The template's boundary in Nichols coordinates
    (:func:`~qftsynth.qft.boundary.template_boundary`) is not used: it is safe for
    the continuous template only where c lies outside it, and for a sampled
    template an interior sample can be nearer to c than every boundary sample.

    *Nothing is missed between scan nodes* (:func:`_search_rays`): on a cell
    between two evaluated nodes, A lies below its chord (convex) and B above its
    chord (concave), so replacing them by their chords gives a convex quadratic
    ĝ ≤ g whose negative part J contains every forbidden point of the cell,
    however narrow; the extreme pair found at each node forbids its own pair
    quadratic's interval exactly; cells where J is not covered by those intervals
    are split, down to ``tol_db``, and settled exactly from their few candidate
    points then. The scan density matters for speed only.

    *Ends.* For l ≥ l_top = W_max (δ + 1)/(δ − 1), W = |w|, every loop is allowed
    (|c − w_i| ∈ [l − W_max, l + W_max]); for l ≤ l_low = |W_max − δ W_min|/(1 + δ)
    the status is that of l → 0 (forbidden iff W_max/W_min > δ), by the same
    triangle inequality. If l_low is below 10⁻⁶ W_min (the template's own spread
    within 2·10⁻⁶ of δ), l = 0 is a scan node and the cells below split towards 0
    (those still undecided 240 dB below W_min are settled exactly).
    """
    n_phase = psi.size
    w, any_zero = _inverse_template(rel, "tracking")
    if delta < 1.0 and (w.size or any_zero):  # even identical plants: |T|/|T| = 1 > δ
        return _everything(n_phase, k_max)
    if w.size + int(any_zero) <= 1:
        return np.full((n_phase, k_max, 2), np.nan)  # one distinct plant: spread 1 <= δ
    if any_zero or delta == 1.0:
        # T_i = 0 beside nonzero T_k: infinite spread at every loop. δ = 1: the spread
        # exceeds 1 except where all distances tie (isolated points: forbidden too)
        return _everything(n_phase, k_max)
    d2 = delta * delta
    geo = _DistanceGeometry(w, psi, alpha=d2 - 1.0, kappa=d2, far=True)
    w_abs = np.abs(w)
    w_min, w_max = float(w_abs.min()), float(w_abs.max())
    l_top = w_max * (delta + 1.0) / (delta - 1.0)
    l_low = abs(w_max - delta * w_min) / (1.0 + delta)
    floor = _SEARCH_FLOOR * (w_min if w_min > 0.0 else float(w_abs[w_abs > 0].min()))
    if l_low >= floor:
        # [0, l_low] has the status of l -> 0 (no evaluation needed)
        grid = np.geomspace(l_low, l_top, _scan_count(l_low, l_top))
        below = (0.0, l_low) if w_max > delta * w_min else None
    else:
        # the template's own spread is within 2e-6 of δ: evaluate l = 0 too, and let
        # the cells below the floor split towards 0
        grid = np.concatenate([[0.0], np.geomspace(floor, l_top, _scan_count(floor, l_top))])
        below = None
    return _search_rays(geo, grid, k_max, tol_db=_SEARCH_TOL_DB if tol_db is None else tol_db,
                        l_stop=_SEARCH_FLOOR * floor, below=below)


def stability_nearest(rel: np.ndarray, psi: np.ndarray, w_bound: float, k_max: int, *,
                       tol_db: float | None = None) -> np.ndarray:
    """Forbidden |L0| where max_i |L_i/(1 + L_i)| > W (W > 1), linear in the template.

    Parameters and returns as :func:`tracking_spread`, with ``w_bound`` = W.

    Notes
    -----
    |T_i| = l/|c − w_i| (see :func:`tracking_spread`), so the spec fails exactly
    where the NEAREST inverse template point is closer to c = −L0 than l/W:

        forbidden  ⇔  h(l) = (1 − 1/W²) l² + B(l) < 0,  B = min_i λ_i (concave),

    the tracking search without the farthest point (:func:`_search_rays`); at a
    node the nearest plant's own quadratic is the per-plant interval of the
    quadratic-inequality method. Ends: d_i ≥ |w_i| − l ≥ l/W for
    l ≤ |w_i| W/(W + 1), and d_i ≥ l − W_max ≥ l/W for l ≥ W_max W/(W − 1). A
    point w = 0 (t = inf, T = 1 < W) never fails and a dropped t = 0 (T = 0)
    neither.
    """
    n_phase = psi.size
    w, _ = _inverse_template(rel, "stability")
    w = w[w != 0]  # T = 1 < W: never violated (its quadratic α l² only rounds)
    w_abs = np.abs(w)
    if w.size == 0:
        return np.full((n_phase, k_max, 2), np.nan)
    geo = _DistanceGeometry(w, psi, alpha=1.0 - 1.0 / (w_bound * w_bound), kappa=1.0,
                            far=False)
    l_low = float(w_abs.min()) * w_bound / (w_bound + 1.0)
    l_top = float(w_abs.max()) * w_bound / (w_bound - 1.0)
    grid = np.geomspace(l_low, l_top, _scan_count(l_low, l_top))
    return _search_rays(geo, grid, k_max, tol_db=_SEARCH_TOL_DB if tol_db is None else tol_db,
                        l_stop=0.0, below=None)


def _search_rays(geo: _DistanceGeometry, grid: np.ndarray, k_max: int, *, tol_db: float,
                 l_stop: float, below: tuple[float, float] | None) -> np.ndarray:
    """Forbidden l-intervals of h(l) = α l² + κ B(l) − A(l) < 0 along every phase's ray.

    Parameters
    ----------
    geo : _DistanceGeometry
    grid : ndarray, shape (m,)
        First scan nodes, ascending (0 allowed first), the same for every phase;
        outside [grid[0], grid[-1]] the caller knows the status.
    k_max : int
    tol_db : float [dB]
    l_stop : float
        A cell from l = 0 is no longer split once it ends below this.
    below : (lo, hi) or None
        An interval forbidden at every phase (the status below the grid).

    Returns
    -------
    ndarray, shape (n_phase, k_max, 2), linear magnitude, NaN-padded.

    Notes
    -----
    On a cell [l_a, l_b] between two evaluated nodes, A (convex) lies below its
    chord and B (concave) above its chord, so ĝ(l) = α l² + κ chord_B(l) −
    chord_A(l) ≤ h(l) (α > 0): the negative part J of this convex quadratic
    contains every forbidden point of the cell, however narrow: no sign change
    between nodes is missed. Conversely, the extreme lines at a node (farthest q,
    nearest p) give a quadratic α l² + κ λ_p − λ_q ≥ h whose negative interval I is
    forbidden for certain. A cell is finished when J is empty or J ⊆ I_a ∪ I_b,
    in particular when the same points are extreme at both ends (then A and B are
    those lines on the whole cell, ĝ = h, and J = I exactly). Other cells are split
    at their geometric midpoint (a cell from 0 at 1 % of its end) until ``tol_db``
    wide; a cell still undecided then (the ray grazing the bound where the extreme
    points change, e.g. at a tangency) is settled exactly by
    :meth:`_DistanceGeometry.exact_cells`. The result, ∪ I ∪ ∪ J, is the forbidden
    set up to rounding.
    """
    n_phase = geo.n_phase
    pieces = _Pieces()
    if below is not None:
        pieces.add(np.arange(n_phase), np.full(n_phase, below[0]), np.full(n_phase, below[1]))
    m0 = grid.size
    r_nodes = np.repeat(np.arange(n_phase), m0)
    nodes = geo.evaluate(r_nodes, np.tile(grid, n_phase))
    pieces.add(nodes.r, nodes.i_lo, nodes.i_hi)
    left = np.arange(n_phase * m0).reshape(n_phase, m0)[:, :-1].ravel()
    cell_a = nodes.take(left)
    cell_b = nodes.take(left + 1)
    tol_ratio = 10.0 ** (tol_db / 20.0)
    while cell_a.r.size:
        lo_j, hi_j, split, leaf = geo.classify(cell_a, cell_b, tol_ratio, l_stop)
        done = ~split & ~leaf
        pieces.add(cell_a.r[done], lo_j[done], hi_j[done])
        if np.any(leaf):
            idx = np.flatnonzero(leaf)
            pieces.add(*geo.exact_cells(cell_a.take(idx), cell_b.take(idx)))
        if not np.any(split):
            break
        idx = np.flatnonzero(split)
        a, b = cell_a.take(idx), cell_b.take(idx)
        mid = geo.evaluate(a.r, np.where(a.l > 0.0, np.sqrt(a.l * b.l), 0.01 * b.l))
        pieces.add(mid.r, mid.i_lo, mid.i_hi)
        cell_a = a.concat(mid)
        cell_b = mid.concat(b)
    return pieces.union(n_phase, k_max)


def _scan_count(l_first: float, l_last: float) -> int:
    """Nodes of the first scan: about one per ``_SEARCH_SCAN_DB``, at least 3."""
    return max(3, int(math.ceil(20.0 * math.log10(l_last / l_first) / _SEARCH_SCAN_DB)) + 1)


class _Pieces:
    """Forbidden intervals (phase row, lo, hi) gathered during a search."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.los: list[np.ndarray] = []
        self.his: list[np.ndarray] = []

    def add(self, r: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Keep the nonempty ones (lo < hi)."""
        ok = lo < hi
        if np.any(ok):
            self.rows.append(r[ok])
            self.los.append(lo[ok])
            self.his.append(hi[ok])

    def union(self, n_phase: int, k_max: int) -> np.ndarray:
        """Per phase row, the union as a (n_phase, k_max, 2) table (gaps filled beyond
        k_max pieces, as :func:`union_intervals`)."""
        if not self.rows:
            return np.full((n_phase, k_max, 2), np.nan)
        r = np.concatenate(self.rows)
        order = np.argsort(r, kind="stable")
        r = r[order]
        counts = np.bincount(r, minlength=n_phase)
        pos = np.arange(r.size) - (np.cumsum(counts) - counts)[r]
        lo = np.full((n_phase, int(counts.max())), np.nan)
        hi = np.full_like(lo, np.nan)
        lo[r, pos] = np.concatenate(self.los)[order]
        hi[r, pos] = np.concatenate(self.his)[order]
        return union_nan(lo, hi, k_max)


@dataclass(frozen=True)
class _Nodes:
    """Evaluated points of the rays, each field of shape (m,): phase row r, magnitude
    l, the farthest hull vertex ``i_far`` (−1 without one) and the nearest point
    ``i_near`` with their distances from c = −L0, h(l), and the interval
    (i_lo, i_hi) that those two points forbid for certain."""

    r: np.ndarray
    l: np.ndarray
    i_far: np.ndarray
    d_far: np.ndarray
    i_near: np.ndarray
    d_near: np.ndarray
    h: np.ndarray
    i_lo: np.ndarray
    i_hi: np.ndarray

    def take(self, idx: np.ndarray) -> _Nodes:
        return _Nodes(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))

    def concat(self, other: _Nodes) -> _Nodes:
        return _Nodes(*(np.concatenate([getattr(self, f), getattr(other, f)])
                        for f in self.__dataclass_fields__))


def _local_interval(alpha: float, slope: np.ndarray, value: np.ndarray, l0: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """{l > 0 : α (l − l0)² + slope·(l − l0) + value < 0} (α > 0) as (lo, hi), (inf, inf)
    if empty. Expanding about a nearby l0 keeps the digits that a quadratic in l itself
    loses when −L0 nearly meets a template point (value and slope are small there)."""
    beta = 0.5 * slope
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = beta * beta - alpha * value
        q = -(beta + np.copysign(np.sqrt(np.maximum(disc, 0.0)), beta))
        r1 = q / alpha
        r2 = value / q
        lo = l0 + np.fmin(r1, r2)
        hi = l0 + np.fmax(r1, r2)
    ok = (disc > 0) & (hi > 0) & (q != 0)
    return np.where(ok, np.maximum(lo, 0.0), np.inf), np.where(ok, hi, np.inf)


class _DistanceGeometry:
    """The inverse template {w_i} at one frequency, and along the ray c = l·e_r of each
    phase row r (e_r = −e^{jψ_r}) the function

        h(l) = κ d_near(l)² − [far] d_far(l)² + c0 l²,   c0 = α − κ + [far],

    which equals α l² + κ B(l) − A(l) with the lines λ_i(l) = |c − w_i|² − l²
    (B = min_i λ_i over all points, by a k-d tree; A = max_i λ_i over the hull
    vertices with ``far=True``, A ≡ 0 otherwise). Forbidden: h < 0. Distances are
    taken from coordinates (never as l² + λ, which cancels near a point)."""

    def __init__(self, w: np.ndarray, psi: np.ndarray, *, alpha: float, kappa: float,
                 far: bool) -> None:
        from scipy.spatial import cKDTree

        if not alpha > 0.0:
            raise ValueError("the distance search needs α > 0")
        self.alpha, self.kappa = float(alpha), float(kappa)
        self.c0 = self.alpha - self.kappa + (1.0 if far else 0.0)
        self.n_phase = psi.size
        self.pts = np.column_stack([w.real, w.imag])
        self.ex = -np.cos(psi)  # e = −e^{jψ}: the ray of c = −L0
        self.ey = -np.sin(psi)
        self.hull = hull_vertices(self.pts) if far else np.zeros(0, dtype=np.intp)
        # farthest vertex by |c − w|² − |c − o|², linear in l, about the centroid o:
        # the terms stay of the template's size, not of l²
        self.origin = self.pts.mean(axis=0)
        hv = self.pts[self.hull] - self.origin
        self.hull_b = np.sum(hv * hv, axis=1)
        self.hull_a = self.ex[:, None] * hv[None, :, 0] + self.ey[:, None] * hv[None, :, 1]
        self.hull_o = self.origin[0] * self.ex + self.origin[1] * self.ey  # o·e_r
        self.tree = cKDTree(self.pts)

    def _delta(self, r: np.ndarray, l: np.ndarray, i: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """(|c − w_i|², (c − w_i)·e_r) for c = l·e_r, from coordinates."""
        dx = l * self.ex[r] - self.pts[i, 0]
        dy = l * self.ey[r] - self.pts[i, 1]
        return dx * dx + dy * dy, dx * self.ex[r] + dy * self.ey[r]

    def _pair(self, r: np.ndarray, l: np.ndarray, q: np.ndarray | None, p: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """Q(l) = κ |c − w_p|² − |c − w_q|² + c0 l² (no q term without the farthest
        point) and dQ/dl at l: the quadratic of one (farthest, nearest) pair, whose
        negative set that pair forbids for certain."""
        dp2, sp = self._delta(r, l, p)
        value = self.kappa * dp2 + self.c0 * l * l
        slope = 2.0 * self.kappa * sp + 2.0 * self.c0 * l
        if q is not None:
            dq2, sq = self._delta(r, l, q)
            value = value - dq2
            slope = slope - 2.0 * sq
        return value, slope

    def _pair_interval(self, r: np.ndarray, l: np.ndarray, q: np.ndarray | None,
                       p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The l-interval where Q < 0 for each (q, p) (see :meth:`_pair`), expanded
        about Q's own vertex: a narrow interval far from l would lose its width to
        rounding in an expansion about l (its discriminant cancels)."""
        value, slope = self._pair(r, l, q, p)
        vertex = np.maximum(l - slope / (2.0 * self.alpha), 0.0)
        value, slope = self._pair(r, vertex, q, p)
        lo, hi = _local_interval(self.alpha, slope, value, vertex)
        # the small root of a wide interval, l_hi/l_lo ~ 1e5, keeps only ~1e-8 of its
        # digits about the vertex: expand once more about each end and take the root
        # there (one step, the expansion being exact)
        for end in (lo, hi):
            ok = (end > 0.0) & (end < np.inf)
            if np.any(ok):
                e = end[ok]
                v, s = self._pair(r[ok], e, None if q is None else q[ok], p[ok])
                with np.errstate(invalid="ignore", divide="ignore"):
                    beta = 0.5 * s
                    disc = beta * beta - self.alpha * v
                    qq = -(beta + np.copysign(np.sqrt(np.maximum(disc, 0.0)), beta))
                    step = v / qq  # the root nearer the expansion point
                good = (disc > 0) & np.isfinite(step) & (np.abs(step) < 0.5 * e)
                end[ok] = np.where(good, e + step, e)
        return lo, hi

    def evaluate(self, r: np.ndarray, l: np.ndarray) -> _Nodes:
        """The farthest hull vertex and the nearest point of c = l·e_r, per node."""
        m = r.size
        h = self.hull.size
        i_far = np.full(m, -1, dtype=np.intp)
        step = max(1, intervals.BLOCK_ELEMENTS // max(1, h))
        for s in range(0, m if h else 0, step):
            sl = slice(s, min(m, s + step))
            # |c − w|² − |c − o|² = |w − o|² − 2 (c − o)·(w − o), with (c − o)·(w − o)
            # = l (w − o)·e − o·(w − o); the last term is folded in per vertex below
            lam = self.hull_a[r[sl]]
            lam *= -2.0 * l[sl, None]
            lam += self.hull_b[None, :]
            lam += 2.0 * (self.origin[0] * (self.pts[self.hull, 0] - self.origin[0]) +
                          self.origin[1] * (self.pts[self.hull, 1] - self.origin[1]))[None, :]
            i_far[sl] = self.hull[np.argmax(lam, axis=1)]
        c = np.column_stack([l * self.ex[r], l * self.ey[r]])
        d_near, i_near = self.tree.query(c)
        q = i_far if h else None
        value, _ = self._pair(r, l, q, i_near)
        lo, hi = self._pair_interval(r, l, q, i_near)
        d_far = np.sqrt(self._delta(r, l, i_far)[0]) if h else np.zeros(m)
        return _Nodes(r, l, i_far, d_far, i_near, d_near, value, lo, hi)

    def classify(self, a: _Nodes, b: _Nodes, tol_ratio: float, l_stop: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per cell [a.l, b.l]: the enclosure J = {ĝ < 0} (lo, hi; lo >= hi if empty),
        whether the cell must be split (J not covered by the end nodes' intervals,
        and the cell still wider than the tolerance, or for a cell from 0, still
        reaching above ``l_stop``) and whether it is an undecided leaf (not covered,
        too narrow to split).

        ĝ = α l² + κ chord_B − chord_A = chord_h − α (l − l_a)(l_b − l), since l² lies
        below its chord by (l − l_a)(l_b − l): in x = l − l_a,
        ĝ = α x² + ((h_b − h_a)/Δ − αΔ) x + h_a. A cell whose ĝ comes within rounding
        of 0 without crossing it is not taken as allowed: it is split (or settled
        exactly), where smaller cells condition ĝ better.
        """
        la, lb = a.l, b.l
        width = lb - la
        alpha = self.alpha
        with np.errstate(invalid="ignore", divide="ignore"):
            slope = (b.h - a.h) / width - alpha * width
            x_min = np.clip(-slope / (2.0 * alpha), 0.0, width)
            g_min = (alpha * x_min + slope) * x_min + a.h
        lo_j, hi_j = _local_interval(alpha, slope, a.h, la)
        lo_j = np.maximum(lo_j, la)
        hi_j = np.minimum(hi_j, lb)
        exact = (a.i_far == b.i_far) & (a.i_near == b.i_near)
        near_zero = ~(lo_j < hi_j) & (g_min <= _SEARCH_ZERO_RTOL * (np.abs(a.h) + np.abs(b.h)))
        lo_j = np.where(near_zero, la, lo_j)  # undecided: the whole cell, until settled
        hi_j = np.where(near_zero, lb, hi_j)
        empty = ~(lo_j < hi_j) | exact  # exact: J is the end nodes' own interval
        pa_lo, pa_hi, pb_lo, pb_hi = a.i_lo, a.i_hi, b.i_lo, b.i_hi
        slack = _SEARCH_COVER_RTOL * hi_j
        j0, j1 = lo_j + slack, hi_j - slack
        covered = ((pa_lo <= j0) & (pa_hi >= j1)) | ((pb_lo <= j0) & (pb_hi >= j1)) | \
            ((pa_lo <= j0) & (pb_hi >= j1) & (pb_lo <= pa_hi)) | \
            ((pb_lo <= j0) & (pa_hi >= j1) & (pa_lo <= pb_hi))
        open_ = ~empty & ~covered
        split = open_ & (lb > la * tol_ratio) & (lb > l_stop)
        lo_j = np.where(empty, np.inf, lo_j)
        return lo_j, hi_j, split, open_ & ~split

    def exact_cells(self, a: _Nodes, b: _Nodes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The exact forbidden set of a few narrow cells [a.l, b.l], as (row, lo, hi).

        Along a segment S of the ray from c_a (length |S| = l_b − l_a), the nearest
        point of any c ∈ S lies within d_near(c_a) + 2|S| of c_a, and the farthest at
        least d_far(c_a) − 2|S| from it (triangle inequality). The union, over those
        candidates' pairs (farthest q, nearest p), of the pair intervals within the
        cell is exact: every pair interval is forbidden, and at each c its own
        extreme pair is among the candidates. Cells arrive here rarely (a ray
        grazing the bound where the extreme points change), so one at a time.
        """
        rows, los, his = [], [], []
        la, lb = a.l, b.l
        seg = lb - la
        ca = np.column_stack([la * self.ex[a.r], la * self.ey[a.r]])
        slack = 1e-12 * (la + np.abs(self.pts).max())
        near_lists = self.tree.query_ball_point(ca, a.d_near + 2.0 * seg + slack)
        hull_pts = self.pts[self.hull]
        for k in range(a.r.size):
            p = np.asarray(near_lists[k], dtype=np.intp)
            if self.hull.size:
                dist = np.hypot(hull_pts[:, 0] - ca[k, 0], hull_pts[:, 1] - ca[k, 1])
                q = self.hull[dist >= a.d_far[k] - 2.0 * seg[k] - slack[k]]
                p, q = np.repeat(p, q.size), np.tile(q, p.size)
            else:
                q = None
            rk = np.full(p.size, a.r[k])
            lo, hi = self._pair_interval(rk, np.full(p.size, la[k]), q, p)
            rows.append(rk)
            los.append(np.maximum(lo, la[k]))
            his.append(np.minimum(hi, lb[k]))
        return np.concatenate(rows), np.concatenate(los), np.concatenate(his)


def hull_vertices(pts: np.ndarray) -> np.ndarray:
    """Indices of the convex-hull vertices of 2-D points (n, 2): every point that can
    be farthest from some c. Collinear points: the two ends of the segment; if Qhull
    fails otherwise, all points (always exact, only slower)."""
    from scipy.spatial import ConvexHull, QhullError

    n = pts.shape[0]
    if n <= 3:
        return np.arange(n)
    try:
        return np.sort(ConvexHull(pts).vertices)
    except QhullError:
        pass
    centred = pts - pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    if sv[1] <= 1e-12 * sv[0]:
        u = centred @ vt[0]
        return np.unique([int(np.argmin(u)), int(np.argmax(u))])
    return np.arange(n)
