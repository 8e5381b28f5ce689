"""A prefilter shaped against the step targets themselves (CONTRACT §6).

Takes: the family's closed-loop step responses with F = 1 (s_i(t) of
T_i = L_i/(1 + L_i), G fixed: :func:`qftsynth.analysis.check.family_step_curves`), the
step targets, a prefilter structure and a start F.  Returns:
:class:`StepPrefilter`, the F whose family of responses F·T_i meets the
targets with the most room, and the worst excess of each target on the plants
it was shaped on.

Method. With G fixed every closed loop is linear and time invariant, so the
step response of F·T_i is F's response to T_i's own step response s_i(t): the
s_i are simulated once, and a trial F costs one IIR filter over all of them (F
discretized by the first-order hold, exact for an input linear between the
samples, applied along time by ``scipy.signal.lfilter`` to every plant at once;
a sampled-data F(z) filters each sub-step phase of the sampled loop's output
sequence, which is exact). No figure depends on F's DC gain (each is relative
to the response's own final value), so F keeps its DC gain and is searched over
its root magnitudes (and ζ of its complex pairs), the vector of
:class:`qftsynth.synthesis.parametrization.DCParametrization`: Nelder–Mead minimizes the worst
excess of any target over the plants (:func:`qftsynth.model.steptargets.target_excess`,
continuous in F: the settling target as the largest deviation from the final
value after the settling time), from the start and from the best of a scan of
F with every root at one frequency. The targets are scaled by ``room`` (met
with that much to spare, for the plants between the samples; the box search
checks them). The plants are screened: the ones that are extreme at some
instant, then every plant where the found F fails joins and the search goes on
(constraint generation) until F holds on every plant or nothing changes.

References
----------
Horowitz, I., *Quantitative Feedback Design Theory (QFT)*, QFT Publications,
1993, ch. 3 (the prefilter shapes tracking once the loop has fixed the spread).
Franklin, G. F., Powell, J. D., Workman, M. L., *Digital Control of Dynamic
Systems*, 3rd ed., 1998, §6.3 (triangle-hold equivalent).
Nelder, J. A., Mead, R., "A simplex method for function minimization", The
Computer Journal 7(4), 1965.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.signal import cont2discrete, lfilter, ss2tf, zpk2ss

from ..lti.tf import ZPK
from ..model.problem import ControllerStructure, PrefilterStructure
from ..model.steptargets import StepTargets, target_excess
from .parametrization import DCParametrization

__all__ = ["StepCurves", "StepPrefilter", "shape_step_prefilter", "filtered_responses",
           "structure_of", "STEP_ROOM"]

#: the targets the prefilter is shaped on, as a share of the user's: room for the
#: plants between the verified samples (the box search checks those)
STEP_ROOM = 0.9
# weight [dB per decade²] of the distance from the start F once the targets are met
# with room: small against any excess, so it only chooses among the Fs that meet them
_NEAR = 0.01


@dataclass(frozen=True)
class StepCurves:
    """The family's closed-loop step responses with F = 1.

    Attributes
    ----------
    t : ndarray, shape (n_t,) [s]
        Uniform time grid from 0.
    y : ndarray, shape (n, n_t)
        s_i(t) of every stable plant.
    final : ndarray, shape (n,)
        Their final values T_i(0).
    rows : ndarray of int, shape (n,)
        The row of the verified parameter set of each curve.
    period : float or None
        Sampled-data loop: the sampling period [s]; ``t`` then has ``substeps``
        points per period and F is a z-plane filter of the reference samples.
    substeps : int
    """

    t: np.ndarray
    y: np.ndarray
    final: np.ndarray
    rows: np.ndarray
    period: float | None = None
    substeps: int = 1

    def __post_init__(self) -> None:
        if self.y.ndim != 2 or self.y.shape[1] != self.t.size or \
                self.final.shape != (self.y.shape[0],) or self.rows.shape != self.final.shape:
            raise ValueError("StepCurves: y (n, n_t), final (n,), rows (n,) on t (n_t,)")


@dataclass(frozen=True)
class StepPrefilter:
    """A prefilter shaped against the step targets.

    Attributes
    ----------
    zpk : ZPK
        F (in s; in z for a sampled loop).
    worst_db : dict of str to float
        Each target's worst excess over the shaped-on plants [dB], against the
        targets scaled by ``room`` (≤ 0: met with that room).
    room : float
    evaluations : int
        Trial prefilters evaluated.
    screened : int
        Plants in the final screen.
    start_db : float
        The start's worst excess on the same plants (for the log).
    """

    zpk: ZPK
    worst_db: dict[str, float]
    room: float
    evaluations: int
    screened: int
    start_db: float

    @property
    def worst(self) -> float:
        return max(self.worst_db.values(), default=-math.inf)


def structure_of(f: ZPK, given: bool = True) -> PrefilterStructure:
    """The prefilter structure of ``f``: its real and complex-pair zeros and poles."""
    def count(roots: np.ndarray) -> tuple[int, int]:
        roots = np.asarray(roots, complex)
        pairs = int(np.sum(roots.imag > 1e-12 * np.maximum(1.0, np.abs(roots))))
        return roots.size - 2 * pairs, pairs

    rz, cz = count(f.zeros)
    rp, cp = count(f.poles)
    return PrefilterStructure(real_zeros=rz, real_poles=rp, complex_zeros=cz,
                              complex_poles=cp, given=given)


def filtered_responses(f: ZPK, curves: StepCurves, rows: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(y, final): the step responses of F·T_i on ``curves.t`` and their final values,
    for the curves ``rows`` (positions in ``curves``; None: all)."""
    s = curves.y if rows is None else curves.y[rows]
    final = curves.final if rows is None else curves.final[rows]
    if curves.period is None:
        b, a, dc = _foh_filter(f, float(curves.t[1] - curves.t[0]))
        return lfilter(b, a, s, axis=1), final * dc
    # F(z) acts on the reference samples: every sub-step phase of the output is the
    # same F filtering the sampled loop's response one period apart
    num = np.atleast_1d(np.real(np.poly(f.zeros))) * f.gain
    den = np.atleast_1d(np.real(np.poly(f.poles)))
    num = np.concatenate([np.zeros(max(0, den.size - num.size)), num])
    dc = float(np.sum(num) / np.sum(den))
    n_sub = curves.substeps
    y = np.empty_like(s)
    for m in range(n_sub):
        y[:, m::n_sub] = lfilter(num, den, s[:, m::n_sub], axis=1)
    return y, final * dc


def _foh_filter(f: ZPK, dt: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(b, a) of F's first-order-hold equivalent at ``dt``, and F(0)."""
    dc = float(np.real(f.freqresp(np.array([0.0]))[0]))
    if f.poles.size == 0:
        return np.array([float(f.gain)]), np.array([1.0]), dc
    a, b, c, d = zpk2ss(f.zeros, f.poles, f.gain)
    ad, bd, cd, dd, _ = cont2discrete((a, b, c, d), dt, method="foh")
    num, den = ss2tf(ad, bd, cd, dd)
    return np.real(num[0]), np.real(den), dc


def _screen(curves: StepCurves, limit: int) -> np.ndarray:
    """Positions of the plants extreme at some instant (largest and smallest s_i/final
    on a coarse time grid), at most ``limit``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = curves.y / curves.final[:, None]
    rel = np.where(np.isfinite(rel), rel, 0.0)
    step = max(1, curves.t.size // 200)
    cols = rel[:, ::step]
    picks = np.unique(np.concatenate([np.argmax(cols, axis=0), np.argmin(cols, axis=0)]))
    if picks.size > limit:
        picks = picks[np.round(np.linspace(0, picks.size - 1, limit)).astype(int)]
    return picks


def shape_step_prefilter(curves: StepCurves, targets: StepTargets,
                         structure: ControllerStructure, start: ZPK,
                         root_range: tuple[float, float], *,
                         to_filter: Callable[[ZPK], ZPK] | None = None,
                         room: float = STEP_ROOM, max_evaluations: int = 3000,
                         screen: int = 300, rounds: int = 4) -> StepPrefilter:
    """F of ``structure`` meeting every step target over the family's responses
    ``curves`` with ``room`` (the least worst excess where none does), nearest
    ``start`` in its log-root coordinates.

    Parameters
    ----------
    curves : StepCurves
    targets : StepTargets
    structure : ControllerStructure
        F's counts (real and complex zeros and poles; no integrators).
    start : ZPK
        A prefilter of that structure (e.g. the one fitted to the tracking band), in s.
        F(0) is set to centre the family's final values on 1 (1/√(max·min)).
    root_range : (float, float) [rad/s]
        Every root magnitude of F (in s) within it.
    to_filter : callable, optional
        Maps the s-plane F of the search to the filter applied to ``curves`` (a sampled
        loop: its z-plane F); identity by default.
    room : float
        The targets scaled by this.
    max_evaluations : int
        Trial prefilters over all rounds (the work budget).
    screen : int
        Plants in the first screen.
    rounds : int
        Rounds of constraint generation (plants where F fails join).

    Returns
    -------
    StepPrefilter
        ``zpk`` in the form ``to_filter`` returns.
    """
    param = DCParametrization(structure)
    lbf, ubf = param.bounds(*root_range)
    x0 = np.clip(param.of(start), lbf, ubf)
    # F(0) centres the family's final values on the reference (no figure depends on
    # it: each is relative to the response's own final value)
    fin = np.abs(curves.final[np.isfinite(curves.final) & (curves.final != 0)])
    x0[0] = -0.5 * math.log10(fin.max() * fin.min()) if fin.size else param.of(start)[0]
    free = np.arange(1, param.n)
    lo, hi = lbf[free], ubf[free]
    mapping = to_filter or (lambda z: z)
    n_eval = [0]

    def worst_on(x_free: np.ndarray, rows: np.ndarray) -> tuple[float, dict[str, float]]:
        x = x0.copy()
        x[free] = np.clip(x_free, lo, hi)
        n_eval[0] += 1
        try:
            f = mapping(param.to_zpk(x))
            y, final = filtered_responses(f, curves, rows)
        except (ValueError, np.linalg.LinAlgError):
            return math.inf, {}
        ex = target_excess(curves.t, y, final, targets, room)
        per = {k: float(np.max(v)) for k, v in ex.items()}
        return max(per.values()), per

    def objective(x_free: np.ndarray, rows: np.ndarray) -> float:
        # met with room is enough: beyond it, the F nearest the start (the band's F,
        # a response no faster than the targets ask, so no more control effort)
        worst = worst_on(x_free, rows)[0]
        return max(worst, 0.0) + _NEAR * float(np.sum((np.clip(x_free, lo, hi)
                                                        - x0[free]) ** 2))

    rows = _screen(curves, screen)
    start_db, _ = worst_on(x0[free], rows)
    best_x = x0[free].copy()
    if free.size == 0:
        worst, per = worst_on(best_x, np.arange(curves.final.size))
        return StepPrefilter(mapping(param.to_zpk(x0)), per, room, n_eval[0],
                             int(curves.final.size), start_db)
    # a scan: every root at one frequency (ζ 0.8), over the range the targets ask for
    t_s = targets.settling_time
    scan = np.logspace(math.log10(0.3 / t_s), math.log10(300.0 / t_s), 25)
    sl = param.slices()
    candidates = [x0[free].copy()]
    for w in scan:
        x = x0.copy()
        for name in ("rz", "rp"):
            x[sl[name]] = math.log10(w)
        for name in ("cz", "cp"):
            x[sl[name].start:sl[name].stop:2] = math.log10(w)
            x[sl[name].start + 1:sl[name].stop:2] = 0.8
        if "rz" in sl and sl["rz"].stop > sl["rz"].start:
            x[sl["rz"]] = math.log10(10.0 * w)  # zeros above: a lead that speeds up
        candidates.append(np.clip(x[free], lo, hi))
    scored = sorted(((objective(c, rows), k) for k, c in enumerate(candidates)),
                    key=lambda p: p[0])
    starts = [candidates[0]] + [candidates[k] for _, k in scored[:2] if k != 0][:1]
    budget_per = max(50, max_evaluations // (2 * max(1, rounds)))
    for _ in range(rounds):
        results = []
        screen_rows = rows
        for xs in starts:
            res = minimize(lambda v, r=screen_rows: objective(v, r), xs, method="Nelder-Mead",
                           options={"maxfev": budget_per, "xatol": 1e-4, "fatol": 1e-4,
                                    "adaptive": True})
            results.append((float(res.fun), np.clip(res.x, lo, hi)))
        results.append((objective(best_x, rows), best_x))
        best_x = min(results, key=lambda p: p[0])[1]
        if n_eval[0] >= max_evaluations:
            break
        # every plant: where F fails (beyond the room) the plant joins the screen
        x = x0.copy()
        x[free] = best_x
        y, final = filtered_responses(mapping(param.to_zpk(x)), curves)
        ex = target_excess(curves.t, y, final, targets, room)
        over = np.max(np.vstack(list(ex.values())), axis=0)
        limit = max(worst_on(best_x, rows)[0], 0.0)
        new = np.setdiff1d(np.flatnonzero(over > limit + 1e-9), rows)
        if new.size == 0:
            break
        new = new[np.argsort(-over[new])][:screen]
        rows = np.union1d(rows, new)
        starts = [best_x]
    worst, per = worst_on(best_x, np.arange(curves.final.size))
    x = x0.copy()
    x[free] = best_x
    return StepPrefilter(mapping(param.to_zpk(x)), per, room, n_eval[0], int(rows.size),
                         start_db)
