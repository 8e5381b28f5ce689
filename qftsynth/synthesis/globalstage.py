"""Global stage of the loop shaping: screen the whole root box before any NLP.

The loop-shaping NLP (:mod:`qftsynth.synthesis.loopshape`) is local: from a random
start it finds the nearest basin, and basins of the same structure differ by
tens of dB of high-frequency gain. This stage looks at the whole box first.

For a fixed set of controller roots, the loop's phase at every design
frequency does not depend on the gain, so the QFT bounds at that phase become
forbidden intervals of the gain itself (each bound interval shifted by the
unit-gain loop's magnitude), and the nominal closed loop is stable on a union
of gain intervals that the imaginary-axis crossings of the root locus
delimit. The lowest gain that is allowed at every design frequency and
stabilizes the nominal loop is then computed exactly: no NLP, no smoothing.
This lowest gain is the cost of the root set. The stage

1. screens a scrambled Sobol sequence over the log-root box (ζ of complex
   pairs in its range), a few thousand root sets per controller sign,
2. refines the best distinct sets by a Nelder–Mead descent of that cost,
3. returns the best distinct refined sets, each with its gain, as seeds for
   the NLP.

The cost is exact on the bound tables (between phase nodes the union of both
bracketing nodes' intervals is forbidden, as :meth:`Bounds.margin_db` reads
them), so a seed meets the bounds at the design frequencies up to
``margin_db``; the NLP then moves it onto the smoothed bound field.

For a measured nominal plant (no polynomial) the stable gains come from the
Nyquist criterion on its measured frequencies instead
(:func:`qftsynth.lti.nyquist.gain_pieces`).

Takes: Bounds, ControllerStructure, the nominal plant's stability polynomial
(or its measured response, :class:`~qftsynth.lti.nyquist.NyquistPlant`).
Returns: :class:`GlobalResult` (seeds for :func:`qftsynth.synthesis.loopshape.shape_loop`).

References
----------
Sobol', I. M. (1967). On the distribution of points in a cube and the
approximate evaluation of integrals. USSR Comput. Math. Math. Phys. 7(4).
Chait, Y., Chen, Q., Hollot, C. V. (1999). Automatic loop-shaping of QFT
controllers via linear programming. J. Dyn. Sys. Meas. Control 121(3)
(the observation that with the roots fixed the bounds constrain the gain
linearly in dB).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from ..analysis.closedloop import closed_loop_magnitudes
from ..lti.nyquist import (
    NyquistPlant,
    contour_frequencies,
    gain_pieces,
    measured_loop,
    nyquist_verdict,
)
from ..lti.poly import batched_roots
from ..lti.tf import polymul_rows
from ..model.problem import ControllerStructure
from ..qft.bounds import Bounds, bracketing_nodes
from ..qft.intervals import union_nan
from .neldermead import initial_simplex, nelder_mead_batch
from .parametrization import Parametrization, unit_gain_polys

__all__ = ["GlobalOptions", "Seed", "GlobalResult", "NominalCheck", "global_stage", "refine_seeds",
           "least_relaxation", "lowest_gain",
           "stable_gain_intervals", "stable_gain_pieces"]

_LOG10_GAIN_RANGE = (-12.0, 20.0)  # the NLP's box on log10 |gain|


@dataclass(frozen=True)
class GlobalOptions:
    """Settings of the global stage.

    n_points : Sobol points per controller sign (rounded up to a power of 2).
    n_refine : best distinct screened sets refined by Nelder–Mead.
    refine_evals : cost evaluations per refinement.
    n_seeds : distinct refined sets returned (per sign, best first).
    distinct : two sets closer than this in every log-root coordinate [decades]
        (and ζ) count as one basin.
    margin_db : clearance from every bound interval [dB].
    seed : scrambling of the Sobol sequence.
    n_near : where no root set of any sign has a feasible stabilizing gain, the
        first this many screened sets of each sign are measured for how near
        they come (:meth:`_Problem.violations`) and the nearest distinct ones
        returned as NLP starts (``GlobalResult.near``, per sign at most
        ``near_starts`` and 3 per root coordinate, at least 4); 0: none.
    near_max_db : none of them when the nearest is deeper into the bounds than this
        [dB].
    batched : the refinements advance together, one cost call per step for all
        (:func:`qftsynth.synthesis.neldermead.nelder_mead_batch`); False: one start at a time
        by scipy's Nelder–Mead (the same method; the reference the batched one is
        tested and benchmarked against).
    """

    n_points: int = 4096
    n_refine: int = 8
    refine_evals: int = 200
    n_seeds: int = 6
    distinct: float = 0.15
    margin_db: float = 0.05
    seed: int = 0
    batched: bool = True
    n_near: int = 4096
    near_starts: int = 24
    near_max_db: float = 3.0


@dataclass(frozen=True)
class Seed:
    """A root set with its lowest feasible stabilizing gain.

    x : the :class:`~qftsynth.synthesis.parametrization.Parametrization` vector (x[0] = log10 gain).
    """

    sign: int
    x: np.ndarray
    log10_khf: float


@dataclass(frozen=True)
class GlobalResult:
    """What the global stage found.

    seeds : best first, every sign together.
    screened, feasible : root sets screened, and those with a feasible gain.
    evaluations : cost evaluations in all (screen and refinement).
    seconds : wall time.
    """

    seeds: tuple[Seed, ...]
    screened: int
    feasible: int
    evaluations: int
    seconds: float
    # where no sign's screen found a feasible root set: the distinct stabilizable
    # ones nearest to meeting the bounds (:meth:`_Problem.violations`), least
    # depth first, each at the gain where it is least (infeasible: NLP starts only),
    # and their depths [dB]
    near: tuple[Seed, ...] = ()
    near_depth_db: tuple[float, ...] = ()

    @property
    def best_db(self) -> float:
        return 20.0 * self.seeds[0].log10_khf if self.seeds else math.inf


# ---------------------------------------------------------------------------
# the cost of one root set: lowest allowed, stabilizing gain
# ---------------------------------------------------------------------------

def _unit_responses(param: Parametrization, roots: np.ndarray, omega: np.ndarray
                    ) -> np.ndarray:
    """G(jω) at unit gain for each root set (rows of ``roots`` = x[1:]),
    shape (n_sets, n_freq), complex."""
    s = 1j * omega[None, :]
    sl = param.slices()
    out = np.full((roots.shape[0], omega.size), float(param.sign), dtype=complex)
    out = out / s ** param.structure.integrators
    x = np.concatenate([np.zeros((roots.shape[0], 1)), roots], axis=1)
    for name, power in (("rz", 1), ("rp", -1)):
        for i in range(sl[name].start, sl[name].stop):
            out = out * (s + 10.0 ** x[:, i:i + 1]) ** power
    for name, power in (("cz", 1), ("cp", -1)):
        for i in range(sl[name].start, sl[name].stop, 2):
            wn = 10.0 ** x[:, i:i + 1]
            zeta = x[:, i + 1:i + 2]
            out = out * (s * s + 2.0 * zeta * wn * s + wn * wn) ** power
    return out


def _phase_intervals(bnd: Bounds, phase_deg: np.ndarray) -> np.ndarray:
    """Forbidden |L0| intervals [dB] at each (set, frequency) phase: both
    bracketing phase nodes' intervals (on the finer grid where the bounds have
    one), shape (n_sets, n_freq, 2k, 2)."""
    i0, i1 = bracketing_nodes(bnd.phase_deg.size, phase_deg)
    j = np.arange(bnd.omega.size)[None, :]
    out = np.concatenate([bnd.forbidden[j, i0], bnd.forbidden[j, i1]], axis=-2)
    for jf, table in enumerate(bnd.fine):
        if table is not None:
            f0, f1 = bracketing_nodes(table.shape[0], phase_deg[:, jf])
            out[:, jf] = np.concatenate([table[f0], table[f1]], axis=-2)
    return out


def _allowed_gaps(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Allowed gaps of the union of intervals, per row.

    lo, hi : (n_sets, m) interval ends in log10 gain, NaN = no interval.
    Returns (start, end), each (n_sets, m + 1): the gaps in increasing order;
    an empty gap has start >= end.
    """
    lo = np.where(np.isnan(lo), np.inf, lo)
    hi = np.where(np.isnan(hi), np.inf, hi)
    order = np.argsort(lo, axis=1)
    lo_s = np.take_along_axis(lo, order, axis=1)
    hi_s = np.take_along_axis(hi, order, axis=1)
    # intervals with lo = +inf (padding) end the sweep: their hi is +inf too
    hi_run = np.maximum.accumulate(np.where(lo_s < np.inf, hi_s, -np.inf), axis=1)
    n = lo.shape[0]
    start = np.concatenate([np.full((n, 1), -np.inf), hi_run], axis=1)
    end = np.concatenate([lo_s, np.full((n, 1), np.inf)], axis=1)
    return start, end


def _shift_poly(p: np.ndarray, sigma: float) -> np.ndarray:
    """Coefficients of p(s − σ) (descending): its roots are p's shifted by +σ."""
    if sigma == 0.0:
        return p
    out = np.zeros(1)
    for c in p:  # Horner in s − σ
        out = np.convolve(out, [1.0, -sigma])
        out[-1] += c
    return out[1:] if out.size > p.size else out


def _is_stable(char: np.ndarray) -> bool:
    nz = np.flatnonzero(char)
    char = char[nz[0]:] if nz.size else char[-1:]
    if char.size <= 1:
        return True
    if not np.all(np.isfinite(char)):
        return False
    r = np.roots(char)
    return bool(np.all(r.real < -1e-9 * np.maximum(1.0, np.abs(r))))


def stable_gain_intervals(num: np.ndarray, den: np.ndarray, shift: float = 0.0
                          ) -> list[tuple[float, float]]:
    """Gains k > 0 for which den(s) + k·num(s) has every root left of −shift.

    Stability can change only where a root crosses the line Re s = −shift,
    i.e. at the real positive k = −den(s)/num(s) with s = −shift + jω, or
    where the leading coefficient of den + k·num vanishes (a root leaves
    through infinity). Those breakpoints split (0, ∞); one test of the roots
    inside each piece decides it.

    Parameters
    ----------
    num, den : ndarray, descending coefficients (real)
    shift : float [rad/s], >= 0

    Returns
    -------
    list of (k_lo, k_hi) with 0 <= k_lo < k_hi <= inf, merged, increasing.
    """
    num = _shift_poly(_lead_trim(np.asarray(num, float)), shift)
    den = _shift_poly(_lead_trim(np.asarray(den, float)), shift)
    width = max(num.size, den.size)
    num = np.pad(num, (width - num.size, 0))
    den = np.pad(den, (width - den.size, 0))
    # N(jω), D(jω) as real polynomials in ω: s^k = (jω)^k
    unit = (1j) ** np.arange(width - 1, -1, -1)
    nr, ni = (num * unit).real, (num * unit).imag
    dr, di = (den * unit).real, (den * unit).imag
    im = _lead_trim(np.polysub(np.polymul(di, nr), np.polymul(dr, ni)))  # Im(D·conj N)
    omegas = np.zeros(1)
    if im.size > 1 and np.any(im != 0):
        r = np.roots(im)
        scale = np.max(np.maximum(1.0, np.abs(r)))
        omegas = np.concatenate([omegas, r.real[(np.abs(r.imag) <= 1e-7 * scale) & (r.real > 0)]])
    nv = np.polyval(num, 1j * omegas)
    dv = np.polyval(den, 1j * omegas)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = -dv / nv
    keep = (np.abs(nv) > 0) & (k.real > 0) & (np.abs(k.imag) <= 1e-6 * np.abs(k))
    breaks = list(k.real[keep])
    if num[0] != 0.0 and den[0] / num[0] < 0:
        breaks.append(float(-den[0] / num[0]))
    breaks = np.unique(np.array([b for b in breaks if np.isfinite(b) and b > 0]))
    edges = np.concatenate([[0.0], breaks, [np.inf]])
    a_, b_ = edges[:-1], edges[1:]
    finite = np.isfinite(b_)
    tests = np.where(a_ == 0.0, np.where(finite, b_ / 10.0, 1.0),
                     np.where(finite, np.sqrt(a_ * np.where(finite, b_, 1.0)), a_ * 10.0))
    stable = _stable_rows(den[None, :] + tests[:, None] * num[None, :])
    # a row whose leading coefficient vanishes at the test gain: decide by roots
    for i in np.flatnonzero(~stable & ((den[0] + tests * num[0]) == 0.0)):
        stable[i] = _is_stable(den + tests[i] * num)
    out: list[tuple[float, float]] = []
    for lo, hi, ok in zip(a_, b_, stable, strict=True):
        if ok:
            if out and out[-1][1] == lo:
                out[-1] = (out[-1][0], float(hi))
            else:
                out.append((float(lo), float(hi)))
    return out


def stable_gain_pieces(num: np.ndarray, den: np.ndarray, shift: float = 0.0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`stable_gain_intervals` for many loops at once (rows).

    num, den : ndarray (n, w), descending coefficients, one loop per row (the
        same width; leading zeros allowed).
    Returns (edges, stable): edges (n, q + 1) the breakpoints 0 < … < ∞ of each
    row in increasing order (padding: +inf), stable (n, q) whether den + k·num
    has every root left of −shift for k inside piece (edges[:, i], edges[:, i+1])
    (padding pieces: False). The same breakpoints and one root test per piece as
    the single-row function, batched over rows.
    """
    num = np.atleast_2d(np.asarray(num, float))
    den = np.atleast_2d(np.asarray(den, float))
    parts = []
    for rows, nb, db in _lead_groups(num, den):
        edges, ns, ds = _gain_breakpoints(nb, db, shift)
        real = np.isfinite(edges[:, :-1])
        i, j = np.nonzero(real)
        stable = np.zeros(real.shape, dtype=bool)
        stable[i, j] = _stable_at(ns[i], ds[i], _inside(edges[i, j], edges[i, j + 1]))
        parts.append((rows, edges, stable))
    q = max(p[1].shape[1] for p in parts)
    out_e = np.full((num.shape[0], q), np.inf)
    out_s = np.zeros((num.shape[0], q - 1), dtype=bool)
    for rows, e, s in parts:
        out_e[rows, :e.shape[1]] = e
        out_s[rows, :s.shape[1]] = s
    return out_e, out_s


def _lead_groups(num: np.ndarray, den: np.ndarray):
    """(rows, num, den) blocks of rows sharing their first column that is not zero in
    both (the degree of den + k·num for k in general position)."""
    nz = (num != 0.0) | (den != 0.0)
    first = np.where(nz.any(axis=1), np.argmax(nz, axis=1), num.shape[1] - 1)
    for f in np.unique(first):
        rows = np.flatnonzero(first == f)
        yield rows, num[rows, f:], den[rows, f:]


def _gain_breakpoints(num: np.ndarray, den: np.ndarray, shift: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gains where a root of den + k·num crosses Re s = −shift or leaves through
    infinity, per row, as sorted edges [0, …, ∞] (padding +inf, one column per
    possible crossing); with the shifted rows num(s − σ), den(s − σ). Rows whose
    first column is not zero in both."""
    n, w = num.shape
    if shift:
        m = _shift_matrix(w, shift)
        num, den = num @ m, den @ m
    unit = (1j) ** np.arange(w - 1, -1, -1)
    nu, du = num * unit, den * unit
    im = polymul_rows(du.imag, nu.real) - polymul_rows(du.real, nu.imag)  # Im(D·conj N)
    roots = batched_roots(im)
    omegas = np.full((n, max([r.size for r in roots] + [0]) + 1), np.nan)
    omegas[:, 0] = 0.0
    for i, r in enumerate(roots):
        if r.size:
            scale = np.max(np.maximum(1.0, np.abs(r)))
            real = r.real[(np.abs(r.imag) <= 1e-7 * scale) & (r.real > 0)]
            omegas[i, 1:1 + real.size] = real
    s = 1j * np.nan_to_num(omegas)
    nv = np.zeros(s.shape, complex)
    dv = np.zeros(s.shape, complex)
    for c in range(w):  # Horner, every row and point at once
        nv = nv * s + num[:, c:c + 1]
        dv = dv * s + den[:, c:c + 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        k = -dv / nv
        lead = np.where((num[:, 0] != 0.0) & (den[:, 0] / num[:, 0] < 0),
                        -den[:, 0] / num[:, 0], np.nan)
    keep = (~np.isnan(omegas) & (np.abs(nv) > 0) & (k.real > 0)
            & (np.abs(k.imag) <= 1e-6 * np.abs(k)))
    breaks = np.concatenate([np.where(keep, k.real, np.nan), lead[:, None]], axis=1)
    breaks = np.sort(np.where(np.isfinite(breaks) & (breaks > 0), breaks, np.inf), axis=1)
    breaks[:, 1:][breaks[:, 1:] == breaks[:, :-1]] = np.inf  # duplicates
    breaks = np.sort(breaks, axis=1)
    edges = np.concatenate([np.zeros((n, 1)), breaks, np.full((n, 1), np.inf)], axis=1)
    return edges, num, den


def _inside(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A test gain strictly inside each piece (a, b), 0 <= a < b <= inf."""
    finite = np.isfinite(b)
    bb = np.where(finite, b, 1.0)
    return np.where(a == 0.0, np.where(finite, bb / 10.0, 1.0),
                    np.where(finite, np.sqrt(a * bb), a * 10.0))


def _stable_at(num: np.ndarray, den: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """den + k·num Hurwitz, row by row at its gain k (rows already shifted)."""
    char = den + gains[:, None] * num
    stable = _stable_rows(char)
    for i in np.flatnonzero(~stable & (char[:, 0] == 0.0)):  # the degree drops here
        stable[i] = _is_stable(char[i])
    return stable


def _lead_trim(p: np.ndarray) -> np.ndarray:
    nz = np.flatnonzero(p)
    return p[nz[0]:] if nz.size else p[-1:]


@dataclass(frozen=True)
class NominalCheck:
    """The specs on the nominal plant's closed loop over a dense grid: a necessary
    condition for the family (the nominal plant is one of it) that the bounds,
    known only at the design frequencies, cannot see between them. A root set
    whose lowest gain puts a closed-loop peak of the nominal loop over a spec
    between design frequencies is not a seed (the dense check would send it
    back at once).

    omega : ndarray (m,) [rad/s]; p0 : P0(jω) there, complex (m,);
    limits : per spec, (magnitude key "T", "S", "PS" or "GS", upper |W| (m,),
    active (m,) bool).
    general : per general or margins spec, ((A, B, C, D) of the nominal plant, each
    complex (m,), upper |W| (m,), active (m,) bool): |A + B·G| <= |W|·|C + D·G|.
    """

    omega: np.ndarray
    p0: np.ndarray
    limits: tuple[tuple[str, np.ndarray, np.ndarray], ...]
    general: tuple = ()

    def relaxed(self, db: float) -> NominalCheck:
        """The same check with every limit raised by ``db``."""
        f = 10.0 ** (db / 20.0)
        return replace(self, limits=tuple((k, u * f, a) for k, u, a in self.limits),
                       general=tuple((t, u * f, a) for t, u, a in self.general))

    def holds(self, param: Parametrization, roots: np.ndarray, log10_gain: np.ndarray
              ) -> np.ndarray:
        """Per root set (rows) at its gain: every spec held (ratio <= 1 + 1e-9)."""
        g = (10.0 ** log10_gain)[:, None] * _unit_responses(param, roots, self.omega)
        mags = closed_loop_magnitudes(self.p0[None, :], 1.0, g, 1.0,
                                      tuple(dict.fromkeys(k for k, _, _ in self.limits)))
        ok = np.ones(roots.shape[0], dtype=bool)
        with np.errstate(invalid="ignore"):
            for key, upper, active in self.limits:
                if np.any(active):
                    r = mags[key][:, active] / upper[active][None, :]
                    ok &= ~np.any(~(r <= 1.0 + 1e-9), axis=1)  # NaN fails too
            for (a, b, c, d), upper, active in self.general:
                if np.any(active):
                    ga = g[:, active]
                    r = np.abs(a[active] + b[active] * ga) / (
                        np.abs(c[active] + d[active] * ga) * upper[active][None, :])
                    ok &= ~np.any(~(r <= 1.0 + 1e-9), axis=1)
        return ok


@dataclass
class _Problem:
    """What the cost needs, precomputed: the parametrization, the bound tables,
    the nominal plant response and its stability polynomial."""

    param: Parametrization
    bnd: Bounds
    p0: np.ndarray
    plant: tuple[np.ndarray, np.ndarray, int] | None
    margin_db: float
    shift: float
    evaluations: int = 0
    nominal: NominalCheck | None = None

    def lower_costs(self, roots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Allowed gain gaps (log10) for each root set, ignoring stability:
        (start, end), each (n_sets, m)."""
        lo, hi, bad = self._forbidden(roots)
        start, end = _allowed_gaps(lo, hi)
        start = np.maximum(start, _LOG10_GAIN_RANGE[0])
        end = np.minimum(end, _LOG10_GAIN_RANGE[1])
        if bad.any():
            start[bad], end[bad] = np.inf, -np.inf
        return start, end

    def _forbidden(self, roots: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The forbidden gain intervals (log10, widened by the margin) of each root
        set: (lo, hi), each (n_sets, n_freq·2k), NaN = no interval; and the rows
        whose loop has a zero or a pole on a design frequency (n_sets,) bool."""
        self.evaluations += roots.shape[0]
        l1 = self.p0[None, :] * _unit_responses(self.param, roots, self.bnd.omega)
        with np.errstate(divide="ignore"):
            mag1 = 20.0 * np.log10(np.abs(l1))
        phase = np.rad2deg(np.angle(l1))
        iv = _phase_intervals(self.bnd, phase)  # (n, f, 2k, 2) in |L0| dB
        m = self.margin_db
        if m < 0:  # a relaxation shrinks the union of the intervals, not each one
            n, f, k2, _ = iv.shape
            iv = union_nan(iv[..., 0].reshape(-1, k2).copy(),
                            iv[..., 1].reshape(-1, k2).copy(), k2).reshape(n, f, k2, 2)
            gone = iv[..., 1] - iv[..., 0] <= -2.0 * m
            iv[gone] = np.nan
        lo = (iv[..., 0] - m - mag1[:, :, None]) / 20.0
        hi = (iv[..., 1] + m - mag1[:, :, None]) / 20.0
        bad = ~np.isfinite(mag1).all(axis=1)
        return lo.reshape(roots.shape[0], -1), hi.reshape(roots.shape[0], -1), bad

    def violations(self, roots: np.ndarray, per_piece: int = 16, zooms: int = 3,
                   chunk: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """For root sets with no feasible stabilizing gain: how near they come.
        Per set, the least over stabilizing gains of its worst depth inside the
        forbidden region [dB] (the deepest over the design frequencies of the
        depth into the union of the frequency's intervals, as
        :meth:`Bounds.margin_db` reads it, widened by the margin), and the gain
        (log10) where it is least. The gains searched: ``per_piece``
        log-even points inside each stable gain piece of the nominal loop
        (:func:`stable_gain_pieces`), then ``zooms`` times as many points again
        across the best one's two neighbouring steps. inf and NaN where no gain
        stabilizes (and for a measured nominal plant, which has no polynomial)."""
        n = roots.shape[0]
        depth = np.full(n, np.inf)
        gain = np.full(n, np.nan)
        if n == 0 or self.plant is None or isinstance(self.plant, NyquistPlant):
            return depth, gain
        lo, hi, bad = self._forbidden(roots)
        n_freq = self.bnd.omega.size
        # each frequency's intervals merged: the depth is then into their union
        k2 = lo.shape[1] // n_freq
        merged = union_nan(lo.reshape(-1, k2).copy(), hi.reshape(-1, k2).copy(), k2)
        width = max(1, int((~np.isnan(merged[..., 0])).sum(axis=1).max()))
        lo = merged[:, :width, 0].reshape(n, -1)
        hi = merged[:, :width, 1].reshape(n, -1)
        nl, dl = self._loops(roots)
        edges, stable = stable_gain_pieces(nl, dl, self.shift)
        with np.errstate(divide="ignore"):
            ke = np.clip(np.log10(edges), *_LOG10_GAIN_RANGE)
        a, b = ke[:, :-1], ke[:, 1:]
        usable = stable & (b > a)
        usable[bad] = False
        t = (np.arange(per_piece) + 0.5) / per_piece
        for c in range(0, n, chunk):
            rows = np.arange(c, min(n, c + chunk))
            rows = rows[usable[rows].any(axis=1)]
            if rows.size == 0:
                continue
            r = np.arange(rows.size)
            k = a[rows, :, None] + (b - a)[rows, :, None] * t  # (r, q, per_piece)
            k = np.where(usable[rows, :, None], k, np.nan).reshape(rows.size, -1)
            worst = _worst_depth(k, lo[rows], hi[rows], n_freq)
            j = np.argmin(worst, axis=1)
            best_k, best_d = k[r, j], worst[r, j]
            piece = j // per_piece
            pa, pb = a[rows, piece], b[rows, piece]
            step = (pb - pa) / per_piece
            for _ in range(zooms):
                k = best_k[:, None] + step[:, None] * np.linspace(-1.0, 1.0, per_piece + 1)
                k = np.where((k > pa[:, None]) & (k < pb[:, None]), k, np.nan)
                worst = _worst_depth(k, lo[rows], hi[rows], n_freq)
                j = np.argmin(worst, axis=1)
                better = worst[r, j] < best_d
                best_k = np.where(better, k[r, j], best_k)
                best_d = np.where(better, worst[r, j], best_d)
                step = 2.0 * step / per_piece
            depth[rows] = 20.0 * best_d
            gain[rows] = best_k
        return depth, gain

    def _loops(self, roots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) rows of the nominal loop at unit gain, each (n_sets, w),
        common factors s cancelled."""
        pn, pd, cancel = self.plant
        gn, gd = unit_gain_polys(self.param, roots, float(self.param.sign))
        if self.param.structure.integrators:
            gd = np.pad(gd, ((0, 0), (0, self.param.structure.integrators)))
        nl = polymul_rows(pn[None, :], gn)
        dl = polymul_rows(pd[None, :], gd)
        width = max(nl.shape[1], dl.shape[1])
        nl = np.pad(nl, ((0, 0), (width - nl.shape[1], 0)))
        dl = np.pad(dl, ((0, 0), (width - dl.shape[1], 0)))
        if cancel:
            nl, dl = nl[:, :-cancel], dl[:, :-cancel]
        return nl, dl

    def costs(self, roots: np.ndarray) -> np.ndarray:
        """Lowest log10 gain in an allowed gap that stabilizes the nominal loop
        (inf if none), for each root set (row); inf also where that gain breaks
        a spec on the nominal loop between design frequencies (``nominal``)."""
        out = self._costs(roots)
        if self.nominal is not None:
            rows = np.flatnonzero(np.isfinite(out))
            if rows.size:
                ok = self.nominal.holds(self.param, roots[rows], out[rows])
                out[rows[~ok]] = np.inf
        return out

    def _costs(self, roots: np.ndarray) -> np.ndarray:
        start, end = self.lower_costs(roots)
        ok = start < end
        has = ok.any(axis=1)
        out = np.full(roots.shape[0], np.inf)
        first = np.argmax(ok, axis=1)
        r = np.arange(roots.shape[0])
        pick = start[r, first] + np.minimum(1e-4, 0.5 * (end[r, first] - start[r, first]))
        if self.plant is None:
            out[has] = pick[has]
            return out
        if isinstance(self.plant, NyquistPlant):
            rows = np.flatnonzero(has)
            if rows.size:
                out[rows] = self._costs_nyquist(roots[rows], pick[rows], start[rows],
                                                end[rows])
            return out
        rows = np.flatnonzero(has)
        if rows.size == 0:
            return out
        nl, dl = self._loops(roots[rows])
        shift = _shift_matrix(nl.shape[1], self.shift)
        char = (dl + (10.0 ** pick[rows])[:, None] * nl) @ shift
        # most often the lowest allowed gain stabilizes: one batched root test
        stable = _stable_rows(char)
        out[rows[stable]] = pick[rows[stable]]
        slow = np.flatnonzero(~stable)
        if slow.size:
            out[rows[slow]] = self._costs_unstable_pick(nl[slow], dl[slow], start[rows[slow]],
                                                        end[rows[slow]])
        return out

    def _costs_unstable_pick(self, nl: np.ndarray, dl: np.ndarray, start: np.ndarray,
                             end: np.ndarray) -> np.ndarray:
        """For loops whose lowest allowed gain does not stabilize: the lowest point
        of an allowed gap inside a stable gain piece, strictly inside both (a
        breakpoint itself is marginal); inf where there is none. Rows of (nl, dl)
        with their gaps (start, end), log10 gain (empty gaps: start >= end).

        The same answer as :meth:`_cost_slow` row by row: per row the pieces
        (:func:`stable_gain_pieces`' breakpoints) that meet a gap, lowest first,
        are tested for stability until one holds, every row at once."""
        out = np.full(nl.shape[0], np.inf)
        for rows, nb, db in _lead_groups(nl, dl):
            edges, ns, ds = _gain_breakpoints(nb, db, self.shift)
            with np.errstate(divide="ignore"):
                k = np.log10(edges)  # 0 -> -inf
            st, en = start[rows], end[rows]
            n, q = k.shape[0], k.shape[1] - 1
            low = np.full((n, q), np.inf)  # per piece: lowest gap point in it
            width = np.zeros((n, q))
            r = np.arange(n)
            for j in range(q):
                lo = np.maximum(st, k[:, j:j + 1])
                hi = np.minimum(en, k[:, j + 1:j + 2])
                lo = np.where(lo < hi, lo, np.inf)
                g = np.argmin(lo, axis=1)
                low[:, j], width[:, j] = lo[r, g], hi[r, g] - lo[r, g]
            order = np.argsort(low, axis=1)
            todo = np.ones(n, dtype=bool)
            for rank in range(q):
                j = order[:, rank]
                cand = todo & np.isfinite(low[r, j])
                if not cand.any():
                    break
                i = np.flatnonzero(cand)
                e = edges[i, j[i]], edges[i, j[i] + 1]
                ok = _stable_at(ns[i], ds[i], _inside(*e))
                hit = i[ok]
                out[rows[hit]] = low[hit, j[hit]] + np.minimum(1e-4, 0.5 * width[hit, j[hit]])
                todo[i] = False
                todo[i[~ok]] = True
        return out

    def _costs_nyquist(self, roots: np.ndarray, pick: np.ndarray, start: np.ndarray,
                       end: np.ndarray) -> np.ndarray:
        """:meth:`_costs` for a measured nominal plant: the closed loop is judged by the
        Nyquist criterion on the measured frequencies (no polynomials, no shift); the
        lowest allowed gap point is kept where its gain is stable, else the lowest
        gap point inside a stable gain piece (:func:`qftsynth.lti.nyquist.gain_pieces`)."""
        plant = self.plant
        sl = self.param.slices()
        cols = [i for name in ("rz", "rp") for i in range(sl[name].start, sl[name].stop)]
        cols += [i for name in ("cz", "cp") for i in range(sl[name].start, sl[name].stop, 2)]
        x = np.concatenate([np.zeros((roots.shape[0], 1)), roots], axis=1)
        w_lo, w_hi = contour_frequencies(plant.omega, 10.0 ** x[:, cols] if cols else [])
        l1, w, top = measured_loop(
            plant.response[None, :], plant.omega, _unit_responses(self.param, roots, w_lo),
            _unit_responses(self.param, roots, plant.omega),
            _unit_responses(self.param, roots, w_hi), w_lo, plant.integrators)
        p_ol = plant.unstable_poles  # (the screened roots all lie in the left half plane)
        m = plant.integrators + self.param.structure.integrators
        out = np.full(roots.shape[0], np.inf)
        ok = nyquist_verdict((10.0 ** pick)[:, None] * l1, w, open_loop_rhp=p_ol,
                             integrators=m, high_magnitude=(10.0 ** pick) * top).stable
        out[ok] = pick[ok]
        slow = np.flatnonzero(~ok)
        if slow.size == 0:
            return out
        edges, stable = gain_pieces(l1[slow], w, open_loop_rhp=p_ol, integrators=m,
                                    high_magnitude=top[slow])
        with np.errstate(divide="ignore"):
            k = np.log10(edges)
        for r, i in enumerate(slow):
            pieces = np.flatnonzero(stable[r])
            if pieces.size == 0:
                continue
            lo = np.maximum(start[i][:, None], k[r, pieces][None, :])
            hi = np.minimum(end[i][:, None], k[r, pieces + 1][None, :])
            good = lo < hi
            if good.any():
                a, b = np.unravel_index(np.argmin(np.where(good, lo, np.inf)), lo.shape)
                out[i] = lo[a, b] + min(1e-4, 0.5 * (hi[a, b] - lo[a, b]))
        return out

    def _cost_slow(self, nl: np.ndarray, dl: np.ndarray, starts: np.ndarray,
                   ends: np.ndarray) -> float:
        """The lowest allowed gap point inside a stable gain interval."""
        stab = stable_gain_intervals(nl, dl, self.shift)
        if not stab:
            return math.inf
        with np.errstate(divide="ignore"):
            k = np.log10(np.array(stab, float))  # (m, 2), −inf / inf at the ends
        lo = np.maximum(starts[:, None], k[None, :, 0])
        hi = np.minimum(ends[:, None], k[None, :, 1])
        ok = lo < hi
        if not ok.any():
            return math.inf
        # the first gap (increasing) with a stable piece, and its lowest such piece;
        # strictly inside (a breakpoint itself is marginal)
        i = int(np.argmax(ok.any(axis=1)))
        j = int(np.argmin(np.where(ok[i], lo[i], np.inf)))
        return float(lo[i, j] + min(1e-4, 0.5 * (hi[i, j] - lo[i, j])))

    def screen(self, roots: np.ndarray, keep: int) -> np.ndarray:
        """Exact costs of the sets that can be among the ``keep`` best (the
        others: inf). The lowest allowed gain ignoring stability bounds each
        set's cost from below, so sets are taken in that order, a batch at a
        time, until the bound passes the keep-th best exact cost."""
        start, end = self.lower_costs(roots)
        has = start < end
        bound = np.where(has.any(axis=1), np.where(has, start, np.inf).min(axis=1), np.inf)
        out = np.full(roots.shape[0], np.inf)
        order = np.argsort(bound, kind="stable")
        order = order[np.isfinite(bound[order])]
        batch = max(64, 4 * keep)
        for k in range(0, order.size, batch):
            idx = order[k:k + batch]
            found = np.sort(out[np.isfinite(out)])
            if found.size >= keep and bound[idx[0]] > found[keep - 1]:
                break
            out[idx] = self.costs(roots[idx])
        return out


def _worst_depth(k: np.ndarray, lo: np.ndarray, hi: np.ndarray, n_freq: int) -> np.ndarray:
    """Per row and candidate gain k (log10, NaN: none), the deepest over the design
    frequencies of the depth inside one of the frequency's disjoint forbidden
    intervals (lo, hi), each (rows, n_freq·w), NaN = no interval; 0 where k is
    allowed everywhere, inf for a NaN candidate. In log10 gain."""
    with np.errstate(invalid="ignore"):
        d = np.minimum(k[:, :, None] - lo[:, None, :], hi[:, None, :] - k[:, :, None])
        d = np.where(np.isnan(d), -np.inf, d).reshape(k.shape[0], k.shape[1], n_freq, -1)
        worst = np.maximum(d.max(axis=3), 0.0).max(axis=2)
    return np.where(np.isnan(k), np.inf, worst)


def _shift_matrix(width: int, sigma: float) -> np.ndarray:
    """M with (p @ M) = coefficients of p(s − σ), for descending rows of ``width``."""
    n = width - 1
    m = np.zeros((width, width))
    for i in range(width):
        deg = n - i  # c·(s − σ)^deg
        for k in range(deg + 1):
            m[i, n - k] = math.comb(deg, k) * (-sigma) ** (deg - k)
    return m


def _stable_rows(char: np.ndarray) -> np.ndarray:
    """Every root of each row strictly in the left half plane (rows descending;
    a row whose leading coefficient vanishes is reported unstable, for the slow
    path to decide)."""
    lead = char[:, 0]
    good = np.isfinite(char).all(axis=1) & (lead != 0.0)
    out = np.zeros(char.shape[0], dtype=bool)
    if char.shape[1] <= 1:
        out[good] = True
        return out
    rows = np.flatnonzero(good)
    if rows.size:
        from ..lti.poly import companion

        vals = np.linalg.eigvals(companion(char[rows]))
        out[rows] = np.all(vals.real < -1e-9 * np.maximum(1.0, np.abs(vals)), axis=1)
    return out


def lowest_gain(structure: ControllerStructure, sign: int, roots: np.ndarray, bnd: Bounds,
                plant: tuple[np.ndarray, np.ndarray, int] | None, *, margin_db: float = 0.0,
                shift: float = 0.0, nominal: NominalCheck | None = None) -> np.ndarray:
    """The lowest log10 |gain| of each root set that meets every bound (by
    ``margin_db``) at every bound frequency and keeps the nominal closed loop's
    poles left of −shift; inf where no gain does.

    Parameters
    ----------
    structure : ControllerStructure
    sign : ±1, the controller's sign.
    roots : ndarray, shape (n_sets, n − 1)
        Parametrization vectors without the gain (log10 root magnitudes, ζ).
    bnd : Bounds, with ``nominal_response``.
    plant : (num, den, cancel) of the nominal plant (see
        :func:`qftsynth.synthesis.structure.stability_poly`), or None to ignore stability.
    """
    prob = _Problem(Parametrization(structure, sign), bnd, bnd.nominal_response, plant,
                    margin_db, shift, nominal=nominal)
    return prob.costs(np.atleast_2d(np.asarray(roots, float)))


# ---------------------------------------------------------------------------
# the stage
# ---------------------------------------------------------------------------

def _distinct(xs: np.ndarray, costs: np.ndarray, limit: int, tol: float) -> list[int]:
    """Indices of the best rows, skipping any within ``tol`` (every coordinate)
    of one already taken."""
    order = np.argsort(costs, kind="stable")
    taken: list[int] = []
    for i in order:
        if not np.isfinite(costs[i]):
            break
        if all(np.max(np.abs(xs[i] - xs[j])) > tol for j in taken):
            taken.append(int(i))
        if len(taken) >= limit:
            break
    return taken


def _refine(prob: _Problem, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, evals: int
            ) -> tuple[np.ndarray, float]:
    """Nelder–Mead descent of the (piecewise smooth) cost inside the box, one start,
    by scipy (the reference for :func:`_refine_all`)."""
    from scipy.optimize import minimize

    def f(r: np.ndarray) -> float:
        c = prob.costs(np.clip(r, lo, hi)[None, :])[0]
        return c if np.isfinite(c) else _INFEASIBLE

    c0 = f(x0)
    if x0.size == 0 or evals <= 0:
        return x0, c0
    res = minimize(f, x0, method="Nelder-Mead", bounds=list(zip(lo, hi, strict=True)),
                   options={"maxfev": evals, "xatol": 1e-3, "fatol": 1e-5,
                            "initial_simplex": initial_simplex(x0, lo, hi, _STEP)[0]})
    x = np.clip(res.x, lo, hi)
    c = f(x)
    return (x, c) if c <= c0 else (x0, c0)


_INFEASIBLE = 1e6  # the descents' cost of a set with no feasible stabilizing gain
_STEP = 0.2  # the initial simplex's edge [decades, or ζ]


def _refine_all(prob: _Problem, starts: list[np.ndarray], lo: np.ndarray, hi: np.ndarray,
                evals: int, batched: bool = True) -> list[tuple[np.ndarray, float]]:
    """:func:`_refine` from each start, every descent advancing together (one
    batched cost call per step for all of them: a row alone costs some 30 times
    its share of a batch). Each start keeps its own point where the descent ends
    no lower."""
    if not batched or not starts:
        return [_refine(prob, x, lo, hi, evals) for x in starts]
    x0 = np.clip(np.array(starts, float), lo, hi)

    def f(rows: np.ndarray) -> np.ndarray:
        c = prob.costs(np.clip(rows, lo, hi))
        return np.where(np.isfinite(c), c, _INFEASIBLE)

    c0 = f(x0)
    if x0.shape[1] == 0 or evals <= 0:
        return list(zip(x0, c0, strict=True))
    x, c, _ = nelder_mead_batch(f, x0, lo, hi, maxfev=evals, step=_STEP)
    return [(x[i], float(c[i])) if c[i] <= c0[i] else (x0[i], float(c0[i]))
            for i in range(x0.shape[0])]


def refine_seeds(structure: ControllerStructure, starts: list[tuple[int, np.ndarray]],
                 bnd: Bounds, plant: tuple[np.ndarray, np.ndarray, int] | None,
                 root_range: tuple[float, float], options: GlobalOptions | None = None, *,
                 zeta: tuple[float, float] = (0.1, 1.5), shift: float = 0.0,
                 nominal: NominalCheck | None = None) -> list[Seed]:
    """The stage's refinement alone from given root sets (``(sign, x)``, x as the
    :class:`~qftsynth.synthesis.parametrization.Parametrization` vector; its gain is ignored) on
    new bounds: each set's lowest feasible stabilizing gain, descended by
    Nelder–Mead. Sets with no feasible gain nearby are dropped; best first."""
    opts = options or GlobalOptions()
    base = Parametrization(structure, 1)
    lbx, ubx = base.bounds(root_range[0], root_range[1], zeta)
    lo, hi = lbx[1:], ubx[1:]
    out = []
    for sign in dict.fromkeys(s for s, _ in starts):
        prob = _Problem(Parametrization(structure, sign), bnd, bnd.nominal_response, plant,
                        opts.margin_db, shift, nominal=nominal)
        xs = [np.clip(np.asarray(x, float)[1:], lo, hi) for s, x in starts if s == sign]
        for r, c in _refine_all(prob, xs, lo, hi, opts.refine_evals, opts.batched):
            if np.isfinite(c) and c < _INFEASIBLE:
                out.append(Seed(sign, np.concatenate([[c], r]), float(c)))
    out.sort(key=lambda s: s.log10_khf)
    return out


def global_stage(structure: ControllerStructure, signs: list[int], bnd: Bounds,
                 plant: tuple[np.ndarray, np.ndarray, int] | None,
                 root_range: tuple[float, float], options: GlobalOptions | None = None, *,
                 zeta: tuple[float, float] = (0.1, 1.5), shift: float = 0.0,
                 progress=None, nominal: NominalCheck | None = None) -> GlobalResult:
    """Screen the log-root box and return the best distinct seeds.

    Parameters
    ----------
    structure : ControllerStructure
    signs : controller signs to screen (±1).
    bnd : Bounds at the design frequencies (with ``nominal_response``).
    plant : (num, den, cancel) of the nominal plant for the stability test.
    root_range : (ω_lo, ω_hi) [rad/s], the box of every root magnitude.
    options : GlobalOptions
    zeta : range of ζ of complex pairs.
    shift : nominal closed-loop poles must lie left of −shift [rad/s].
    progress : callable(str), optional
    nominal : NominalCheck, optional
        The specs on the nominal closed loop over a dense grid, required of every
        seed.

    Returns
    -------
    GlobalResult
    """
    from scipy.stats import qmc

    opts = options or GlobalOptions()
    t0 = time.perf_counter()
    base = Parametrization(structure, 1)
    lbx, ubx = base.bounds(root_range[0], root_range[1], zeta)
    lo, hi = lbx[1:], ubx[1:]
    seeds: list[Seed] = []
    near: list[tuple[float, Seed]] = []
    empty = []  # (sign, its problem, its screened sets) of the signs without a seed
    screened = feasible = evaluations = 0
    for sign in signs:
        prob = _Problem(Parametrization(structure, sign), bnd, bnd.nominal_response, plant,
                        opts.margin_db, shift, nominal=nominal)
        if lo.size == 0:  # a pure gain (with integrators): nothing to screen
            c = prob.costs(np.zeros((1, 0)))
            screened += 1
            evaluations += prob.evaluations
            if np.isfinite(c[0]):
                feasible += 1
                seeds.append(Seed(sign, np.array([c[0]]), float(c[0])))
            continue
        m = max(1, int(math.ceil(math.log2(max(2, opts.n_points)))))
        sob = qmc.Sobol(d=lo.size, scramble=True, seed=opts.seed + 101 * (sign < 0))
        pts = qmc.scale(sob.random_base2(m), lo, hi)
        # real roots of one kind are interchangeable: sort them (fewer duplicate basins)
        sl = base.slices()
        for name in ("rz", "rp"):
            a, b = sl[name].start - 1, sl[name].stop - 1
            if b - a > 1:
                pts[:, a:b] = np.sort(pts[:, a:b], axis=1)
        costs = prob.screen(pts, 4 * opts.n_refine)
        screened += pts.shape[0]
        feasible += int(np.isfinite(costs).sum())
        picks = _distinct(pts, costs, opts.n_refine, opts.distinct)
        refined = _refine_all(prob, [pts[i] for i in picks], lo, hi, opts.refine_evals,
                              opts.batched)
        if refined:
            xs = np.array([r[0] for r in refined])
            cs = np.array([r[1] for r in refined])
            for i in _distinct(xs, cs, opts.n_seeds, opts.distinct):
                seeds.append(Seed(sign, np.concatenate([[cs[i]], xs[i]]), float(cs[i])))
        else:
            empty.append((sign, prob, pts))
        evaluations += prob.evaluations
    if not seeds and opts.n_near > 0:
        # no root set of any sign met the bounds with a stabilizing gain (an open-loop
        # unstable plant whose feasible root sets are a thin sliver of the box): the
        # stabilizable sets nearest to the bounds are the NLP's starts
        for sign, prob, pts in empty:
            before = prob.evaluations
            pts = pts[:opts.n_near]  # (a Sobol prefix of 2^k points is as even)
            depth, gain = prob.violations(pts)
            # a box of few coordinates holds few basins: 3 starts per coordinate
            for i in _distinct(pts, depth, min(opts.near_starts, max(4, 3 * lo.size)),
                               opts.distinct):
                near.append((float(depth[i]), Seed(sign, np.concatenate([[gain[i]], pts[i]]),
                                                   float(gain[i]))))
            evaluations += prob.evaluations - before
    near.sort(key=lambda t: t[0])
    if near and near[0][0] > opts.near_max_db:
        # the nearest set that deep inside the bounds at its best stabilizing gain:
        # the structure is far from feasible (purohit_fopdt_pade's 5.9 dB and the
        # unseen thirdorder_effort's 11 dB, whose bounds admit the structure only
        # relaxed by 5.5 and 10.3 dB; toolbox example 10's 1.2 dB is a start), and
        # NLP starts from there only spend the time the closest controller needs
        near = []
    seeds.sort(key=lambda s: s.log10_khf)
    result = GlobalResult(tuple(seeds), screened, feasible, evaluations,
                          time.perf_counter() - t0, tuple(s for _, s in near),
                          tuple(d for d, _ in near))
    if progress:
        progress(f"global stage: {screened} root sets screened ({feasible} with a feasible "
                 f"stabilizing gain), {len(seeds)} seeds, best {result.best_db:.2f} dB "
                 f"({result.seconds:.1f} s)")
        if near:
            progress(f"  no root set met the bounds with a stabilizing gain; the "
                     f"{len(near)} stabilizable ones nearest to them (depth into the "
                     f"bounds {near[0][0]:.2f} dB and more) are NLP starts")
    return result


def least_relaxation(structure: ControllerStructure, signs: list[int], bnd: Bounds,
                     plant: tuple[np.ndarray, np.ndarray, int] | None,
                     root_range: tuple[float, float], options: GlobalOptions | None = None, *,
                     zeta: tuple[float, float] = (0.1, 1.5), shift: float = 0.0,
                     nominal: NominalCheck | None = None, tol_db: float = 0.05,
                     max_db: float = 64.0) -> tuple[float, GlobalResult] | None:
    """The least relaxation of the bounds at which the screen finds a root set of
    ``structure`` with a feasible stabilizing gain.

    Relaxed by δ dB, every forbidden interval of |L0| shrinks by δ at both ends
    (the screen's margin is −δ) and every limit of the nominal dense check rises
    by δ. δ is found by doubling from 1 dB (up to ``max_db``), then bisection to
    ``tol_db``. The screen samples the box, so δ is an upper bound on what the
    structure needs, not a proof that less cannot do: it says how far from the
    specs the closest controller of the structure the search can find is.

    Returns (δ [dB], the global stage at δ: its seeds are that closest
    controller), or None when even ``max_db`` finds none.
    """
    opts = options or GlobalOptions()

    def screen(db: float) -> GlobalResult:
        return global_stage(structure, signs, bnd, plant, root_range,
                            replace(opts, margin_db=-db, n_near=0), zeta=zeta, shift=shift,
                            nominal=None if nominal is None else nominal.relaxed(db))

    lo, hi = 0.0, 1.0
    found = screen(hi)
    while not found.seeds:
        if hi >= max_db:
            return None
        lo, hi = hi, min(2.0 * hi, max_db)
        found = screen(hi)
    while hi - lo > tol_db:
        mid = 0.5 * (lo + hi)
        got = screen(mid)
        if got.seeds:
            hi, found = mid, got
        else:
            lo = mid
    return hi, found
