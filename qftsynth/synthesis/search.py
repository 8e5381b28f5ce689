"""The search over structures and root boxes: the given structure, larger ones,
a wider box; where none certifies, the closest controller.

Takes: Problem and SynthOptions.  Returns: Synthesis.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ..analysis.certificate import Report
from ..analysis.check import (
    verify_continuous,
    with_step_responses,
)
from ..analysis.closedloop import (
    closed_loop_magnitudes,
    closed_loop_sigma,
    spec_excess,
    spec_keys,
    with_general,
)
from ..lti.tf import ZPK
from ..model.design import Design
from ..model.problem import ControllerStructure, Problem
from ..qft.templates import Templates
from .budget import Budget
from .certify import certify
from .globalstage import (
    GlobalOptions,
    global_stage,
    least_relaxation,
)
from .loopshape import LoopShapeOptions
from .options import Synthesis, SynthOptions
from .parametrization import Parametrization
from .prefiltering import prefilter_and_verify
from .prepare import nominal_check
from .rounds import run_once
from .structure import controller_signs, stability_poly

__all__ = ["search_structures"]


def search_structures(problem: Problem, opts: SynthOptions, say, budget: Budget) -> Synthesis:
    """The synthesis of the frequency-domain specs: two passes, a wider root box when
    the default one holds no controller, the closest controller when none is found."""
    result = _passes(problem, opts, say, budget)
    if result.design.extra.get("controller_found", True) or not result.rounds:
        return result
    d = opts.widen_root_decades
    if d <= 0 or problem.controller.root_range is not None or budget.spent("wider root box"):
        return _closest(problem, result, opts, say, budget)
    # no controller of the structure meets the bounds with its roots in the default
    # box: a loop that needs a root beyond it (the maglev's lead must reach past
    # 100·ω_max to cross over where its tracking spread at 0.1 rad/s asks) gets
    # one more search in a box a decade wider at each end, said as such
    lo, hi = problem.root_range
    wide = (lo / 10 ** d, hi * 10 ** d)
    say(f"no controller with its roots in [{lo:.4g}, {hi:.4g}] rad/s: searching again "
        f"in [{wide[0]:.4g}, {wide[1]:.4g}] rad/s")
    wider = replace(problem, controller=replace(problem.controller, root_range=wide))
    second = _passes(wider, opts, say, budget)
    for key, value in result.timings.items():
        second.timings[f"default root box: {key}"] = value
    second.design.extra["root_range_default"] = [lo, hi]
    if not second.design.extra.get("controller_found", False):
        second.diagnosis.append(f"the default root box [{lo:.4g}, {hi:.4g}] rad/s was "
                                "searched first: no controller there either")
        return _closest(wider, second, opts, say, budget)
    return second


def _least_excess(problem: Problem, structure: ControllerStructure, tpl: Templates, seed,
                  opts: SynthOptions) -> tuple[ZPK, float]:
    """G of ``structure`` that minimizes the worst excess [dB] of every spec over the
    design templates (tracking: the spread max|T|/min|T| against upper/lower, which
    no prefilter can change), every template plant's closed loop stable; a
    Nelder–Mead descent from the global stage's ``seed`` within the root box."""
    from scipy.optimize import minimize

    param = Parametrization(structure, seed.sign)
    lbx, ubx = param.bounds(*problem.root_range, LoopShapeOptions().zeta)
    lbx[0], ubx[0] = -12.0, 20.0
    omega, resp = tpl.omega, tpl.response
    shift = opts.stability_shift * float(problem.design_omega.min())
    specs = [(sp, sp.active(omega)) for sp in problem.specs]
    spread_room = {id(sp): 20 * np.log10(sp.upper_mag(omega) / sp.lower_mag(omega))
                   for sp, _ in specs if sp.kind == "tracking"}

    def worst(x: np.ndarray) -> float:
        g = param.to_zpk(np.clip(x, lbx, ubx))
        sigma = float(np.max(closed_loop_sigma(problem, tpl.parameters, g)))
        if not sigma < -shift:  # unstable (or nearly): worse than any excess
            return 1e3 + min(sigma + shift, 1e3)
        gw = g.freqresp(omega)[None, :]
        mags = closed_loop_magnitudes(resp, 1.0, gw, 1.0, spec_keys(problem.specs))
        with_general(mags, problem.specs, problem, tpl.parameters, omega, resp, 1.0, gw, 1.0)
        out = -np.inf
        for sp, active in specs:
            if not active.any():
                continue
            if sp.kind == "tracking":
                t = mags["T"][:, active]
                with np.errstate(divide="ignore"):
                    spread = 20 * np.log10(t.max(axis=0) / t.min(axis=0))
                out = max(out, float(np.max(spread - spread_room[id(sp)][active])))
            else:
                _, ex = spec_excess(sp, mags, None, omega)
                out = max(out, float(np.max(ex[:, active])))
        return out if np.isfinite(out) else 1e3

    x0 = np.clip(np.asarray(seed.x, float), lbx, ubx)
    at_x0 = worst(x0)
    res = minimize(worst, x0, method="Nelder-Mead",
                   options={"maxfev": 200 * x0.size, "xatol": 1e-4, "fatol": 1e-4})
    if res.fun < at_x0:
        return param.to_zpk(np.clip(res.x, lbx, ubx)), float(res.fun)
    return param.to_zpk(x0), float(at_x0)


def _closest(problem: Problem, result: Synthesis, opts: SynthOptions, say,
             budget: Budget) -> Synthesis:
    """No controller of the structure meets the bounds: the closest one the global
    stage finds (the least relaxation of the bounds it needs,
    :func:`qftsynth.synthesis.globalstage.least_relaxation`), verified, becomes the returned
    (uncertified) design, and the diagnosis says how far it is from the specs."""
    extra = dict(result.design.extra)
    if not opts.closest_controller or budget.spent("closest controller"):
        extra["diagnosis"] = result.diagnosis
        return replace(result, design=replace(result.design, extra=extra))
    t0 = time.perf_counter()
    structure = result.structure
    signs, _ = controller_signs(problem, structure)
    plant = stability_poly(problem, problem.plant.nominal_values(), structure)
    say("closest controller: screening the root box on the bounds relaxed by 1, 2, 4 … dB "
        "(bisected to 0.05 dB) for the least relaxation that admits one …")
    g_opts = GlobalOptions(n_points=opts.global_points, n_seeds=_CLOSEST_STARTS,
                           seed=opts.seed)
    shift = opts.stability_shift * float(problem.design_omega.min())
    nominal = nominal_check(problem)
    got = least_relaxation(structure, signs, result.bounds, plant, problem.root_range,
                           g_opts, zeta=LoopShapeOptions().zeta, shift=shift,
                           nominal=nominal)
    timings = dict(result.timings)
    diagnosis = list(result.diagnosis)
    if got is None:
        timings["closest controller"] = time.perf_counter() - t0
        diagnosis.append("no root set of the structure meets the bounds even relaxed by "
                         "64 dB")
        extra.update(diagnosis=diagnosis, timings_s=timings)
        return replace(result, design=replace(result.design, extra=extra),
                       diagnosis=diagnosis, timings=timings)
    relax_db, found = got
    seed = found.seeds[0]
    g0 = Parametrization(structure, seed.sign).to_zpk(np.asarray(seed.x, float))
    starts = list(found.seeds[:_CLOSEST_STARTS])
    if len(starts) < _CLOSEST_STARTS:
        # at the least relaxation the screen admits a sliver, often one root set:
        # the distinct sets of a screen relaxed _CLOSEST_MORE_DB more are starts too
        wider = global_stage(structure, signs, result.bounds, plant, problem.root_range,
                             replace(g_opts, margin_db=-(relax_db + _CLOSEST_MORE_DB),
                                     n_near=0),
                             zeta=LoopShapeOptions().zeta, shift=shift,
                             nominal=None if nominal is None else
                             nominal.relaxed(relax_db + _CLOSEST_MORE_DB))
        starts += list(wider.seeds[:_CLOSEST_STARTS - len(starts)])
    say(f"closest controller: the bounds relaxed by {relax_db:.2f} dB admit "
        f"{g0.describe()} ({20 * seed.log10_khf:.2f} dB); reshaping it"
        + (" and the next distinct root set" if len(starts) > 1 else "")
        + " for the least excess over the specs")
    # one local descent from each (the least excess of one depends on which of the
    # relaxed screen's sets came first, i.e. on the seed)
    g, worst = min((_least_excess(problem, structure, result.templates, s, opts)
                    for s in starts), key=lambda t: t[1])
    say(f"  least worst excess on the design templates {worst:+.3f} dB: {g.describe()}; "
        "verifying it")
    g_rep = verify_continuous(problem, Design(g, None, problem=problem.name, name="closest"),
                   time_domain=False, n_jobs=opts.n_jobs, box_search=False)
    design, report, f_fit = prefilter_and_verify(problem, g, (None, g_rep, []), opts,
                                                  timings, say)
    report = certify(problem, design, report, opts, timings, say)
    if opts.step_responses:
        if problem.tracking_spec is not None:
            say(f"step responses of the {report.n_plants} verified closed loops …")
        report = with_step_responses(problem, design, report)
    misses = [f"{c.spec} by {c.worst_excess_db:+.3f} dB at ω = {c.at_frequency:.4g} rad/s"
              for c in report.checks if not c.passed]
    if report.n_unstable:
        misses.append(f"stability: {report.n_unstable} of {report.n_plants} closed loops "
                      "unstable")
    diagnosis.append(
        f"the closest controller of the structure found (the QFT bounds admit a root set "
        f"of it only relaxed by {relax_db:.2f} dB; from there reshaped for the least worst "
        "excess over the specs on the design templates: a local search, no proof that "
        f"less cannot do) is the returned design, G = {g.describe()}; it misses "
        + ("; ".join(misses) if misses else "nothing on the sampled check") +
        ". A larger structure ([controller] max_order) or wider specs may meet them")
    timings["closest controller"] = time.perf_counter() - t0
    extra.update(diagnosis=diagnosis, timings_s=timings,
                 closest={"relaxation_db": relax_db, "least_excess_db": worst,
                          "misses": misses})
    design = Design(g, design.prefilter_zpk, problem=problem.name, name="synth", extra=extra)
    return replace(result, design=design, report=report, diagnosis=diagnosis,
                   timings=timings, prefilter_fit=f_fit)


# the closest controller is reshaped from this many of the relaxed screen's best
# distinct root sets, and the least worst excess kept
_CLOSEST_STARTS = 2


_CLOSEST_MORE_DB = 1.0


def _passes(problem: Problem, opts: SynthOptions, say, budget: Budget) -> Synthesis:
    """One synthesis, and (when its G certified but no prefilter fitted the band it
    leaves) a second one on a tracking band narrowed by ``retry_tracking_margin_db``;
    the better certified result."""
    first = run_once(problem, opts, say, budget)
    retry = opts.retry_tracking_margin_db
    # (step targets are not this pass's business: meet_step_targets narrows for them)
    if _frequency_certified(first.report) or not problem.has_tracking or \
            retry <= opts.tracking_margin_db or not opts.shape_f_with_g or \
            not first.rounds or first.rounds[-1].get("failures") != [] or \
            budget.spent("retry"):
        return first
    say(f"prefilter does not fit: shaping G again on a tracking band narrowed by {retry:g} dB")
    second = run_once(problem, replace(opts, tracking_margin_db=retry), say, budget)
    for key, value in first.timings.items():
        second.timings[f"first pass: {key}"] = value
    return second if _frequency_certified(second.report) else first


def _frequency_certified(report: Report) -> bool:
    """Certified but for step targets: every spec on the dense grid and the box, every
    closed loop stable."""
    return all(c.passed for c in report.checks) and report.n_unstable == 0 and \
        (report.box is None or report.box.held)
