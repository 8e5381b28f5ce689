"""Rigorous bounds over the parameter box: interval enclosures, bisection, Kharitonov.

The optional proof of the box search (:mod:`qftsynth.analysis.worstcase`,
``BoxSearchOptions(rigorous=True)``):

* :func:`excess_upper_bound`: an upper bound of a spec's excess [dB] over a
  parameter sub-box and a frequency interval, from the interval enclosures of
  :mod:`qftsynth.analysis.interval` (|L/(1+L)| ≤ max|PG| / min|D + N|, and so on);
* :func:`closed_loops_stable`: every closed loop of a parameter sub-box stable,
  by Kharitonov's theorem on the interval hull of the characteristic
  polynomial's coefficients (the Padé model of a delay);
* :func:`branch_and_bound`: bisection of [0, 1]^n until every bound is below a
  threshold (proven), a box centre is above it (a counterexample), or the budget
  is spent (undecided).

Takes: Problem, ZPK controller, arrays of parameter and frequency ranges.
Returns: arrays of bounds, :class:`Proof`.

References
----------
Kharitonov, V. L., "Asymptotic stability of an equilibrium position of a family
of systems of linear differential equations", Differential Equations 14, 1979.
Moore, R. E., Kearfott, R. B. and Cloud, M. J., *Introduction to Interval
Analysis*, SIAM, 2009 (branch and bound with interval extensions).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..lti.poly import batched_roots
from ..lti.tf import ZPK
from ..model.problem import Problem, Spec
from .closedloop import PADE_ORDER
from .interval import (
    ComplexBox,
    Interval,
    pade_intervals,
    plant_coefficient_intervals,
    polyval_box,
    zpk_box,
    zpk_magnitude_range,
)

__all__ = ["Proof", "branch_and_bound", "excess_upper_bound", "closed_loops_stable",
           "kharitonov_stable"]


@dataclass(frozen=True)
class Proof:
    """Outcome of :func:`branch_and_bound`.

    Attributes
    ----------
    status : {"proven", "counterexample", "undecided"}
    upper_bound : float
        The largest bound over the boxes that cover the domain when it stopped
        (NaN where the bounds are only a yes/no, as for stability).
    boxes : int
        Bounds computed.
    counterexample : (value, point) or None
        A box centre (n,) above the threshold, and its value.
    """

    status: str
    upper_bound: float
    boxes: int
    counterexample: tuple[float, np.ndarray] | None = None


def branch_and_bound(upper: Callable[[np.ndarray, np.ndarray], np.ndarray],
                      point: Callable[[np.ndarray], np.ndarray], n: int, threshold: float,
                      max_boxes: int, first_splits: int = 1, batch: int = 256,
                      inclusive: bool = False) -> Proof:
    """Prove ``upper`` ≤ threshold over [0, 1]^n by bisection, or find a point above it.

    ``upper(lo, hi)`` bounds the function from above over each box (m, n) → (m,);
    ``point(x)`` evaluates it at points. A box whose bound exceeds the threshold is
    cut in two along the dimension whose halves have the lower bound (each
    dimension is tried), until every box is below the threshold (proven), a box
    centre lies above it (or on it, ``inclusive``: a counterexample) or
    ``max_boxes`` bounds were computed. The boxes with the highest bounds are cut
    first, of equal bounds those whose centres come closest to a counterexample.
    The last dimension is first cut into ``first_splits`` equal pieces.
    """
    cuts = np.linspace(0.0, 1.0, first_splits + 1)
    lo = np.zeros((first_splits, n))
    hi = np.ones((first_splits, n))
    if n:
        lo[:, -1], hi[:, -1] = cuts[:-1], cuts[1:]
    ub = upper(lo, hi)
    boxes = lo.shape[0]
    settled = -math.inf
    while True:
        open_ = ~(ub <= threshold)              # nan counts as open
        if np.any(~open_):
            settled = max(settled, float(np.max(ub[~open_])))
        lo, hi, ub = lo[open_], hi[open_], ub[open_]
        if lo.shape[0] == 0:
            return Proof("proven", settled, boxes)
        centre = 0.5 * (lo + hi)
        v = np.nan_to_num(point(centre), nan=np.inf)
        j = int(np.argmax(v))
        if v[j] > threshold or (inclusive and v[j] >= threshold):
            return Proof("counterexample", max(settled, float(np.max(ub))), boxes,
                          (float(v[j]), centre[j]))
        if boxes >= max_boxes or n == 0:
            return Proof("undecided", max(settled, float(np.max(ub))), boxes)
        order = np.lexsort((-v, -np.nan_to_num(ub, nan=np.inf)))
        take, keep = order[:batch], order[batch:]
        lo_t, hi_t = lo[take], hi[take]
        m = take.size
        mid = 0.5 * (lo_t + hi_t)
        # children of every box along every dimension: (2, n, m, n) ends
        c_lo = np.repeat(lo_t[None, None], 2, 0).repeat(n, 1)
        c_hi = np.repeat(hi_t[None, None], 2, 0).repeat(n, 1)
        dims = np.arange(n)
        c_hi[0, dims, :, dims] = mid.T
        c_lo[1, dims, :, dims] = mid.T
        c_ub = upper(c_lo.reshape(-1, n), c_hi.reshape(-1, n)).reshape(2, n, m)
        boxes += 2 * n * m
        worse = np.fmax(c_ub[0], c_ub[1])
        worse = np.where(np.isnan(worse), np.inf, worse)
        # the cut whose worse half has the lower bound; among equal ones (all infinite,
        # typically, while a box still holds a closed-loop pole's neighbourhood) the
        # widest dimension, so that every dimension keeps being cut
        tied = worse == worse.min(axis=0, keepdims=True)
        best_dim = np.argmax(np.where(tied, (hi_t - lo_t).T, -1.0), axis=0)
        cols = np.arange(m)
        new_lo = np.concatenate([c_lo[0, best_dim, cols], c_lo[1, best_dim, cols]])
        new_hi = np.concatenate([c_hi[0, best_dim, cols], c_hi[1, best_dim, cols]])
        new_ub = np.concatenate([c_ub[0, best_dim, cols], c_ub[1, best_dim, cols]])
        lo = np.concatenate([lo[keep], new_lo])
        hi = np.concatenate([hi[keep], new_hi])
        ub = np.concatenate([ub[keep], new_ub])


def excess_upper_bound(problem: Problem, spec: Spec, g: ZPK, f: ZPK | None,
                       p_lo: np.ndarray, p_hi: np.ndarray, w_lo: np.ndarray,
                       w_hi: np.ndarray) -> np.ndarray:
    """Upper bounds [dB] of a spec's excess over parameter boxes × frequency intervals.

    Parameters
    ----------
    problem : Problem
        Its plant must be an :class:`~qftsynth.ExpressionPlant`.
    spec : Spec
    g, f : ZPK
        Controller and prefilter (tracking: F = 1 when there is none).
    p_lo, p_hi : ndarray, shape (m, n_parameters)
    w_lo, w_hi : ndarray, shape (m,) [rad/s]

    Returns
    -------
    ndarray, shape (m,)
        +inf where no finite bound follows (a closed-loop denominator whose
        enclosure contains 0).
    """
    num, den, delay = plant_coefficient_intervals(problem.plant, p_lo, p_hi)
    pn, pd = polyval_box(num, w_lo, w_hi), polyval_box(den, w_lo, w_hi)
    if np.any(delay.hi > 0):
        theta = Interval(w_lo, w_hi) * delay
        pn = pn * ComplexBox(theta.cos(), -theta.sin())
    gn, gd = zpk_box(g, w_lo, w_hi)
    loop = pn * gn
    den_cl = pd * gd + loop
    with np.errstate(divide="ignore", invalid="ignore"):
        if spec.kind == "tracking":
            f_min, f_max = zpk_magnitude_range(f, w_lo, w_hi)
            up_min = zpk_magnitude_range(spec.bound, w_lo, w_hi)[0]
            low_max = zpk_magnitude_range(spec.lower, w_lo, w_hi)[1]
            t_max = loop.abs_max / den_cl.abs_min
            t_min = loop.abs_min / den_cl.abs_max
            out = np.fmax(20 * np.log10(f_max * t_max / up_min),
                          20 * np.log10(low_max / (f_min * t_min)))
        else:
            top = {"stability": loop, "output_disturbance": pd * gd,
                   "input_disturbance": pn * gd, "control_effort": pd * gn}[spec.kind]
            up_min = zpk_magnitude_range(spec.bound, w_lo, w_hi)[0]
            out = 20 * np.log10(top.abs_max / den_cl.abs_min / up_min)
    return np.where(np.isnan(out), np.inf, out)


def closed_loops_stable(problem: Problem, g: ZPK, p_lo: np.ndarray, p_hi: np.ndarray
                        ) -> np.ndarray:
    """Is every closed loop of each parameter box stable (Kharitonov)? Shape (m,) bool;
    False means "not proven", not "unstable"."""
    return kharitonov_stable(_characteristic_intervals(problem, g, p_lo, p_hi))


def _characteristic_intervals(problem: Problem, g: ZPK, p_lo: np.ndarray, p_hi: np.ndarray
                              ) -> list[Interval]:
    """Coefficient intervals (descending) of the characteristic polynomial of L = PG
    over parameter boxes, with the factors of s that P's structurally zero trailing
    coefficients share with G cancelled, as :func:`~qftsynth.analysis.closedloop.loop_polynomials`
    does; a delay enters as its Padé approximant."""
    num, den, delay = plant_coefficient_intervals(problem.plant, p_lo, p_hi)
    if np.any(delay.hi > 0):
        dn, dd = pade_intervals(delay, PADE_ORDER)
        num, den = _interval_polymul(num, dn), _interval_polymul(den, dd)

    def trailing(coeffs: list[Interval]) -> int:
        k = 0
        for c in reversed(coeffs):
            if np.all(c.lo == 0) and np.all(c.hi == 0):
                k += 1
            else:
                break
        return k

    gz0, gp0 = int(np.sum(g.zeros == 0)), int(np.sum(g.poles == 0))
    gnum, gden = ZPK(g.gain, g.zeros[g.zeros != 0], g.poles[g.poles != 0]).num_den()
    kn, kd = trailing(num), trailing(den)
    common = min(kn + gz0, kd + gp0)
    zero = Interval.point(np.zeros(p_lo.shape[0]))
    num_l = _interval_polymul(num[:len(num) - kn] or [zero],
                              [Interval.point(np.full(p_lo.shape[0], c)) for c in gnum])
    den_l = _interval_polymul(den[:len(den) - kd] or [zero],
                              [Interval.point(np.full(p_lo.shape[0], c)) for c in gden])
    num_l += [zero] * (kn + gz0 - common)
    den_l += [zero] * (kd + gp0 - common)
    length = max(len(num_l), len(den_l))
    num_l = [zero] * (length - len(num_l)) + num_l
    den_l = [zero] * (length - len(den_l)) + den_l
    return [a + b for a, b in zip(num_l, den_l, strict=True)]


def _interval_polymul(a: list[Interval], b: list[Interval]) -> list[Interval]:
    out = [Interval.point(np.zeros_like(a[0].lo)) for _ in range(len(a) + len(b) - 1)]
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] = out[i + j] + x * y
    return out


def kharitonov_stable(coeffs: list[Interval]) -> np.ndarray:
    """Every polynomial with coefficients in the intervals (descending, shape (m,)
    each) Hurwitz? True where the four Kharitonov polynomials are (Kharitonov 1978);
    False where the leading coefficient may vanish (the degree is not fixed)."""
    lead = next((i for i, c in enumerate(coeffs)
                 if not (np.all(c.lo == 0) and np.all(c.hi == 0))), None)
    if lead is None:
        return np.zeros(coeffs[0].lo.shape, dtype=bool)
    coeffs = coeffs[lead:]
    sign = np.where(coeffs[0].lo > 0, 1.0, np.where(coeffs[0].hi < 0, -1.0, 0.0))
    ok = sign != 0
    lo = np.stack([np.where(sign > 0, c.lo, -c.hi) for c in coeffs], axis=1)
    hi = np.stack([np.where(sign > 0, c.hi, -c.lo) for c in coeffs], axis=1)
    deg = lo.shape[1] - 1
    if deg == 0:
        return ok
    power = deg - np.arange(deg + 1)          # the power of s of each column
    for pattern in ("llhh", "hhll", "lhhl", "hllh"):
        use_hi = np.array([pattern[p % 4] == "h" for p in power])
        poly = np.where(use_hi[None, :], hi, lo)
        roots = batched_roots(poly)
        ok &= np.array([r.size == deg and bool(np.all(r.real < 0)) for r in roots])
    return ok
