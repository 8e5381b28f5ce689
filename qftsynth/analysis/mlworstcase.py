"""Worst case of a multi-loop design over the parameter box.

After the sampled check (:func:`qftsynth.analysis.multiloop.verify_multiloop`),
every spec entry's excess [dB] is maximized over (uncertain parameters in their
box, log ω in the spec's band within the check range), and the largest real
part of the multi-loop closed loop's eigenvalues over the parameters, by the
bounded local ascent of the SISO box search
(:func:`qftsynth.analysis.worstcase.local_maxima`) from the worst samples: at
the highest distinct peaks of each row's excess over frequency, and the least
stable plants. Every value reported was evaluated at a point of the box, so an
excess above the tolerance is a counterexample; one below it is the result of
a local search, not a proof.

Takes: MultiLoopProblem, MultiDesign, the sampled MultiLoopReport.
Returns: :class:`~qftsynth.analysis.certificate.BoxSearch` (one BoxWorstCase per
entry row, in the report's order).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from ..model.design import MultiDesign
from ..model.multiloop import MultiLoopProblem
from .certificate import BoxSearch, BoxSearchOptions, BoxWorstCase, LocalMaximum, PoleWorstCase
from .mimoloop import (
    closed_loop_matrices,
    closed_loops,
    controller_responses,
    entry_ratio,
    multiloop_stability,
    prefilter_responses,
    spec_matrices,
)
from .worstcase import ParameterBox, excess_peaks, local_maxima

if TYPE_CHECKING:  # the sampled report is only read here
    from .mlcertificate import MultiLoopReport

__all__ = ["search_multiloop_box"]

# points evaluated together at their own frequencies
_CHUNK = 32


def search_multiloop_box(problem: MultiLoopProblem, design: MultiDesign,
                         report: MultiLoopReport, *, options: BoxSearchOptions | None = None
                         ) -> BoxSearch:
    """Search the parameter box for the worst case of every entry row and of the
    multi-loop closed loop's stability.

    Parameters
    ----------
    problem, design : the checked design
    report : MultiLoopReport
        Its sampled check: the frequencies, plants, per-frequency worst excess and
        worst plant of each row, and each plant's largest pole real part.
    options : BoxSearchOptions, optional

    Returns
    -------
    BoxSearch
    """
    opts = options or BoxSearchOptions()
    t0 = time.perf_counter()
    box = _UnitBox(problem, report)
    tol = problem.verification.tolerance_db
    keys = spec_matrices(problem)

    def row_excess(k: int, band: tuple[float, float]):
        ref = report.refs[k]
        sp = problem.specs[ref.spec]

        def excess(x: np.ndarray) -> np.ndarray:
            rows, w = box.rows(x), box.omega(x, band)
            p = _point_response(problem, rows, w)
            g = controller_responses(design, w)
            f = prefilter_responses(problem, design, w)
            mats = closed_loop_matrices(problem, p, g, f, keys)
            ratio = entry_ratio(problem, sp, ref.entry, mats, f, w)[1][0]
            with np.errstate(divide="ignore"):
                return 20.0 * np.log10(ratio)
        return excess

    specs = []
    for k, check in enumerate(report.checks):
        sp = problem.specs[report.refs[k].spec].spec
        band = box.band(sp)
        peaks = excess_peaks(check.excess_by_frequency, report.omega, opts.starts,
                             opts.separation_decades)
        sampled = dict(sampled_excess_db=float(check.worst_excess_db),
                       sampled_omega=float(check.at_frequency),
                       sampled_parameters=dict(check.at_parameters))
        if band is None or peaks.size == 0:
            specs.append(BoxWorstCase(check.spec, check.kind, float(check.worst_excess_db),
                                      float(check.at_frequency), dict(check.at_parameters),
                                      evaluations=0, held=bool(check.passed), **sampled))
            continue
        starts = [box.point(report.parameters[int(check.worst_plant_by_frequency[j])],
                            float(report.omega[j]), band) for j in peaks]
        found, evaluations = local_maxima(row_excess(k, band), starts, opts)
        maxima = [LocalMaximum(v, float(box.omega(x[None], band)[0]),
                               box.params(box.rows(x[None])[0])) for v, x in found]
        worst = maxima[0]
        if not worst.value >= check.worst_excess_db:  # the samples' worst stays the floor
            worst = LocalMaximum(float(check.worst_excess_db), float(check.at_frequency),
                                 dict(check.at_parameters))
            maxima = [worst, *maxima]
        specs.append(BoxWorstCase(check.spec, check.kind, worst.value, worst.omega,
                                  worst.parameters, evaluations=evaluations,
                                  held=bool(worst.value <= tol), local_maxima=tuple(maxima),
                                  **sampled))
    poles = _search_poles(problem, design, report, box, opts, multiloop_stability)
    return BoxSearch(specs=tuple(specs), spread=None, poles=poles, searched=box.names,
                     tolerance_db=tol, seconds=time.perf_counter() - t0,
                     method=f"{opts.method} from the {opts.starts} worst distinct samples "
                     f"per entry, at most {opts.max_iterations} iterations each, on the "
                     "multi-loop closed loop; a local search, not a proof")


def _search_poles(problem: MultiLoopProblem, design: MultiDesign, report: MultiLoopReport,
                  box: _UnitBox, opts: BoxSearchOptions, stability) -> PoleWorstCase:
    """The largest closed-loop eigenvalue real part over the parameters, from the least
    stable samples."""
    sampled = report.stability.max_pole_real
    order = np.argsort(-np.where(np.isnan(sampled), np.inf, sampled), kind="stable")
    starts, seen = [], []
    for j in order:
        u = box.unit(report.parameters[j])
        if all(np.max(np.abs(u - v), initial=0.0) > 1e-3 for v in seen):
            seen.append(u)
            starts.append(u)
        if len(starts) == opts.starts:
            break

    def largest(x: np.ndarray) -> np.ndarray:
        return stability(problem, design, box.rows(x)).max_pole_real

    j0 = int(order[0])
    base = dict(sampled_max_real=float(sampled[j0]),
                sampled_parameters=report.parameters_at(j0))
    if box.k == 0:
        return PoleWorstCase(float(sampled[j0]), _pole(problem, design, report.parameters[j0]),
                             report.parameters_at(j0), evaluations=0,
                             stable=bool(sampled[j0] < 0), **base)
    found, evaluations = local_maxima(largest, starts, opts)
    maxima = [LocalMaximum(v, math.nan, box.params(box.rows(x[None])[0])) for v, x in found]
    worst = maxima[0]
    row = box.rows(found[0][1][None])[0]
    if not worst.value >= sampled[j0]:
        worst, row = LocalMaximum(float(sampled[j0]), math.nan, base["sampled_parameters"]), \
            report.parameters[j0]
    return PoleWorstCase(worst.value, _pole(problem, design, row), worst.parameters,
                         evaluations=evaluations, stable=bool(worst.value < 0),
                         local_maxima=tuple(maxima), **base)


def _pole(problem: MultiLoopProblem, design: MultiDesign, row: np.ndarray) -> complex:
    """The closed-loop eigenvalue of largest real part of one plant."""
    _, closed, well = closed_loops(problem, design, np.atleast_2d(row))[0]
    if not well[0] or closed.n_states == 0:
        return complex(np.inf) if not well[0] else complex(-np.inf)
    ev = np.linalg.eigvals(closed.a[0])
    return complex(ev[int(np.argmax(ev.real))])


def _point_response(problem: MultiLoopProblem, rows: np.ndarray, w: np.ndarray
                    ) -> np.ndarray:
    """P of row i at ω_i, shape (1, m, n_out, n_in): the points as the frequency axis."""
    n_out, n_in = problem.plant.shape
    out = np.empty((rows.shape[0], n_out, n_in), complex)
    for start in range(0, rows.shape[0], _CHUNK):
        sl = slice(start, start + _CHUNK)
        uniq, inverse = np.unique(w[sl], return_inverse=True)
        resp = problem.plant.response(rows[sl], uniq)
        out[sl] = resp[np.arange(inverse.size), inverse]
    return out[None]


class _UnitBox(ParameterBox):
    """The uncertain parameters (:class:`~qftsynth.analysis.worstcase.ParameterBox`)
    and log ω mapped to [0, 1]; a point's last coordinate is log ω, over a band given
    per call (absent when the band is one frequency)."""

    def omega(self, x: np.ndarray, band: tuple[float, float]) -> np.ndarray:
        t_lo, t_hi = band
        if x.shape[1] <= self.k:
            return np.full(x.shape[0], 10.0 ** t_lo)
        w = 10.0 ** (t_lo + np.clip(x[:, self.k], 0, 1) * (t_hi - t_lo))
        return np.clip(w, 10.0 ** t_lo, 10.0 ** t_hi)

    def rows(self, x: np.ndarray) -> np.ndarray:
        return super().rows(x[:, :self.k])

    def point(self, row: np.ndarray, omega: float, band: tuple[float, float]) -> np.ndarray:
        t_lo, t_hi = band
        parts = [self.unit(row)]
        if t_hi - t_lo > 1e-12:
            parts.append([np.clip((math.log10(omega) - t_lo) / (t_hi - t_lo), 0.0, 1.0)])
        return np.concatenate(parts)
