"""The bound rounds: the loop-shaping NLP on the bounds, the dense check of G,
design frequencies and plants added where it fails, until G certifies; then
the polish and the prefilter (one structure, one root box).

Takes: Problem and SynthOptions.  Returns: Synthesis.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from ..analysis.certificate import Report
from ..analysis.check import (
    verify_continuous,
    with_step_responses,
)
from ..lti.tf import ZPK
from ..model.design import Design
from ..model.problem import ControllerStructure, Problem
from ..qft.bounds import Bounds
from ..qft.bounds import bounds as compute_bounds
from ..qft.templates import Templates
from ..qft.templates import templates as compute_templates
from .budget import Budget
from .certify import certify, round_diagnosis
from .failures import (
    below_design,
    describe_failure,
    failing_plants,
    failure_rank,
    failures_below,
    new_frequencies,
    spec_failures,
)
from .loopshape import (
    LoopShapeOptions,
    bound_fields,
    shape_loop,
)
from .options import Synthesis, SynthOptions
from .polish import Polished
from .polishrounds import polish_design
from .prefilter import PrefilterFit
from .prefiltering import prefilter_and_verify
from .prepare import (
    BoundStage,
    Prepared,
    global_start,
    hand_starts,
    hop_budget,
    prepare,
    refine_warm,
    roll_off,
    seed_candidate,
)
from .structure import stability_poly

__all__ = ["run_once"]


@dataclass
class _Rounds:
    """What the bound rounds carry from one round to the next."""
    tpl: Templates
    bnd: Bounds
    n_phase: int
    margin: float
    out: BoundStage
    hand: list
    extra_plants: list = field(default_factory=list)
    ranked: tuple | None = None  # (Candidate, Report, failures) ranked best so far
    warm: list = field(default_factory=list)
    restarted: bool = False
    rescreens: int = 0
    # polishes handed over from a bound round: a second one from a later round's G
    # where the first did not certify (it may have ended on a rounding-level path;
    # the refined bounds give another start, or another basin)
    handovers: int = 0
    fresh: bool = True  # this round starts from the global stage (round 0, or a restart)
    extended_low: bool = False  # bounds were added below the lowest design frequency
    low_note: tuple | None = None  # (lowest design frequency, lowest added, what failed)


@dataclass(frozen=True)
class _Context:
    """What every round of one structure reads."""
    problem: Problem
    prep: Prepared
    structure: ControllerStructure
    opts: SynthOptions
    budget: Budget
    timings: dict
    solver_stats: dict
    say: Callable[[str], None]
    checked: dict = field(default_factory=dict)  # the dense checks of G so far, by G


def _bound_rounds(problem: Problem, prep: Prepared, structure: ControllerStructure,
                  opts: SynthOptions, budget: Budget, timings: dict, solver_stats: dict,
                  say) -> BoundStage:
    """Stage 2: the NLP on the bounds from the global stage's seeds, verified
    densely; while something fails, add the worst frequencies and plants (the
    unstable ones get Routh conditions of their own) and solve again from the
    last solutions. A refinement that runs away (failures at ever higher
    frequencies while khf grows) gets the frequency range its failures reach
    and a fresh global stage, once; a second runaway ends the stage."""
    cx = _Context(problem, prep, structure, opts, budget, timings, solver_stats, say)
    bnd = roll_off(prep.bounds, problem, structure, prep.signs)
    st = _Rounds(prep.templates, bnd, bnd.phase_deg.size, opts.margin_db,
                 BoundStage(structure, None, None, [], prep.templates, bnd, [], []),
                 hand_starts(problem, structure, prep.signs))
    for rnd in range(opts.max_rounds):
        # (round 0 always runs: without it there is no design to return)
        if rnd > 0 and budget.spent("bound rounds"):
            say(f"time limit reached ({budget.seconds:g} s): bound rounds stop")
            break
        screened_now = st.fresh
        cands, stab = _round_search(cx, st, rnd)
        feas = _round_feasible(cx, st, cands, screened_now)
        info = {"round": rnd, "structure": structure.describe(),
                "frequencies": int(st.bnd.omega.size), "plants": int(st.tpl.n_plants),
                "stability_plants": len(stab), "starts": len(cands), "feasible": len(feas)}
        st.out.rounds.append(info)
        if not feas:
            if _none_feasible(cx, st, rnd, cands, screened_now, info):
                continue
            break  # (after round 0: the previous best is kept)
        checked = _check_round(cx, st, feas, info)
        if checked is None:
            break
        if not _refine(cx, st, checked, feas):
            break
    if st.ranked is not None:
        st.out.best, st.out.report, st.out.failures = st.ranked
    st.out.templates, st.out.bounds = st.tpl, st.bnd
    return st.out


def _round_search(cx: _Context, st: _Rounds, rnd: int) -> tuple[list, list]:
    """The loop-shaping NLP of one round: from the global stage's seeds (and the hand
    designs, the last round's solutions) on a fresh round, else from the last
    round's solutions; a wider search where no start is feasible. Returns the
    candidates and the stability polynomials they were solved with."""
    problem, structure, opts, prep = cx.problem, cx.structure, cx.opts, cx.prep
    stab = [stability_poly(problem, problem.plant.nominal_values(), structure)] + \
        [stability_poly(problem, row, structure) for row in st.out.unstable_rows]
    fields = bound_fields(st.bnd, phase_step_deg=opts.field_phase_step_deg, dilation_deg=0.0)
    t0 = time.perf_counter()
    search = partial(shape_loop, structure, prep.signs, fields, st.bnd.nominal_response, stab,
                     w_range=(problem.design_omega.min(), problem.design_omega.max()),
                     root_range=problem.root_range, progress=cx.say)
    ls_round = LoopShapeOptions(margin_db=st.margin, n_starts=opts.n_starts, seed=opts.seed,
                                n_jobs=opts.n_jobs, hops=opts.hops)
    fresh = st.fresh
    # a round after this one to run a fresh global stage in, and one of them left
    rescreen_left = st.rescreens < _RESCREENS and rnd + 1 < opts.max_rounds
    if st.fresh:
        g = _fresh_global_stage(cx, st)
        # the screen's nearest stabilizable sets (when it found no seed) only where
        # the spec brings no design of the structure: with the hand design's
        # basin among the starts, hops from theirs lose it (toolbox example 10,
        # 16 hops: 2 of 6 seeds end in a basin 23 dB higher; bench_hops.py)
        seeds = [(s.sign, s.x) for s in g.seeds] + st.warm + st.hand + \
            ([] if st.hand else [(s.sign, s.x) for s in g.near])
        # random starts and basin hopping only where the screen found few basins:
        # from elsewhere the NLP tends to exploit the gaps between the design
        # frequencies (a resonance there) and the dense check sends it back
        few = len(g.seeds) < 2
        # the best seed meets these bounds: a start far above it late is given up
        ref = min((s.log10_khf for s in g.seeds), default=None)
        # there the hops are the search: they go on while they find lower basins
        # (a patience of the same count, in solved hops) and half of them swap a
        # real root's slot with a complex pair's (LoopShapeOptions.hop_patience,
        # hop_swap): a fixed count of hops decided the basin by itself
        n_hops = hop_budget(opts.hops, structure) if few else 0
        cands = search(replace(ls_round, n_starts=opts.n_starts if few else 0,
                               hops=n_hops, hop_patience=n_hops,
                               hop_swap=0.5 if few else 0.0, seed=opts.seed + rnd),
                       warm=seeds, reference_log10=ref)
        st.fresh = False
    else:
        # (while a fresh global stage is left for a round whose warm starts all fail,
        # those still unfinished after LoopShapeOptions.first_iter iterations do not
        # go on: qftex15's loop 2, seed 2, spent 9.7 s there for none feasible)
        cands = search(replace(ls_round, n_starts=0, seed=opts.seed + rnd, hops=4,
                               max_iter=ls_round.first_iter if rescreen_left
                               else ls_round.max_iter),
                       warm=st.warm)
    if not any(c.feasible for c in cands) and not cx.budget.spent("bound rounds") and \
            (fresh or not rescreen_left):
        # hard problems (open-loop unstable plants, tight tracking) leave most
        # starts without a stabilizing gain: widen the search once. Where the
        # refined bounds cut every warm start off, a fresh global stage on them
        # comes first (_none_feasible), and the wider search only after it
        # (qftex15's loop 2, seed 2: 38 random starts and hops took 27.4 s there,
        # and a round more; the screen and its starts took 8.9 s, certified after
        # 83.0 s instead of 139.5; the 25 corpus problems never came here)
        n_more = 4 * max(opts.n_starts, 3) if rnd == 0 else max(opts.n_starts, 6)
        cx.say(f"  no feasible start: searching again from {n_more} fresh starts")
        cands += search(replace(ls_round, n_starts=n_more, seed=opts.seed + 1000 + rnd,
                                hops=2 * hop_budget(opts.hops, structure)))
    cx.timings["loop shaping"] = cx.timings.get("loop shaping", 0.0) + \
        time.perf_counter() - t0
    cx.solver_stats["starts"] += len(cands)
    cx.solver_stats["iterations"] += sum(c.iterations for c in cands)
    return cands, stab


def _fresh_global_stage(cx: _Context, st: _Rounds):
    """The global stage on the round's bounds, the spec's hand designs of this
    structure among its seeds (their root sets by the global stage's exact cost)."""
    problem, structure, opts = cx.problem, cx.structure, cx.opts
    g = global_start(problem, structure, cx.prep.signs, st.bnd, opts, cx.say,
                     min(st.margin, opts.margin_db))
    if st.hand:
        t0 = time.perf_counter()
        own = refine_warm(problem, structure, st.bnd, st.hand, opts,
                          min(st.margin, opts.margin_db))
        cx.say(f"  hand designs of this structure as starts: {len(st.hand)}, "
               f"{len(own)} with a feasible stabilizing gain on the bounds" +
               (f" (best {20 * own[0].log10_khf:.2f} dB)" if own else ""))
        g = replace(g, seeds=tuple(sorted(g.seeds + tuple(own), key=lambda d: d.log10_khf)),
                    seconds=g.seconds + time.perf_counter() - t0)
    st.out.globals.append(g)
    cx.timings["global stage"] = cx.timings.get("global stage", 0.0) + g.seconds
    return g


def _round_feasible(cx: _Context, st: _Rounds, cands: list, screened_now: bool) -> list:
    """The round's feasible candidates, lowest khf first; the global stage's seeds
    join them where the NLP lost every start or where a seed is far cheaper."""
    feas = sorted([c for c in cands if c.feasible], key=lambda c: c.log10_khf)
    structure = cx.structure
    if screened_now:
        pool = list(st.out.globals[-1].seeds)
    else:
        # the warm starts' root sets on the refined bounds, by the global
        # stage's exact cost (no smoothing)
        t0 = time.perf_counter()
        pool = refine_warm(cx.problem, structure, st.bnd, st.warm, cx.opts,
                           min(st.margin, cx.opts.margin_db))
        cx.timings["global stage"] = cx.timings.get("global stage", 0.0) + \
            time.perf_counter() - t0
    if not feas and pool and (screened_now or st.rescreens >= _RESCREENS):
        # the NLP on the smoothed bound fields lost every start, but each seed
        # meets the exact bounds with a stabilizing gain by construction: the
        # best goes on to the dense check and the polish (toolbox example 4's
        # seeds: 851 feasible root sets, no NLP start feasible)
        cx.say("  no NLP start feasible: going on from the global stage's best seeds")
        feas = [seed_candidate(structure, s, k) for k, s in enumerate(pool)]
    elif feas and pool:
        # a seed far cheaper than every NLP result: the smoothed fields (2°
        # phase cells) hide an allowed window of the exact bounds that the seed
        # uses (a narrow template's fine phase grid, Bounds.fine); it competes
        lead = [seed_candidate(structure, s, k) for k, s in enumerate(pool)
                if s.log10_khf < feas[0].log10_khf - _SEED_LEAD_DB / 20.0]
        if lead:
            cx.say(f"  the global stage's best seed ({20 * lead[0].log10_khf:.2f} dB) is "
                   f"{20 * (feas[0].log10_khf - lead[0].log10_khf):.2f} dB below the NLP's "
                   "best: the seeds compete")
            feas = sorted(lead + feas, key=lambda c: c.log10_khf)
    cx.solver_stats["feasible"] += len(feas)
    return feas


def _none_feasible(cx: _Context, st: _Rounds, rnd: int, cands: list, screened_now: bool,
                   info: dict) -> bool:
    """A round without a feasible candidate: True to go on (a fresh global stage on
    the refined bounds, or the bounds on a finer phase grid), False to stop."""
    say, opts = cx.say, cx.opts
    if not screened_now and st.rescreens < _RESCREENS:
        # the refined bounds cut off every warm start (the last G exploited a
        # gap between the design frequencies that the dense check found): a
        # fresh global stage on them
        st.rescreens += 1
        info["result"] = "no warm start met the refined bounds: a fresh global stage"
        say(f"round {rnd}: no warm start feasible; a fresh global stage on the "
            "refined bounds")
        st.fresh = True
        return True
    if st.ranked is None and st.n_phase < _FINER_PHASES * opts.n_phase:
        # nothing met the bounds yet: between phase nodes they forbid the union of
        # both nodes' sets, which can be more conservative than the problem's
        # room, and the margin may be more than it has (toolbox example 10's hand
        # design is forbidden by 0.035 dB on the 0.5° grid, allowed by 0.014 dB
        # on 0.125°): the same frequencies on a finer grid, a margin of
        # _FINER_MARGIN_DB, and a fresh global stage
        if cx.budget.spent("bound rounds"):
            info["result"] = "no start met the bounds; the time limit stopped the rounds"
            return False
        st.n_phase *= _FINER_PHASES
        st.margin = min(st.margin, _FINER_MARGIN_DB)
        info["result"] = f"no start met the bounds: bounds on {st.n_phase} phases"
        say(f"round {rnd}: no feasible start; bounds again on a {360 / st.n_phase:g}° "
            "phase grid and a fresh global stage")
        t0 = time.perf_counter()
        st.bnd = roll_off(compute_bounds(cx.prep.shaping, st.tpl, n_phase=st.n_phase,
                                         n_jobs=opts.n_jobs),
                          cx.problem, cx.structure, cx.prep.signs)
        cx.timings["bounds"] += time.perf_counter() - t0
        st.fresh = True
        return True
    info["result"] = "no start met the bounds at the design frequencies"
    say(f"round {rnd}: no feasible start ({len(cands)} starts)")
    if st.low_note is not None and st.ranked is not None:
        w_design, w_added, what = st.low_note
        st.out.diagnosis.append(
            f"below the lowest design frequency ({w_design:.3g} rad/s) the best "
            f"controller of the structure failed ({what}); with bounds added down "
            f"to {w_added:.3g} rad/s no controller of the structure met them (a fresh "
            f"global stage and {len(cands)} NLP starts): the specs ask more there "
            "than the structure gives in its root box (a tracking band that "
            "closes towards DC, a disturbance bound at low frequency); the design "
            "returned is the best one found before, and fails as listed")
    return False


def _verify_g(cx: _Context, cand) -> Report:
    """The dense check of G alone (no prefilter, no time domain, no box search); a G
    checked before in this stage (a round's best that the last round found too) is
    not checked again."""
    g = cand.zpk
    key = (float(g.gain), g.zeros.tobytes(), g.poles.tobytes())
    if key in cx.checked:
        return cx.checked[key]
    t0 = time.perf_counter()
    design = Design(cand.zpk, None, problem=cx.problem.name, name="synth")
    report = verify_continuous(cx.problem, design, time_domain=False, n_jobs=cx.opts.n_jobs,
                               box_search=False)
    cx.timings["verification"] = cx.timings.get("verification", 0.0) + \
        time.perf_counter() - t0
    cx.checked[key] = report
    return report


def _check_round(cx: _Context, st: _Rounds, feas: list, info: dict):
    """The round's best candidate checked densely; where it fails by little, the
    polish takes over (from it, or from the next distinct start). Returns the
    round's failing report and failures to refine on, or None when the rounds end
    (G certified, or the polish certified, or nothing left)."""
    say, opts, problem = cx.say, cx.opts, cx.problem
    best = feas[0]
    info["khf"] = float(10 ** best.log10_khf)
    say(f"round {info['round']}: {len(feas)}/{info['starts']} starts feasible, best khf "
        f"{10 ** best.log10_khf:.6g} ({20 * best.log10_khf:.2f} dB); verifying …")
    g_report = _verify_g(cx, best)
    failures = spec_failures(problem, g_report)
    info["failures"] = [f[0] for f in failures]
    info["failure_omega"] = _failure_frequency(failures)
    if st.ranked is None or failure_rank(failures, best) < failure_rank(st.ranked[2],
                                                                         st.ranked[0]):
        st.ranked = (best, g_report, failures)
    if not failures:
        say(f"  G certified on {g_report.n_plants} plants × {g_report.omega.size} "
            "frequencies")
        return None
    say("  fails: " + "; ".join(describe_failure(*f) for f in failures))
    start = (best, g_report) if _small_excess(g_report, failures, opts) else None
    if start is None and opts.polish and st.handovers < 2:
        # the best start is no optimum of the problem (its loop breaks far between
        # the design frequencies, or destabilizes plants of the family): the next
        # distinct feasible start may be a near one (toolbox_1 with a capped
        # barrier: 108.47 dB with 1,311 unstable loops, then 110.41 dB at +4.7 dB)
        nxt = next((c for c in feas[1:] if best.log10_khf + _DISTINCT < c.log10_khf
                    <= best.log10_khf + _NEXT_DB / 20.0), None)
        if nxt is not None:
            rep2 = _verify_g(cx, nxt)
            fail2 = spec_failures(problem, rep2)
            say(f"  the next start, {20 * nxt.log10_khf:.2f} dB: " +
                ("certified" if not fail2 else
                 "fails: " + "; ".join(describe_failure(*f) for f in fail2)))
            if failure_rank(fail2, nxt) < failure_rank(st.ranked[2], st.ranked[0]):
                st.ranked = (nxt, rep2, fail2)
            if not fail2:
                return None
            if _small_excess(rep2, fail2, opts):
                start = (nxt, rep2)
    if start is not None and opts.polish and st.handovers < 2:
        # close enough: the polish on the sampled loops refines from here (its
        # own rounds add the failing frequencies) faster than more bound rounds
        st.handovers += 1
        say("  small excess only: polishing from this G")
        t0 = time.perf_counter()
        cand, cand_report = start
        st.out.early = polish_design(problem, cx.structure, cand,
                                     Design(cand.zpk, None, problem=problem.name),
                                     False, st.tpl, st.out.unstable_rows, opts, cx.budget,
                                     say, report=cand_report)
        cx.timings["polish"] = cx.timings.get("polish", 0.0) + time.perf_counter() - t0
        if st.out.early is not None:
            st.ranked = (cand, st.out.early[1], [])
            return None
        say("  the polish did not certify: back to the bounds stage")
    return g_report, failures


def _refine(cx: _Context, st: _Rounds, checked: tuple, feas: list) -> bool:
    """The next round's frequencies, plants and stability constraints from the
    round's failures (a range below the design frequencies, a runaway's reach, a
    wider margin); False when the rounds stop here."""
    g_report, failures = checked
    say, opts, problem = cx.say, cx.opts, cx.problem
    new_w = new_frequencies(problem, g_report, st.bnd.omega, opts.max_new_frequencies)
    below = below_design(new_w, st.bnd.omega, opts.frequencies_per_decade)
    if below.size:
        # a failure below every design frequency: the loop is unbounded down
        # there, and one frequency a round only moves the failing peak within
        # that range (a low-frequency resonance of the controller, round after
        # round); bound the whole range down to it at once
        new_w = np.union1d(new_w, below)
        msg = (f"  failure below the lowest design frequency: {below.size} frequencies "
               f"down to {below.min():.3g} rad/s")
        if not st.extended_low:  # the landscape changed: look at the whole box again
            st.extended_low = st.fresh = True
            msg += " and a fresh global stage"
            st.low_note = (float(st.bnd.omega.min()), float(below.min()),
                           failures_below(problem, g_report, float(st.bnd.omega.min())))
        say(msg)
    rounds = st.out.rounds
    if _runaway(rounds):
        top = max(r["failure_omega"] for r in rounds[-3:])
        msg = (f"the refinement runs away: failures moved from "
               f"{rounds[-3]['failure_omega']:.4g} to {top:.4g} rad/s while khf grew "
               f"from {20 * math.log10(rounds[-3]['khf']):.2f} to "
               f"{20 * math.log10(rounds[-1]['khf']):.2f} dB")
        rounds[-1]["runaway"] = msg
        if st.restarted:
            say(f"  {msg} again: this structure stops here")
            st.out.diagnosis.append(msg + "; with the frequency range it needs and a fresh "
                                    "global stage it ran away again")
            return False
        # the loop needs bounds over the whole range its failures reach: a
        # frequency set up to a decade above them, and a fresh global stage
        st.restarted = True
        w_top = st.bnd.omega.max()
        reach = np.logspace(math.log10(w_top), math.log10(10.0 * top),
                            max(2, int(4 * math.log10(10.0 * top / w_top)) + 1))
        new_w = np.union1d(new_w, reach[1:])
        say(f"  {msg}: bounds up to {10 * top:.3g} rad/s and a fresh global stage")
        st.fresh = True
    new_rows = failing_plants(problem, g_report, st.tpl.parameters)[1]
    if g_report.n_unstable:
        worst = g_report.unstable_indices[np.argsort(
            -g_report.max_pole_real[g_report.unstable_indices])][:3]
        st.out.unstable_rows.extend(g_report.parameters[i] for i in worst)
    st.extra_plants.extend(new_rows)
    if not new_w.size and not new_rows and not g_report.n_unstable:
        if st.margin >= 1.0:
            say("  nothing left to refine")
            return False
        # the failure sits at a design frequency and a template plant: the
        # smooth bound field was not conservative enough there; widen the margin
        st.margin = min(1.0, 2.0 * st.margin)
        say(f"  failure at a design frequency: margin raised to {st.margin:.2f} dB")
    prep = cx.prep
    values_now = np.vstack([prep.values] + [r[None, :] for r in st.extra_plants]) \
        if st.extra_plants else prep.values
    t0 = time.perf_counter()
    st.tpl = compute_templates(problem, np.union1d(st.bnd.omega, new_w), values=values_now,
                               n_jobs=opts.n_jobs)
    st.bnd = roll_off(compute_bounds(prep.shaping, st.tpl, n_phase=st.n_phase,
                                     n_jobs=opts.n_jobs),
                      problem, cx.structure, prep.signs)
    cx.timings["bounds"] += time.perf_counter() - t0
    st.warm = [(c.sign, c.x) for c in feas[:3]]
    return True


# fresh global stages when the refined bounds cut off every warm start
_RESCREENS = 2


# a round whose best start fails by more than the polish takes checks its next
# distinct start (more than _DISTINCT [log10] above it, within _NEXT_DB [dB])
_DISTINCT = 0.0005


_NEXT_DB = 3.0


# when no start meets the bounds, they are computed again on this many times the phases
_FINER_PHASES = 4


_FINER_MARGIN_DB = 0.005


# a global-stage seed this much cheaper than every NLP result [dB] joins the candidates
_SEED_LEAD_DB = 1.0


def _small_excess(report: Report, failures: list, opts: SynthOptions) -> bool:
    """A dense check that fails by little enough for the polish to take over: no
    unstable closed loop, every excess within ``opts.polish_handover_db``."""
    return opts.polish and not report.n_unstable and \
        max(f[1] for f in failures) <= opts.polish_handover_db


def _failure_frequency(failures: list) -> float:
    """The highest frequency at which a spec fails (NaN when only stability of
    the family fails)."""
    ws = [f[2] for f in failures if np.isfinite(f[2])]
    return float(max(ws)) if ws else math.nan


def _runaway(rounds: list[dict]) -> bool:
    """Two successive rounds whose failures moved to a frequency at least 1.5×
    higher while khf grew by more than 1 dB each time."""
    last = [r for r in rounds[-3:] if "khf" in r and r.get("failures")]
    if len(last) < 3 or any(not np.isfinite(r.get("failure_omega", math.nan)) for r in last):
        return False
    return all(b["failure_omega"] >= 1.5 * a["failure_omega"] and
               20 * math.log10(b["khf"] / a["khf"]) > 1.0
               for a, b in zip(last[:-1], last[1:], strict=True))


def run_once(problem: Problem, opts: SynthOptions, progress: Callable[[str], None] | None,
              budget: Budget) -> Synthesis:
    """The method, stage by stage: prepare (templates, bounds) → for each structure:
    global stage and bound rounds → polish on the sampled loops → prefilter →
    certificate (dense check and worst case over the parameter box)."""
    say = progress or (lambda s: None)
    timings: dict[str, float] = {"loop shaping": 0.0, "verification": 0.0}
    solver_stats = {"starts": 0, "feasible": 0, "iterations": 0}
    t_start = time.perf_counter()
    prep = prepare(problem, opts, timings, say)
    stage = BoundStage(prep.structures[0], None, None, [], prep.templates, prep.bounds, [], [])
    rounds: list[dict] = []
    for structure in ([] if prep.hopeless else prep.structures):
        got = _bound_rounds(problem, prep, structure, opts, budget, timings, solver_stats, say)
        rounds += got.rounds
        if stage.best is None or (got.best is not None and failure_rank(got.failures, got.best)
                                  < failure_rank(stage.failures, stage.best)):
            stage = got
        if stage.certified or budget.spent("bound rounds"):
            break
        if structure is not prep.structures[-1]:
            say(f"structure {structure.describe()} not certified; trying a larger one")
    design, report, f_fit, pol = _finish(problem, prep, stage, opts, budget, timings, say)
    if opts.step_responses:
        t0 = time.perf_counter()  # the returned design's step responses, simulated once
        if problem.tracking_spec is not None:
            say(f"step responses of the {report.n_plants} verified closed loops …")
        report = with_step_responses(problem, design, report)
        timings["verification"] += time.perf_counter() - t0
    if pol is not None:
        solver_stats["polish_iterations"] = pol.iterations
    diagnosis = round_diagnosis(prep, stage, report, budget, pol is not None)
    timings["total"] = time.perf_counter() - t_start
    g = design.controller_zpk
    extra = {"certified": bool(report.certified), "structure": stage.structure.describe(),
             # False: no search found a controller; G = 1 stands in (the plant alone)
             "controller_found": stage.best is not None,
             "khf_db": 20 * math.log10(abs(g.gain)) if g.gain else None,
             "root_range": list(problem.root_range),
             "timings_s": timings, "solver": solver_stats, "rounds": rounds,
             "design_frequencies": [float(w) for w in stage.bounds.omega],
             "design_frequencies_given": [float(w) for w in problem.design_omega],
             "design_frequencies_added": {k: v for k, v in prep.omega_added.items() if v},
             "global_stage": [{"screened": gr.screened, "feasible": gr.feasible,
                               "best_db": gr.best_db, "seconds": gr.seconds}
                              for gr in stage.globals],
             "time_limit_s": budget.seconds, "cut_short": list(budget.cut),
             "template_plants": int(stage.templates.n_plants), "diagnosis": diagnosis}
    design = Design(g, design.prefilter_zpk, problem=problem.name, name="synth", extra=extra)
    return Synthesis(design=design, report=report, structure=stage.structure, rounds=rounds,
                     timings=timings, solver=solver_stats, diagnosis=diagnosis,
                     bounds=stage.bounds, templates=stage.templates, prefilter_fit=f_fit)


def _finish(problem: Problem, prep: Prepared, stage: BoundStage, opts: SynthOptions,
            budget: Budget, timings: dict, say
            ) -> tuple[Design, Report, PrefilterFit | None, Polished | None]:
    """Stages 3–5: polish on the sampled loops, prefilter, certificate."""
    if stage.early is not None:
        design, report, pol = stage.early
        return design, certify(problem, design, report, opts, timings, say), None, pol
    g = stage.best.zpk if stage.best is not None else ZPK(1.0)
    ranked = None if stage.best is None else (stage.best, stage.report, stage.failures)
    design, report, f_fit = prefilter_and_verify(problem, g, ranked, opts, timings, say)
    pol = None
    if opts.polish and stage.certified and not budget.spent("polish"):
        t0 = time.perf_counter()
        polished = polish_design(problem, stage.structure, stage.best, design,
                                      report.certified, stage.templates, stage.unstable_rows,
                                      opts, budget, say, report=stage.report)
        timings["polish"] = timings.get("polish", 0.0) + time.perf_counter() - t0
        if polished is not None:
            design, report, pol = polished
    return design, certify(problem, design, report, opts, timings, say), f_fit, pol
