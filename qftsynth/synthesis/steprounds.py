"""Step targets as the spec: G shaped on the derived band, F against the targets
themselves, narrowing rounds, and the diagnosis of a missed target.

Takes: Problem with step targets.  Returns: Synthesis.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from ..analysis.certificate import Report, step_figure_text
from ..analysis.check import (
    family_step_curves,
    verify_continuous,
    with_step_responses,
)
from ..lti.tf import ZPK
from ..model.design import Design
from ..model.problem import Problem
from ..model.steptargets import derive_tracking_models
from .bands import means_problem, narrowed_for_targets
from .budget import Budget
from .certify import certify
from .options import Synthesis, SynthOptions
from .prefilter import prefilter_root_range
from .search import search_structures

__all__ = ["meet_step_targets", "has_step_targets"]


# where no controller of the structure meets the derived band, G is shaped on the band
# of targets this many times looser (the targets themselves then decide F)
_WIDER_TARGETS = (2.0, 4.0)


def meet_step_targets(problem: Problem, opts: SynthOptions, say, budget: Budget
                       ) -> Synthesis:
    """Step targets are the spec (CONTRACT §6). G is shaped on the tracking band derived
    from them (its means: the band's spread is what a prefilter cannot change), F on
    the band first; then the family's step responses decide: where they miss a
    target, F is shaped against the targets themselves with G kept
    (:func:`qftsynth.synthesis.stepshape.shape_step_prefilter`, the time responses batched).
    Only when no prefilter of the structure meets them with this G is G shaped again:
    on tracking bands narrowed where the missed target says it matters
    (:class:`StepNarrowed`: the low-frequency band for a late settling, the upper
    side for overshoot, the lower side for a slow rise), each missed target halving
    its side's share, for up to ``opts.step_rounds`` rounds, each again followed by F
    against the targets; and last, where F never fitted the band, G and F shaped
    together on it. Every result is verified on the
    problem itself (the targets over the verified plants and over the parameter box,
    every other spec; the derived band only reported); the best is returned."""
    tracking = problem.tracking_spec
    inner = replace(opts, step_responses=False)
    say("step targets: G is shaped on the tracking band derived from them (the tool's "
        "means; report.md prints its models), then F against the targets themselves")
    t_start = time.perf_counter()
    history: list[dict] = []
    tried: list[str] = []
    # (the derived band is a means: where no controller of the structure meets it in
    # the root box, the looser bands below come before a wider box)
    first = search_structures(means_problem(problem), replace(
        inner, shape_f_with_g=False, closest_controller=False, widen_root_decades=0.0),
        say, budget)
    best = _on_targets(problem, first, opts, say, budget, tried)
    history.append(_step_history("G on the derived band, F against the targets", None, best))
    # the band the best G was shaped on and its models (narrowed below if targets miss)
    base, base_models = tracking, None
    for factor in _WIDER_TARGETS:
        if best.certified or first.design.extra.get("controller_found", True) or \
                budget.spent("step targets"):
            break
        # no controller of the structure meets the derived band: the band is a means,
        # so G is shaped on the band of targets this many times looser, and F against
        # the targets themselves decides
        loose = replace(tracking.step, settling_time=factor * tracking.step.settling_time,
                        overshoot=min(0.9, factor * tracking.step.overshoot),
                        settling_band=min(0.2, factor * tracking.step.settling_band),
                        rise_time=None if tracking.step.rise_time is None
                        else factor * tracking.step.rise_time)
        models_loose = derive_tracking_models(loose)
        wide = replace(tracking, bound=models_loose.upper, lower=models_loose.lower)
        say(f"step targets: no controller of the structure meets the derived band; G shaped "
            f"on the band of targets {factor:g} times looser, F against the targets "
            "themselves")
        first = search_structures(means_problem(problem, wide), replace(
            inner, shape_f_with_g=False, closest_controller=factor < _WIDER_TARGETS[-1]),
            say, budget)
        got = _on_targets(problem, first, opts, say, budget, tried)
        history.append(_step_history(f"G on the band of targets {factor:g} times looser, "
                                     "F against the targets", None, got))
        if _step_rank(got) < _step_rank(best):
            best, base, base_models = got, wide, models_loose
    shares: dict[str, float] = {}
    for _ in range(opts.step_rounds):
        rep = best.report
        missed = [c for c in rep.step_checks if not c.passed]
        if rep.certified or not missed or _others_fail(rep) is not False or \
                budget.spent("step targets"):
            break
        narrowed, shares = narrowed_for_targets(base, missed, shares, base_models)
        what = ", ".join(_SHARE_WORDS[k] + f" to {100 * v:g} % of its width"
                         for k, v in shares.items() if v < 1.0)
        say("step targets missed (" + "; ".join(_miss_text(c) for c in missed) + "): G "
            f"shaped again on the {'derived' if base is tracking else 'looser'} band "
            f"narrowed ({what})")
        again = search_structures(means_problem(problem, narrowed),
                                  replace(inner, shape_f_with_g=False), say, budget)
        got = _on_targets(problem, again, opts, say, budget, tried)
        history.append(_step_history("G on a narrowed band, F against the targets",
                                     {k[2:]: v for k, v in shares.items()}, got))
        if _step_rank(got) < _step_rank(best):
            best = got
    band_missed = first.report.check(f"{tracking.name} (derived band)").worst_excess_db > 0.0
    if not best.certified and _others_fail(best.report) is False and band_missed and \
            not budget.spent("step targets"):
        say("step targets: still missed; G and F shaped together on the derived band (its "
            "prefilter never fitted it)")
        again = search_structures(means_problem(problem), inner, say, budget)
        got = _on_targets(problem, again, opts, say, budget, tried)
        history.append(_step_history("G and F together on the derived band", None, got))
        if _step_rank(got) < _step_rank(best):
            best = got
    if best.report.certified and not budget.spent("lower gain"):
        got = _lower_gain(problem, best, opts, say, budget)
        if got is not best:
            history.append(_step_history("G's gain lowered, F against the targets", None,
                                         got))
            best = got
    timings = dict(best.timings)
    timings["total"] = time.perf_counter() - t_start
    extra = dict(best.design.extra)
    extra["certified"] = bool(best.report.certified)
    extra["timings_s"] = timings
    extra["step_refinement"] = history
    diagnosis = [] if best.report.certified else list(best.diagnosis)
    if _others_fail(best.report) is False:
        diagnosis += _step_diagnosis(problem, best.design, best.report, tried)
    extra["diagnosis"] = diagnosis
    return replace(best, design=replace(best.design, extra=extra), diagnosis=diagnosis,
                   timings=timings)


# a certified design's gain is lowered by at most this much [dB], in this many trials
# (the whole drop, then bisections: 0.375 dB apart at the end)
_LOWER_DB = 6.0
_LOWER_STEPS = 5


def _lower_gain(problem: Problem, best: Synthesis, opts: SynthOptions, say, budget: Budget
                ) -> Synthesis:
    """Where the step targets, not the frequency-domain specs, hold khf up (G shaped on
    a band the targets need only in part): G's gain lowered with its roots kept, by
    bisection in dB up to _LOWER_DB, each trial's F shaped against the targets again
    and the whole certificate checked; the lowest certified design, else ``best``.
    (A PI on a lag with dead time: the derived band admits no PI, the looser band's
    narrowing leaves the gain 1.5 dB above what the targets need.)"""
    g = best.design.controller_zpk
    if best.design.prefilter_zpk is None or g.gain == 0:
        return best
    out, lo, hi = best, 0.0, _LOWER_DB
    timings = dict(best.timings)
    t0 = time.perf_counter()
    for step in range(_LOWER_STEPS):
        if budget.spent("lower gain"):
            break
        trial = hi if step == 0 else 0.5 * (lo + hi)  # (the whole drop first)
        g_try = ZPK(g.gain * 10 ** (-trial / 20), g.zeros, g.poles)
        cand = Design(g_try, out.design.prefilter_zpk, problem=problem.name, name="synth",
                      extra=dict(out.design.extra))
        quick = verify_continuous(problem, cand, time_domain=False, n_jobs=opts.n_jobs,
                                  box_search=False)
        if quick.n_unstable or any(not c.passed and not c.informational
                                   for c in quick.checks):
            hi = trial  # (a spec other than the targets, or stability, sets the gain)
            continue
        got = _shape_f_on_targets(problem, cand, quick, opts, lambda s: None, timings, [],
                                  budget)
        if got is not None and got[1].certified:
            lo = trial
            out = replace(out, design=got[0], report=got[1])
            say(f"  G's gain lowered by {trial:.3g} dB: certified with F = "
                f"{got[0].prefilter_zpk.describe()}")
        else:
            hi = trial
    timings["lower gain"] = time.perf_counter() - t0
    if out is best:
        say(f"step targets: G's gain lowered by {_LOWER_DB:g} dB and less: not certified; "
            "kept")
        return replace(best, timings={**best.timings, "lower gain": timings["lower gain"]})
    extra = dict(out.design.extra)
    if "khf_db" in extra:
        extra["khf_db"] = out.design.khf_db
    return replace(out, design=replace(out.design, extra=extra), timings=timings)


_SHARE_WORDS = {"q_settle": "below its edge frequency on both sides",
                "q_upper": "on its upper side", "q_lower": "on its lower side"}


def _miss_text(c) -> str:
    """'settling time 3.19 s against 3 s' in the user's terms."""
    what = c.spec.split(": ", 1)[-1]
    return (f"{what} {step_figure_text(c.kind, c.value)} against "
            f"{step_figure_text(c.kind, c.target)}")


def _step_history(how: str, shares: dict | None, got: Synthesis) -> dict:
    rep = got.report
    return {"how": how, "shares": shares, "certified": bool(rep.certified),
            "missed": [c.spec for c in rep.step_checks if not c.passed],
            "khf_db": 20 * math.log10(abs(got.design.high_frequency_gain))
            if got.design.high_frequency_gain else None}


def _step_diagnosis(problem: Problem, design: Design, report: Report, tried: list[str]
                    ) -> list[str]:
    """Why a step target is missed, in the user's terms: for the worst plant of each
    missed target, the closed-loop mode that holds the response back (pole, its
    share of the final value, its decay rate, a plant zero it sits next to), and
    what was tried, with the outcome."""
    from scipy.signal import residue

    from ..analysis.closedloop import loop_polynomials
    from ..lti.tf import polymul_rows

    targets = problem.tracking_spec.step
    out = []
    g, f = design.controller_zpk, design.prefilter_zpk or ZPK.constant(1.0)
    for c in report.step_checks:
        if c.passed or not c.at_parameters:
            continue
        row = np.array([[c.at_parameters[k] for k in problem.plant.names]])
        where = ", ".join(f"{k} = {c.at_parameters[k]:.4g}"
                          for k in problem.plant.names
                          if problem.plant.parameters[problem.plant.names.index(k)].uncertain)
        text = f"{_miss_text(c)} for the plant {where or 'of the family'}"
        loops = loop_polynomials(problem, row, g)
        if c.kind == "step_final_value":
            text += (": the closed loops' DC gains differ from plant to plant more than the "
                     "settling band allows (the prefilter scales them all alike)"
                     + ("" if problem.controller.integrators else
                        "; the controller has no integrator ([controller] integrators = 1 "
                        "makes every final value 1; not tried)"))
            loops = None
        if loops is not None:
            num_l, den_l, _ = loops
            fn, fd = f.num_den()
            b = polymul_rows(num_l, fn[None, :])[0]
            a = np.append(polymul_rows(den_l + num_l, fd[None, :])[0], 0.0)
            r, p, _ = residue(np.trim_zeros(b, "f"), np.trim_zeros(a, "f"))
            final = float(np.real(np.sum(r[np.abs(p) < 1e-12])))
            live = (np.abs(p) >= 1e-12) & (p.real < 0)
            t_s = targets.settling_time
            if final != 0 and np.any(live):
                size = np.abs(r[live]) * (1 + (np.abs(p[live].imag) > 0)) / abs(final)
                at_ts = size * np.exp(p[live].real * t_s)
                k = int(np.argmax(at_ts if c.kind != "step_rise_time" else size))
                pole = p[live][k]
                num_p = problem.plant.polynomials(row)
                zero_text = ""
                if num_p is not None:
                    zeros = np.roots(np.trim_zeros(num_p[0][0], "f")) \
                        if np.count_nonzero(num_p[0][0]) > 1 else np.zeros(0)
                    near = zeros[np.abs(zeros - pole) < 0.5 * np.abs(pole)] if zeros.size \
                        else zeros
                    if near.size:
                        zero_text = (f", next to the plant zero at s = "
                                     f"{_root_text(near[np.argmin(np.abs(near - pole))])}")
                pole_text = _root_text(pole)
                own = f.poles.size and np.min(np.abs(f.poles - pole)) < 1e-6 * abs(pole)
                if own:
                    zero_text = ", the prefilter's own pole"
                text += (f": its slowest mode (a pole at s = {pole_text}"
                         f"{zero_text}) carries {100 * size[k]:.2g} % of the final value, "
                         f"decaying at {-pole.real:.3g} 1/s, so {100 * at_ts[k]:.2g} % is "
                         f"still left at {_seconds_text(t_s)} against the ±"
                         f"{100 * targets.settling_band:g} % band")
                if c.kind == "step_settling_time" and zero_text and not own:
                    text += ("; no prefilter removes it for every plant (the zero moves "
                             "with the parameters): settling in time needs the loop to "
                             "pull that pole onto its zero (more loop gain around "
                             f"{abs(pole):.3g} rad/s) or the mode faster")
        out.append(text)
    if tried:
        out.append("tried: " + "; ".join(tried))
    out.append("not tried: a larger [controller] structure, or looser targets")
    return out


def _root_text(r: complex) -> str:
    if abs(r.imag) < 1e-9 * max(1.0, abs(r)):
        return f"{r.real:.4g}"
    return f"{r.real:.4g} ± {abs(r.imag):.4g}j"


def _seconds_text(t: float) -> str:
    return f"{1e3 * t:.4g} ms" if t < 1 else f"{t:.4g} s"


def _others_fail(report: Report) -> bool | None:
    """None: certified; False: only step targets fail; True: something else fails."""
    if report.certified:
        return None
    return not report.only_step_targets_fail


def _on_targets(problem: Problem, res: Synthesis, opts: SynthOptions, say, budget: Budget,
                tried: list[str]) -> Synthesis:
    """``res`` (shaped on the means problem) verified on the problem itself; where only
    step targets fail, F shaped against them with G kept, and the better result."""
    timings = dict(res.timings)
    design = replace(res.design, extra=dict(res.design.extra))
    say("checking the step targets on the family's step responses (and over the "
        "parameter box) …")
    t0 = time.perf_counter()
    rep = _step_check(problem, design, opts, timings, say)
    budget.checked(time.perf_counter() - t0)
    out = replace(res, report=rep, timings=timings)
    if rep.certified or _others_fail(rep) is not False or res.design.prefilter_zpk is None:
        return out
    say("  missed: " + "; ".join(_miss_text(c) for c in rep.step_checks if not c.passed)
        + ": F shaped against the targets themselves, G kept")
    if budget.spent("prefilter against the step targets"):
        return out
    got = _shape_f_on_targets(problem, design, rep, opts, say, timings, tried, budget)
    if got is None:
        return out
    cand, cand_rep = got
    better = replace(out, design=cand, report=cand_rep, timings=timings)
    return better if _step_rank(better) < _step_rank(out) else out


def _prefilter_structures(problem: Problem, f: ZPK):
    """F's structure for the targets (that of the design's F), then one real zero and
    one real pole more (used where [prefilter] did not give F's structure)."""
    from .stepshape import structure_of

    base = structure_of(f)
    out = [(base, True)]
    grown = replace(base, real_zeros=base.real_zeros + 1, real_poles=base.real_poles + 1)
    out.append((grown, not problem.prefilter.given))
    return out


def _shape_f_on_targets(problem: Problem, design: Design, rep: Report, opts: SynthOptions,
                        say, timings: dict, tried: list[str], budget: Budget
                        ) -> tuple[Design, Report] | None:
    """F against the step targets with G kept (:mod:`qftsynth.synthesis.stepshape`), on the
    verified plants and then on those the box search adds; (design, report) of the
    best F found, verified, or None when the family cannot be simulated."""
    from .stepshape import StepCurves, shape_step_prefilter

    t0 = time.perf_counter()
    g = design.controller_zpk
    values = rep.parameters
    if rep.box is not None:  # the worst plants the box search found between the samples
        extra = [np.array([c.parameters[k] for k in problem.plant.names])
                 for c in rep.box.steps if c.parameters and not c.held]
        if extra:
            values = np.vstack([values] + [e[None, :] for e in extra])
    st = family_step_curves(problem, g, values)
    if st is None or st.plant_rows is None:
        return None
    curves = StepCurves(st.t, st.curves_y, st.final, np.asarray(st.plant_rows, int))
    best = None
    base = design.prefilter_zpk
    for k, (structure, usable) in enumerate(_prefilter_structures(problem, base)):
        if best is not None and budget.spent("prefilter against the step targets"):
            break
        try:
            start = base if k == 0 else _grown_start(base, structure)
            sp = shape_step_prefilter(curves, problem.tracking_spec.step,
                                      structure.as_controller(), start,
                                      prefilter_root_range(problem))
        except ValueError:
            continue
        verdict = "met with room" if sp.worst <= 0 else f"worst excess {sp.worst:+.2f} dB"
        say(f"  F of {structure.describe()} against the targets (each with "
            f"{100 * (1 - sp.room):g} % to spare, {sp.screened} plants screened, "
            f"{sp.evaluations} trials): {verdict}: F = {sp.zpk.describe()}")
        cand = Design(g, sp.zpk, problem=problem.name, name="synth",
                      extra=dict(design.extra))
        t1 = time.perf_counter()
        cand_rep = _step_check(problem, cand, opts, timings, say)
        budget.checked(time.perf_counter() - t1)
        label = (f"F of {structure.describe()} shaped against the targets: "
                 + ("certified" if cand_rep.certified else "; ".join(
                     _miss_text(c) for c in cand_rep.step_checks if not c.passed) or
                    "the targets hold, another spec fails"))
        if not usable:
            tried.append(label + " (not used: [prefilter] gives F's structure; "
                         "allowing it there would)")
            continue
        tried.append(label)
        if best is None or _rank_report(cand_rep, cand) < _rank_report(best[1], best[0]):
            best = (cand, cand_rep)
        if cand_rep.certified:
            break
    timings["prefilter against the step targets"] = \
        timings.get("prefilter against the step targets", 0.0) + time.perf_counter() - t0
    return best


def _grown_start(f: ZPK, structure) -> ZPK:
    """A start of the grown structure from ``f``: the extra zero and pole at ten times
    F's fastest root (the extra pair is then nearly a unit dipole)."""
    w = 10.0 * float(np.max(np.abs(np.concatenate([f.zeros, f.poles, [1.0]]))))
    z = np.concatenate([f.zeros, [-w]])
    p = np.concatenate([f.poles, [-1.2 * w]])
    return ZPK(f.gain * 1.2, z, p)


def _rank_report(rep: Report, design: Design) -> tuple:
    """Certified first; then a controller the search found before the stand-in G = 1;
    then the least summed excess [dB] of the failing rows, the fewest of them, khf."""
    failing = [c for c in rep.all_checks if c.counts and not c.passed]
    return (not rep.certified, not design.extra.get("controller_found", True),
            sum(max(0.0, min(c.worst_excess_db, 1e3)) for c in failing) + 1e3 * rep.n_unstable,
            len(failing) + rep.n_unstable, math.log10(abs(design.high_frequency_gain)))


def _step_check(problem: Problem, design: Design, opts: SynthOptions, timings: dict, say
                ) -> Report:
    """The whole certificate of ``design`` on the problem itself: dense check, box
    search, family step responses and the targets over the box."""
    t0 = time.perf_counter()
    rep = verify_continuous(problem, design, time_domain=False, n_jobs=opts.n_jobs,
                            box_search=False)
    rep = with_step_responses(problem, design, certify(problem, design, rep, opts, timings,
                                                        say))
    timings["verification"] = timings.get("verification", 0.0) + time.perf_counter() - t0
    return rep


def _step_rank(result: Synthesis) -> tuple:
    return _rank_report(result.report, result.design)


def has_step_targets(problem: Problem) -> bool:
    tracking = problem.tracking_spec
    return tracking is not None and tracking.step is not None
