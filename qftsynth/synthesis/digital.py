"""Sampled-data synthesis as a reduction: the problem mapped to its
w-plane equivalent, solved by the continuous synthesizer, the design
mapped back to z and checked there."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from ..analysis.digital import (
    closed_loop_dc,
    omega_mapper,
    verify_digital,
    w_problem,
    z_poles_max_ss,
)
from ..model.design import Design
from ..model.problem import Problem
from ..model.wplane import zpk_z_to_w


def _prefilter_on_targets(problem: Problem, design: Design, report, res, wp: Problem,
                          progress) -> tuple[Design, object] | None:
    """F(z) shaped against the step targets with G(z) kept
    (:func:`qftsynth.stepshape.shape_step_prefilter` on the hybrid simulation's
    responses with F = 1, F searched in w and mapped to z), verified in z; None when
    no responses can be simulated."""
    from ..analysis.simulate import hybrid_steps, step_horizon
    from ..model.wplane import zpk_w_to_z
    from .prefilter import prefilter_root_range
    from .stepshape import StepCurves, shape_step_prefilter, structure_of

    t = problem.digital.period
    g = design.controller_zpk
    values = report.parameters
    stable = np.flatnonzero(z_poles_max_ss(problem, values, g) < 1.0 - 1e-12)
    f_w = res.design.prefilter_zpk
    if stable.size == 0 or f_w is None:
        return None
    t_end = step_horizon(problem)
    n_k = max(2, int(math.ceil(t_end / t - 1e-9)))
    substeps = int(np.clip(math.ceil(2000 / n_k), 4, 20))
    final = closed_loop_dc(problem, values[stable], g, None)
    hs = hybrid_steps(problem, values[stable], g, None, t_end, final, substeps=substeps,
                      keep=stable.size, band=problem.tracking_spec.step.settling_band)
    curves = StepCurves(hs.t, hs.curves_y, final, stable, t, substeps)
    structure = structure_of(f_w)
    sp = shape_step_prefilter(curves, problem.tracking_spec.step, structure.as_controller(),
                              f_w, prefilter_root_range(wp),
                              to_filter=lambda fw: zpk_w_to_z(fw, t))
    if progress:
        verdict = "met with room" if sp.worst <= 0 else f"worst excess {sp.worst:+.2f} dB"
        progress(f"F(z) of {structure.describe()} against the step targets (G(z) kept, "
                 f"{sp.screened} plants screened, {sp.evaluations} trials): {verdict}; "
                 "verifying in z")
    cand = Design(g, sp.zpk, problem=problem.name, name="synth",
                  extra={**design.extra, "prefilter_against_step_targets": True},
                  sampling_period=t)
    rep = verify_digital(problem, cand)
    if progress:
        progress("sampled-data check in z: " + ("certified" if rep.certified else
                                                "NOT certified"))
    return cand, rep


def synthesize_digital(problem: Problem, options=None, progress=None):
    """G(z) (and F(z)) for a sampled problem, by the continuous synthesizer on its
    w-plane equivalent.

    The z-structure's r = (poles + integrators − zeros) factors (1 − wT/2) are
    folded into the w-plant (:func:`w_problem`), so the w-structure searched has
    the z counts, its khf K_w gives |G(−1)| = K_w·(T/2)^r, and every root the
    w-box allows maps inside the unit circle. F is fitted in w unfolded and maps
    to z by the same substitution (an F with more poles than zeros gets its
    surplus zeros at z = −1). The result is verified again in z
    (:func:`verify_digital`, box search included): that report is the one
    returned.
    """
    from ..model.problem import HandDesign
    from .bands import narrowed_for_targets
    from .options import SynthOptions

    t = problem.digital.period
    st = problem.controller
    fold = st.n_poles - st.n_zeros
    hands = tuple(HandDesign(h.name, zpk_z_to_w(h.controller, t, fold),
                             None if h.prefilter is None else zpk_z_to_w(h.prefilter, t),
                             h.discretize)
                  for h in problem.hand_designs)
    # the synthesizer spreads its design frequencies in ν (the w-plant does not roll
    # off: its bounds matter all the way up, where ω approaches π/T), and checks up
    # to 10^-4 below π/T (ν about 6,000·2/T); the final check in z goes to 10^-7
    wp = replace(w_problem(problem, fold=fold, nyquist_share=1.0 - 1e-4), hand_designs=hands)
    if progress:
        progress(f"digital controller at T = {t:g} s: synthesized on the w-plane equivalent "
                 "(until the check in z below, frequencies are ν = (2/T)·tan(ωT/2) and khf "
                 f"is K_w, |G(-1)| = K_w·(T/2)^{fold})")
    # step targets: G and F are shaped on the band derived from them, a spec of the
    # w-problem (their responses are simulated in z below, where the targets decide)
    steps = any(sp.derived_band for sp in wp.specs)
    means = replace(wp, specs=tuple(replace(sp, step=None, name=f"{sp.name} (derived band)")
                                    if sp.derived_band else sp for sp in wp.specs))
    opts = replace(options or SynthOptions(), step_responses=False)
    # step targets: F is shaped against them in z where the band's F does not fit,
    # before G and F are shaped together on the band (as for a continuous loop)
    t0 = time.perf_counter()
    out = _in_z(problem, wp, means, replace(opts, shape_f_with_g=not steps), fold, progress)

    def left() -> float | None:
        return None if not opts.time_limit else opts.time_limit - (time.perf_counter() - t0)

    # G shaped again on the band narrowed where a missed target says it matters (as for
    # a continuous loop: synth._meet_step_targets), each time F(z) against the targets
    shares: dict[str, float] = {}
    tracking_w = next((sp for sp in wp.specs if sp.derived_band), None)
    for _ in range(opts.step_rounds if steps else 0):
        rep = out.report
        missed = [c for c in rep.step_checks if not c.passed]
        budget_left = left()
        if rep.certified or not missed or not rep.only_step_targets_fail or \
                (budget_left is not None and budget_left < 0.25 * opts.time_limit):
            break
        band, shares = narrowed_for_targets(tracking_w, missed, shares)
        band = replace(band, name=f"{tracking_w.name} (derived band)")
        if progress:
            progress("step targets missed: G(z) shaped again on the derived band narrowed "
                     "(its shares " + ", ".join(f"{k[2:]} {v:g}" for k, v in shares.items()
                                                if v < 1.0) + ")")
        narrowed = replace(wp, specs=tuple(band if sp is tracking_w else sp for sp in wp.specs))
        again = _in_z(problem, wp, narrowed, replace(opts, shape_f_with_g=False,
                                                     time_limit=budget_left), fold, progress)
        if again.report.certified or _misses(again.report) < _misses(out.report):
            out = again
    if steps and not out.report.certified and opts.shape_f_with_g:
        budget_left = left()
        if budget_left is not None and budget_left < 0.25 * opts.time_limit:
            extra = dict(out.design.extra)
            extra["cut_short"] = [*extra.get("cut_short", []), "step targets"]
            extra["time_limit_reached"] = True
            return replace(out, design=replace(out.design, extra=extra))
        if progress:
            progress("step targets still missed: G and F shaped together on the derived band")
        again = _in_z(problem, wp, means, replace(opts, time_limit=budget_left), fold,
                      progress)
        if again.report.certified or (not out.report.certified and
                                      _misses(again.report) < _misses(out.report)):
            out = again
    return out


def _misses(report) -> tuple[int, float]:
    """(failing rows and unstable loops, their summed excess [dB]): lower is closer."""
    failing = [c for c in report.all_checks if c.counts and not c.passed]
    return (len(failing) + report.n_unstable,
            sum(max(0.0, min(c.worst_excess_db, 1e3)) for c in failing))


def _in_z(problem: Problem, wp: Problem, means: Problem, opts, fold: int, progress):
    """The w-plane synthesis of ``means``, its design mapped to z and verified there;
    where only step targets fail, F(z) shaped against them."""
    from ..model.wplane import nyquist_gain, zpk_w_to_z
    from .continuous import run_continuous

    t = problem.digital.period
    res = run_continuous(means, opts, progress)
    g = zpk_w_to_z(res.design.controller_zpk, t, fold)
    f = None if res.design.prefilter_zpk is None else zpk_w_to_z(res.design.prefilter_zpk, t)
    to_omega = omega_mapper(t)
    extra = dict(res.design.extra)
    khf = nyquist_gain(g)
    extra["khf_db"] = 20 * math.log10(khf) if khf > 0 else None
    extra["w_plane"] = {"khf_w": res.design.controller_zpk.gain, "fold": fold,
                        "root_range_w": extra.pop("root_range", None)}
    if "root_range_default" in extra:  # (the w-box was widened: both boxes are in ν)
        extra["w_plane"]["root_range_default_w"] = extra.pop("root_range_default")
    for key in ("design_frequencies", "design_frequencies_given"):
        if key in extra:
            extra[key] = [float(to_omega(w)) for w in extra[key]]
    extra["design_frequencies_added"] = {
        f"{why} (in w: ν = (2/T)·tan(ωT/2))": [float(to_omega(w)) for w in ws]
        for why, ws in extra.get("design_frequencies_added", {}).items()}
    design = Design(g, f, problem=problem.name, name="synth", extra=extra,
                    sampling_period=t)
    report = verify_digital(problem, design)
    if report.step_checks and f is not None and report.only_step_targets_fail:
        got = _prefilter_on_targets(problem, design, report, res, wp, progress)
        if got is not None and (got[1].certified or not report.certified and
                                sum(not c.passed for c in got[1].step_checks) <
                                sum(not c.passed for c in report.step_checks)):
            design, report = got
            extra = design.extra
    if progress:
        db = "-inf" if extra["khf_db"] is None else f"{extra['khf_db']:.2f}"
        verdict = "certified" if report.certified else "NOT certified"
        progress(f"sampled-data check in z: {verdict}, |G(-1)| = {khf:.6g} ({db} dB)")
    extra["certified"] = bool(report.certified)
    # (the w-plane synthesis's diagnosis is about its means problem: the z check decides)
    diagnosis = [] if report.certified else list(res.diagnosis)
    extra["diagnosis"] = diagnosis
    if not report.certified and not diagnosis:
        diagnosis.append("the design certified on the w-plane problem fails its check in z "
                         "(see the report)")
    bounds = res.bounds if res.bounds is None else replace(res.bounds,
                                                           omega=to_omega(res.bounds.omega))
    tpl = res.templates if res.templates is None else replace(res.templates,
                                                              omega=to_omega(res.templates.omega))
    return replace(res, design=design, report=report, diagnosis=diagnosis, bounds=bounds,
                   templates=tpl)
