"""Forbidden-interval tables: the roots of a quadratic inequality as |L0| intervals,
and unions of intervals as NaN-padded tables.

The bound kernels (:mod:`qftsynth.qft.quadratic`, :mod:`qftsynth.qft.raysearch`)
give each (phase, plant) or (phase, plant pair) element its forbidden interval(s)
of the nominal loop magnitude l = |L0|; the bound at a phase is their union. A
union is found by four NaN-ignoring reductions when a row's intervals share a
point, by sorting otherwise, and is kept as at most ``k_max`` disjoint intervals:
when it has more pieces, the smallest allowed gaps are filled, which only
forbids more (conservative). ``BLOCK_ELEMENTS`` sizes the (phase × plant) work
arrays of the kernels, so that memory stays bounded for any template size.

Takes: quadratic coefficients (a, b, c), or interval ends (lo, hi), as arrays.
Returns: interval tables, shape (rows, k_max, 2), sorted and NaN-padded (linear
magnitude, or dB with :func:`to_db`).

References
----------
Chait, Y., Yaniv, O. (1993). Multi-input/single-output computer-aided control
design using the quantitative feedback theory. Int. J. Robust Nonlinear
Control 3(1), 47–54.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "BLOCK_ELEMENTS",
    "quadratic_forbidden",
    "forbidden_convex",
    "to_db",
    "union_intervals",
    "union_nan",
    "union_rows",
]

# (phase × plant) elements per block of the kernels' work arrays: 1 MB per buffer. The
# kernels read it as ``intervals.BLOCK_ELEMENTS`` when they run (one value for all of
# them; a test sets it small to take every blocked path)
BLOCK_ELEMENTS = 131_072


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
        lo[..., 0], hi[..., 0] = forbidden_convex(a, b, c)
    else:
        _forbidden_general(a, b, c, lo, hi)
    if db:
        lo = np.where(lo == np.inf, np.inf, _db(lo))
        hi = np.where(lo == np.inf, np.inf, _db(hi))
    return lo, hi


def forbidden_convex(a: np.ndarray, b: np.ndarray, c: np.ndarray, empty: float = np.inf
                      ) -> tuple[np.ndarray, np.ndarray]:
    """a > 0 everywhere: one forbidden interval between the real roots (linear l);
    an entry without one (or whose lower end overflows) is (``empty``, ``empty``):
    +inf, or NaN as :func:`union_nan` reads them.

    Whole-array arithmetic (no gathers: they cost more than the roots) with
    the cancellation-free root pair q/a, c/q, q = −(b + sign(b)·√(b² − ac)), in
    place where it can be, the empty entries written by a masked copy (half the
    time of fresh arrays and ``np.where``, the same values: qftex15's bounds).
    """
    a, b, c = np.broadcast_arrays(a, b, c)
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = b * b
        disc -= a * c
        ok = disc > 0
        q = np.maximum(disc, 0.0, out=disc)
        np.sqrt(q, out=q)
        np.copysign(q, b, out=q)
        np.add(b, q, out=q)
        np.negative(q, out=q)  # q = −(b + sign(b)·√disc)
        big = q / a
        small = np.divide(c, q, out=q)
        lo = np.fmin(big, small)
        hi = np.fmax(big, small, out=big)
        ok &= hi > 0
        np.maximum(lo, 0.0, out=lo)
        none = ~ok
        if empty != np.inf:
            none |= lo == np.inf  # (what union_intervals counts as empty)
        np.copyto(lo, empty, where=none)
        np.copyto(hi, empty, where=none)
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


def to_db(table: np.ndarray) -> np.ndarray:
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
    (a reduction per row costs more than the arithmetic for a few columns: on 131,072
    entries, 20 columns 0.25 ms against 1.05 ms, 100 columns about even)."""
    if a.shape[1] > 64:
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


def union_rows(parts: list[np.ndarray], k_max: int) -> np.ndarray:
    """Union of several (R, k, 2) NaN-padded interval tables."""
    stacked = np.concatenate(parts, axis=1)
    return union_nan(np.ascontiguousarray(stacked[..., 0]),
                     np.ascontiguousarray(stacked[..., 1]), k_max)

