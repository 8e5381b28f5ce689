"""What a verification report says still fails, and where to add design
frequencies and plants for the next round.

Takes: Problem and Report.  Returns: failures, frequencies, plant rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..analysis.certificate import Report
from ..model.problem import ControllerStructure, Problem
from ..qft.templates import Templates
from ..qft.templates import templates as compute_templates
from .budget import Budget
from .loopshape import Candidate
from .options import SynthOptions
from .structure import stability_poly

__all__ = ["PolishState", "spec_failures", "below_design", "new_frequencies", "failing_plants",
           "describe_failure", "failure_rank", "failures_below", "sample_failures"]



@dataclass
class PolishState:
    """What the polish's rounds carry between calls: the sampled frequencies and
    plants its program constrains (and the templates of them), the stability
    plants, the plants sampled at every frequency (``always``), the screen of the
    last dense check, the margin, and the work and time budgets."""
    omega: np.ndarray
    values: np.ndarray
    stab: list
    tpl: Templates
    n_grid: int
    iterations: int
    budget: Budget
    margin: float
    always: np.ndarray | None = None
    screen: np.ndarray | None = None
    box_regrown: int = 0

    @classmethod
    def of(cls, tpl: Templates, stab: list, opts: SynthOptions, budget: Budget
           ) -> PolishState:
        """The state of a polish that starts on ``tpl``'s frequencies and plants."""
        return cls(tpl.omega, tpl.parameters, stab, tpl, int(tpl.parameters.shape[0]),
                   opts.polish_iterations, budget, opts.polish_margin_db)

    def always_rows(self) -> np.ndarray:
        """``always``, empty before the first plant is added to it."""
        return self.always if self.always is not None else np.zeros(0, int)

    def retemplate(self, problem: Problem, n_jobs: int) -> None:
        """The templates of the sampled frequencies and plants, computed again."""
        self.tpl = compute_templates(problem, self.omega, values=self.values, n_jobs=n_jobs)


def failures_below(problem: Problem, report: Report, w_low: float) -> str:
    """Each check's (and the spread's) worst excess below ``w_low`` [rad/s] where it
    exceeds, described (G's check: tracking by its spread, F = 1 says nothing)."""
    curves = [(c.spec, c.excess_by_frequency) for c in report.checks if c.kind != "tracking"]
    if report.spread is not None and problem.tracking_spec is not None:
        sp = report.spread
        curves.append(("tracking spread", np.where(problem.tracking_spec.active(report.omega),
                                                   sp.family_db - sp.allowed_db,
                                                   -np.inf)))
    parts = []
    for name, exc in curves:
        e = np.where((report.omega < w_low) & np.isfinite(exc), exc, -np.inf)
        j = int(np.argmax(e))
        if e[j] > problem.verification.tolerance_db:
            parts.append(f"{name} by {e[j]:+.4f} dB at ω = {report.omega[j]:.3g} rad/s")
    return "; ".join(parts) or "by less than the tolerance"


# The polish refines until every excess is at most 0 dB (CONTRACT: "≤ 0 means held"),
# not only within the problem's tolerance_db, which is there for printed hand designs.
POLISH_TARGET_DB = 0.0


# frequencies sampled on either side of each peak, 0.008 decade apart: a resonance
# peak moves as the polish reshapes G (toolbox-1: 213.6 -> 193.7 -> 191.5 rad/s,
# 0.05 decade, over three rounds with two)
_NEIGHBOURS = 6


def sample_failures(problem: Problem, structure: ControllerStructure, rep: Report,
                    state: PolishState, opts: SynthOptions, with_f: bool, peak_db: float
                    ) -> bool:
    """Sample what the dense check ``rep`` found for the polish's next round: the
    peaks of every spec's excess above ``peak_db`` (with _NEIGHBOURS on either side), the
    worst plant of every failing check (at every frequency from then on, on its
    template's boundary or not), and the worst unstable plants' Routh
    conditions. False when there was nothing new to sample."""
    new_w = new_frequencies(problem, rep, state.omega, opts.max_new_frequencies,
                            neighbours=_NEIGHBOURS, tracking=with_f, tol=peak_db)
    always = state.always_rows()
    known, new_rows = failing_plants(problem, rep, state.values, tracking=with_f,
                                     tol=POLISH_TARGET_DB)
    known = np.setdiff1d(known, always)
    n_have = state.values.shape[0]
    state.always = np.union1d(always, np.concatenate(
        [known, np.arange(n_have, n_have + len(new_rows))])).astype(int)
    if rep.n_unstable:
        worst = rep.unstable_indices[np.argsort(
            -rep.max_pole_real[rep.unstable_indices])][:3]
        state.stab += [stability_poly(problem, rep.parameters[i], structure)
                       for i in worst]
    if not new_w.size and not new_rows and not known.size and not rep.n_unstable:
        return False
    state.omega = np.union1d(state.omega, new_w)
    if new_rows:
        state.values = np.vstack([state.values] + [r[None, :] for r in new_rows])
    state.retemplate(problem, opts.n_jobs)
    return True


def describe_failure(name: str, excess: float, omega: float) -> str:
    if name.startswith("closed-loop stability"):
        count = name[len("closed-loop stability"):].strip(" ()").split()[0]
        return (f"{count} closed loops of the verification set are unstable (largest pole "
                f"real part {excess:+.4g})")
    return f"{name} exceeds its bound by {excess:+.3f} dB at ω = {omega:.4g} rad/s"


def failure_rank(failures: list, cand: Candidate) -> tuple:
    return (len(failures), sum(max(0.0, f[1]) for f in failures), cand.log10_khf)


def spec_failures(problem: Problem, report: Report, tracking: bool = False,
              tol: float | None = None) -> list[tuple[str, float, float]]:
    """What fails: every closed loop must be stable, and every spec hold (excess at
    most ``tol``, by default the problem's ``tolerance_db``). With ``tracking``
    False the design is G alone: tracking is then the spread (a prefilter can
    fit), not the tracking check itself."""
    tol = problem.verification.tolerance_db if tol is None else tol
    out = [(c.spec, c.worst_excess_db, c.at_frequency) for c in report.checks
           if (tracking or c.kind != "tracking") and c.worst_excess_db > tol]
    if not tracking and report.spread is not None and report.spread.worst_db > tol:
        out.append(("tracking spread", report.spread.worst_db, report.spread.at_frequency))
    if report.n_unstable:
        i = int(report.unstable_indices[np.argmax(report.max_pole_real[report.unstable_indices])])
        out.append((f"closed-loop stability ({report.n_unstable} unstable)",
                    float(report.max_pole_real[i]), math.nan))
    return out


def below_design(new_w: np.ndarray, have: np.ndarray, per_decade: float) -> np.ndarray:
    """Log-spaced frequencies (``per_decade``) from a fifth of a decade below the
    lowest of ``new_w`` up to the lowest of ``have``, when ``new_w`` reaches below
    ``have`` (empty otherwise)."""
    if not new_w.size or new_w.min() >= have.min() or per_decade <= 0:
        return np.zeros(0)
    lo, hi = math.log10(new_w.min()) - 0.2, math.log10(have.min())
    n = max(2, int(round((hi - lo) * per_decade)) + 1)
    return np.logspace(lo, hi, n)[:-1]


def new_frequencies(problem: Problem, report: Report, have: np.ndarray, limit: int,
                     neighbours: int = 0, tracking: bool = False,
                     tol: float | None = None) -> np.ndarray:
    """Local maxima of each failing spec's excess over frequency (worst first), each
    with ``neighbours`` frequencies on either side, 0.008 decade apart (a peak such as
    a resonance moves a little as G is reshaped around it). ``tracking``: the
    tracking check itself (a design with F) instead of the spread."""
    tol = problem.verification.tolerance_db if tol is None else tol
    cands: list[tuple[float, float]] = []
    curves = [c.excess_by_frequency for c in report.checks
              if c.kind != "tracking" or tracking]
    if report.spread is not None and not tracking:
        sp = report.spread
        active = problem.tracking_spec.active(report.omega)
        curves.append(np.where(active, sp.family_db - sp.allowed_db, -np.inf))
    for exc in curves:
        e = np.where(np.isfinite(exc), exc, -np.inf)
        peaks = np.flatnonzero((e > tol) & (e >= np.roll(e, 1)) & (e >= np.roll(e, -1)))
        cands += [(float(e[i]), float(report.omega[i])) for i in peaks]
    cands.sort(reverse=True)
    out: list[float] = []
    steps = 10.0 ** (0.008 * np.concatenate([[0], np.arange(1, neighbours + 1),
                                             -np.arange(1, neighbours + 1)]))
    n_peaks = 0
    for _, w in cands:
        # a peak at a frequency sampled already fails between the samples' plants
        # or by the solver's tolerance: nothing to add. One next to a sample is
        # added all the same (a sharp resonance peak moves by less than the
        # neighbours' spacing and still fails between them)
        if np.min(np.abs(np.log(np.concatenate([have, out]) / w))) <= 1e-9:
            continue
        n_peaks += 1
        out.append(float(w))
        for wk in w * steps[1:]:
            if np.min(np.abs(np.log(np.concatenate([have, out]) / wk))) > 0.002:
                out.append(float(wk))
        if n_peaks >= limit:
            break
    return np.array(out)


def failing_plants(problem: Problem, report: Report, have: np.ndarray,
                    tracking: bool = False, tol: float | None = None
                    ) -> tuple[np.ndarray, list[np.ndarray]]:
    """The worst plant of every failing check: (indices of those ``have`` holds
    already, parameter rows of the others)."""
    tol = problem.verification.tolerance_db if tol is None else tol
    known, new = [], []
    for c in report.checks:
        if (c.kind == "tracking" and not tracking) or c.worst_excess_db <= tol or \
                not c.at_parameters:
            continue
        row = np.array([c.at_parameters[k] for k in problem.plant.names])
        match = np.flatnonzero(np.all(np.isclose(have, row[None, :]), axis=1))
        if match.size:
            known += match.tolist()
        else:
            new.append(row)
    return np.unique(np.array(known, int)), new
