"""The polish stage: G (and F) solved again on the sampled closed loop
(qftsynth.synthesis.polish.polish_on_samples), in rounds that add the
failing plants and frequencies the check finds, until it certifies.

Takes: Problem, structure, a start.  Returns: the polished Design and Report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..analysis.certificate import Report
from ..analysis.check import (
    verify_continuous,
    with_prefilter,
)
from ..analysis.worstcase import search_box
from ..model.design import Design
from ..model.problem import ControllerStructure, Problem
from ..qft.templates import Templates
from .budget import Budget
from .certify import box_additions, box_worst_omega
from .failures import (
    POLISH_TARGET_DB,
    PolishState,
    describe_failure,
    sample_failures,
    spec_failures,
)
from .loopshape import Candidate, LoopShapeOptions
from .options import SynthOptions
from .parametrization import DCParametrization, Parametrization
from .polish import Polished, PolishOptions, polish_on_samples
from .prefilter import fit_prefilter_grown, prefilter_root_range
from .prefiltering import clearance_text, refit_between_fit_points, say_grown
from .structure import dc_gain_box, stability_poly

__all__ = ["polish_design", "polish_check", "screen_rows"]


def polish_design(problem: Problem, structure: ControllerStructure, start: Candidate,
                       design: Design, certified: bool, tpl: Templates,
                       unstable_rows: list[np.ndarray], opts: SynthOptions, budget: Budget,
                       say, report: Report | None = None
                       ) -> tuple[Design, Report, Polished] | None:
    """Reshape G with every spec imposed on the sampled closed loops
    (:func:`~qftsynth.synthesis.polish.polish_on_samples`), refined by the dense check like the
    bound stage (each re-solve starts again from the same point, feasible for
    any sample), then fit F. Where F of the given structure does not fit, G and
    F are shaped together: from the polished G with the best-fitting F, else
    from ``design`` itself (certified, F included). Returns a certified result
    that beats ``design`` (lower khf, or certified where ``design`` is not), else
    None. ``report``, the dense check of ``start``'s G, gives the polish's first
    round its peaks within _NEAR_PEAK_DB of a limit (and its failing plants) to
    sample besides ``tpl``'s: where the start fails or nearly does, the polish
    would otherwise find them one round at a time."""
    param = Parametrization(structure, start.sign)
    # the bound stage's root range (a zero pushed to its top acts as a gain: khf
    # keeps falling as it moves out, so the range must be the same for both)
    lbx, ubx = param.bounds(*problem.root_range, LoopShapeOptions().zeta)
    x0 = start.x
    lbx, ubx = np.minimum(lbx, x0), np.maximum(ubx, x0)
    stab = [stability_poly(problem, problem.plant.nominal_values(), structure)] + \
        [stability_poly(problem, row, structure) for row in unstable_rows]
    state = PolishState.of(tpl, stab, opts, budget)
    if report is not None:
        sample_failures(problem, structure, report, state, opts, False, -_NEAR_PEAK_DB)
        state.screen = screen_rows(report)  # (the start's own dense check)
    khf0 = math.log10(abs(design.controller_zpk.gain)) if certified else math.inf
    room = opts.polish_tracking_margin_db
    got = _polish_rounds(problem, structure, start.sign, x0, lbx, ubx, room, state, opts,
                         say)
    if got is None:
        return None
    pol, g_rep = got
    if pol.log10_khf >= khf0 - 1e-4:
        # the design was certified on the samples only; where the box search finds it
        # failing between them, the polished one (box included) is the better even
        # a little above it: the certificate, not the path, decides
        held = search_box(problem, design, report).held \
            if design.prefilter_zpk is None and report is not None else \
            verify_continuous(problem, design, time_domain=False, n_jobs=opts.n_jobs).certified
        if held:
            say("  polish: no lower khf than the certified design")
            return None
        say(f"  polish: no lower khf ({20 * pol.log10_khf:.2f} dB) than the design "
            "certified on the samples, but that one fails the box search between them: "
            "the polished G goes on")
        khf0 = math.inf
    f = None
    f_fit = None
    if problem.has_tracking:
        f_fit = fit_prefilter_grown(problem, g_rep.omega, g_rep.spread.t_max,
                                    g_rep.spread.t_min, problem.prefilter, seed=opts.seed)
        say_grown(f_fit, say)
        say(f"  polish: {clearance_text(f_fit.clearance_db)}")
        f = f_fit.zpk
    cand = Design(pol.zpk, f, problem=problem.name, name="synth")
    # (without a prefilter the design is the polished G, which g_rep checked)
    rep = g_rep if f is None else with_prefilter(problem, cand, g_rep) or \
        verify_continuous(problem, cand, time_domain=False, n_jobs=opts.n_jobs, box_search=False)
    if f_fit is not None and not rep.n_unstable:
        cand, rep, f_fit = refit_between_fit_points(problem, cand, rep, f_fit, g_rep, opts,
                                                     say)
    # held only within tolerance_db (a fitted F a little outside the band) is not
    # held: CONTRACT's "<= 0 means held", and the box search asks it too
    # (dycops_dcmotor_fourth_order: F clearance -0.001 dB, tracking +0.0008 dB)
    strict = rep.certified and not spec_failures(problem, rep, tracking=True,
                                             tol=POLISH_TARGET_DB)
    if strict or (rep.certified and f_fit is None):
        say(f"  polished design certified on {rep.n_plants} plants × "
            f"{rep.omega.size} frequencies")
        return cand, rep, pol
    if f_fit is None or rep.n_unstable:
        return None
    if not opts.shape_f_with_g:
        # (the step targets decide F: the polished G with the band's best F, uncertified
        # on the band, goes on to the prefilter shaped against the targets)
        say("  polish: F does not fit the derived band; kept for the step targets")
        return cand, rep, pol
    # F of this structure does not fit the polished G's band: shape both together
    # (G's start has the band its spread leaves; F's start, the best fit in it)
    f_param = DCParametrization(f_fit.structure.as_controller())
    f_lo, f_hi = prefilter_root_range(problem)
    dc_box = dc_gain_box(problem, structure, state.values, room)
    if dc_box is None and problem.tracking_spec.band[0] < state.omega.min() and \
            g_rep.omega.min() < state.omega.min():
        # the band reaches below the sampled frequencies (towards DC): sample the
        # lowest verified frequency as well
        state.omega = np.union1d(state.omega, [g_rep.omega.min()])
        state.retemplate(problem, opts.n_jobs)
    found = None
    starts = [("the polished G", pol.x, f_fit.zpk)]
    if design.prefilter_zpk is not None:
        starts.append(("the certified design" if certified else "the bounds-stage G", x0,
                       design.prefilter_zpk))
    def attempt(xg, xf, lbf, ubf, best_log10):
        """Shape G and F from (xg, xf), refine; (design, report, Polished) when it
        certifies below ``best_log10``, else None."""
        got = _polish_rounds(problem, structure, start.sign, xg, np.minimum(lbx, xg),
                             np.maximum(ubx, xg), room, state, opts, say,
                             prefilter=(f_param, xf, lbf, ubf))
        if got is None or got[0].log10_khf >= best_log10 - 1e-4:
            return None
        pj = got[0]
        cand = Design(pj.zpk, pj.prefilter, problem=problem.name, name="synth")
        rep = verify_continuous(problem, cand, time_domain=False, n_jobs=opts.n_jobs,
                                box_search=False)
        if not rep.certified:
            return None
        say(f"  G and F certified on {rep.n_plants} plants × {rep.omega.size} "
            f"frequencies, khf {20 * pj.log10_khf:.2f} dB")
        return cand, rep, pj

    for label, xg, fz in starts:
        if found is not None:
            break  # (the second start is the fallback: each costs a time budget)
        try:
            xf = f_param.of(fz)
        except ValueError:
            continue  # that F has another structure (the default grew since)
        lbf, ubf = f_param.bounds(f_lo, f_hi)
        if dc_box is not None:
            lbf[0], ubf[0] = dc_box
            xf[0] = float(np.clip(xf[0], *dc_box))
        lbf, ubf = np.minimum(lbf, xf), np.maximum(ubf, xf)
        say(f"  polish: F does not fit; shaping G and F together from {label}")
        if budget.spent("joint G and F polish"):
            say("  time limit reached: G and F are not shaped together")
            break
        # the second start is a fallback from farther away: a quarter of the budget
        share = 1.0 if label == starts[0][0] else 0.25
        state.iterations = int(share * opts.polish_iterations)
        found = attempt(xg, xf, lbf, ubf, khf0)
        if found is not None and state.iterations > _FREE_F_AGAIN * opts.polish_iterations:
            # the refinement kept F fixed; with work left (same budget), free F once
            # more on every sample the refinement has gathered
            say("  polish: work budget left: G and F again, F free, from the certified "
                "design")
            # at most a quarter of the budget: an improvement is small when it comes
            # (fip_step's ran 189 s and ended 11 dB worse)
            state.iterations = min(state.iterations, opts.polish_iterations // 4)
            pj = found[2]
            again = attempt(pj.x, np.clip(pj.x_prefilter, lbf, ubf), lbf, ubf, pj.log10_khf)
            found = again or found
    return found


# A refinement round that corrects the last polish solution keeps every parameter
# within this much of it (log10 of a root or the gain, or ζ): a small correction
# is all it needs, and over the whole range IPOPT sometimes left for a far worse
# basin (toolbox_1 and fip_paper did, by 5 and 44 dB, while this was written)
_LOCAL_STEP = 0.1


_LOCAL_DB = 0.5  # ... when it fails by at most this much (no unstable closed loop)


@dataclass
class _Walk:
    """Where the polish's rounds go on from: the start of the next solve, whether it
    is confined to the step around it, the prefilter's state, and a certified result
    IPOPT left short of an optimum (gone on from) or one on the edge of its step
    whose dense check waits (its report None: :func:`_settled`)."""
    x0: np.ndarray
    prefilter: tuple | None
    local: bool = False  # re-solve within _LOCAL_STEP of the last solution
    near_only: bool = False  # ... and not again over the whole range when that fails
    kept: tuple | None = None  # (Polished, Report or None: its dense check deferred)
    chain: list = field(default_factory=list)  # every kept result, in order
    last: tuple | None = None  # the last round's (Polished, Report) of a dense check
    # IPOPT stopping short of the samples' limits (its iteration limit, a failed
    # restoration) says nothing of the problem: the polish goes on from there, or
    # starts again near the round's start, this many times (each a round, its
    # iterations from the budget), instead of ending on a rounding-level path
    # (toolbox_ex5_acc: its round-0 polish from the same G, the start moved by 10⁻⁶
    # relative, ends with an unstable nominal loop for 2 of 30 moves)
    restarts_left: int = 2

    def keep(self, result: tuple) -> None:
        """``result`` (its report None while its dense check is deferred) is the one to
        fall back on, and the walk goes on from its solution within its step."""
        self.kept = result
        self.chain.append(result)
        self.x0, self.local = result[0].x, True

    def go_on_from(self, pol: Polished, fix_f: bool = False) -> None:
        """The next round corrects ``pol`` within the step around it (F fixed at
        its solution with ``fix_f``)."""
        self.x0, self.local = pol.x, True
        if fix_f and self.prefilter is not None:
            self.prefilter = (self.prefilter[0], pol.x_prefilter, pol.x_prefilter,
                              pol.x_prefilter)


def _polish_rounds(problem: Problem, structure: ControllerStructure, sign: int,
                   x0: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, room: float,
                   state: PolishState, opts: SynthOptions, say,
                   prefilter: tuple | None = None) -> tuple[Polished, Report] | None:
    """Polish G (and F: ``prefilter`` = (DCParametrization, xf0, lbf, ubf)) and refine
    the sampled frequencies/plants until the dense check passes: of G alone (every
    non-tracking spec, the spread, stability), or of G and F (every spec).
    ``state`` carries the sampled frequencies, plants and stability plants between
    calls, and the budgets."""
    shift = opts.stability_shift * float(problem.design_omega.min())

    def solve(x_start, lo, hi, prefilter):
        return polish_on_samples(
            problem, structure, sign, x_start, state.tpl, state.stab, lo, hi,
            options=PolishOptions(margin_db=state.margin, tracking_margin_db=room,
                                  stability_shift=shift,
                                  max_iter=150 if prefilter is None else 300,
                                  max_iter_total=state.iterations,
                                  max_seconds=state.budget.left(),
                                  prune_db=opts.polish_prune_db,
                                  prune_far_db=opts.polish_prune_far_db, n_jobs=opts.n_jobs),
            shape_prefilter=prefilter, always=state.always, boundary_rows=state.n_grid)

    walk = _Walk(x0, prefilter)
    result = _walk_rounds(problem, structure, walk, solve, lbx, ubx, state, opts, say)
    return _settled(problem, walk, result, opts, say)


def _walk_rounds(problem: Problem, structure: ControllerStructure, walk: _Walk, solve,
                 lbx: np.ndarray, ubx: np.ndarray, state: PolishState, opts: SynthOptions,
                 say) -> tuple[Polished, Report | None] | None:
    """The rounds of :func:`_polish_rounds`: solve, check, sample what fails, until a
    result (its report None when it is a kept one whose dense check was deferred)."""
    for rnd in range(opts.polish_rounds):
        if state.iterations <= 0:
            say(f"  polish: work budget ({opts.polish_iterations} IPOPT iterations) spent")
            return walk.kept
        if state.budget.spent("polish"):
            say("  polish: time limit reached")
            return walk.kept
        pol, near, tried_near = _solve_round(walk, solve, lbx, ubx, state, rnd, say)
        if not pol.feasible:
            if _restart(walk, pol, tried_near, rnd, opts, say):
                continue
            return walk.kept
        with_f = walk.prefilter is not None
        design = Design(pol.zpk, pol.prefilter, problem=problem.name, name="synth")
        if _goes_on_unchecked(walk, pol, near, (lbx, ubx), state, opts, rnd):
            # a step that only leads to the next one: its screen decides, and its
            # dense check waits until a result needs it (qftex15's loop 1 walks 4
            # such steps, each dense check 1.2 s against its screen's 0.1 s)
            quick = screen_check(problem, design, state, opts)
            if not spec_failures(problem, quick, tracking=with_f, tol=POLISH_TARGET_DB):
                walk.keep((pol, None))
                where = "on the edge of its step" if pol.converged else \
                    f"where IPOPT stopped short ({pol.status})"
                say(f"  polish: holds on the screen's {quick.n_plants} plants {where}; going "
                    "on from there (its dense check deferred)")
                continue
            rep, screened = quick, True
        else:
            rep, screened = polish_check(problem, design, state, opts, with_f)
        if not screened:
            walk.last = (pol, rep)
        failures = spec_failures(problem, rep, tracking=with_f, tol=POLISH_TARGET_DB)
        if not failures:
            # the samples hold: search the parameter box between them (the dense
            # check searched it already)
            done, result = _held_on_samples(problem, structure, walk, pol, rep, design, near,
                                            (lbx, ubx), state, opts, rnd, say)
            if done:
                return result
            continue
        done, result = _failed_round(problem, structure, walk, pol, rep, design, failures,
                                     screened, state, opts, say)
        if done:
            return result
    return walk.kept


def _goes_on_unchecked(walk: _Walk, pol: Polished, near: tuple | None, box_range: tuple,
                       state: PolishState, opts: SynthOptions, rnd: int) -> bool:
    """Whether this round's solution, certified, would only be gone on from (IPOPT
    stopped short, or it lies on the edge of its step, and khf fell), so that its
    dense check can wait: there is a screen to check it on first, and a round
    after it."""
    return state.screen is not None and rnd + 1 < opts.polish_rounds and \
        (not pol.converged or _on_edge(pol, near, *box_range)) and \
        (walk.kept is None or pol.log10_khf < walk.kept[0].log10_khf - _GOING_ON)


def _on_edge(pol: Polished, near: tuple | None, lbx: np.ndarray, ubx: np.ndarray) -> bool:
    """The solution lies on a side of the step it was confined to that is not the
    root box's."""
    return near is not None and bool(np.any(
        ((pol.x <= near[0] + 1e-6) & (near[0] > lbx + 1e-6)) |
        ((pol.x >= near[1] - 1e-6) & (near[1] < ubx - 1e-6))))


def _settled(problem: Problem, walk: _Walk, result: tuple | None, opts: SynthOptions,
             say) -> tuple[Polished, Report] | None:
    """``result`` with its deferred dense check done. A kept step that fails it gives
    way to the one kept before it (checked the same way), or to the last round's
    dense-checked result where that is certified and lower: the lowest certified of
    the steps gone on from, as when every step was checked at once."""
    if result is None or result[1] is not None:
        return result
    with_f = walk.prefilter is not None
    last = walk.last
    last_ok = last is not None and last[1].certified and not spec_failures(
        problem, last[1], tracking=with_f, tol=POLISH_TARGET_DB)
    upto = next(i for i, r in enumerate(walk.chain) if r is result)
    for pol, rep in reversed(walk.chain[:upto + 1]):
        if last_ok and last[0].log10_khf <= pol.log10_khf:
            return last
        if rep is not None:
            return pol, rep
        design = Design(pol.zpk, pol.prefilter, problem=problem.name, name="synth")
        rep, _ = polish_check(problem, design, None, opts, with_f)
        fails = spec_failures(problem, rep, tracking=with_f, tol=POLISH_TARGET_DB)
        if rep.certified and not fails:
            say(f"  polish: the deferred dense check of the {20 * pol.log10_khf:.2f} dB step "
                "holds")
            return pol, rep
        say(f"  polish: the deferred dense check of the {20 * pol.log10_khf:.2f} dB step "
            "fails" + (": " + "; ".join(describe_failure(*f) for f in fails) if fails else
                       " (the box search)") + "; the step before it")
    return last


def _solve_round(walk: _Walk, solve, lbx: np.ndarray, ubx: np.ndarray, state: PolishState,
                 rnd: int, say) -> tuple[Polished, tuple | None, bool]:
    """One round's solve: within the step around the last solution where the walk is
    local (over the whole range again where that fails, unless it may not), else
    over the whole range. Returns the solution, the step it was confined to (None:
    the whole range) and whether the round solved within the step."""
    near = None  # the step around x0 this round's solution was confined to
    tried_near = walk.local  # (this round solved within the step, whatever came after)
    x0, prefilter = walk.x0, walk.prefilter
    if walk.local:
        near = (np.maximum(lbx, x0 - _LOCAL_STEP), np.minimum(ubx, x0 + _LOCAL_STEP))
        pol = solve(x0, *near, prefilter)
        if not pol.feasible and not walk.near_only:
            say("  polish: not met near the last solution; again over the whole range")
            state.iterations -= pol.iterations  # (both solves are the round's work)
            pol, near = solve(x0, lbx, ubx, prefilter), None
    else:
        pol = solve(x0, lbx, ubx, prefilter)
    walk.near_only = False
    state.iterations -= pol.iterations
    if pol.status == "Maximum_WallTime_Exceeded":
        state.budget.spent("polish")  # (IPOPT stopped at the user's limit)
    what = "" if prefilter is None else " (G and F)" if np.any(prefilter[2] < prefilter[3]) \
        else " (G, F fixed)"
    say(f"polish {rnd}{what}: {pol.n_points} sampled "
        f"points, khf {10 ** pol.log10_khf:.6g} ({20 * pol.log10_khf:.2f} dB), "
        f"{pol.status}, {pol.iterations} iterations, {pol.seconds:.1f} s")
    return pol, near, tried_near


def _restart(walk: _Walk, pol: Polished, tried_near: bool, rnd: int, opts: SynthOptions,
             say) -> bool:
    """A solve that did not meet the samples' limits: True when the walk goes on (from
    where IPOPT stopped, or from the round's start within a step of it)."""
    say(f"  polish: sampled constraints not met (slack {pol.max_violation_db:.3g} dB"
        + ("" if pol.nominal_stable else ", nominal loop unstable") + ")")
    if pol.converged or not walk.restarts_left or rnd + 1 >= opts.polish_rounds:
        return False  # (converged with slack: the samples' limits are not met)
    walk.restarts_left -= 1
    if pol.nominal_stable and pol.max_violation_db <= _LOCAL_DB:
        say(f"  polish: IPOPT stopped short ({pol.status}); going on from there")
        walk.x0, walk.local = pol.x, True
        if walk.prefilter is not None:
            walk.prefilter = (walk.prefilter[0], pol.x_prefilter) + tuple(walk.prefilter[2:])
        return True
    if not tried_near:
        # it wandered off (an unstable loop, or far outside the limits): from
        # the round's start again, confined to the step around it
        say(f"  polish: IPOPT stopped short ({pol.status}) far from the samples' "
            "limits; again from this round's start, within a step of it")
        walk.local = walk.near_only = True
        return True
    return False  # (confined to the step already)


def _held_on_samples(problem: Problem, structure: ControllerStructure, walk: _Walk,
                     pol: Polished, rep: Report, design: Design, near: tuple | None,
                     box_range: tuple, state: PolishState, opts: SynthOptions, rnd: int,
                     say) -> tuple[bool, tuple | None]:
    """A round whose design holds on the samples: the box search between them decides.
    Returns (True, the result) when the rounds end, (False, None) when they go on
    (with the plants and frequencies it found sampled too, or from this solution)."""
    with_f = walk.prefilter is not None
    box = rep.box if rep.box is not None else search_box(problem, design, rep)
    rows, omegas = box_additions(problem, box, with_f, POLISH_TARGET_DB)
    have = state.values
    always = state.always_rows()
    known = [int(np.flatnonzero(m)[0]) for m in
             (np.all(np.isclose(have, r[None, :]), axis=1) for r in rows) if m.any()]
    rows = [r for r in rows if not np.any(np.all(np.isclose(have, r[None, :]), axis=1))]
    new_known = np.setdiff1d(np.array(known, int), always)
    omegas = [w for w in omegas if np.min(np.abs(np.log(state.omega / w))) > 1e-9]
    if not rows and not omegas and not new_known.size:
        return _nothing_new_between(problem, walk, pol, rep, box, near, box_range, state,
                                    opts, rnd, say)
    # (a peak between the check frequencies, or a plant between the samples)
    say(f"  box search: exceeds between the samples (worst at ω = "
        f"{box_worst_omega(box):.4g} rad/s): {len(rows)} plants and {len(omegas)} "
        "frequencies sampled too")
    n_have = have.shape[0]
    if rows:
        state.values = np.vstack([have] + [r[None, :] for r in rows])
    state.always = np.union1d(np.union1d(always, new_known),
                              np.arange(n_have, n_have + len(rows))).astype(int)
    if omegas:
        state.omega = np.union1d(state.omega, omegas)
    if box.poles is not None and not box.poles.stable and rows:
        state.stab.append(stability_poly(problem, rows[-1], structure))
    state.retemplate(problem, opts.n_jobs)
    walk.go_on_from(pol, fix_f=with_f)
    return False, None


def _nothing_new_between(problem: Problem, walk: _Walk, pol: Polished, rep: Report, box,
                         near: tuple | None, box_range: tuple, state: PolishState,
                         opts: SynthOptions, rnd: int, say) -> tuple[bool, tuple | None]:
    """The box search found nothing to sample that is not sampled already: a small
    excess grows the margin, a failure ends the rounds, a solution IPOPT left short
    of an optimum (or on the edge of its step) is gone on from; else the result."""
    with_f = walk.prefilter is not None
    lbx, ubx = box_range
    worst = max((c.excess_db for c in box.specs), default=-math.inf)
    if 0.0 < worst <= _PEAK_GAP_DB and state.box_regrown < 2:
        # it fails by a little where it has sampled already (between
        # the sampled plants of a template's boundary): the margin
        # grows by that much and the polish goes on from here
        state.box_regrown += 1
        state.margin += worst
        say(f"  box search: exceeds by {worst:+.4f} dB where it has sampled "
            "already; the polish's margin grows by that much")
        walk.go_on_from(pol, fix_f=with_f)
        return False, None
    if box_additions(problem, box, with_f, problem.verification.tolerance_db)[0]:
        say("  polish: the box search fails where it has sampled already")
        # (a certified result gone on from beats one that fails)
        return True, walk.kept or (pol, rep)
    edge = _on_edge(pol, near, lbx, ubx)
    if (not pol.converged or edge) and rnd + 1 < opts.polish_rounds and \
            (walk.kept is None or pol.log10_khf < walk.kept[0].log10_khf - _GOING_ON):
        # certified where IPOPT stopped short (its iteration limit, a failed
        # restoration), or on the edge of the step it was confined to, not at
        # an optimum: go on from there while khf still falls
        # (toolbox_ex5_acc stopped at -73.50 dB for one seed, -73.61 for
        # another; from starts moved by 10⁻⁶ relative, at -69.46 dB on the
        # edge of its steps of 0.1 in log10 k, 2 dB, and at -68.87 dB where
        # IPOPT's restoration failed)
        walk.keep((pol, rep))
        say(f"  polish: certified where IPOPT stopped short ({pol.status}); "
            "going on from there" if not edge else
            "  polish: certified on the edge of its step; going on from there")
        return False, None
    return True, _lower(walk.kept, (pol, rep))


def _failed_round(problem: Problem, structure: ControllerStructure, walk: _Walk,
                  pol: Polished, rep: Report, design: Design, failures: list,
                  screened: bool, state: PolishState, opts: SynthOptions, say
                  ) -> tuple[bool, tuple | None]:
    """A round whose design fails the dense check (or its screen): what failed is
    sampled for the next round. Returns (True, the result) when nothing is left to
    sample, else (False, None) with the walk's next start set."""
    with_f = walk.prefilter is not None
    say("  fails: " + "; ".join(describe_failure(*f) for f in failures))
    worst_fail = max(f[1] for f in failures)
    if worst_fail <= _PEAK_GAP_DB:
        # a peak between the samples, next to them: the samples alone chase it
        # a round at a time as it moves (toolbox-1: +0.003, then +0.002 dB at
        # 190.4, then 189.3 rad/s); the margin grows by what it fell short
        state.margin += worst_fail
    if not sample_failures(problem, structure, rep, state, opts, with_f, POLISH_TARGET_DB):
        # nothing left to sample: a design held within tolerance_db is kept (on
        # the whole dense check, not only on its screen)
        if screened:
            rep, _ = polish_check(problem, design, None, opts, with_f)
        return True, (walk.kept if spec_failures(problem, rep, tracking=with_f) else
                      _lower(walk.kept, (pol, rep)))
    if with_f:
        # G and F together: go on from this round's solution with F fixed (F fits
        # there; the failures left between the samples are small, and G alone,
        # with its exact Hessian, corrects them in a fraction of the time)
        walk.go_on_from(pol, fix_f=True)
    elif not rep.n_unstable and max(f[1] for f in failures) <= _LOCAL_DB:
        # G alone, failing by a little: a small correction of this round's
        # solution (a re-solve from the first start, or over the whole range,
        # may wander to another basin)
        walk.x0, walk.local = pol.x, True
    else:
        walk.local = False
    return False, None


def polish_check(problem: Problem, design: Design, state: PolishState | None,
                 opts: SynthOptions, with_f: bool) -> tuple[Report, bool]:
    """The dense check of a polish round's design, box search included, and False;
    or, when it fails on the screen (``state.screen``: the plants where the last
    dense check was worst at some frequency), the screen's check and True. A round
    that still fails where the last one did costs a fraction of the dense check
    (toolbox-2: 0.03 s against 0.5 s, three rounds of four); a failure on the screen
    is one of the dense check (its plants are verification samples). Without
    ``state``: the dense check alone, recorded nowhere."""
    quick = screen_check(problem, design, state, opts)
    if quick is not None and spec_failures(problem, quick, tracking=with_f,
                                           tol=POLISH_TARGET_DB):
        return quick, True
    rep = verify_continuous(problem, design, time_domain=False, n_jobs=opts.n_jobs)
    if state is not None:
        state.screen = screen_rows(rep)
    return rep, False


def screen_check(problem: Problem, design: Design, state: PolishState | None,
                 opts: SynthOptions) -> Report | None:
    """The check of ``design`` on ``state.screen``'s plants only (no box search), or
    None without a screen."""
    rows = state.screen if state is not None else None
    if rows is None:
        return None
    return verify_continuous(problem, design, values=rows, time_domain=False,
                             n_jobs=opts.n_jobs, box_search=False)


# the screen is skipped when it would hold more than this share of the dense check's
# plants (it would save little)
_SCREEN_SHARE = 0.25


def screen_rows(rep: Report) -> np.ndarray | None:
    """Parameter rows of the plants where ``rep`` found a spec's worst case at some
    frequency (the spread's extremes, the unstable loops and the nominal too), or
    None when they are more than _SCREEN_SHARE of its plants."""
    idx = [c.worst_plant_by_frequency[np.isfinite(c.excess_by_frequency)]
           for c in rep.checks if c.worst_plant_by_frequency is not None]
    if rep.spread is not None:
        idx.append(rep.spread.t_rows.ravel())
    idx += [np.asarray(rep.unstable_indices, int), np.array([rep.nominal_index])]
    rows = np.unique(np.concatenate(idx).astype(int))
    if rows.size > _SCREEN_SHARE * rep.n_plants:
        return None
    return rep.parameters[rows]


# after a joint G and F polish certified with more than this share of its work budget
# left, F is freed once more
_FREE_F_AGAIN = 0.1875


# a certified polish left at IPOPT's iteration limit goes on while khf falls by more
# than this [log10] (0.01 dB)
_GOING_ON = 0.0005


def _lower(a: tuple | None, b: tuple) -> tuple:
    """Of two (Polished, Report) results, the one with the lower khf."""
    return b if a is None or b[0].log10_khf <= a[0].log10_khf else a


# a failure this small after a polish round grows the polish's margin by itself [dB]
_PEAK_GAP_DB = 0.02


# the polish's first round samples the start's excess peaks within this of a limit
# [dB] (constraint generation keeps the points that never bind out of its program)
_NEAR_PEAK_DB = 1.0
