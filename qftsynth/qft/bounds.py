"""QFT bounds on the Nichols chart by the quadratic-inequality method.

For a nominal-loop phase ψ and a template point t_i = P_i/P0 = τ_i e^{jθ_i},
every closed-loop spec becomes a quadratic inequality in the nominal loop
magnitude l = |L0(jω)|::

    a·l² + 2·b·l + c ≥ 0     (allowed)

whose roots give the forbidden magnitude interval(s) of that plant; the bound
at (ω, ψ) is the union over plants (tracking: over ordered plant pairs).

Tracking and stability depend on the template only through the distances from
−L0 to the inverse template points P0/P_i (|T_i| = |L0| / |L0 + P0/P_i|); by
default they are found by a search along each phase's ray that needs the
farthest hull vertex and the nearest point (a k-d tree) at each trial |L0|, so
their cost is linear in the template size (:func:`_tracking_spread`,
:func:`_stability_nearest`); the per-plant and pair quadratics stay as the
brute-force reference (``pairs="all"``).
Everything is vectorized over (phase, plant) with numpy and computed in
blocks of ``_BLOCK_ELEMENTS`` (phase × plant) elements, in place in reused
buffers, so that memory stays bounded for any template size. The kernels
use the structure of each case: a per-plant spec depends on the phase only
through cos(ψ + θ_i) (so, e.g., a stability bound costs about ten array
passes per plant·phase); a tracking pair's quadratic, made monic, has
separable coefficients; and the union of a block's intervals is found by
four NaN-ignoring reductions when they share a point, by sorting otherwise.

Bounds are kept multi-valued: at each (ω, ψ) up to ``k_max`` disjoint
forbidden intervals of |L0| in dB (−inf/+inf allowed), NaN-padded. When a
union has more pieces than ``k_max``, the smallest allowed gaps are filled,
which only forbids more (conservative).

Takes: Problem and Templates.  Returns: :class:`Bounds`.

References
----------
Chait, Y., Yaniv, O. (1993). Multi-input/single-output computer-aided control
design using the quantitative feedback theory. Int. J. Robust Nonlinear
Control 3(1), 47–54.
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT). QFT Publications.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model.problem import Problem, Spec
from .templates import Templates
from .templates import templates as compute_templates

__all__ = [
    "Bounds",
    "Infeasibility",
    "bounds",
    "spec_bound",
    "quadratic_forbidden",
    "general_quadratic",
    "union_intervals",
    "template_boundary",
    "bracketing_nodes",
    "fine_factors",
]

_BLOCK_ELEMENTS = 131_072  # (phase × plant) elements per block: 1 MB per work buffer


@dataclass(frozen=True)
class Infeasibility:
    """A spec that no controller can meet at one frequency."""

    spec: str
    omega: float
    reason: str


@dataclass(frozen=True)
class Bounds:
    """Forbidden regions of the nominal loop L0(jω) on the Nichols chart.

    Attributes
    ----------
    omega : ndarray, shape (n_freq,) [rad/s]
    phase_deg : ndarray, shape (n_phase,) [deg]
        Nominal-loop phase grid over one period, [−360, 0).
    forbidden : ndarray, shape (n_freq, n_phase, k_max, 2) [dB]
        Intersection of all specs: disjoint forbidden intervals (lo, hi) of
        |L0| in dB, sorted, NaN-padded.
    spec_names : tuple of str, length n_spec
    spec_forbidden : ndarray, shape (n_spec, n_freq, n_phase, k_max, 2) [dB]
        The same per spec (all NaN where the spec is inactive).
    spec_active : ndarray of bool, shape (n_spec, n_freq)
    infeasible : tuple of Infeasibility
    nominal_response : ndarray of complex, shape (n_freq,)
        P0(jω) at ``omega`` (to turn controller values into loop values).
    sampling : str
        How the templates were sampled.
    fine : tuple, one entry per frequency
        None, or the intersection's intervals on a finer uniform phase grid of
        that frequency, shape (n_phase·r, k_max, 2) for an integer r > 1 (its
        nodes −360 + 360·i/(n_phase·r); every r-th one is a node of
        ``phase_deg``, with the same intervals as ``forbidden``). Computed where
        the template spans less than two phase steps: there the bound's allowed
        windows can be narrower than the grid (a tracking band of 10⁻⁵ dB far
        below crossover allows a moderate |L0| only in a window of a few
        hundredths of a degree). :meth:`margin_db` and the global stage read it;
        the per-spec tables, the NLP's smoothed fields and the plots stay on
        ``phase_deg``.
    """

    omega: np.ndarray
    phase_deg: np.ndarray
    forbidden: np.ndarray
    spec_names: tuple[str, ...]
    spec_forbidden: np.ndarray
    spec_active: np.ndarray
    infeasible: tuple[Infeasibility, ...]
    nominal_response: np.ndarray
    sampling: str = ""
    fine: tuple = ()

    def __post_init__(self) -> None:
        nf, nph = self.omega.size, self.phase_deg.size
        if self.fine and len(self.fine) != nf:
            raise ValueError(f"Bounds.fine must have one entry per frequency ({nf}), got "
                             f"{len(self.fine)}")
        for t in self.fine:
            if t is not None and (t.shape[0] % nph or t.shape[1:] != self.forbidden.shape[2:]):
                raise ValueError(f"a Bounds.fine table must be ({nph}·r, "
                                 f"{self.forbidden.shape[2]}, 2), got {t.shape}")
        if self.forbidden.ndim != 4 or self.forbidden.shape[:2] != (nf, nph) or \
                self.forbidden.shape[3] != 2:
            raise ValueError(f"Bounds.forbidden must be ({nf}, {nph}, k, 2), got "
                             f"{self.forbidden.shape}")
        if self.spec_forbidden.shape[0] != len(self.spec_names):
            raise ValueError("Bounds.spec_forbidden must have one entry per spec")

    @property
    def k_max(self) -> int:
        return self.forbidden.shape[2]

    def table(self, j: int) -> np.ndarray:
        """The finest intersection table at frequency index j, shape (m, k_max, 2)
        on the uniform grid −360 + 360·i/m."""
        if self.fine and self.fine[j] is not None:
            return self.fine[j]
        return self.forbidden[j]

    def frequency_index(self, omega: float) -> int:
        """Index of a bound frequency (exact up to 1e-9 relative)."""
        idx = np.flatnonzero(np.isclose(self.omega, omega, rtol=1e-9, atol=0.0))
        if idx.size == 0:
            raise KeyError(f"no bound at ω = {omega:g} rad/s (bound frequencies: "
                           f"{', '.join(f'{w:g}' for w in self.omega)})")
        return int(idx[0])

    def margin_db(self, omega: float | int, mag_db: np.ndarray, phase_deg: np.ndarray, *,
                  spec: str | None = None, by_index: bool = False) -> np.ndarray:
        """Signed distance [dB] of nominal-loop points from the forbidden region.

        Positive: allowed, by that many dB; negative: forbidden, that deep.
        Between phase nodes the forbidden set is the union of both bracketing
        nodes' sets (conservative).

        Parameters
        ----------
        omega : float, or int with ``by_index=True``
            A bound frequency [rad/s] (or its index).
        mag_db, phase_deg : array_like, broadcastable
            Nominal loop magnitude [dB] and phase [deg] (any unwrapping).
        spec : str, optional
            One spec's bound instead of the intersection.
        """
        j = int(omega) if by_index else self.frequency_index(float(omega))
        table = self.table(j) if spec is None else \
            self.spec_forbidden[self.spec_names.index(spec), j]
        mag = np.asarray(mag_db, dtype=float)
        ph = np.asarray(phase_deg, dtype=float)
        mag, ph = np.broadcast_arrays(mag, ph)
        i0, i1 = bracketing_nodes(table.shape[0], ph)
        both = np.concatenate([table[i0], table[i1]], axis=-2)  # (..., 2k, 2)
        flat = both.reshape(-1, both.shape[-2], 2)
        merged = union_nan(flat[..., 0].copy(), flat[..., 1].copy(), flat.shape[1])
        merged = merged.reshape(*mag.shape, flat.shape[1], 2)
        return _signed_distance(merged, mag)

    def allowed(self, omega: float, mag_db: np.ndarray, phase_deg: np.ndarray) -> np.ndarray:
        return self.margin_db(omega, mag_db, phase_deg) >= 0.0

    def lowest_allowed_db(self, index: int) -> np.ndarray:
        """Per phase, the top of the highest forbidden interval (the classic
        'performance bound' read from below), shape (n_phase,); −inf if none."""
        hi = self.forbidden[index, :, :, 1]
        out = np.nanmax(np.where(np.isnan(hi), -np.inf, hi), axis=-1)
        return out

    def to_dict(self) -> dict:
        """JSON-friendly form (intervals as lists; inf as strings)."""
        def clean(a: np.ndarray):
            out = np.where(np.isnan(a), None, a).tolist() if a.size else []
            return _replace_inf(out)
        return {
            "format": "qftsynth.bounds/1",
            "omega": self.omega.tolist(),
            "phase_deg": self.phase_deg.tolist(),
            "sampling": self.sampling,
            "spec_names": list(self.spec_names),
            "spec_active": self.spec_active.tolist(),
            "infeasible": [{"spec": i.spec, "omega": i.omega, "reason": i.reason}
                           for i in self.infeasible],
            "forbidden_db": clean(self.forbidden),
        }


def bracketing_nodes(n_nodes: int, phase_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i0, i1) of the phase nodes −360 + 360·i/n_nodes that bracket each
    phase (any winding); i0 = i1 on a node (to 1e-9 of a step)."""
    pos = np.mod(np.mod(phase_deg, 360.0) * (n_nodes / 360.0), n_nodes)
    i0 = np.floor(pos).astype(int) % n_nodes
    on_node = np.abs(pos - np.round(pos)) <= 1e-9
    i0 = np.where(on_node, np.round(pos).astype(int) % n_nodes, i0)
    i1 = np.where(on_node, i0, (i0 + 1) % n_nodes)
    return i0, i1


def _replace_inf(obj):
    if isinstance(obj, list):
        return [_replace_inf(x) for x in obj]
    if isinstance(obj, float) and math.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    return obj


def _signed_distance(intervals: np.ndarray, x: np.ndarray) -> np.ndarray:
    """min_j max(lo_j − x, x − hi_j) over disjoint intervals; +inf if none."""
    lo = intervals[..., 0]
    hi = intervals[..., 1]
    with np.errstate(invalid="ignore"):
        d = np.maximum(lo - x[..., None], x[..., None] - hi)
    d = np.where(np.isnan(d), np.inf, d)
    return np.min(d, axis=-1)


# ---------------------------------------------------------------------------
# kernels
# ---------------------------------------------------------------------------

def quadratic_forbidden(a: np.ndarray, b: np.ndarray, c: np.ndarray, *, db: bool = True
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Forbidden set {l > 0 : a l² + 2 b l + c < 0} as up to two intervals per entry.

    Returns (lo, hi), each of shape ``a.shape + (2,)``: |L0| in dB (or linear
    with ``db=False``); empty intervals are (+inf, +inf).
    """
    a, b, c = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float),
                                  np.asarray(c, float))
    lo = np.full(a.shape + (2,), np.inf)
    hi = np.full(a.shape + (2,), np.inf)
    if np.all(a > 0):
        lo[..., 0], hi[..., 0] = _forbidden_convex(a, b, c)
    else:
        _forbidden_general(a, b, c, lo, hi)
    if db:
        lo = np.where(lo == np.inf, np.inf, _db(lo))
        hi = np.where(lo == np.inf, np.inf, _db(hi))
    return lo, hi


def _forbidden_convex(a: np.ndarray, b: np.ndarray, c: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """a > 0 everywhere: one forbidden interval between the real roots (linear l).

    Whole-array arithmetic (no gathers: they cost more than the roots) with
    the cancellation-free root pair q/a, c/q, q = −(b + sign(b)·√(b² − ac)).
    """
    a, b, c = np.broadcast_arrays(a, b, c)
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = b * b - a * c
        real = disc > 0
        sq = np.sqrt(np.maximum(disc, 0.0))
        q = -(b + np.copysign(sq, b))
        r1 = q / a
        r2 = c / q
        small = np.fmin(r1, r2)
        big = np.fmax(r1, r2)
        ok = real & (big > 0)
        lo = np.where(ok, np.maximum(small, 0.0), np.inf)
        hi = np.where(ok, big, np.inf)
    return lo, hi


def _forbidden_general(a: np.ndarray, b: np.ndarray, c: np.ndarray, lo: np.ndarray,
                       hi: np.ndarray) -> None:
    """Any sign of a; fills lo/hi (shape a.shape + (2,)) in linear magnitude."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        q = -(b + np.copysign(sq, b))
        r1 = q / a
        r2 = c / q
        small = np.fmin(r1, r2)
        big = np.fmax(r1, r2)
        real = disc > 0
        pos = a > 0
        neg = a < 0
        # a > 0: forbidden between the roots
        m = pos & real & (big > 0)
        lo[..., 0] = np.where(m, np.maximum(small, 0.0), lo[..., 0])
        hi[..., 0] = np.where(m, big, hi[..., 0])
        # a < 0, real roots: forbidden below the small root and above the big one
        m1 = neg & real & (small > 0)
        lo[..., 0] = np.where(m1, 0.0, lo[..., 0])
        hi[..., 0] = np.where(m1, small, hi[..., 0])
        m2 = neg & real
        lo[..., 1] = np.where(m2, np.maximum(big, 0.0), lo[..., 1])
        hi[..., 1] = np.where(m2, np.inf, hi[..., 1])
        # a < 0 without real roots: everything forbidden
        m3 = neg & ~real
        lo[..., 0] = np.where(m3, 0.0, lo[..., 0])
        hi[..., 0] = np.where(m3, np.inf, hi[..., 0])
        zero = a == 0
        if np.any(zero):
            root = -c / (2.0 * b)
            below = zero & (b > 0) & (root > 0)
            lo[..., 0] = np.where(below, 0.0, lo[..., 0])
            hi[..., 0] = np.where(below, root, hi[..., 0])
            above = zero & (b < 0)
            lo[..., 0] = np.where(above, np.maximum(root, 0.0), lo[..., 0])
            hi[..., 0] = np.where(above, np.inf, hi[..., 0])
            everywhere = zero & (b == 0) & (c < 0)
            lo[..., 0] = np.where(everywhere, 0.0, lo[..., 0])
            hi[..., 0] = np.where(everywhere, np.inf, hi[..., 0])
    empty = ~(hi > lo)
    lo[empty] = np.inf
    hi[empty] = np.inf


def _db(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return 20.0 * np.log10(x)


def _to_db(table: np.ndarray) -> np.ndarray:
    """Linear-magnitude interval table (NaN-padded) to dB (0 -> -inf)."""
    return _db(table)


def union_intervals(lo: np.ndarray, hi: np.ndarray, k_max: int) -> np.ndarray:
    """Union of intervals along the last axis, as at most ``k_max`` disjoint intervals.

    Parameters
    ----------
    lo, hi : ndarray, shape (R, N)
        Interval ends; an empty interval has lo = +inf (its hi is ignored).
    k_max : int

    Returns
    -------
    ndarray, shape (R, k_max, 2)
        Sorted disjoint intervals, NaN-padded. If a row's union has more than
        ``k_max`` pieces, its smallest gaps are filled (a superset: conservative).

    Notes
    -----
    Sorting lo and hi independently is enough: just after the k-th smallest
    hi, the coverage count is #{lo < x} − k, which is zero exactly when the
    (k+1)-th smallest lo exceeds the k-th smallest hi.
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    rows, n = lo.shape
    if n == 0 or rows == 0:
        return np.full((rows, k_max, 2), np.nan)
    empty = ~(lo < np.inf)
    return union_nan(np.where(empty, np.nan, lo), np.where(empty, np.nan, hi), k_max)


def union_nan(lo: np.ndarray, hi: np.ndarray, k_max: int,
               work: np.ndarray | None = None) -> np.ndarray:
    """:func:`union_intervals` of (R, C) interval ends with NaN marking an empty entry
    (in both lo and hi). Overwrites ``lo`` and ``hi``; ``work`` (at least R·C floats)
    is scratch space for the gaps.

    Rows whose intervals share a common point are found by four NaN-ignoring
    reductions; only the other rows are sorted (NaN sorts last), and their gaps
    are located with one comparison and kept as a sparse list.
    """
    rows, n = lo.shape
    out = np.full((rows, k_max, 2), np.nan)
    lo_min = _row_reduce(np.fmin, lo)
    hi_max = _row_reduce(np.fmax, hi)
    simple = _row_reduce(np.fmax, lo) < _row_reduce(np.fmin, hi)  # False if no interval
    out[simple, 0, 0] = lo_min[simple]
    out[simple, 0, 1] = hi_max[simple]
    hard = np.flatnonzero(~simple & ~np.isnan(lo_min))
    if hard.size == 0:
        return out
    if hard.size == rows:
        lo_s, hi_s = lo, hi
    else:
        lo_s, hi_s = lo[hard], hi[hard]
    lo_s.sort(axis=1)
    hi_s.sort(axis=1)
    out[hard] = _pieces_from_sorted(lo_s, hi_s, lo_min[hard], hi_max[hard], k_max, work)
    return out


def _row_reduce(ufunc: np.ufunc, a: np.ndarray) -> np.ndarray:
    """ufunc.reduce over the last axis of (R, C); column by column when rows are short
    (a reduction per row costs more than the arithmetic for a few columns)."""
    if a.shape[1] > 16:
        return ufunc.reduce(a, axis=1)
    acc = a[:, 0].copy()
    for j in range(1, a.shape[1]):
        ufunc(acc, a[:, j], out=acc)
    return acc


def _pieces_from_sorted(lo_s: np.ndarray, hi_s: np.ndarray, lo_min: np.ndarray,
                        hi_max: np.ndarray, k_max: int, work: np.ndarray | None
                        ) -> np.ndarray:
    """Pieces of rows of independently sorted ends (NaN last), at least one interval
    per row: a gap follows the k-th smallest hi where the (k+1)-th smallest lo exceeds
    it. Rows with more than k_max − 1 gaps keep their largest ones."""
    rows, n = lo_s.shape
    out = np.full((rows, k_max, 2), np.nan)
    out[:, 0, 0] = lo_min
    size = rows * (n - 1)
    gaps = np.empty(size) if work is None or work.size < size else work.ravel()[:size]
    gaps = gaps.reshape(rows, n - 1)
    with np.errstate(invalid="ignore"):
        np.subtract(lo_s[:, 1:], hi_s[:, :-1], out=gaps)  # NaN beyond the last interval
        flat = np.flatnonzero(gaps > 0)
    row, pos = np.divmod(flat, n - 1)
    n_gaps = np.bincount(row, minlength=rows)
    if np.any(n_gaps > k_max - 1):
        width = gaps.ravel()[flat]
        order = np.lexsort((-width, row))  # per row, widest first
        row, pos = row[order], pos[order]
        first = np.cumsum(n_gaps) - n_gaps
        keep = np.arange(row.size) - first[row] < k_max - 1
        row, pos = row[keep], pos[keep]
        order = np.lexsort((pos, row))  # back to ascending position
        row, pos = row[order], pos[order]
        n_gaps = np.minimum(n_gaps, k_max - 1)
    rank = np.arange(row.size) - (np.cumsum(n_gaps) - n_gaps)[row]
    out[row, rank, 1] = hi_s[row, pos]
    out[row, rank + 1, 0] = lo_s[row, pos + 1]
    out[np.arange(rows), n_gaps, 1] = hi_max
    return out


def _union_rows(parts: list[np.ndarray], k_max: int) -> np.ndarray:
    """Union of several (R, k, 2) NaN-padded interval tables."""
    stacked = np.concatenate(parts, axis=1)
    return union_nan(np.ascontiguousarray(stacked[..., 0]),
                      np.ascontiguousarray(stacked[..., 1]), k_max)


# ---------------------------------------------------------------------------
# per-spec bounds at one frequency
# ---------------------------------------------------------------------------

def _coefficients(kind: str, tau: np.ndarray, cos_t: np.ndarray, w: float,
                  p_abs: np.ndarray, p0_abs: float):
    """(a, b, c) of the allowed quadratic for per-plant specs; shapes broadcast
    (n_phase, n_plants)."""
    w2 = w * w
    if kind == "stability":
        return tau * tau * (w2 - 1.0), w2 * tau * cos_t, np.full_like(cos_t, w2)
    if kind == "output_disturbance":
        return tau * tau, tau * cos_t, np.full_like(cos_t, 1.0 - 1.0 / w2)
    if kind == "input_disturbance":
        return w2 * tau * tau, w2 * tau * cos_t, w2 - p_abs * p_abs
    if kind == "control_effort":
        return w2 * tau * tau - 1.0 / (p0_abs * p0_abs), w2 * tau * cos_t, \
            np.full_like(cos_t, w2)
    raise ValueError(kind)


def spec_bound(spec: Spec, rel: np.ndarray, p_abs: np.ndarray, p0_abs: float, omega: float,
               phase_deg: np.ndarray, *, k_max: int = 4, method: str = "auto",
               pair_rows: np.ndarray | None = None,
               general: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
    """Forbidden |L0| intervals of one spec at one frequency.

    Parameters
    ----------
    spec : Spec
    rel : ndarray of complex, shape (n_plants,)
        Template relative to the nominal, P_i/P0 at ``omega``.
    p_abs : ndarray, shape (n_plants,)
        |P_i(jω)| (input disturbance).
    p0_abs : float
        |P0(jω)| (control effort).
    omega : float [rad/s]
    phase_deg : ndarray, shape (n_phase,)
        Nominal-loop phase grid.
    k_max : int
    method : {"auto", "search", "quadratic"}
        "search": the specs that depend on the template only through the
        distances from −L0 to the inverse template points P0/P_i are searched
        along each phase's ray, in time linear in the template size: tracking
        (the spread max_i|T_i| / min_i|T_i|, :func:`_tracking_spread`) and
        stability with W > 1 (the nearest point, :func:`_stability_nearest`).
        "quadratic": the quadratic inequality of every plant and, for tracking,
        of every ordered plant pair, O(n²): the brute-force reference. "auto"
        (default): the search from ``_SEARCH_MIN_PLANTS`` template points on
        (tracking 32, stability 800: below, the quadratics cost less than the
        search's fixed cost of 10 to 20 ms per frequency at 720 phases). Both
        are exact up to rounding. Other specs always use their per-plant
        quadratics.
    pair_rows : ndarray of int, optional
        ``method="quadratic"`` only: template rows that enter the tracking pairs
        (default all).
    general : tuple of 4 ndarray of complex, shape (n_plants,), optional
        General and margins specs (``spec.is_general``), required for them:
        (A, B/P0, C, D/P0) of each template plant at ``omega``
        (:func:`general_quadratic`).

    Returns
    -------
    ndarray, shape (n_phase, k_max, 2) [dB], NaN-padded.
    """
    if method not in ("auto", "search", "quadratic"):
        raise ValueError("method must be 'auto', 'search' or 'quadratic'")
    if pair_rows is not None and method != "quadratic":
        raise ValueError("pair_rows needs method='quadratic'")
    if spec.is_general:
        if general is None:
            raise ValueError(f"{spec.kind} bound needs its terms (A, B/P0, C, D/P0)")
        return _to_db(_drop_degenerate(_general_bound(general, float(spec.upper_mag(omega)),
                                                      np.deg2rad(phase_deg), k_max)))
    return _to_db(_spec_bound_linear(spec, rel, p_abs, p0_abs, omega, phase_deg, k_max,
                                     pair_rows, method))


def general_quadratic(terms: tuple[np.ndarray, ...], w: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, K, c) of the allowed quadratic of a general spec, per template plant.

    With G = L0/P0, L0 = l·e^{jψ}, and (A, b, C, d) = (A, B/P0, C, D/P0) of a plant,
    |A + B·G|² <= W²·|C + D·G|² reads a·l² + 2·Re(K·e^{jψ})·l + c >= 0 with

        a = W²|d|² − |b|²,  K = W²·conj(C)·d − conj(A)·b,  c = W²|C|² − |A|².

    (A = 0, B = D = P, C = 1 gives the stability quadratic τ²(W²−1) l² +
    2W²τ cos(ψ + θ) l + W² of :func:`_coefficients`.)
    """
    a_, b_, c_, d_ = (np.asarray(t, dtype=complex) for t in terms)
    w2 = w * w
    qa = w2 * np.abs(d_) ** 2 - np.abs(b_) ** 2
    k = w2 * np.conj(c_) * d_ - np.conj(a_) * b_
    qc = w2 * np.abs(c_) ** 2 - np.abs(a_) ** 2
    return qa, k, qc


def _general_bound(terms: tuple[np.ndarray, ...], w: float, psi: np.ndarray, k_max: int
                   ) -> np.ndarray:
    """Union over template plants of a general spec's forbidden |L0| (linear), every
    root case of the quadratic (:func:`general_quadratic`); the phase enters only
    through cos(ψ + ∠K)."""
    qa, k, qc = general_quadratic(terms, w)
    bad = np.flatnonzero(~(np.isfinite(qa) & np.isfinite(k) & np.isfinite(qc)))
    if bad.size:
        raise ValueError(f"general bound: the terms of template point {int(bad[0])} are "
                         "not finite")
    k_abs, k_arg = np.abs(k), np.angle(k)

    def make(rs: slice, cs: slice):
        cos_t = np.cos(psi[rs, None] + k_arg[None, cs])
        return qa[None, cs], k_abs[None, cs] * cos_t, qc[None, cs]

    return _blocked_union(make, psi.size, qa.size, k_max)


def _spec_bound_linear(spec: Spec, rel: np.ndarray, p_abs: np.ndarray, p0_abs: float,
                       omega: float, phase_deg: np.ndarray, k_max: int,
                       pair_rows: np.ndarray | None, method: str = "auto") -> np.ndarray:
    return _drop_degenerate(_spec_bound_kernels(spec, rel, p_abs, p0_abs, omega, phase_deg,
                                                k_max, pair_rows, method))


def _drop_degenerate(table: np.ndarray) -> np.ndarray:
    """Remove zero-width pieces (lo >= hi: a tangent quadratic forbids nothing, but its
    rounded roots can leave a point), keeping pieces first and NaN padding last."""
    bad = table[..., 0] >= table[..., 1]  # False for NaN padding
    if not np.any(bad):
        return table
    table = table.copy()
    table[bad] = np.nan
    order = np.argsort(np.isnan(table[..., 0]), axis=-1, kind="stable")
    return np.take_along_axis(table, order[..., None], axis=-2)


def _spec_bound_kernels(spec: Spec, rel: np.ndarray, p_abs: np.ndarray, p0_abs: float,
                        omega: float, phase_deg: np.ndarray, k_max: int,
                        pair_rows: np.ndarray | None, method: str = "auto") -> np.ndarray:
    psi = np.deg2rad(phase_deg)
    if method == "auto":
        method = "search" if np.size(rel) >= _SEARCH_MIN_PLANTS.get(spec.kind, np.inf) \
            else "quadratic"
    if method == "search" and spec.kind in ("tracking", "stability"):
        level = float(spec.upper_mag(omega))
        if spec.kind == "tracking":
            level /= float(spec.lower_mag(omega))
        if spec.kind == "tracking" or level > 1.0:
            bad = np.flatnonzero(np.isnan(rel))
            if bad.size:  # no silent answer: a NaN plant has no |T|
                raise ValueError(f"{spec.kind} bound: template point {int(bad[0])} is NaN at "
                                 f"ω = {omega:g} rad/s")
            if spec.kind == "tracking":
                return _tracking_spread(rel, psi, level, k_max)
            return _stability_nearest(rel, psi, level, k_max)
    tau = np.abs(rel)
    theta = np.angle(rel)
    if spec.kind == "tracking":
        delta = float(spec.upper_mag(omega) / spec.lower_mag(omega))
        rows = np.arange(tau.size) if pair_rows is None else np.asarray(pair_rows)
        return _tracking_bound(tau[rows], theta[rows], psi, delta, k_max)
    w = float(spec.upper_mag(omega))
    alpha, gamma = _plant_form(spec.kind, w, tau, p_abs, p0_abs)
    # classes of plants by the signs of (α, γ); the union over all is the union of the
    # classes' unions (exact), each computed by the cheapest kernel that fits it
    convex = (alpha > 0) & (gamma > 0)
    below = (alpha > 0) & (gamma < 0) & (alpha * gamma < -1e-9)
    tables = []
    if np.all(convex):  # the common case: no copies of the template
        return _per_plant_convex(alpha, gamma, tau, theta, psi, k_max)
    if np.any(convex):
        idx = np.flatnonzero(convex)
        tables.append(_per_plant_convex(alpha[idx], gamma[idx], tau[idx], theta[idx], psi,
                                        k_max))
    if np.any(below):
        idx = np.flatnonzero(below)
        tables.append(_per_plant_below(alpha[idx], gamma[idx], tau[idx], theta[idx], psi,
                                       k_max))
    rest = ~(convex | below)
    if np.any(rest):
        idx = np.flatnonzero(rest)
        tables.append(_per_plant_general(spec.kind, w, tau[idx], theta[idx], p_abs[idx], p0_abs,
                                         psi, k_max))
    if len(tables) == 1:
        return tables[0]
    return _union_rows(tables, k_max)


def _plant_form(kind: str, w: float, tau: np.ndarray, p_abs: np.ndarray, p0_abs: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(α_i, γ_i) of the allowed quadratic in x = |L_i| = τ_i·l:

    α x² + 2 x cos(ψ + θ_i) + γ >= 0

    (the coefficients of :func:`_coefficients` divided by the one of 2x). The
    forbidden set of a plant depends on the phase only through cos(ψ + θ_i).
    """
    ones = np.ones_like(tau)
    if kind == "stability":  # |L| <= w |1 + L|
        return ones * (1.0 - 1.0 / (w * w)), ones
    if kind == "output_disturbance":  # 1 <= w |1 + L|
        return ones, ones * (1.0 - 1.0 / (w * w))
    if kind == "input_disturbance":  # |P| <= w |1 + L|
        return ones, 1.0 - (p_abs / w) ** 2
    if kind == "control_effort":  # |L0/P0| <= w |1 + L|, i.e. |L|/(τ|P0|) <= w |1 + L|
        return 1.0 - 1.0 / (w * tau * p0_abs) ** 2, ones
    raise ValueError(kind)


def _block_shape(n_cols: int) -> tuple[int, int]:
    """(rows, cols) of a (phase x column) block of about _BLOCK_ELEMENTS elements."""
    cols = max(1, min(n_cols, _BLOCK_ELEMENTS))
    return max(1, _BLOCK_ELEMENTS // cols), cols


def _per_plant_convex(alpha: np.ndarray, gamma: np.ndarray, tau: np.ndarray,
                      theta: np.ndarray, psi: np.ndarray, k_max: int) -> np.ndarray:
    """Plants with α > 0 and γ > 0 (e.g. stability with W > 1).

    With u = −cos(ψ + θ) and r = √(αγ), the forbidden x-interval exists iff u > r:
    x ∈ (γ/t, t/α), t = u + √(u² − r²) (no cancellation: both terms are positive).
    Computed in place in reused buffers (fresh temporaries of this size cost page
    faults, more than the arithmetic); entries without an interval are NaN.
    """
    n, n_phase = tau.size, psi.size
    rows, cols = _block_shape(n)
    r2 = alpha * gamma
    g = gamma / tau  # lo = g / t   (l = x / τ)
    h = 1.0 / (alpha * tau)  # hi = h · t
    sin_th, cos_th = np.sin(theta), np.cos(theta)
    sin_ps, cos_ps = np.sin(psi), np.cos(psi)
    buf = np.empty((4, rows * cols))
    out = np.full((n_phase, k_max, 2), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        for r0 in range(0, n_phase, rows):
            rs = slice(r0, min(n_phase, r0 + rows))
            nr = rs.stop - rs.start
            parts = []
            for c0 in range(0, n, cols):
                cs = slice(c0, min(n, c0 + cols))
                size = nr * (cs.stop - cs.start)
                u, t, lo, hi = (b[:size].reshape(nr, -1) for b in buf)
                np.multiply(sin_ps[rs, None], sin_th[None, cs], out=u)
                np.multiply(cos_ps[rs, None], cos_th[None, cs], out=t)
                np.subtract(u, t, out=u)  # u = −cos(ψ + θ)
                np.maximum(u, 0.0, out=u)  # u <= 0 never forbids: make u² − r² < 0
                np.multiply(u, u, out=t)
                np.subtract(t, r2[None, cs], out=t)
                np.sqrt(t, out=t)  # NaN where u < r: no interval
                np.add(t, u, out=t)
                np.divide(g[None, cs], t, out=lo)
                np.multiply(t, h[None, cs], out=hi)
                parts.append(union_nan(lo, hi, k_max, work=u))
                if len(parts) >= 32:
                    parts = [_union_rows(parts, k_max)]
            out[rs] = parts[0] if len(parts) == 1 else _union_rows(parts, k_max)
    return out


def _per_plant_below(alpha: np.ndarray, gamma: np.ndarray, tau: np.ndarray,
                     theta: np.ndarray, psi: np.ndarray, k_max: int) -> np.ndarray:
    """Plants with α > 0 > γ (e.g. disturbance rejection below the 0 dB line).

    The roots have opposite signs at every phase: each plant forbids (0, x₊) with
    x₊ = (u + √(u² − αγ))/α, so the union is (0, max_i x₊/τ_i): no sorting.
    """
    n, n_phase = tau.size, psi.size
    rows, cols = _block_shape(n)
    m = -alpha * gamma
    h = 1.0 / (alpha * tau)
    sin_th, cos_th = np.sin(theta), np.cos(theta)
    sin_ps, cos_ps = np.sin(psi), np.cos(psi)
    buf = np.empty((2, rows * cols))
    top = np.full(n_phase, -np.inf)
    for r0 in range(0, n_phase, rows):
        rs = slice(r0, min(n_phase, r0 + rows))
        nr = rs.stop - rs.start
        for c0 in range(0, n, cols):
            cs = slice(c0, min(n, c0 + cols))
            size = nr * (cs.stop - cs.start)
            u, t = (b[:size].reshape(nr, -1) for b in buf)
            np.multiply(sin_ps[rs, None], sin_th[None, cs], out=u)
            np.multiply(cos_ps[rs, None], cos_th[None, cs], out=t)
            np.subtract(u, t, out=u)  # u = −cos(ψ + θ)
            np.multiply(u, u, out=t)
            np.add(t, m[None, cs], out=t)
            np.sqrt(t, out=t)
            np.add(t, u, out=t)  # u + √(u² + |αγ|) > 0
            np.multiply(t, h[None, cs], out=t)
            np.maximum(top[rs], np.max(t, axis=1), out=top[rs])
    out = np.full((n_phase, k_max, 2), np.nan)
    out[:, 0, 0] = 0.0
    out[:, 0, 1] = top
    return out


def _per_plant_general(kind: str, w: float, tau: np.ndarray, theta: np.ndarray,
                       p_abs: np.ndarray, p0_abs: float, psi: np.ndarray, k_max: int
                       ) -> np.ndarray:
    """Any signs: the (a, b, c) quadratic of :func:`_coefficients`, every root case."""
    cos_psi, sin_psi = np.cos(psi), np.sin(psi)
    cos_th, sin_th = np.cos(theta), np.sin(theta)

    def make(rs: slice, cs: slice):
        cos_t = cos_psi[rs, None] * cos_th[None, cs] - sin_psi[rs, None] * sin_th[None, cs]
        return _coefficients(kind, tau[None, cs], cos_t, w, p_abs[None, cs], p0_abs)

    return _blocked_union(make, psi.size, tau.size, k_max)


def _blocked_union(make, n_phase: int, n_cols: int, k_max: int) -> np.ndarray:
    """Union over columns of forbidden sets, computed in cache-sized blocks.

    ``make(rows, cols)`` returns (a, b, c) broadcastable to (n_rows, n_cols) for
    a block of phases and a block of plants (or pairs). Blocks of about 10⁵
    elements keep every temporary in cache (a 10× speed-up over whole arrays)
    and bound memory for any template size.
    """
    col_block = min(n_cols, _BLOCK_ELEMENTS)
    row_block = max(1, _BLOCK_ELEMENTS // max(1, col_block))
    out = np.full((n_phase, k_max, 2), np.nan)
    for r0 in range(0, n_phase, row_block):
        rs = slice(r0, min(n_phase, r0 + row_block))
        parts = []
        for c0 in range(0, n_cols, col_block):
            a, b, c = make(rs, slice(c0, min(n_cols, c0 + col_block)))
            parts.append(_forbidden_union(a, b, c, k_max))
            if len(parts) >= 32:
                parts = [_union_rows(parts, k_max)]
        out[rs] = parts[0] if len(parts) == 1 else _union_rows(parts, k_max)
    return out


def _forbidden_union(a: np.ndarray, b: np.ndarray, c: np.ndarray, k_max: int) -> np.ndarray:
    """Union over the last axis of each entry's forbidden set; linear magnitude."""
    a, b, c = np.broadcast_arrays(a, b, c)
    n_phase = a.shape[0]
    if np.all(a > 0):
        lo, hi = _forbidden_convex(a, b, c)
        return union_intervals(lo, hi, k_max)
    lo, hi = quadratic_forbidden(a, b, c, db=False)
    if np.all(lo[..., 1] == np.inf):
        return union_intervals(lo[..., 0], hi[..., 0], k_max)
    return union_intervals(lo.reshape(n_phase, -1), hi.reshape(n_phase, -1), k_max)


def _tracking_bound(tau: np.ndarray, theta: np.ndarray, psi: np.ndarray, delta: float,
                    k_max: int) -> np.ndarray:
    """Union over ordered pairs (i, k), i ≠ k, of {l : |T_i|/|T_k| > δ}.

    |T_i|² ≤ δ²|T_k|² with L_i = l·τ_i e^{j(ψ+θ_i)} is
    τ_i²τ_k²(δ²−1) l² + 2 τ_iτ_k(δ²τ_k cos_i − τ_i cos_k) l + (δ²τ_k² − τ_i²) ≥ 0.
    """
    if tau.size < 2 or delta < 1.0:
        out = np.full((psi.size, k_max, 2), np.nan)
        if tau.size >= 1 and delta < 1.0:
            # the pair (i, i): |T|/|T| = 1 > δ everywhere (the pair quadratics of
            # distinct plants forbid everything too, but for identical plants they
            # left a gap of 0.2 mdB where the loop passes through −1, T = ∞)
            out[:, 0, 0] = 0.0
            out[:, 0, 1] = np.inf
        return out
    if delta > 1.0:
        return _tracking_monic(tau, theta, psi, delta, k_max)
    return _tracking_general(tau, theta, psi, delta, k_max)


def _tracking_monic(tau: np.ndarray, theta: np.ndarray, psi: np.ndarray, delta: float,
                    k_max: int) -> np.ndarray:
    """δ > 1: the pair quadratic divided by its (positive) leading coefficient is
    l² + 2βl + κ with separable β = p_i − q_k and κ = g_i − h_k:

    p = δ²/(δ²−1)·cos(ψ+θ)/τ,  q = p/δ²,  g = δ²/((δ²−1) τ²),  h = g/δ².

    Forbidden: l in (κ/l₊, l₊), l₊ = −β + √(β² − κ), where real and l₊ > 0. The
    union is taken in y = √l (monotone), where both conditions become NaNs of a
    square root: y₊ = √(l₊), y₋ = √(max(κ, 0))/y₊ = √(max(lower root, 0)).
    """
    n, n_phase = tau.size, psi.size
    d2 = delta * delta
    big_p = d2 / (d2 - 1.0)
    cos_all = np.cos(psi[:, None] + theta[None, :])  # (n_phase, n)
    p_all = cos_all * (big_p / tau)[None, :]
    q_all = p_all / d2
    g = big_p / (tau * tau)
    h = g / d2
    # blocks of (phases × first plants i × all second plants k)
    i_block = max(1, min(n, _BLOCK_ELEMENTS // (8 * n)))
    r_block = max(1, _BLOCK_ELEMENTS // (i_block * n))
    buf = np.empty((3, r_block * i_block * n))
    out = np.full((n_phase, k_max, 2), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        for r0 in range(0, n_phase, r_block):
            rs = slice(r0, min(n_phase, r0 + r_block))
            nr = rs.stop - rs.start
            q_r = q_all[rs, None, :]
            parts = []
            for i0 in range(0, n, i_block):
                isl = slice(i0, min(n, i0 + i_block))
                ni = isl.stop - isl.start
                kappa = g[isl, None] - h[None, :]  # (ni, n), phase-independent
                # i == k: (l + cos/τ)² + sin²/τ² >= 0 never forbids; κ = inf keeps the
                # tangent case cos = −1 from leaving a zero-width piece
                kappa[np.arange(ni), np.arange(i0, i0 + ni)] = np.inf
                root_k = np.sqrt(np.maximum(kappa, 0.0))
                size = nr * ni * n
                beta, d, y = (b[:size].reshape(nr, ni, n) for b in buf)
                np.subtract(p_all[rs, isl, None], q_r, out=beta)
                np.multiply(beta, beta, out=d)
                np.subtract(d, kappa[None], out=d)
                np.sqrt(d, out=d)  # NaN: no real root
                np.subtract(d, beta, out=d)  # l₊
                np.sqrt(d, out=d)  # y₊; NaN also where l₊ < 0
                np.divide(root_k[None], d, out=y)  # y₋
                # rounding must not invert a near-tangent pair; fmin, since κ = 0 with
                # l₊ = 0 (τ_i = δ·τ_k exactly) gives y₋ = 0/0: a NaN lo beside a real hi
                # would break the union's count of ends (it lost the pair (0, l₊) of
                # another plant: hypothesis found it)
                np.fmin(y, d, out=y)
                parts.append(union_nan(y.reshape(nr, -1), d.reshape(nr, -1), k_max,
                                        work=beta))
                if len(parts) >= 32:
                    parts = [_union_rows(parts, k_max)]
            out[rs] = parts[0] if len(parts) == 1 else _union_rows(parts, k_max)
    out *= out  # back from y = √l to l (NaN padding stays NaN)
    return out


def _tracking_general(tau: np.ndarray, theta: np.ndarray, psi: np.ndarray, delta: float,
                      k_max: int) -> np.ndarray:
    """Any δ (δ ≤ 1 forbids everything: then every sign case of the quadratic occurs)."""
    n = tau.size
    n_phase = psi.size
    d2 = delta * delta
    cos_all = np.cos(psi[:, None] + theta[None, :])  # (n_phase, n)
    i_block = max(1, min(n, _BLOCK_ELEMENTS // (8 * n)))
    r_block = max(1, _BLOCK_ELEMENTS // (i_block * n))
    tk = tau[None, :]
    out = np.full((n_phase, k_max, 2), np.nan)
    for r0 in range(0, n_phase, r_block):
        rs = slice(r0, min(n_phase, r0 + r_block))
        rows = rs.stop - rs.start
        ck = cos_all[rs, None, :]
        parts = []
        for i0 in range(0, n, i_block):
            isl = slice(i0, min(n, i0 + i_block))
            ti = tau[isl, None]
            titk = ti * tk
            a = (titk * titk * (d2 - 1.0)).reshape(1, -1)
            c = (d2 * tk * tk - ti * ti).reshape(1, -1)
            ci = cos_all[rs, isl, None]
            b = (titk[None] * (d2 * tk[None] * ci - ti[None] * ck)).reshape(rows, -1)
            parts.append(_forbidden_union(a, b, c, k_max))
            if len(parts) >= 32:
                parts = [_union_rows(parts, k_max)]
        out[rs] = parts[0] if len(parts) == 1 else _union_rows(parts, k_max)
    return out


# ---------------------------------------------------------------------------
# distance searches: tracking spread and stability, linear in the template size
# ---------------------------------------------------------------------------

_SEARCH_TOL_DB = 1e-4  # cells undecided at this width are settled from their candidates
_SEARCH_SCAN_DB = 10.0  # spacing of the first scan; only speed depends on it (fip_paper:
# 2 dB 478k node evaluations, 3 dB 331k, 6 dB 199k, 10 dB 145k, 20 dB 116k but more rounds)
_SEARCH_FLOOR = 1e-6  # lowest scan node, relative to the nearest inverse template point
_SEARCH_COVER_RTOL = 1e-12  # rounding slack when a cell's enclosure meets node intervals
_SEARCH_ZERO_RTOL = 1e-9  # a chord bound this close to 0 (relative to h) is undecided
# template sizes from which method="auto" searches: below, the quadratics are cheaper
# (fip_paper family, 720 phases, per frequency: stability 14 ms search against 11 ms
# per-plant at 640 plants, 23 ms at 1,280; tracking 20 ms against 38 ms pairs at 40)
_SEARCH_MIN_PLANTS = {"tracking": 32, "stability": 800}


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


def _tracking_spread(rel: np.ndarray, psi: np.ndarray, delta: float, k_max: int, *,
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
    (:func:`template_boundary`) is not used: it is safe for the continuous template
    only where c lies outside it, and for a sampled template an interior sample
    can be nearer to c than every boundary sample.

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


def _stability_nearest(rel: np.ndarray, psi: np.ndarray, w_bound: float, k_max: int, *,
                       tol_db: float | None = None) -> np.ndarray:
    """Forbidden |L0| where max_i |L_i/(1 + L_i)| > W (W > 1), linear in the template.

    Parameters and returns as :func:`_tracking_spread`, with ``w_bound`` = W.

    Notes
    -----
    |T_i| = l/|c − w_i| (see :func:`_tracking_spread`), so the spec fails exactly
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
        self.hull = _hull_vertices(self.pts) if far else np.zeros(0, dtype=np.intp)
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
        step = max(1, _BLOCK_ELEMENTS // max(1, h))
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


def _hull_vertices(pts: np.ndarray) -> np.ndarray:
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


# ---------------------------------------------------------------------------
# template reduction for pairs
# ---------------------------------------------------------------------------

def template_boundary(rel: np.ndarray, *, alpha: float = 2.5) -> np.ndarray:
    """Indices of template points on (or near) the template's boundary.

    Every spec is |exp(harmonic function)| of log L, so over a template region
    its extremes lie on the region's boundary (maximum principle), as long as
    the region holds no plant with L_i = −1 (there |T| is unbounded inside).
    For a sampled template that is an approximation: an interior sample can be
    nearer the critical point than every boundary sample, so bounds from the
    boundary points alone (``bounds(pairs="boundary")``) can miss a little.

    The boundary of the sampled template is taken from a Delaunay triangulation
    in Nichols coordinates (phase, log-magnitude, each scaled to the
    template's extent) with triangles whose longest edge
    exceeds ``alpha`` × the median edge removed (an alpha shape), so concave
    templates keep their concave edges.

    Parameters
    ----------
    rel : ndarray of complex, shape (n,)
        Template points (relative or absolute).

    Returns
    -------
    ndarray of int, sorted indices into ``rel``.
    """
    from scipy.spatial import Delaunay, QhullError

    n = rel.size
    if n <= 8:
        return np.arange(n)
    x = np.unwrap(np.angle(rel))
    x = x - np.median(x)
    x = np.angle(np.exp(1j * x))
    y = np.log(np.abs(rel))
    pts = np.column_stack([x, y])
    span = np.ptp(pts, axis=0)
    if np.any(span < 1e-12):
        return np.arange(n)
    pts = pts / span
    uniq, inverse = np.unique(np.round(pts, 12), axis=0, return_inverse=True)
    if uniq.shape[0] <= 8:
        return np.arange(n)
    try:
        tri = Delaunay(uniq)
    except QhullError:
        return np.arange(n)
    simp = tri.simplices
    edges = np.stack([simp[:, [0, 1]], simp[:, [1, 2]], simp[:, [2, 0]]], axis=1)
    lengths = np.linalg.norm(uniq[edges[..., 0]] - uniq[edges[..., 1]], axis=-1)
    keep = lengths.max(axis=1) <= alpha * np.median(lengths)
    kept = edges[keep].reshape(-1, 2)
    kept = np.sort(kept, axis=1)
    # an edge on one kept triangle only is a boundary edge (each edge as one integer:
    # np.unique over rows sorts a structured view, 40 times slower)
    code, counts = np.unique(kept[:, 0] * uniq.shape[0] + kept[:, 1], return_counts=True)
    once = code[counts == 1]
    boundary_unique = np.unique(np.concatenate([once // uniq.shape[0], once % uniq.shape[0]]))
    # vertices not in any kept triangle are isolated: keep them too
    in_kept = np.zeros(uniq.shape[0], dtype=bool)
    in_kept[simp[keep].ravel()] = True
    mask_u = np.zeros(uniq.shape[0], dtype=bool)
    mask_u[boundary_unique] = True
    mask_u |= ~in_kept
    return np.flatnonzero(mask_u[inverse.reshape(-1)])


# ---------------------------------------------------------------------------
# all specs
# ---------------------------------------------------------------------------

# Finer phase grids where the template is narrow (Bounds.fine): at least this many
# nodes across the template's phase extent, at most this refinement of the grid,
# and at most this many (template point × phase node) evaluations in all (a budget
# shared by the refined frequencies, the narrowest first: about 5 s on this machine).
_FINE_NODES_ACROSS = 6
_FINE_MAX_FACTOR = 128
_FINE_BUDGET = 2.0e7


def fine_factors(rel: np.ndarray, n_phase: int) -> np.ndarray:
    """Refinement r of the phase grid at each frequency (1 = none): where the
    template ``rel`` (n_plants, n_freq) spans less than two phase steps,
    r = ⌈_FINE_NODES_ACROSS · step / extent⌉ (at most _FINE_MAX_FACTOR), cut back,
    the widest templates first, to fit _FINE_BUDGET."""
    step = 360.0 / n_phase
    # (rel = P/P0 is 1 at the nominal: a narrow template's angles are all near 0)
    extent = np.degrees(np.ptp(np.angle(rel), axis=0)) if rel.size else np.zeros(rel.shape[1])
    r = np.ones(rel.shape[1], dtype=int)
    narrow = (extent < 2.0 * step) & (rel.shape[0] > 1)
    with np.errstate(divide="ignore"):
        want = np.ceil(_FINE_NODES_ACROSS * step / np.maximum(extent, 1e-12))
    r[narrow] = np.clip(want[narrow], 2, _FINE_MAX_FACTOR).astype(int)
    while np.sum(r[r > 1]) * n_phase * rel.shape[0] > _FINE_BUDGET:
        k = int(np.argmax(r))
        r[k] = r[k] // 2 if r[k] > 3 else 1
    return r


def bounds(problem: Problem, templates: Templates | None = None, *, n_phase: int = 360,
           k_max: int = 4, pairs: str = "none", n_jobs: int = 1, fine: bool = True) -> Bounds:
    """Compute the QFT bounds of every spec at the template frequencies.

    Parameters
    ----------
    problem : Problem
    templates : Templates, optional
        Default: ``qftsynth.templates(problem)`` at the design frequencies.
    n_phase : int
        Phase-grid points over 360° (default 360, i.e. 1°).
    k_max : int
        Forbidden intervals kept per (ω, phase).
    pairs : {"none", "all", "boundary"}
        "none" (default): no pairs; tracking and stability bounds are searched
        along each phase's ray over every template point, in time linear in
        the template size, when the template is large enough for that to pay
        (:func:`spec_bound`, ``method="auto"``; exact up to rounding). "all":
        the quadratic-inequality method throughout, tracking by the union over
        every ordered plant pair, O(n²): the brute-force reference. "boundary":
        the same with pairs of the template boundary points only
        (:func:`template_boundary`), O(m²), an approximation: an interior sample
        can be nearer the critical point than every boundary sample.
    n_jobs : int
        joblib workers over frequencies (1 = serial).
    fine : bool
        Where the template spans less than two phase steps, compute the bounds
        on a finer phase grid too (``Bounds.fine``, :func:`fine_factors`).

    Returns
    -------
    Bounds

    Notes
    -----
    A spec that no controller can meet at a frequency (every magnitude
    forbidden at every phase, or a tracking band with upper < lower) is listed
    in ``Bounds.infeasible``; it is never silently dropped.
    """
    if pairs not in ("none", "all", "boundary"):
        raise ValueError("pairs must be 'none', 'all' or 'boundary'")
    if n_phase < 8:
        raise ValueError("n_phase must be at least 8")
    tpl = templates if templates is not None else compute_templates(problem)
    omega = tpl.omega
    phase = -360.0 + 360.0 * np.arange(n_phase) / n_phase
    specs = problem.specs
    rel_all = tpl.relative()
    p_abs_all = np.abs(tpl.response)
    p0_all = np.abs(tpl.nominal)
    factors = fine_factors(rel_all, n_phase) if fine else np.ones(omega.size, dtype=int)
    # general and margins specs: (A, B/P0, C, D/P0) of every template plant
    general = {}
    for s in specs:
        if s.is_general:
            a_, b_, c_, d_ = s.terms.at(problem.plant, tpl.parameters, omega, tpl.response)
            with np.errstate(divide="ignore", invalid="ignore"):
                general[s.name] = (a_, b_ / tpl.nominal[None, :], c_, d_ / tpl.nominal[None, :])

    def one_frequency(j: int):
        rel = rel_all[:, j]
        rows = None
        if any(s.kind == "tracking" and s.active(omega[j]) for s in specs):
            rows = template_boundary(rel) if pairs == "boundary" else None
        r = int(factors[j])
        grid = phase if r == 1 else -360.0 + 360.0 * np.arange(n_phase * r) / (n_phase * r)
        out = []
        for s in specs:
            if not s.active(omega[j]):
                out.append(None)
                continue
            terms = tuple(t[:, j] for t in general[s.name]) if s.is_general else None
            out.append(spec_bound(s, rel, p_abs_all[:, j], float(p0_all[j]), float(omega[j]),
                                  grid, k_max=k_max, pair_rows=rows,
                                  method="auto" if pairs == "none" else "quadratic",
                                  general=terms))
        return out

    if n_jobs == 1 or omega.size == 1:
        results = [one_frequency(j) for j in range(omega.size)]
    else:
        from joblib import Parallel, delayed

        results = Parallel(n_jobs=n_jobs, prefer="threads")(
            delayed(one_frequency)(j) for j in range(omega.size))

    n_spec = len(specs)
    spec_forbidden = np.full((n_spec, omega.size, n_phase, k_max, 2), np.nan)
    active = np.zeros((n_spec, omega.size), dtype=bool)
    fine_tables: list[np.ndarray | None] = [None] * omega.size
    for j, per in enumerate(results):
        r = int(factors[j])
        for s_idx, table in enumerate(per):
            if table is not None:
                spec_forbidden[s_idx, j] = table[::r]
                active[s_idx, j] = True
        if r > 1:
            tables = [t for t in per if t is not None]
            fine_tables[j] = _union_rows(tables, k_max) if tables else \
                np.full((n_phase * r, k_max, 2), np.nan)
    combined = np.full((omega.size, n_phase, k_max, 2), np.nan)
    for j in range(omega.size):
        if fine_tables[j] is not None:
            combined[j] = fine_tables[j][::int(factors[j])]
            continue
        tables = [spec_forbidden[s, j] for s in range(n_spec) if active[s, j]]
        if tables:
            combined[j] = _union_rows(tables, k_max)
    infeasible = _infeasibility(problem, omega, spec_forbidden, active, combined)
    return Bounds(omega=omega, phase_deg=phase, forbidden=combined,
                  spec_names=tuple(s.name for s in specs), spec_forbidden=spec_forbidden,
                  spec_active=active, infeasible=tuple(infeasible),
                  nominal_response=tpl.nominal.copy(), sampling=tpl.sampling,
                  fine=tuple(fine_tables) if any(t is not None for t in fine_tables) else ())


def _covers_everything(table: np.ndarray) -> np.ndarray:
    """(n_phase, k, 2) -> bool (n_phase,): one interval spans (−inf, +inf)."""
    lo = table[..., 0]
    hi = table[..., 1]
    return np.any((lo == -np.inf) & (hi == np.inf), axis=-1)


def _infeasibility(problem: Problem, omega: np.ndarray, spec_forbidden: np.ndarray,
                   active: np.ndarray, combined: np.ndarray) -> list[Infeasibility]:
    out = []
    for s_idx, spec in enumerate(problem.specs):
        for j, w in enumerate(omega):
            if not active[s_idx, j]:
                continue
            if spec.kind == "tracking":
                up = float(spec.upper_mag(w))
                lo = float(spec.lower_mag(w))
                if up < lo:
                    out.append(Infeasibility(spec.name, float(w),
                                             f"upper bound {20 * np.log10(up):.2f} dB is below "
                                             f"lower bound {20 * np.log10(lo):.2f} dB"))
                    continue
            if np.all(_covers_everything(spec_forbidden[s_idx, j])):
                out.append(Infeasibility(spec.name, float(w),
                                         "every loop magnitude is forbidden at every phase"))
    names_blocked = {(i.spec, i.omega) for i in out}
    for j, w in enumerate(omega):
        if np.all(_covers_everything(combined[j])) and \
                not any(o == float(w) for _, o in names_blocked):
            out.append(Infeasibility("all specs", float(w),
                                     "the specs together forbid every loop magnitude at every "
                                     "phase"))
    return out
