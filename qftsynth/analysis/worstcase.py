"""Worst case over the parameter box: the certificate between the samples.

The sampled check (:func:`qftsynth.verify`) evaluates every spec for a dense
but finite plant set on a dense frequency grid. A lightly damped closed-loop
peak between the samples can still exceed a bound. This stage searches for
it, after the sampled check and from what that check found:

* every spec: maximize its excess [dB] over (uncertain parameters in their
  [min, max] box, log ω in the spec's band within the check range), by
  bounded local optimization (L-BFGS-B, batched forward-difference
  gradients) from the worst samples at the few highest distinct peaks of the
  spec's excess over frequency, keeping a few distinct local maxima;
* tracking with a prefilter: |F·T| against upper and lower; a design without
  a prefilter is checked with F = 1 as the sampled check does, and the
  F-independent spread max|T|/min|T| against upper/lower is searched as well,
  over a PAIR of plants (max and min plant) at one frequency;
* closed-loop stability: maximize the largest real part of the closed-loop
  poles (roots of the characteristic polynomial of L = PG, exact factors of
  s cancelled, a delay as its Padé approximant) from the least-stable samples.

Fixed parameters are not searched. Every value reported was evaluated at a
point inside the box, so an excess above the tolerance (or a pole in the
right half plane) is a counterexample; an excess at or below it is the
result of a local search from many starts, not a proof.

Takes: Problem, Design and the sampled Report.  Returns: :class:`BoxSearch`.

References
----------
Horowitz, I., *Quantitative Feedback Design Theory (QFT)*, QFT Publications,
1993: the templates of a parameter box are its image; sampling it
under-estimates them.
Byrd, R. H., Lu, P., Nocedal, J. and Zhu, C., "A limited memory algorithm for
bound constrained optimization", SIAM J. Sci. Comput. 16(5), 1995 (L-BFGS-B).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import minimize

from ..lti.tf import ZPK
from ..model.design import Design
from ..model.plant import ExpressionPlant
from ..model.problem import Problem, Spec
from .certificate import (
    BoxSearch,
    BoxSearchOptions,
    BoxWorstCase,
    LocalMaximum,
    PoleWorstCase,
    box_db,
    box_fmt,
    fmt_params,
)
from .closedloop import (
    closed_loop_magnitudes,
    closed_loop_poles,
    largest_real_part,
    spec_excess,
    with_general,
)
from .interval import ROUNDING
from .rigorous import Proof, branch_and_bound, closed_loops_stable, excess_upper_bound

if TYPE_CHECKING:  # the sampled Report is only read here; verify imports this module
    from .certificate import Report

__all__ = ["BoxSearchOptions", "LocalMaximum", "BoxWorstCase", "PoleWorstCase", "BoxSearch",
           "search_box", "search_step_targets", "box_notes", "local_maxima", "excess_peaks",
           "ParameterBox"]

# rows evaluated together at their distinct frequencies (see _PointLoop.magnitudes)
# Values handed to the optimizer are clipped to this many dB (or 1/s): an
# infinite excess (a closed-loop pole on the jω axis) is recorded as it is,
# but L-BFGS-B needs finite numbers.
_CLIP = 1e3

_POINT_CHUNK = 32


def search_box(problem: Problem, design: Design, report: Report, *,
               options: BoxSearchOptions | None = None) -> BoxSearch:
    """Search the parameter box for the worst case of every spec and of stability.

    Parameters
    ----------
    problem : Problem
    design : Design
        A tracking problem's design without a prefilter is searched with F = 1.
    report : Report
        The sampled check of the same design (``verify(..., box_search=False)``):
        its frequencies, plants, per-frequency worst excess and worst plant of
        each spec, and the closed-loop poles' largest real parts give the starts.
    options : BoxSearchOptions, optional

    Returns
    -------
    BoxSearch
        Empty (nothing searched, held) for a family of finitely many plants
        (``problem.plant.cases()``, e.g. measured data): it has no box.
    """
    opts = options or BoxSearchOptions()
    if problem.plant.cases() is not None:
        # a family of finitely many plants (measured cases): no box between them, so
        # nothing to search; verify and synth say so in the report
        return BoxSearch(specs=(), spread=None, poles=None, searched=(),
                         tolerance_db=problem.verification.tolerance_db, seconds=0.0,
                         method="not searched: the family has no parameter box")
    t0 = time.perf_counter()
    box = ParameterBox(problem, report)
    g = design.controller_zpk
    f = design.prefilter_zpk
    if problem.has_tracking and f is None:
        f = ZPK.constant(1.0)
    loop = _PointLoop(problem, g, f)
    tol = problem.verification.tolerance_db
    specs = tuple(replace(_search_spec(sp, check, box, loop, report, opts, tol),
                          informational=sp.derived_band)
                  for sp, check in zip(problem.specs, report.checks, strict=True))
    spread = None
    tracking = problem.tracking_spec
    if tracking is not None and design.prefilter_zpk is None and report.spread is not None:
        spread = _search_spread(tracking, box, loop, report, opts, tol)
    poles = _search_poles(problem, g, box, report, opts)
    return BoxSearch(specs=specs, spread=spread, poles=poles, searched=box.names,
                     tolerance_db=tol, seconds=time.perf_counter() - t0,
                     method=_method_text(opts))


def search_step_targets(problem: Problem, report: Report,
                        figures: Callable[[np.ndarray], dict[str, tuple[np.ndarray, np.ndarray]]],
                        *, options: BoxSearchOptions | None = None) -> tuple[BoxWorstCase, ...]:
    """Search the parameter box for the worst case of each step target (CONTRACT §6).

    Parameters
    ----------
    problem : Problem
    report : Report
        The sampled check with the family's step responses (``report.step``) and its
        step-target rows (``report.step_checks``): the worst verified plants of each
        target are the starts.
    figures : callable
        ``figures(rows)`` for parameter rows (m, n_parameters) returns, per target
        kind, (excess [dB] continuous in the parameters, as
        :func:`qftsynth.model.steptargets.target_excess`: ≤ 0 exactly when the target is
        met; the figure itself: overshoot fraction, settling or rise time [s]), each
        shape (m,); +inf for a closed loop that is not stable.
    options : BoxSearchOptions, optional

    Returns
    -------
    tuple of BoxWorstCase
        One per step-target row of ``report``: the largest figure found (its
        ``excess_db`` 20·log10(figure/target), as the rows), where, and whether it held.
    """
    # each evaluation is a simulation: fewer starts and iterations than a spec's
    opts = options or BoxSearchOptions(starts=3, max_iterations=30)
    step = report.step
    if not report.step_checks or step is None or step.plant_rows is None or \
            problem.plant.cases() is not None:
        return ()
    box = ParameterBox(problem, report)
    space = _Space(box)
    tol = problem.verification.tolerance_db
    per_kind = {"step_overshoot": step.overshoot_pct / 100.0,
                "step_settling_time": step.settling_time, "step_rise_time": step.rise_time,
                "step_final_value": np.abs(step.final - 1.0)}
    out = []
    for check in report.step_checks:
        sampled = per_kind.get(check.kind)
        sampled_value = float(check.value) if check.value is not None else math.nan
        base = dict(sampled_excess_db=float(check.worst_excess_db), sampled_omega=math.nan,
                    sampled_parameters=dict(check.at_parameters), value=sampled_value,
                    target=check.target, sampled_value=sampled_value)
        if sampled is None or box.k == 0 or not check.passed:
            # nothing to search (no uncertain parameter), or failed on the samples already
            # (the samples' worst is the counterexample)
            out.append(BoxWorstCase(check.spec, check.kind, float(check.worst_excess_db),
                                    math.nan, dict(check.at_parameters), evaluations=0,
                                    held=bool(check.passed), **base))
            continue
        order = np.argsort(-np.where(np.isnan(sampled), np.inf, sampled), kind="stable")
        starts = [box.unit(report.parameters[int(step.plant_rows[j])])
                  for j in order[:opts.starts]]
        def excess(x: np.ndarray, kind: str = check.kind) -> np.ndarray:
            return np.asarray(figures(space.rows(x))[kind][0], dtype=float)

        maxima, evaluations = _search(excess, space, starts, opts)
        # the figure of the worst point found, as the row counts it
        rows = box.rows(np.array([box.unit(box.base_row(m.parameters)) for m in maxima]))
        values = figures(rows)[check.kind][1]
        k = int(np.argmax(np.where(np.isnan(values), np.inf, values)))
        value = float(values[k]) if np.isfinite(values[k]) else math.inf
        if not value >= sampled_value:  # (the samples' worst stays the floor)
            value, at = sampled_value, dict(check.at_parameters)
        else:
            at = maxima[k].parameters
        with np.errstate(divide="ignore"):
            ex = 20.0 * math.log10(value / check.target) if value > 0 else -math.inf
        out.append(BoxWorstCase(check.spec, check.kind, ex, math.nan, at,
                                evaluations=evaluations, held=bool(ex <= tol),
                                local_maxima=tuple(maxima),
                                **{**base, "value": value}))
    return tuple(out)


def _method_text(opts: BoxSearchOptions) -> str:
    text = (f"{opts.method} from the {opts.starts} worst distinct samples per spec, at most "
            f"{opts.max_iterations} iterations each")
    if not opts.rigorous:
        return text + "; a local search, not a proof"
    return (text + f"; then interval bounds over (parameter × log ω) sub-boxes, at most "
            f"{opts.max_boxes} per spec, and Kharitonov's theorem for the closed-loop poles")


def box_notes(box: BoxSearch) -> list[str]:
    """Notes for a report: where the box search found more than the samples showed."""
    notes = []
    for c in box.specs:
        if c.excess_db > box.tolerance_db and c.sampled_excess_db <= box.tolerance_db:
            notes.append(f"spec '{c.spec}' holds on every sample but not over the parameter "
                         f"box: {box_db(c.excess_db)} dB at ω = {box_fmt(c.omega)} rad/s ("
                         f"{fmt_params(c.parameters, box.searched) or 'the fixed plant'}), "
                         f"samples {box_db(c.sampled_excess_db)} dB")
    p = box.poles
    if p is not None and not p.stable and p.sampled_max_real < 0:
        notes.append("every verified closed loop is stable but not every plant of the box: "
                     f"a pole at {p.pole.real:.4g}{p.pole.imag:+.4g}j for "
                     f"{fmt_params(p.parameters, box.searched)}")
    return notes


# -- the box and its scaled coordinates ---------------------------------------------------

class ParameterBox:
    """Uncertain parameters and log frequency mapped to [0, 1] (of a problem whose
    ``plant`` has ``parameters``, ``names`` and ``nominal_values()``, and a report
    with ``omega``: the multi-loop box search uses it too)."""

    def __init__(self, problem: Problem, report: Report) -> None:
        plant = problem.plant
        self.all_names = plant.names
        self.index = np.array([i for i, p in enumerate(plant.parameters) if p.uncertain],
                              dtype=int)
        self.names = tuple(plant.names[i] for i in self.index)
        self.lo = np.array([plant.parameters[i].min for i in self.index])
        self.hi = np.array([plant.parameters[i].max for i in self.index])
        self.base = plant.nominal_values()
        self.omega_lo = float(report.omega.min())
        self.omega_hi = float(report.omega.max())

    @property
    def k(self) -> int:
        return int(self.index.size)

    def rows(self, u: np.ndarray) -> np.ndarray:
        """Parameter rows (m, n_parameters) of scaled points u (m, k)."""
        out = np.repeat(self.base[None, :], u.shape[0], axis=0)
        out[:, self.index] = self.lo + np.clip(u, 0.0, 1.0) * (self.hi - self.lo)
        return out

    def unit(self, row: np.ndarray) -> np.ndarray:
        """Scaled coordinates (k,) of a parameter row."""
        return np.clip((row[self.index] - self.lo) / (self.hi - self.lo), 0.0, 1.0)

    def params(self, row: np.ndarray) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self.all_names, row, strict=True)}

    def base_row(self, params: dict[str, float]) -> np.ndarray:
        """The parameter row (n_parameters,) of a ``params`` dict."""
        return np.array([params[k] for k in self.all_names], dtype=float)

    def band(self, spec: Spec) -> tuple[float, float] | None:
        """log10 ω range of the spec's band within the check range, or None."""
        lo = max(spec.band[0], self.omega_lo)
        hi = min(spec.band[1], self.omega_hi)
        return None if hi < lo else (math.log10(lo), math.log10(hi))


class _Space:
    """The search variables, each scaled to [0, 1]: the uncertain parameters of
    ``n_plants`` plants, then log10 ω over ``band`` (absent for the poles, and when
    the band is a single frequency)."""

    def __init__(self, box: ParameterBox, n_plants: int = 1,
                 band: tuple[float, float] | None = None) -> None:
        self.box = box
        self.n_plants = n_plants
        self.band = band
        self.free = band is not None and band[1] - band[0] > 1e-12
        self.n = n_plants * box.k + int(self.free)

    def omega(self, x: np.ndarray) -> np.ndarray:
        """Frequencies (m,) [rad/s] of points x (m, n)."""
        t_lo, t_hi = self.band
        if not self.free:
            return np.full(x.shape[0], 10.0 ** t_lo)
        w = 10.0 ** (t_lo + np.clip(x[:, -1], 0.0, 1.0) * (t_hi - t_lo))
        # clipped after the power: 10**log10(w) can leave the band by an ulp
        return np.clip(w, 10.0 ** t_lo, 10.0 ** t_hi)

    def rows(self, x: np.ndarray, plant: int = 0) -> np.ndarray:
        """Parameter rows (m, n_parameters) of plant number ``plant`` at points x (m, n)."""
        k = self.box.k
        return self.box.rows(x[:, plant * k:(plant + 1) * k])

    def point(self, rows: list[np.ndarray], omega: float | None = None) -> np.ndarray:
        """Scaled point (n,) of parameter rows (one per plant) and a frequency [rad/s]."""
        parts = [self.box.unit(r) for r in rows]
        if self.free:
            t_lo, t_hi = self.band
            parts.append([np.clip((math.log10(omega) - t_lo) / (t_hi - t_lo), 0.0, 1.0)])
        return np.concatenate(parts) if parts else np.zeros(0)

    def parameter_ranges(self, lo: np.ndarray, hi: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Parameter ranges (m, n_parameters) of scaled boxes [lo, hi] (m, n), one plant."""
        box = self.box
        p_lo = np.repeat(box.base[None, :], lo.shape[0], axis=0)
        p_hi = p_lo.copy()
        p_lo[:, box.index] = box.lo + lo[:, :box.k] * (box.hi - box.lo)
        p_hi[:, box.index] = box.lo + hi[:, :box.k] * (box.hi - box.lo)
        return p_lo, p_hi

    def frequency_ranges(self, lo: np.ndarray, hi: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Frequency ranges (m,) [rad/s] of scaled boxes, widened by the rounding of the
        power so that every ω the point evaluation may use lies inside."""
        return self.omega(lo) * (1 - ROUNDING), self.omega(hi) * (1 + ROUNDING)

    def maximum(self, value: float, x: np.ndarray) -> LocalMaximum:
        x = x[None, :]
        omega = float(self.omega(x)[0]) if self.band is not None else math.nan
        return LocalMaximum(value, omega, self.box.params(self.rows(x)[0]),
                            self.box.params(self.rows(x, 1)[0]) if self.n_plants == 2
                            else None)


def _search(fun: Callable[[np.ndarray], np.ndarray], space: _Space, starts: list[np.ndarray],
            opts: BoxSearchOptions) -> tuple[list[LocalMaximum], int]:
    """Ascend ``fun`` from every start: the distinct local maxima, worst first, and the
    number of points evaluated."""
    counter = _Counter()
    found = [_ascend(fun, x0, opts, counter) for x0 in starts]
    return [space.maximum(v, x) for v, x in _distinct(found, opts.keep)], counter.points


def local_maxima(fun: Callable[[np.ndarray], np.ndarray], starts: list[np.ndarray],
                 options: BoxSearchOptions) -> tuple[list[tuple[float, np.ndarray]], int]:
    """The bounded local ascent of this module, for other searches over a box scaled to
    [0, 1]^n (the multi-loop check's): ``fun`` maps points (m, n) to values (m,); from
    every start, the best point evaluated. Returns the distinct maxima (value, point),
    worst first, at most ``options.keep``, and the number of points evaluated."""
    counter = _Counter()
    found = [_ascend(fun, x0, options, counter) for x0 in starts]
    return _distinct(found, options.keep), counter.points


def excess_peaks(excess: np.ndarray, omega: np.ndarray, count: int, separation: float
                 ) -> np.ndarray:
    """Indices of the ``count`` highest local maxima of ``excess`` over frequency, at
    least ``separation`` decades apart, worst first: where a search starts."""
    return _peaks(excess, omega, count, separation)


class _PointLoop:
    """Closed-loop magnitudes at points: parameter row i at its own frequency ω_i."""

    def __init__(self, problem: Problem, g: ZPK, f: ZPK | None) -> None:
        self.problem = problem
        self.g = g
        self.f = f

    def magnitudes(self, rows: np.ndarray, omega: np.ndarray) -> dict[str, np.ndarray]:
        """|T|, |S|, |PS|, |GS|, each shape (1, m), of rows (m, n_parameters) at omega (m,)."""
        # the plant on the distinct frequencies of a chunk of rows (a finite-difference
        # batch has two), then each row's own column; chunks keep the rows × distinct
        # frequencies product small when every row has its own (box centres)
        pn = np.empty(rows.shape[0], dtype=complex)
        pd = np.empty(rows.shape[0], dtype=complex)
        for start in range(0, rows.shape[0], _POINT_CHUNK):
            sl = slice(start, start + _POINT_CHUNK)
            w, inverse = np.unique(omega[sl], return_inverse=True)
            resp = self.problem.plant.response(rows[sl], w, n_jobs=1)
            i = np.arange(inverse.size)
            pn[sl], pd[sl] = resp.num[i, inverse], resp.den[i, inverse]
        gn, gd = self.g.num_den_at(1j * omega)
        mags = closed_loop_magnitudes(pn[None, :], pd[None, :], gn[None, :], gd[None, :])
        return with_general(mags, self.problem.specs, self.problem, rows, omega, pn, pd, gn,
                            gd, grid=False)

    def prefilter(self, omega: np.ndarray) -> np.ndarray | None:
        return None if self.f is None else self.f.freqresp(omega)


# -- bounded local ascent -----------------------------------------------------------------

class _Counter:
    def __init__(self) -> None:
        self.points = 0


def _ascend(fun: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, opts: BoxSearchOptions,
            counter: _Counter) -> tuple[float, np.ndarray]:
    """Local maximum of ``fun`` over [0, 1]^n from x0: (best value evaluated, its point).

    ``fun`` maps points (m, n) to values (m,). Each gradient is one batch of n + 1
    points (forward differences pointing into the box), so the plant is evaluated
    once per function call of the optimizer. The best point EVALUATED is returned, never an
    extrapolation: it lies in the box, and its value is a genuine value of ``fun``.
    """
    n = x0.size
    best = [-math.inf, x0.copy()]

    def record(x: np.ndarray, v: np.ndarray) -> None:
        counter.points += v.size
        j = int(np.argmax(np.where(np.isnan(v), -np.inf, v)))
        if v[j] > best[0]:
            best[0], best[1] = float(v[j]), x[j].copy()

    if n == 0:
        x = x0[None, :]
        record(x, fun(x))
        return best[0], best[1]
    h = opts.step

    def value_and_gradient(x: np.ndarray) -> tuple[float, np.ndarray]:
        x = np.clip(x, 0.0, 1.0)
        steps = np.where(x + h <= 1.0, h, -h)
        pts = np.repeat(x[None, :], n + 1, axis=0)
        pts[np.arange(1, n + 1), np.arange(n)] += steps
        v = fun(pts)
        record(pts, v)
        v = np.clip(np.nan_to_num(v, nan=_CLIP, posinf=_CLIP, neginf=-_CLIP), -_CLIP, _CLIP)
        grad = (v[1:] - v[0]) / steps
        return -float(v[0]), -grad

    x0 = np.clip(x0, 0.0, 1.0)
    bounds = [(0.0, 1.0)] * n
    if opts.method == "L-BFGS-B":
        minimize(value_and_gradient, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                 options={"maxiter": opts.max_iterations, "maxfun": 3 * opts.max_iterations,
                          "ftol": 1e-13, "gtol": 1e-10})
    else:
        minimize(value_and_gradient, x0, jac=True, method="SLSQP", bounds=bounds,
                 options={"maxiter": opts.max_iterations, "ftol": 1e-10})
    return best[0], best[1]


def _distinct(found: list[tuple[float, np.ndarray]], keep: int, radius: float = 1e-3
              ) -> list[tuple[float, np.ndarray]]:
    """The best ``keep`` of (value, point) pairs, points closer than ``radius`` merged."""
    out: list[tuple[float, np.ndarray]] = []
    for v, x in sorted(found, key=lambda p: -p[0] if not math.isnan(p[0]) else math.inf):
        if all(np.max(np.abs(x - y), initial=0.0) > radius for _, y in out):
            out.append((v, x))
        if len(out) == keep:
            break
    return out


def _peaks(excess: np.ndarray, omega: np.ndarray, count: int, separation: float
           ) -> np.ndarray:
    """Indices of the ``count`` highest local maxima of ``excess`` over frequency,
    at least ``separation`` decades apart, worst first (none where it is -inf)."""
    e = np.where(np.isnan(excess), np.inf, excess)
    ok = e > -np.inf
    if not np.any(ok):
        return np.zeros(0, dtype=int)
    left = np.concatenate([[-np.inf], e[:-1]])
    right = np.concatenate([e[1:], [-np.inf]])
    cand = np.flatnonzero(ok & (e >= left) & (e >= right))
    cand = cand[np.argsort(-e[cand], kind="stable")]
    t = np.log10(omega)
    chosen: list[int] = []
    for j in cand:
        if all(abs(t[j] - t[c]) >= separation for c in chosen):
            chosen.append(int(j))
        if len(chosen) == count:
            break
    return np.array(chosen, dtype=int)


# -- the searches -------------------------------------------------------------------------

def _search_spec(spec: Spec, check, box: ParameterBox, loop: _PointLoop, report: Report,
                 opts: BoxSearchOptions, tol: float) -> BoxWorstCase:
    """Maximize one spec's excess over (parameters, log ω)."""
    sampled = dict(sampled_excess_db=float(check.worst_excess_db),
                   sampled_omega=float(check.at_frequency),
                   sampled_parameters=dict(check.at_parameters))
    if spec.kind == "margins":
        return _search_margins(spec, check, box, loop, report, opts, tol, sampled)
    band = box.band(spec)
    peaks = _peaks(check.excess_by_frequency, report.omega, opts.starts,
                   opts.separation_decades)
    if band is None or peaks.size == 0 or check.worst_plant_by_frequency is None:
        return BoxWorstCase(spec.name, spec.kind, float(check.worst_excess_db),
                            float(check.at_frequency), dict(check.at_parameters), evaluations=0,
                            held=bool(check.passed), **sampled)
    space = _Space(box, 1, band)

    def excess(x: np.ndarray) -> np.ndarray:
        w = space.omega(x)
        return spec_excess(spec, loop.magnitudes(space.rows(x), w), loop.prefilter(w), w)[1][0]

    starts = [space.point([report.parameters[int(check.worst_plant_by_frequency[j])]],
                          float(report.omega[j])) for j in peaks]
    maxima, evaluations = _search(excess, space, starts, opts)
    proof = _attempt(loop.problem, opts, not maxima[0].value <= tol, lambda: _prove_spec(
        spec, loop.problem, space, loop.g, loop.f, excess, opts, tol)) \
        if not spec.is_general else (Proof("unavailable", math.nan, 0) if opts.rigorous
                                     else None)
    maxima = _with_counterexample(maxima, proof, space, opts.keep)
    worst = maxima[0]
    return BoxWorstCase(spec.name, spec.kind, worst.value, worst.omega, worst.parameters,
                        evaluations=evaluations, held=bool(worst.value <= tol),
                        local_maxima=tuple(maxima), **_proof_fields(proof), **sampled)


def _attempt(problem: Problem, opts: BoxSearchOptions, violated: bool,
             prove: Callable[[], Proof]) -> Proof | None:
    """The rigorous proof when asked for and possible (expression plants); a violation
    the local search found already is the counterexample."""
    if not opts.rigorous:
        return None
    if violated:
        return Proof("counterexample", math.nan, 0)
    if not isinstance(problem.plant, ExpressionPlant):
        return Proof("unavailable", math.nan, 0)
    return prove()


def _search_margins(spec: Spec, check, box: ParameterBox, loop: _PointLoop, report: Report,
                    opts: BoxSearchOptions, tol: float, sampled: dict) -> BoxWorstCase:
    """Maximize a margins spec's shortfall over the parameters alone: at each point
    the plant's margins from its loop on the sampled check's frequencies, every
    crossing refined (:func:`qftsynth.model.margins.loop_margins`), as the check computes
    them. Starts: the plants of the worst gain and of the worst phase margin, and the
    worst plants at the highest peaks of the synthesis disc's excess. No interval
    proof (the margins are not a function of one frequency)."""
    from ..model.margins import loop_margins, margin_grid

    problem = loop.problem
    inside, extra = margin_grid(report.omega, spec)
    w = np.sort(np.concatenate([report.omega[inside], extra]))
    gm_req, pm_req = spec.gain_margin_db, spec.phase_margin_deg
    s_req = math.sin(math.radians(pm_req or 90.0) / 2.0)

    def shortfall(x: np.ndarray) -> np.ndarray:
        rows = box.rows(x)
        resp = problem.plant.response(rows, w, n_jobs=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            lm = loop_margins(problem, loop.g, rows, w, resp.num / resp.den *
                              loop.g.freqresp(w)[None, :])
            out = np.full(rows.shape[0], -np.inf)
            if gm_req is not None:
                out = np.fmax(out, gm_req - np.abs(lm.gain_margin_db))
            if pm_req is not None:
                pm = lm.phase_margin_deg
                out = np.fmax(out, np.where(pm > 0, 20 * np.log10(
                    s_req / np.sin(np.radians(np.minimum(pm, 180.0)) / 2.0)), np.inf))
        return out

    m = check.margins or {}
    rows = [box.base_row(m[k]) for k in ("gain_margin_at_parameters",
                                         "phase_margin_at_parameters") if m.get(k)]
    for j in _peaks(check.excess_by_frequency, report.omega, opts.starts,
                    opts.separation_decades):
        rows.append(report.parameters[int(check.worst_plant_by_frequency[j])])
    starts = [box.unit(r) for r in rows[:opts.starts]]
    if box.k == 0 or not starts or w.size < 2:
        return BoxWorstCase(spec.name, spec.kind, float(check.worst_excess_db),
                            float(check.at_frequency), dict(check.at_parameters),
                            evaluations=0, held=bool(check.passed), **sampled)
    counter = _Counter()
    found = [_ascend(shortfall, x0, opts, counter) for x0 in starts]
    maxima = [LocalMaximum(v, math.nan, box.params(box.rows(x[None, :])[0]))
              for v, x in _distinct(found, opts.keep)]
    proof = Proof("unavailable", math.nan, 0) if opts.rigorous else None
    worst = maxima[0]
    return BoxWorstCase(spec.name, spec.kind, worst.value, worst.omega, worst.parameters,
                        evaluations=counter.points, held=bool(worst.value <= tol),
                        local_maxima=tuple(maxima), **_proof_fields(proof), **sampled)


def _with_counterexample(maxima: list[LocalMaximum], proof: Proof | None, space: _Space,
                         keep: int) -> list[LocalMaximum]:
    """The local maxima with a proof's counterexample first when it is worse."""
    if proof is None or proof.counterexample is None or \
            not proof.counterexample[0] > maxima[0].value:
        return maxima
    return [space.maximum(*proof.counterexample), *maxima][:keep]


def _proof_fields(proof: Proof | None) -> dict:
    if proof is None:
        return {}
    return {"proof": proof.status, "boxes": proof.boxes,
            "upper_bound_db": None if math.isnan(proof.upper_bound) else proof.upper_bound}


def _search_spread(spec: Spec, box: ParameterBox, loop: _PointLoop, report: Report,
                   opts: BoxSearchOptions, tol: float) -> BoxWorstCase:
    """Maximize max|T|/min|T| over upper/lower [dB] over (plant pair, log ω)."""
    sp = report.spread
    exc = np.where(spec.active(report.omega), sp.family_db - sp.allowed_db, -np.inf)
    j_worst = int(np.argmax(exc))
    peaks = _peaks(exc, report.omega, opts.starts, opts.separation_decades)
    # the plants of max and min |T| at the peaks (the Report keeps only the envelopes):
    # every verification plant at those few frequencies
    w_peaks = report.omega[np.concatenate([[j_worst], peaks]).astype(int)]
    resp = loop.problem.plant.response(report.parameters, w_peaks, n_jobs=1)
    gn, gd = loop.g.num_den_at(1j * w_peaks)
    t = closed_loop_magnitudes(resp.num, resp.den, gn[None, :], gd[None, :])["T"]
    t = np.where(np.isnan(t), np.inf, t)
    hi_rows = report.parameters[np.argmax(t, axis=0)]
    lo_rows = report.parameters[np.argmin(t, axis=0)]
    sampled = dict(sampled_excess_db=float(exc[j_worst]),
                   sampled_omega=float(report.omega[j_worst]),
                   sampled_parameters=box.params(hi_rows[0]))
    band = box.band(spec)
    if band is None or peaks.size == 0:
        return BoxWorstCase("tracking_spread", "tracking_spread", float(exc[j_worst]),
                            float(report.omega[j_worst]), box.params(hi_rows[0]),
                            evaluations=0, held=bool(exc[j_worst] <= tol),
                            parameters_min=box.params(lo_rows[0]), **sampled)
    space = _Space(box, 2, band)

    def spread(x: np.ndarray) -> np.ndarray:
        w = space.omega(x)
        rows = np.vstack([space.rows(x, 0), space.rows(x, 1)])
        t = loop.magnitudes(rows, np.concatenate([w, w]))["T"][0]
        m = x.shape[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            v = 20 * np.log10(t[:m] / t[m:]) - 20 * np.log10(spec.upper_mag(w)
                                                             / spec.lower_mag(w))
        return np.where(np.isnan(v), np.inf, v)

    starts = [space.point([hi_rows[c], lo_rows[c]], float(w_peaks[c]))
              for c in range(1, w_peaks.size)]
    maxima, evaluations = _search(spread, space, starts, opts)
    worst = maxima[0]
    return BoxWorstCase("tracking_spread", "tracking_spread", worst.value, worst.omega,
                        worst.parameters, evaluations=evaluations,
                        held=bool(worst.value <= tol), local_maxima=tuple(maxima),
                        parameters_min=worst.parameters_min, **sampled)


def _search_poles(problem: Problem, g: ZPK, box: ParameterBox, report: Report,
                  opts: BoxSearchOptions) -> PoleWorstCase | None:
    """Maximize the closed-loop poles' largest real part over the parameter box."""
    max_real = np.where(np.isnan(report.max_pole_real), np.inf, report.max_pole_real)
    if max_real.size == 0:
        return None
    space = _Space(box)

    def poles_of(x: np.ndarray) -> list[np.ndarray]:
        return closed_loop_poles(problem, space.rows(x), g)[0]

    def largest(x: np.ndarray) -> np.ndarray:
        return largest_real_part(poles_of(x))

    # the least-stable distinct samples, worst first
    starts: list[np.ndarray] = []
    for i in np.argsort(-max_real, kind="stable"):
        u = space.point([report.parameters[i]])
        if all(np.max(np.abs(u - v), initial=0.0) > 0.05 for v in starts):
            starts.append(u)
        if len(starts) == opts.starts or box.k == 0:
            break
    try:
        maxima, evaluations = _search(largest, space, starts, opts)
    except NotImplementedError:  # a family with neither polynomials nor an LTI model
        return None
    proof = _attempt(problem, opts, not maxima[0].value < 0.0,
                     lambda: _prove_poles(problem, g, space, largest, opts))
    maxima = _with_counterexample(maxima, proof, space, opts.keep)
    worst = maxima[0]
    poles = closed_loop_poles(problem, box.base_row(worst.parameters)[None, :], g)[0][0]
    pole = complex(poles[np.argmax(poles.real)]) if poles.size else complex(math.nan)
    j = int(np.argmax(max_real))
    return PoleWorstCase(max_real=worst.value, pole=pole, parameters=worst.parameters,
                         sampled_max_real=float(report.max_pole_real[j]),
                         sampled_parameters=box.params(report.parameters[j]),
                         evaluations=evaluations, stable=bool(worst.value < 0.0),
                         local_maxima=tuple(maxima),
                         **({} if proof is None else {"proof": proof.status,
                                                      "boxes": proof.boxes}))


# -- rigorous mode (qftsynth.analysis.rigorous) in the scaled coordinates of a _Space --------------

def _prove_spec(spec: Spec, problem: Problem, space: _Space, g: ZPK, f: ZPK | None,
                point: Callable[[np.ndarray], np.ndarray], opts: BoxSearchOptions,
                tol: float) -> Proof:
    def upper(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        return excess_upper_bound(problem, spec, g, f, *space.parameter_ranges(lo, hi),
                                  *space.frequency_ranges(lo, hi))

    # the frequency axis first in 64 pieces: a lightly damped peak needs them anyway
    return branch_and_bound(upper, point, space.n, tol, opts.max_boxes,
                            first_splits=64 if space.free else 1)


def _prove_poles(problem: Problem, g: ZPK, space: _Space,
                 point: Callable[[np.ndarray], np.ndarray], opts: BoxSearchOptions) -> Proof:
    def upper(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        # -1: every closed loop of the box proven stable; +inf: not proven
        return np.where(closed_loops_stable(problem, g, *space.parameter_ranges(lo, hi)),
                        -1.0, np.inf)

    # a centre whose largest pole real part is >= 0 (largest_real_part raises a pole
    # within the tolerance of the axis to 0) is unstable
    proof = branch_and_bound(upper, point, space.n, 0.0, opts.max_boxes, inclusive=True)
    return Proof(proof.status, math.nan, proof.boxes, proof.counterexample)


# -- formatting ---------------------------------------------------------------------------


