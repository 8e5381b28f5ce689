"""The prefilter stage: F fitted in the band G leaves, verified with G, refitted
where the check finds the fit points too sparse.

Takes: Problem, G and its Report.  Returns: Design, Report, PrefilterFit.
"""

from __future__ import annotations

import time
from dataclasses import replace

from ..analysis.certificate import Report
from ..analysis.check import (
    verify_continuous,
    with_prefilter,
)
from ..lti.tf import ZPK
from ..model.design import Design
from ..model.problem import Problem
from .failures import POLISH_TARGET_DB
from .options import SynthOptions
from .prefilter import PrefilterFit, fit_prefilter, fit_prefilter_grown

__all__ = ["prefilter_misfit", "prefilter_and_verify", "refit_between_fit_points",
           "clearance_text", "say_grown"]


def prefilter_misfit(problem: Problem, report: Report) -> list[str]:
    """When tracking fails although G's spread holds (a prefilter magnitude fits
    the band at every frequency) the prefilter's structure is what fails: say so,
    and whether it was grown."""
    tracking = problem.tracking_spec
    if tracking is None or report.spread is None or problem.prefilter is None:
        return []
    check = report.check(tracking.name)
    if check.passed or report.spread.worst_db > problem.verification.tolerance_db:
        return []
    f = problem.prefilter
    how = ("stated in [prefilter], so not grown: one with more roots may fit" if f.given
           else "the default, grown as far as it goes: a [prefilter] with more roots may fit")
    return [f"the band G leaves for a prefilter holds at every frequency (its spread "
            f"{report.spread.worst_db:+.3g} dB), but F of the structure {f.describe()} "
            f"does not follow it ({how})"]


def prefilter_and_verify(problem: Problem, g: ZPK, best_overall, opts: SynthOptions,
                          timings: dict, say) -> tuple[Design, Report, PrefilterFit | None]:
    """Fit F in the band G leaves (if the problem tracks) and verify G with it."""
    f_fit = None
    f = None
    t0 = time.perf_counter()
    if problem.has_tracking and best_overall is not None:
        rep = best_overall[1]
        say("prefilter: fitting F inside the admissible band …")
        f_fit = fit_prefilter_grown(problem, rep.omega, rep.spread.t_max,
                                    rep.spread.t_min, problem.prefilter, seed=opts.seed)
        say_grown(f_fit, say)
        f = f_fit.zpk
        say(f"  {clearance_text(f_fit.clearance_db)} ({f_fit.status})")
    timings["prefilter"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    design = Design(g, f, problem=problem.name, name="synth")
    # (G's own check, F = 1, gives G with F at once: F enters tracking alone)
    report = (best_overall is not None and with_prefilter(problem, design, best_overall[1])) \
        or verify_continuous(problem, design, time_domain=False, n_jobs=opts.n_jobs,
                             box_search=False)
    if f_fit is not None:
        design, report, f_fit = refit_between_fit_points(problem, design, report, f_fit,
                                                          best_overall[1], opts, say)
    timings["verification"] += time.perf_counter() - t0
    return design, report, f_fit


def refit_between_fit_points(problem: Problem, design: Design, report: Report,
                              f_fit: PrefilterFit, g_report: Report, opts: SynthOptions, say
                              ) -> tuple[Design, Report, PrefilterFit]:
    """F is fitted on a subset of the band's frequencies; where tracking then
    exceeds its bound between them (by any amount: the synthesizer aims at ≤ 0 dB,
    not only within tolerance_db) while the fit had room, fit F again on every band
    frequency of G's report and keep whichever design verifies with the smaller
    tracking excess, certification first."""
    check = report.check(problem.tracking_spec.name)
    if check.worst_excess_db <= POLISH_TARGET_DB or f_fit.clearance_db <= 0:
        return design, report, f_fit
    say(f"  tracking exceeds its bound by {check.worst_excess_db:+.2g} dB between fit "
        "points: refitting on every band frequency")
    fit = fit_prefilter(problem, g_report.omega, g_report.spread.t_max,
                        g_report.spread.t_min, f_fit.structure, n_points=10_000,
                        seed=opts.seed)
    again = Design(design.controller_zpk, fit.zpk, problem=problem.name, name="synth")
    rep = with_prefilter(problem, again, g_report) or \
        verify_continuous(problem, again, time_domain=False, n_jobs=opts.n_jobs, box_search=False)
    if (rep.certified, -rep.check(problem.tracking_spec.name).worst_excess_db) > \
            (report.certified, -check.worst_excess_db):
        return again, rep, replace(fit, tried=f_fit.tried)
    return design, report, f_fit


def clearance_text(db: float) -> str:
    """The fitted prefilter's room in the tracking band G leaves, in words."""
    if db >= 0:
        return f"the prefilter F fits the tracking band the controller leaves ({db:.3f} dB inside)"
    return (f"the prefilter F of this structure does not fit the tracking band the controller "
            f"leaves ({-db:.3f} dB outside it at worst)")


def say_grown(fit: PrefilterFit, say) -> None:
    """Say which default prefilter structures were tried before the fitted one."""
    if len(fit.tried) > 1:
        say("  prefilter structures tried: " + "; ".join(
            f"{st.describe()} {c:+.3f} dB" for st, c in fit.tried))
