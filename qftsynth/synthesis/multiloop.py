"""Sequential loop closing: a multi-loop problem with a diagonal controller designed
loop by loop by the SISO synthesizer, and certified on the multi-loop closed loop.

The reduction (Horowitz's sequential design, the QFT Toolbox's example 15):

1. **The order** of the loops: ``[loops] order``, or chosen here
   (:func:`choose_order`) and reported with its reason.
2. **Each loop in turn** is a SISO :class:`~qftsynth.Problem` whose plant is its
   :class:`~qftsynth.synthesis.mlequivalent.EquivalentPlant` (the loops designed
   so far closed, the others open) and whose specs are every multi-loop spec entry
   as a bound on that loop (:func:`qftsynth.synthesis.mlspecs.stage_specs`); the
   SISO synthesizer (:func:`qftsynth.synthesis.run.run_synthesis`: automatic loop
   shaping, polish, prefilter) designs g_k. A loop that cannot be designed after
   earlier ones is retried with the earlier loops redesigned on bounds tightened
   by ``RETRY_MARGINS_DB`` (said in the notes).
3. **The certificate**: diag(g) (and the prefilters, refitted on each tracked loop's
   final equivalent plant) verified on the multi-loop closed loop itself
   (:func:`qftsynth.analysis.multiloop.verify_multiloop`: dense grid, box search,
   eigenvalues of the multi-loop state matrix), never on the equivalent plants.
   Where it fails, the failing entries' bounds are tightened by their excess and
   the loops redesigned (said in the notes).

The objective is the sum of the loops' khf [dB] (CONTRACT §8); each loop's is
reported. A cascade (inner and outer loop on one actuator) is reduced by
:mod:`qftsynth.synthesis.cascade`.

Takes: MultiLoopProblem, SynthOptions.  Returns: :class:`MultiSynthesis`.

References
----------
Horowitz, I. (1979). Quantitative synthesis of uncertain multiple input-output
feedback system. Int. J. Control 30(1), 81-106.
Borghesani, C., Chait, Y., Yaniv, O. (2003). The QFT Frequency Domain Control
Design Toolbox for use with MATLAB, user's guide, example 15.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from ..analysis.check import verify_continuous
from ..analysis.mlcertificate import MultiLoopReport
from ..analysis.multiloop import verify_multiloop, with_time_responses
from ..lti.tf import ZPK
from ..model.design import MultiDesign
from ..model.multiloop import MultiLoopProblem
from ..model.problem import HandDesign, Problem
from .continuous import run_continuous
from .fixed import absorb_for_synthesis, with_fixed_part
from .mldiagnosis import diagnose_loops
from .mlequivalent import EquivalentPlant
from .mlspecs import StageSpecs, stage_specs
from .options import Synthesis, SynthOptions

__all__ = ["MultiSynthesis", "LoopDesign", "run_multiloop", "choose_order", "stage_problem",
           "RETRY_MARGINS_DB", "loop_options", "siso_synthesis", "cut_short_notes",
           "cut_short_extra", "overrun"]

#: the tightening [dB] of the earlier loops' bounds when a later loop cannot be designed
RETRY_MARGINS_DB = (0.0, 3.0, 6.0)
# rounds of tightening the entries the multi-loop check finds failing
_CHECK_ROUNDS = 2
# extra tightening [dB] beyond an entry's excess
_TIGHTEN_EXTRA_DB = 0.3
# an excess above this [dB] is not worth a redesign on tightened bounds
_MAX_TIGHTEN_DB = 20.0


@dataclass(frozen=True)
class LoopDesign:
    """One loop's design: its SISO synthesis and what its specs were.

    loop : zero-based; label : ``loop 1`` / ``outer`` …; synthesis : Synthesis of its
    SISO problem; problem : that Problem; lines : what each multi-loop entry became;
    attempt : the tightening of earlier loops' bounds it was designed with [dB].
    """

    loop: int
    label: str
    synthesis: Synthesis
    problem: Problem
    lines: tuple[str, ...] = ()
    attempt_db: float = 0.0

    @property
    def controller(self) -> ZPK:
        return self.synthesis.design.controller_zpk

    @property
    def khf_db(self) -> float:
        return self.synthesis.design.khf_db

    @property
    def certified(self) -> bool:
        return self.synthesis.certified


@dataclass
class MultiSynthesis:
    """Everything the multi-loop synthesizer did.

    Attributes
    ----------
    design : MultiDesign
    report : MultiLoopReport
        The certificate on the multi-loop closed loop.
    loops : list of LoopDesign
        In the order designed (the final attempt's).
    loop_order : tuple of int
    order_reason : str
    notes : list of str
        Redesigns and tightenings, in the order they happened.
    diagnosis : list of str
        Why the result is not certified (empty when it is).
    timings : dict
    method : str
        ``sequential`` or a cascade's ``inner first`` / ``outer first``.
    """

    design: MultiDesign
    report: MultiLoopReport
    loops: list[LoopDesign]
    loop_order: tuple[int, ...]
    order_reason: str
    notes: list[str] = field(default_factory=list)
    diagnosis: list[str] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    method: str = "sequential"

    @property
    def certified(self) -> bool:
        return self.report.certified

    @property
    def khf_db(self) -> tuple[float, ...]:
        return tuple(self.design.khf_db)


# -- the order ---------------------------------------------------------------------

def choose_order(problem: MultiLoopProblem) -> tuple[tuple[int, ...], str]:
    """The order the loops are designed in, and why.

    ``[loops] order`` when given. Otherwise the loop that must reach the highest
    frequency first (the top of the band where its diagonal output-disturbance
    specs ask |s_ii| < 1, i.e. where the loop must have gain: the fastest loop,
    Horowitz's rule), ties broken by the best pairing (|λ_ii − 1| smallest, λ the
    relative gain array of the nominal plant at the lowest design frequency), then
    by the loop number.
    """
    if problem.loop_order is not None:
        order = problem.loop_order
        return order, "as given in [loops] order"
    n = problem.n_loops
    w0 = float(problem.design_omega.min())
    p0 = problem.plant.response(problem.plant.nominal_values()[None, :], np.array([w0]))[0, 0]
    with np.errstate(all="ignore"):
        rga = np.real(p0 * np.linalg.inv(p0).T)
    lam = np.diag(rga)
    speed = [_bandwidth(problem, i) for i in range(n)]
    order = tuple(sorted(range(n), key=lambda i: (-speed[i], abs(lam[i] - 1.0), i)))
    parts = [f"loop {i + 1}: needs gain up to {_fmt_w(speed[i])} rad/s, λ{i + 1}{i + 1} = "
             f"{lam[i]:.3g}" for i in range(n)]
    return order, ("chosen: the fastest loop first (the highest frequency where its "
                   "sensitivity must be below 1), then the best paired (relative gain "
                   f"nearest 1 at {w0:g} rad/s); " + "; ".join(parts))


def _bandwidth(problem: MultiLoopProblem, i: int) -> float:
    """The highest frequency where a spec asks |s_ii| < 1 [rad/s] (0 if none)."""
    w = np.union1d(problem.design_omega, problem.check_omega)
    top = 0.0
    for sp in problem.specs:
        if sp.matrix == "S" and (i, i) in sp.entries:
            below = sp.spec.active(w) & (sp.spec.upper_mag(w) < 1.0)
            if below.any():
                top = max(top, float(w[below].max()))
    return top


def _fmt_w(w: float) -> str:
    return f"{w:.3g}" if w > 0 else "0 (no sensitivity spec below 1)"


# -- one stage ---------------------------------------------------------------------

def stage_problem(problem: MultiLoopProblem, k: int, designed: dict[int, ZPK],
                  pending: tuple[int, ...], *, prefilters: dict[int, ZPK] | None = None,
                  margin_db: float = 0.0, tighten: dict | None = None
                  ) -> tuple[Problem, StageSpecs]:
    """The SISO problem of loop k (its equivalent plant, the specs of
    :func:`~qftsynth.synthesis.mlspecs.stage_specs`, the loop's controller and
    prefilter structure, the hand designs' g_k as starts)."""
    stage = stage_specs(problem, k, tuple(designed), pending, margin_db=margin_db,
                        tighten=tighten)
    plant = EquivalentPlant(problem.plant, k, designed, stage.terms,
                            prefilters=prefilters, label=f"loop {k + 1}")
    prefilter = None
    if stage.has_tracking and problem.prefilters is not None and k in problem.tracking_loops:
        prefilter = problem.prefilters[problem.tracking_loops.index(k)]
    hands = []
    for h in problem.hand_designs:
        f = None
        if h.prefilters is not None and prefilter is not None:
            f = h.prefilters[problem.tracking_loops.index(k)]
        hands.append(HandDesign(h.name, h.controllers[k], f))
    siso = Problem(f"{problem.name} loop {k + 1}", plant, stage.specs, problem.design_omega,
                   check_omega=problem.check_omega, sampling=problem.sampling,
                   verification=problem.verification, controller=problem.controllers[k],
                   prefilter=prefilter, hand_designs=tuple(hands),
                   description=f"loop {k + 1} of {problem.name} on its equivalent plant",
                   source=problem.source)
    return siso, stage


def siso_synthesis(problem: Problem, opts: SynthOptions, say) -> Synthesis:
    """The SISO synthesis of one loop's problem: the continuous synthesizer, through the
    fixed-elements reduction when the loop's controller has fixed elements (what
    :func:`qftsynth.synthesis.run.run_synthesis` does for a continuous problem)."""
    if problem.controller.fixed is None:
        return run_continuous(problem, opts, say)
    shaped, shaped_opts = absorb_for_synthesis(problem, opts, say)
    return with_fixed_part(problem, run_continuous(shaped, shaped_opts, say), opts, say)


def loop_options(opts: SynthOptions, deadline: float | None, loops_left: int
                 ) -> SynthOptions:
    """The SISO options of one loop: an equal share of the time left."""
    if deadline is None:
        return replace(opts, start=None)
    left = max(5.0, deadline - time.perf_counter())
    return replace(opts, start=None, time_limit=left / max(1, loops_left))


# -- the synthesis ------------------------------------------------------------------

def run_multiloop(problem: MultiLoopProblem, options: SynthOptions | None = None,
                  progress: Callable[[str], None] | None = None) -> MultiSynthesis:
    """Synthesize a diagonal controller loop by loop and certify it on the multi-loop
    closed loop (module docstring). A cascade is
    :func:`qftsynth.synthesis.cascade.run_cascade`'s.

    Parameters
    ----------
    problem : MultiLoopProblem
    options : SynthOptions, optional
        As for a SISO synthesis; ``time_limit`` is the whole run's (each loop gets an
        equal share of what is left).
    progress : callable(str), optional

    Returns
    -------
    MultiSynthesis
    """
    if problem.cascade is not None:
        raise ValueError("a cascade is synthesized by qftsynth.synthesis.cascade.run_cascade")
    opts = options or SynthOptions()
    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    deadline = None if opts.time_limit is None else t0 + opts.time_limit
    order, reason = choose_order(problem)
    say(f"loop order {', '.join(str(i + 1) for i in order)}: {reason}")
    notes: list[str] = []
    tighten: dict = {}
    best = None
    for check_round in range(_CHECK_ROUNDS + 1):
        loops = _sequential(problem, order, opts, deadline, tighten, notes, say)
        design = _assemble(problem, loops, order, opts, say)
        say(f"multi-loop check of diag(g) on the closed loop itself (khf "
            f"{', '.join(f'{x:.2f}' for x in design.khf_db)} dB, sum "
            f"{sum(design.khf_db):.2f} dB) …")
        report = verify_multiloop(problem, design, time_domain=False)
        say(f"  {'CERTIFIED' if report.certified else 'NOT CERTIFIED'}")
        result = (loops, design, report)
        if best is None or _better(result, best):
            best = result
        if report.certified or check_round == _CHECK_ROUNDS or _out_of_time(deadline):
            break
        failing = _failing(problem, report)
        if not failing:
            break
        if max(failing.values()) > _MAX_TIGHTEN_DB:  # (no tightening closes that)
            notes.append(f"the multi-loop check failed by up to {max(failing.values()):.1f} dB "
                         f"({_failure_text(report)}): more than the {_MAX_TIGHTEN_DB:g} dB "
                         "that tightening the loops' bounds and designing again can close; "
                         "not tried")
            say(f"  {notes[-1]}")
            break
        for key, db in failing.items():
            tighten[key] = tighten.get(key, 0.0) + db + _TIGHTEN_EXTRA_DB
        text = ", ".join(f"{problem.specs[si].name} {_label(problem, si, e)} by "
                         f"{tighten[(si, e)]:.2f} dB" for si, e in failing)
        notes.append(f"the multi-loop check failed ({_failure_text(report)}): the failing "
                     f"entries' bounds tightened ({text}) and the loops redesigned")
        say(f"  {notes[-1]}")
    loops, design, report = best
    report = with_time_responses(problem, design, report)  # (for the figures)
    diagnosis = [] if report.certified else (diagnose_loops(problem, loops)
                                             + _diagnosis(problem, report, loops))
    notes += cut_short_notes(loops)
    late, late_extra = overrun(opts, t0)
    notes += late
    design = replace(design, extra={**design.extra, "certified": bool(report.certified),
                                    **cut_short_extra(loops), **late_extra,
                                    "notes": list(notes), "diagnosis": diagnosis,
                                    "loop_order_reason": reason,
                                    "khf_db_sum": float(sum(design.khf_db))})
    return MultiSynthesis(design, report, loops, order, reason, notes, diagnosis,
                          {"total": time.perf_counter() - t0})


def _sequential(problem: MultiLoopProblem, order: tuple[int, ...], opts: SynthOptions,
                deadline: float | None, tighten: dict, notes: list[str], say
                ) -> list[LoopDesign]:
    """Every loop in ``order``; when a later loop cannot be designed, the earlier ones
    again on bounds tightened by the next of :data:`RETRY_MARGINS_DB`."""
    best: list[LoopDesign] | None = None
    for attempt, margin in enumerate(RETRY_MARGINS_DB):
        designed: dict[int, ZPK] = {}
        prefilters: dict[int, ZPK] = {}
        loops: list[LoopDesign] = []
        failed_late = None
        for pos, k in enumerate(order):
            pending = tuple(order[pos + 1:])
            siso, stage = stage_problem(problem, k, designed, pending, prefilters=prefilters,
                                        margin_db=margin if pending else 0.0,
                                        tighten=tighten)
            loop_say = _prefixed(say, f"loop {k + 1}: ")
            loop_say(f"{len(siso.specs)} SISO specs on its equivalent plant"
                     + (f" (loops {', '.join(str(i + 1) for i in sorted(designed))} closed)"
                        if designed else " (the other loops open)")
                     + (f"; earlier-loop bounds {margin:g} dB tighter" if margin and pending
                        else ""))
            res = siso_synthesis(siso, loop_options(opts, deadline, len(order) - pos),
                                 loop_say)
            siso.plant.release()
            loop = LoopDesign(k, f"loop {k + 1}", res, siso, stage.lines, margin)
            loops.append(loop)
            loop_say(f"khf {loop.khf_db:.2f} dB, "
                     + ("certified on its bounds" if loop.certified else
                        "NOT certified on its bounds"))
            designed[k] = loop.controller
            if res.design.prefilter_zpk is not None:
                prefilters[k] = res.design.prefilter_zpk
            if not loop.certified and pos > 0:
                failed_late = k
                break
        if best is None or _loops_better(loops, best, len(order)):
            best = loops
        if failed_late is None or attempt == len(RETRY_MARGINS_DB) - 1 or \
                _out_of_time(deadline):
            if failed_late is not None:
                notes.append(f"loop {failed_late + 1} could not be designed even with the "
                             "earlier loops' bounds "
                             f"{margin:g} dB tighter" + ("" if not _out_of_time(deadline)
                                                         else " (time limit reached)"))
            break
        nxt = RETRY_MARGINS_DB[attempt + 1]
        notes.append(f"loop {failed_late + 1} could not be designed after loop(s) "
                     f"{', '.join(str(i + 1) for i in order[:order.index(failed_late)])}: "
                     f"those redesigned with their bounds {nxt:g} dB tighter (more margin "
                     "for the loops after them)")
        say(notes[-1])
    if len(best) < len(order):  # the loops not reached: designed anyway, for a result
        designed = {lp.loop: lp.controller for lp in best}
        for pos in range(len(best), len(order)):
            k = order[pos]
            siso, stage = stage_problem(problem, k, designed, tuple(order[pos + 1:]),
                                        tighten=tighten)
            res = siso_synthesis(siso, loop_options(opts, deadline, len(order) - pos),
                                 _prefixed(say, f"loop {k + 1}: "))
            siso.plant.release()
            best.append(LoopDesign(k, f"loop {k + 1}", res, siso, stage.lines))
            designed[k] = best[-1].controller
    return best


def _loops_better(a: list[LoopDesign], b: list[LoopDesign], n: int) -> bool:
    """More loops designed and certified on their bounds, then the lower khf sum."""
    def key(loops):
        ok = sum(lp.certified for lp in loops)
        return (-(len(loops) == n and ok == n), -ok, sum(lp.khf_db for lp in loops))
    return key(a) < key(b)


def _assemble(problem: MultiLoopProblem, loops: list[LoopDesign], order: tuple[int, ...],
              opts: SynthOptions, say) -> MultiDesign:
    """diag(g) in loop order; the prefilters refitted for the final loops: each tracked
    loop's F fitted in the band its g leaves on its equivalent plant with every other
    loop closed (the loops after it changed what it sees)."""
    by_loop = {lp.loop: lp for lp in loops}
    controllers = tuple(by_loop[i].controller for i in range(problem.n_loops))
    prefilters = None
    if problem.has_tracking:
        prefilters = tuple(_final_prefilter(problem, i, controllers, by_loop[i], opts, say)
                           for i in problem.tracking_loops)
    extra = {"loops": [_loop_extra(lp) for lp in loops]}
    return MultiDesign(controllers, prefilters, order, problem=problem.name, name="synth",
                       extra=extra)


def _final_prefilter(problem: MultiLoopProblem, i: int, controllers: tuple[ZPK, ...],
                     loop: LoopDesign, opts: SynthOptions, say) -> ZPK:
    """F_i for t_ii with every other loop closed: t_ii = q·g_i/(1 + q·g_i) on loop i's
    equivalent plant with the other loops closed, so the SISO prefilter fit applies."""
    from .prefiltering import prefilter_and_verify

    designed = {j: g for j, g in enumerate(controllers) if j != i}
    siso, _ = stage_problem(problem, i, designed, ())
    if not siso.has_tracking:
        return loop.synthesis.design.prefilter_zpk or ZPK.constant(1.0)
    say(f"loop {i + 1}: prefilter refitted with every other loop closed")
    g = controllers[i]
    rep = verify_continuous(siso, _siso_design(siso, g), box_search=False,
                            time_domain=False)
    design, _, _ = prefilter_and_verify(siso, g, (None, rep), opts, {"verification": 0.0},
                                        _prefixed(say, f"loop {i + 1}: "))
    return design.prefilter_zpk or loop.synthesis.design.prefilter_zpk or ZPK.constant(1.0)


def _siso_design(problem: Problem, g: ZPK):
    from ..model.design import Design

    return Design(g, None, problem=problem.name, name="synth")


def _loop_extra(loop: LoopDesign) -> dict:
    d = loop.synthesis.design
    return {"loop": loop.loop + 1, "label": loop.label, "khf_db": d.khf_db,
            "certified_on_its_bounds": bool(loop.certified),
            "structure": loop.synthesis.structure.describe(),
            "root_range": d.extra.get("root_range"),
            "earlier_loops_tightened_db": loop.attempt_db, "specs": list(loop.lines)}


def _better(a, b) -> bool:
    """Certified first, by the lower khf sum; the others by their worst excess."""
    def key(r):
        report = r[2]
        if report.certified:
            return (0, sum(r[1].khf_db))
        worst = max([c.worst_excess_db for c in report.checks] + [0.0])
        return (1, (0.0 if report.stability.stable else 1e6) + worst)
    return key(a) < key(b)


def _failing(problem: MultiLoopProblem, report: MultiLoopReport) -> dict:
    """(spec index, entry) -> excess [dB] of every failing entry row (sampled or box)."""
    out: dict = {}
    tol = problem.verification.tolerance_db
    for c, ref in zip(report.checks, report.refs, strict=True):
        if ref.entry is not None and c.worst_excess_db > tol and math.isfinite(
                c.worst_excess_db):
            out[(ref.spec, ref.entry)] = float(c.worst_excess_db)
    if report.box is not None:
        for c, ref in zip(report.box.specs, report.refs, strict=True):
            if ref.entry is not None and not c.held and math.isfinite(c.excess_db):
                out[(ref.spec, ref.entry)] = max(out.get((ref.spec, ref.entry), 0.0),
                                                 float(c.excess_db))
    return out


def _label(problem: MultiLoopProblem, si: int, entry) -> str:
    from ..model.multiloop import entry_label

    return entry_label(problem.specs[si].kind, entry)


def _failure_text(report: MultiLoopReport) -> str:
    bad = [f"{c.spec} {c.worst_excess_db:+.2f} dB" for c in report.checks if not c.passed]
    if not report.stability.stable:
        bad.append(f"{report.stability.n_unstable} unstable closed loops")
    if report.box is not None and not report.box.held:
        bad.append("the box search found a worse case")
    return ", ".join(bad) or "see the report"


def _diagnosis(problem: MultiLoopProblem, report: MultiLoopReport,
               loops: list[LoopDesign]) -> list[str]:
    out = []
    for lp in loops:
        if not lp.certified:
            out.append(f"{lp.label}: no controller of the structure "
                       f"{problem.controllers[lp.loop].describe()} met its bounds"
                       + (f" ({'; '.join(lp.synthesis.diagnosis)})"
                          if lp.synthesis.diagnosis else ""))
    out.append(f"the multi-loop check fails: {_failure_text(report)}")
    return out


def cut_short_notes(loops: list[LoopDesign]) -> list[str]:
    """A note per loop whose SISO synthesis its share of the time limit cut short (its
    result then depends on the machine's speed and load)."""
    out = []
    for lp in loops:
        cut = lp.synthesis.cut_short
        if cut:
            out.append(f"{lp.label}: its share of the time limit cut short "
                       f"{', '.join(cut)} (a longer --time-limit may do better)")
    return out


def overrun(opts: SynthOptions, t0: float) -> tuple[list[str], dict]:
    """A note and design.json's ``time_limit_exceeded_s`` when the run took longer than
    its ``time_limit`` (the loops' syntheses and the final check finish the stage
    they are in, so a short limit can be overrun several times over); nothing
    otherwise. The result then depends on the machine's speed and load."""
    elapsed = time.perf_counter() - t0
    if opts.time_limit is None or elapsed <= opts.time_limit:
        return [], {}
    return ([f"the run took {elapsed:.0f} s against its time limit of {opts.time_limit:g} s: "
             "each loop got a share of the limit, but a stage once started (bounds, an "
             "NLP start, a dense check, the final multi-loop check) runs to its end; the "
             "result depends on the machine's speed and load (--time-limit 0: none)"],
            {"time_limit_exceeded_s": float(elapsed), "time_limit_reached": True})


def cut_short_extra(loops: list[LoopDesign]) -> dict:
    """design.json's ``cut_short``: the stages cut short per loop label (absent when
    no loop reached its share of the time limit)."""
    cut = {lp.label: lp.synthesis.cut_short for lp in loops if lp.synthesis.cut_short}
    return {"cut_short": cut, "time_limit_reached": True} if cut else {}


def _out_of_time(deadline: float | None) -> bool:
    return deadline is not None and time.perf_counter() > deadline


def _prefixed(say, prefix: str):
    return lambda s: say(prefix + s)
