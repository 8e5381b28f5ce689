"""The certificate of a synthesized design: the box search attached, the points
it finds added to the next round, and the diagnosis of what failed.

Takes: Problem, Design and Report.  Returns: Report, additions, diagnosis.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from ..analysis.certificate import Report
from ..analysis.worstcase import box_notes, search_box
from ..model.design import Design
from ..model.problem import Problem
from .budget import Budget
from .failures import describe_failure
from .options import SynthOptions
from .prefiltering import prefilter_misfit
from .prepare import BoundStage, Prepared

__all__ = ["certify", "box_worst_omega", "box_additions", "round_diagnosis"]


def certify(problem: Problem, design: Design, report: Report, opts: SynthOptions,
             timings: dict, say) -> Report:
    """Stage 6: the certificate over the parameter box. ``report`` is the sampled
    check; the worst case is searched between the samples (already done when the
    polish ran it on this very design)."""
    if report.box is not None:
        return report
    if problem.plant.cases() is not None:
        note = ("box search skipped: a measured family has no parameter box (its plants are "
                "the measured cases, nothing lies between them)")
        return report if note in report.notes else replace(report, notes=report.notes + (note,))
    t0 = time.perf_counter()
    box = search_box(problem, design, report)
    timings["certificate"] = timings.get("certificate", 0.0) + time.perf_counter() - t0
    failing = [c.spec for c in (*box.specs, *box.steps) if not c.held and not c.informational]
    if box.poles is not None and not box.poles.stable:
        failing.append("closed-loop stability")
    say("certificate: worst case over the parameter box: "
        + ("every spec held" if box.held else "exceeded by " + ", ".join(failing))
        + f" ({box.evaluations} evaluations, {box.seconds:.1f} s)")
    return replace(report, box=box, certified=report.certified and box.held,
                   notes=report.notes + tuple(box_notes(box)))


def box_worst_omega(box) -> float:
    """The frequency of the largest excess the box search found [rad/s]."""
    worst = max(box.specs, key=lambda c: c.excess_db, default=None)
    return worst.omega if worst is not None else math.nan


def box_additions(problem: Problem, box, with_f: bool, tol: float
                   ) -> tuple[list[np.ndarray], list[float]]:
    """Plants (parameter rows) and frequencies where the box search found a spec
    exceeding by more than ``tol`` or a closed loop unstable: to be sampled."""
    names = problem.plant.names
    rows: list[np.ndarray] = []
    omegas: list[float] = []
    cases = [c for c in box.specs if with_f or c.kind != "tracking"]
    if not with_f and box.spread is not None:
        cases.append(box.spread)
    for c in cases:
        for m in (c.local_maxima or ()):
            if m.value > tol:
                rows.append(np.array([m.parameters[k] for k in names], float))
                if m.parameters_min is not None:
                    rows.append(np.array([m.parameters_min[k] for k in names], float))
                if np.isfinite(m.omega):
                    omegas.append(float(m.omega))
        if c.excess_db > tol:
            rows.append(np.array([c.parameters[k] for k in names], float))
            if np.isfinite(c.omega):
                omegas.append(float(c.omega))
    if box.poles is not None and not box.poles.stable:
        rows.append(np.array([box.poles.parameters[k] for k in names], float))
    return rows, omegas


def round_diagnosis(prep: Prepared, stage: BoundStage, report: Report, budget: Budget,
               polished: bool) -> list[str]:
    """Why the result is not certified (empty when it is)."""
    out: list[str] = []
    if stage.best is None:
        top = prep.shaping.root_range[1]
        out.append("no controller can meet the specs: at the frequencies below they "
                   "forbid every loop" if prep.hopeless else
                   "no controller of the searched structure(s) meets the bounds at the "
                   f"design frequencies with its roots in the root box (up to {top:.4g} "
                   "rad/s) and its crossover below a decade above it (the global stage "
                   f"screened {sum(g.screened for g in stage.globals)} root sets and "
                   "found no stabilizing gain that meets every bound); a larger "
                   "structure, a wider root box or wider specs may meet them")
        out += [f"{inf.spec} cannot be met at ω = {inf.omega:g} rad/s: {inf.reason}"
                for inf in stage.bounds.infeasible]
    elif not polished and not report.certified:
        out += [describe_failure(*f) for f in stage.failures]
    out += stage.diagnosis
    if report.certified:
        return []
    if not out:
        for c in report.checks:
            if not c.passed:
                out.append(f"{c.spec} exceeds its bound by {c.worst_excess_db:+.3f} dB "
                           f"at ω = {c.at_frequency:.4g} rad/s")
        out += prefilter_misfit(prep.shaping, report)
        if report.n_unstable:
            out.append(f"{report.n_unstable} of {report.n_plants} closed loops unstable")
        for c in report.step_checks:
            if not c.passed:
                out.append(f"{c.spec}: the family's worst {c.value:.4g} against the target "
                           f"{c.target:.4g} ({c.worst_excess_db:+.2f} dB)")
        box = getattr(report, "box", None)
        if box is not None and not box.held and not out:
            out.append("the worst case over the parameter box exceeds a bound between "
                       "the verification samples (see the box search)")
    if budget.cut:
        out.append(f"the time limit ({budget.seconds:g} s) cut short: " + ", ".join(budget.cut))
    return out
