"""Automatic synthesis: G by loop-shaping NLP, refined to a certificate; F fitted.

Pipeline: templates and bounds at the design frequencies → loop-shaping NLP
from several starts (:mod:`qftsynth.synthesis.loopshape`) → dense verification of G
(every non-tracking spec, the tracking spread, the closed-loop stability of
every verified plant) → while something fails, add the worst frequencies and
plants (unstable plants get Routh conditions of their own) and re-solve,
warm-started → prefilter fitted inside the admissible band
(:mod:`qftsynth.synthesis.prefilter`) → final verification (CONTRACT §2 certificate).

Takes: Problem.  Returns: :class:`Synthesis` (``synthesize`` returns its Design).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from ..analysis.certificate import Report, step_figure_text
from ..analysis.check import (
    family_step_curves,
    verify_continuous,
    with_prefilter,
    with_step_responses,
)
from ..analysis.closedloop import (
    SPEC_KEY,
    closed_loop_magnitudes,
    closed_loop_sigma,
    spec_excess,
    spec_keys,
    with_general,
)
from ..analysis.worstcase import box_notes, search_box
from ..lti.nyquist import NyquistPlant
from ..lti.poly import pade_coefficients, trailing_zeros
from ..lti.tf import ZPK
from ..model.design import Design
from ..model.measured import MeasuredPlant
from ..model.problem import ControllerStructure, Problem, Spec
from ..model.steptargets import derive_tracking_models
from ..qft.bounds import Bounds
from ..qft.bounds import bounds as compute_bounds
from ..qft.templates import Templates, plant_samples
from ..qft.templates import templates as compute_templates
from .globalstage import (
    GlobalOptions,
    GlobalResult,
    NominalCheck,
    global_stage,
    least_relaxation,
    refine_seeds,
)
from .loopshape import (
    Candidate,
    DCParametrization,
    LoopShapeOptions,
    Parametrization,
    Polished,
    bound_fields,
    polish_on_samples,
    shape_loop,
)
from .options import Synthesis, SynthOptions
from .prefilter import PrefilterFit, fit_prefilter, fit_prefilter_grown, prefilter_root_range

__all__ = ["run_continuous", "design_frequencies", "narrowed_for_targets"]


@dataclass(frozen=True)
class _NarrowedTracking(Spec):
    """A tracking spec whose band [lower, upper] is narrowed by ``margin_db`` (split
    between both sides), never by more than 40 % of its width at that frequency."""

    margin_db: float = 0.0

    def _raw(self, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(upper, lower) before the margin: the spec's own models."""
        return Spec.upper_mag(self, omega), Spec.lower_mag(self, omega)

    def _shrink(self, omega: np.ndarray) -> np.ndarray:
        up, lo = self._raw(omega)
        width = 20 * np.log10(up / lo)
        m = np.minimum(self.margin_db, 0.4 * np.maximum(width, 0.0))
        return 10.0 ** (m / 40.0)

    def upper_mag(self, omega):
        return self._raw(omega)[0] / self._shrink(omega)

    def lower_mag(self, omega):
        return self._raw(omega)[1] * self._shrink(omega)


@dataclass(frozen=True)
class _StepNarrowed(_NarrowedTracking):
    """A tracking band narrowed where a missed step target says it matters, always
    inside the spec's own band (so a design meeting it meets the spec's).

    In dB about the band's centre line c(ω) with half-width h(ω), the new band is
    [c − s_lo·h, c + s_up·h], where each side keeps the share
    s(ω) = Π (1 − (1 − q)·w(ω)) of the factors below, w(ω) = 1/(1 + (ω/ω_e)⁴)
    fading the narrowing out above its edge ω_e:

    - ``q_settle`` both sides, up to ω_e = ω_n of the upper model (slow tails
      and a late settling are a low-frequency matter);
    - ``q_upper`` the upper side, up to 2·ω_n (overshoot is the peak of |F·T|);
    - ``q_lower`` the lower side, up to 2·ω_n (a slow rise is a low lower side).
    """

    q_settle: float = 1.0
    q_upper: float = 1.0
    q_lower: float = 1.0
    omega_n: float = 1.0

    def _raw(self, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        omega = np.asarray(omega, dtype=float)
        up, lo = np.log(Spec.upper_mag(self, omega)), np.log(Spec.lower_mag(self, omega))
        c, h = (up + lo) / 2.0, np.maximum((up - lo) / 2.0, 0.0)

        def fade(q: float, edge: float) -> np.ndarray:
            return 1.0 - (1.0 - q) / (1.0 + (omega / edge) ** 4)

        settle = fade(self.q_settle, self.omega_n)
        s_up = settle * fade(self.q_upper, 2.0 * self.omega_n)
        s_lo = settle * fade(self.q_lower, 2.0 * self.omega_n)
        return np.exp(c + s_up * h), np.exp(c - s_lo * h)


def _tightened(problem: Problem, margin_db: float) -> Problem:
    """The problem with each tracking band narrowed by ``margin_db``: the controller
    designed on it leaves the prefilter that much room."""
    if margin_db <= 0 or not problem.has_tracking:
        return problem
    specs = tuple(replace(s, margin_db=margin_db) if isinstance(s, _NarrowedTracking)
                  else _NarrowedTracking(s.kind, s.bound, s.lower, s.band, s.name,
                                         margin_db=margin_db) if s.kind == "tracking" else s
                  for s in problem.specs)
    return replace(problem, specs=specs)


def design_frequencies(problem: Problem, per_decade: float, *, above_decades: float = 0.0,
                       with_reasons: bool = False):
    """The spec's design frequencies plus a log-spaced set over the check range
    (and, with ``above_decades``, beyond it).

    Bounds at the spec's few frequencies leave the loop free in between, and
    the dense check then fails there round after round; starting from a few
    frequencies per decade over the whole check grid saves those rounds. Above
    the check grid, 3 per decade up to ``above_decades`` above the top of the
    controller root box bound the crossover region of any loop in that box.

    Returns the frequencies [rad/s], and with ``with_reasons`` also a dict from
    why a frequency was added to the list of those added for it.
    """
    measured = problem.plant.measured_omega()
    if measured is not None:
        return _measured_design_frequencies(problem, measured, per_decade, with_reasons)
    # from the lowest spec frequency (below it the loop gain only grows, and the
    # narrow low-frequency templates make phase-sharp bounds) to the top of the check grid
    given = problem.design_omega
    lo, hi = given.min(), problem.check_omega.max()
    out = given.copy()
    added: dict[str, list[float]] = {}
    if per_decade > 0 and hi > lo:
        decades = math.log10(hi / lo)
        extra = np.logspace(math.log10(lo), math.log10(hi),
                            max(2, int(round(decades * per_decade)) + 1))
        # drop extras that nearly coincide with a spec frequency
        extra = [x for x in extra if np.min(np.abs(np.log(given / x))) > 0.1]
        added[f"{per_decade:g} per decade over the check range"] = [float(x) for x in extra]
        out = np.union1d(out, extra)
    if above_decades > 0:
        top = problem.root_range[1] * 10.0 ** above_decades
        start = max(out.max(), hi)
        if top > start * 1.5:
            n = max(2, int(round(3 * math.log10(top / start))) + 1)
            above = np.logspace(math.log10(start), math.log10(top), n)[1:]
            added["above the check range, to a decade over the root box "
                  "(crossover and roll-off)"] = [float(x) for x in above]
            out = np.union1d(out, above)
    return (out, added) if with_reasons else out


def _measured_design_frequencies(problem: Problem, measured: np.ndarray, per_decade: float,
                                 with_reasons: bool):
    """:func:`design_frequencies` of a measured plant: the spec's design frequencies
    plus the measured frequencies nearest to ``per_decade`` log-spaced ones over the
    whole check grid (measured frequencies). From its bottom, not from the lowest
    design frequency: a measured plant has no Routh conditions that would keep the
    family's closed loops stable where no bound constrains the loop, so the bounds
    (stability among them) cover every measured frequency. Nothing above the data
    (nothing is known there: the Nyquist verdict asks |L| < 1 at the top instead)."""
    given = problem.design_omega
    lo, hi = problem.check_omega.min(), problem.check_omega.max()
    out = given.copy()
    added: dict[str, list[float]] = {}
    if per_decade > 0 and hi > lo:
        target = np.logspace(math.log10(lo), math.log10(hi),
                             max(2, int(round(math.log10(hi / lo) * per_decade)) + 1))
        inside = measured[(measured >= lo) & (measured <= hi)]
        if inside.size:
            near = inside[np.abs(np.log(inside)[None, :] - np.log(target)[:, None])
                          .argmin(axis=1)]
            extra = [float(x) for x in np.unique(near)
                     if np.min(np.abs(np.log(given / x))) > 0.1]
            added[f"the measured frequencies nearest to {per_decade:g} per decade over the "
                  "check range"] = extra
            out = np.union1d(out, extra)
    return (out, added) if with_reasons else out


def run_continuous(problem: Problem, opts: SynthOptions,
                   progress: Callable[[str], None] | None) -> Synthesis:
    """The continuous synthesis (:func:`qftsynth.run_synthesis` after its reductions:
    no fixed controller elements, no sampling, no start design left): the search, on
    the step targets where the problem has them, within ``opts.time_limit``."""
    say = progress or (lambda s: None)
    budget = _Budget(opts.time_limit)
    _start_workers(opts.n_jobs)
    if _has_step_targets(problem) and opts.step_responses:
        result = _meet_step_targets(problem, opts, say, budget)
    else:
        result = _search(problem, opts, say, budget)
    return _with_budget(result, budget, say)


def _with_budget(result: Synthesis, budget: _Budget, say) -> Synthesis:
    """The time limit in the result: every stage it cut short (design.json
    ``cut_short``), whether it was reached, and the log's last word on it."""
    extra = dict(result.design.extra)
    extra["time_limit_s"] = budget.seconds
    extra["cut_short"] = list(budget.cut)
    extra["time_limit_reached"] = bool(budget.cut)
    diagnosis = list(result.diagnosis)
    if budget.cut:
        say(f"time limit ({budget.seconds:g} s) reached: cut short: " + ", ".join(budget.cut)
            + "; the best design so far is the result (a longer --time-limit may do better)")
        if not result.report.certified:
            diagnosis.append(
                f"the time limit ({budget.seconds:g} s) decided this result: it cut short "
                + ", ".join(budget.cut) + "; with a longer --time-limit (0: none) the "
                "synthesizer goes on with them (every other budget is counted in work, so "
                "an unlimited run gives the same result on any machine)")
            extra["diagnosis"] = diagnosis
    return replace(result, design=replace(result.design, extra=extra), diagnosis=diagnosis)


def _warm_worker() -> int:
    """Import what the NLP starts and the checks need, and load IPOPT's plugin."""
    import casadi as ca

    from . import driver as synth  # noqa: F401  (the modules the parallel tasks run)

    x = ca.SX.sym("x")
    ca.nlpsol("warm", "ipopt", {"x": x, "f": x * x}, {"ipopt.print_level": 0,
                                                      "print_time": 0, "ipopt.sb": "yes"})
    return os.getpid()


def _start_workers(n_jobs: int) -> None:
    """Start joblib's loky worker processes in the background (they take about 2 s to
    start and import qftsynth, casadi and IPOPT's plugin; the first parallel stage
    then finds them ready while the templates, bounds and global stage run here).
    Only for the default loky backend: a backend that ``joblib.parallel_config``
    chose (threads, dask) is left as it is."""
    if n_jobs == 1:
        return
    import threading

    from joblib import Parallel, delayed
    from joblib._parallel_backends import LokyBackend
    from joblib.parallel import get_active_backend

    backend, _ = get_active_backend()
    if not isinstance(backend, LokyBackend):
        return
    workers = n_jobs if n_jobs > 0 else os.cpu_count() or 1
    if workers < 2:
        return
    threading.Thread(target=lambda: Parallel(n_jobs=workers)(
        delayed(_warm_worker)() for _ in range(workers)), daemon=True,
        name="qftsynth-warm-workers").start()


# where no controller of the structure meets the derived band, G is shaped on the band
# of targets this many times looser (the targets themselves then decide F)
_WIDER_TARGETS = (2.0, 4.0)


def _means_problem(problem: Problem, spec: Spec | None = None) -> Problem:
    """The problem the synthesizer shapes G on when the tracking spec has step
    targets: the band derived from them (or ``spec``, a band narrowed for them) as a
    plain tracking spec, the targets left out. It is the synthesis's means; the
    targets are checked on the problem itself (CONTRACT §6)."""
    tracking = problem.tracking_spec
    band = spec if spec is not None else tracking
    band = replace(band, step=None, name=f"{tracking.name} (derived band)")
    return replace(problem, specs=tuple(band if sp is tracking else sp for sp in problem.specs))


def _meet_step_targets(problem: Problem, opts: SynthOptions, say, budget: _Budget
                       ) -> Synthesis:
    """Step targets are the spec (CONTRACT §6). G is shaped on the tracking band derived
    from them (its means: the band's spread is what a prefilter cannot change), F on
    the band first; then the family's step responses decide: where they miss a
    target, F is shaped against the targets themselves with G kept
    (:func:`qftsynth.synthesis.stepshape.shape_step_prefilter`, the time responses batched).
    Only when no prefilter of the structure meets them with this G is G shaped again:
    on tracking bands narrowed where the missed target says it matters
    (:class:`_StepNarrowed`: the low-frequency band for a late settling, the upper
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
    first = _search(_means_problem(problem), replace(inner, shape_f_with_g=False,
                                                     closest_controller=False), say, budget)
    best = _on_targets(problem, first, opts, say, budget, tried)
    history.append(_step_history("G on the derived band, F against the targets", None, best))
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
        first = _search(_means_problem(problem, wide), replace(
            inner, shape_f_with_g=False, closest_controller=factor < _WIDER_TARGETS[-1]),
            say, budget)
        got = _on_targets(problem, first, opts, say, budget, tried)
        history.append(_step_history(f"G on the band of targets {factor:g} times looser, "
                                     "F against the targets", None, got))
        if _step_rank(got) < _step_rank(best):
            best = got
    shares: dict[str, float] = {}
    for _ in range(opts.step_rounds):
        rep = best.report
        missed = [c for c in rep.step_checks if not c.passed]
        if rep.certified or not missed or _others_fail(rep) is not False or \
                budget.spent("step targets"):
            break
        narrowed, shares = narrowed_for_targets(tracking, missed, shares)
        what = ", ".join(_SHARE_WORDS[k] + f" to {100 * v:g} % of its width"
                         for k, v in shares.items() if v < 1.0)
        say("step targets missed (" + "; ".join(_miss_text(c) for c in missed) + "): G "
            f"shaped again on the derived band narrowed ({what})")
        again = _search(_means_problem(problem, narrowed), replace(inner, shape_f_with_g=False),
                        say, budget)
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
        again = _search(_means_problem(problem), inner, say, budget)
        got = _on_targets(problem, again, opts, say, budget, tried)
        history.append(_step_history("G and F together on the derived band", None, got))
        if _step_rank(got) < _step_rank(best):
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


def narrowed_for_targets(tracking: Spec, missed, shares: dict[str, float] | None = None
                         ) -> tuple[Spec, dict[str, float]]:
    """The tracking band of a step-target spec narrowed for the targets ``missed`` (their
    check rows), and the shares it keeps (:class:`_StepNarrowed`): each missed target
    halves its side's share once per doubling of its miss, starting from ``shares``
    (all 1 by default). The band is a plain tracking spec (its targets left out)."""
    models = derive_tracking_models(tracking.step)
    out = {"q_settle": 1.0, "q_upper": 1.0, "q_lower": 1.0, **(shares or {})}
    for c in missed:
        # halved once per doubling of the miss (fip_step misses settling 2.3-fold:
        # a quarter of the low-frequency band certifies where half did not);
        # not settled within the window: as if twice late, the next round sees more
        ratio = c.value / c.target if math.isfinite(c.value) else 4.0
        out[_SIDE[c.kind]] *= 0.5 ** min(4, max(1, math.ceil(math.log2(ratio))))
    band = _StepNarrowed(tracking.kind, tracking.bound, tracking.lower, tracking.band,
                         tracking.name, omega_n=models.omega_n, **out)
    return band, out


_SIDE = {"step_overshoot": "q_upper", "step_settling_time": "q_settle",
         "step_rise_time": "q_lower", "step_final_value": "q_settle"}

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


def _on_targets(problem: Problem, res: Synthesis, opts: SynthOptions, say, budget: _Budget,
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
                        say, timings: dict, tried: list[str], budget: _Budget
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
    rep = with_step_responses(problem, design, _certify(problem, design, rep, opts, timings,
                                                        say))
    timings["verification"] = timings.get("verification", 0.0) + time.perf_counter() - t0
    return rep


def _step_rank(result: Synthesis) -> tuple:
    return _rank_report(result.report, result.design)


def _has_step_targets(problem: Problem) -> bool:
    tracking = problem.tracking_spec
    return tracking is not None and tracking.step is not None


def _search(problem: Problem, opts: SynthOptions, say, budget: _Budget) -> Synthesis:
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
             budget: _Budget) -> Synthesis:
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
    plant = _stability_poly(problem, problem.plant.nominal_values(), structure)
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
    design, report, f_fit = _prefilter_and_verify(problem, g, (None, g_rep, []), opts,
                                                  timings, say)
    report = _certify(problem, design, report, opts, timings, say)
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


# room kept within the time limit for writing the report and figures [share, s]
_WRITE_SHARE = 0.25
_WRITE_S = 30.0

# the closest controller is reshaped from this many of the relaxed screen's best
# distinct root sets, and the least worst excess kept
_CLOSEST_STARTS = 2
_CLOSEST_MORE_DB = 1.0


def _passes(problem: Problem, opts: SynthOptions, say, budget: _Budget) -> Synthesis:
    """One synthesis, and (when its G certified but no prefilter fitted the band it
    leaves) a second one on a tracking band narrowed by ``retry_tracking_margin_db``;
    the better certified result."""
    first = _run_once(problem, opts, say, budget)
    retry = opts.retry_tracking_margin_db
    # (step targets are not this pass's business: _meet_step_targets narrows for them)
    if _frequency_certified(first.report) or not problem.has_tracking or \
            retry <= opts.tracking_margin_db or not opts.shape_f_with_g or \
            not first.rounds or first.rounds[-1].get("failures") != [] or \
            budget.spent("retry"):
        return first
    say(f"prefilter does not fit: shaping G again on a tracking band narrowed by {retry:g} dB")
    second = _run_once(problem, replace(opts, tracking_margin_db=retry), say, budget)
    for key, value in first.timings.items():
        second.timings[f"first pass: {key}"] = value
    return second if _frequency_certified(second.report) else first


def _frequency_certified(report: Report) -> bool:
    """Certified but for step targets: every spec on the dense grid and the box, every
    closed loop stable."""
    return all(c.passed for c in report.checks) and report.n_unstable == 0 and \
        (report.box is None or report.box.held)


class _Budget:
    """The user's wall-time limit of one synthesis and the stages it cut short.

    The search stops early enough for what must follow it within the limit: the
    certificate of the best design (as long as the longest one measured in this
    run) and the report and figures the command line writes (``_WRITE_SHARE`` of
    the limit, at most ``_WRITE_S``)."""

    def __init__(self, seconds: float | None):
        self.t0 = time.perf_counter()
        self.limited = seconds is not None and seconds > 0
        self.deadline = self.t0 + seconds if self.limited else math.inf
        self.seconds = seconds
        self.cut: list[str] = []
        self.write = min(_WRITE_S, _WRITE_SHARE * seconds) if self.limited else 0.0
        self.check = 0.0

    def left(self) -> float:
        """Seconds the search may still spend (inf without a limit)."""
        return self.deadline - time.perf_counter() - self.write - self.check

    def checked(self, seconds: float) -> None:
        """A certificate took ``seconds``: the last one is kept that much room."""
        self.check = max(self.check, float(seconds))

    def spent(self, stage: str) -> bool:
        """True (and the stage is recorded as cut short) once the limit is reached."""
        if self.left() > 0:
            return False
        if stage not in self.cut:
            self.cut.append(stage)
        return True


@dataclass(frozen=True)
class Prepared:
    """Stage 0: the design frequencies (and why each was added), templates and
    bounds there, the controller signs to search and the structures to try."""

    omega: np.ndarray
    omega_added: dict[str, list[float]]
    values: np.ndarray
    sampling: str
    templates: Templates
    bounds: Bounds
    shaping: Problem
    signs: list[int]
    structures: list[ControllerStructure]
    hopeless: bool  # the specs as given forbid every loop at some frequency


@dataclass
class BoundStage:
    """Stage 2 (bound rounds): the best G of the loop-shaping NLP on the QFT
    bounds, refined by the dense check, with the sampled sets it ended on.

    ``early`` is a design the polish certified straight from a bound round
    (design, report, Polished); ``failures`` what the best G still fails."""

    structure: ControllerStructure
    best: Candidate | None
    report: Report | None
    failures: list
    templates: Templates
    bounds: Bounds
    unstable_rows: list[np.ndarray]
    rounds: list[dict]
    early: tuple | None = None
    globals: list[GlobalResult] = field(default_factory=list)
    diagnosis: list[str] = field(default_factory=list)

    @property
    def certified(self) -> bool:
        return self.best is not None and not self.failures


def _prepare(problem: Problem, opts: SynthOptions, timings: dict, say) -> Prepared:
    """Templates and bounds at the design frequencies; signs and structures."""
    values, _, how = plant_samples(problem)
    omega, added = design_frequencies(problem, opts.frequencies_per_decade,
                                      above_decades=opts.frequencies_above_decades,
                                      with_reasons=True)
    t0 = time.perf_counter()
    tpl = compute_templates(problem, omega, values=values, n_jobs=opts.n_jobs)
    timings["templates"] = time.perf_counter() - t0
    given = problem.design_omega.size
    say(f"templates: {tpl.n_plants} plants × {omega.size} frequencies ({how}; {given} given, "
        + "; ".join(f"added {k}: {len(v)}" for k, v in added.items() if v) + ")")
    t0 = time.perf_counter()
    shaping = _tightened(problem, opts.tracking_margin_db)
    bnd = compute_bounds(shaping, tpl, n_phase=opts.n_phase, n_jobs=1)
    timings["bounds"] = time.perf_counter() - t0
    say(f"bounds: {len(problem.specs)} specs at {omega.size} frequencies "
        f"({timings['bounds']:.1f} s)")
    for inf in bnd.infeasible:
        say(f"  infeasible: {inf.spec} at ω = {inf.omega:g}: {inf.reason}")
    structures = _structures(problem.controller)
    signs, why = controller_signs(problem, structures[0])
    if why:
        say(f"controller {why}")
    # bounds that forbid every loop at some frequency (of the specs as given, not a
    # narrowed band) rule out every controller: no search, straight to the diagnosis
    hopeless = bool(bnd.infeasible) and opts.tracking_margin_db <= 0.0
    if hopeless:
        say("no controller can meet the specs at the frequencies above: no search")
    return Prepared(omega, added, values, how, tpl, bnd, shaping, signs, structures, hopeless)


def _roll_off(bnd: Bounds, problem: Problem, structure: ControllerStructure,
              signs: list[int]) -> Bounds:
    """Bounds above the controller root box, where the loop must roll off.

    Above every controller root the loop follows its asymptote L ≈ khf·P(jω)/(jω)^r
    towards the phase φ∞ = ∠P − 90°·r (+180° for a negative G), its magnitude
    falling. Where the bound at such a frequency has a closed contour across
    φ∞ (a stability or sensitivity bound around −180°), a loop above the
    contour must cross it later on the way down: it fails at a higher
    frequency, and a refinement that adds that frequency only moves the
    crossing up (the runaway seen on open-loop unstable plants). So at these
    frequencies the region above each closed contour is forbidden too: the
    loop crosses over below the root box's top. Frequencies in or below the
    root box are left as they are.
    """
    top = problem.root_range[1]
    rows = np.flatnonzero(bnd.omega > top)
    if rows.size == 0:
        return bnd
    r = structure.n_poles - structure.n_zeros
    forb = bnd.forbidden.copy()
    n_phase = bnd.phase_deg.size
    step = 360.0 / n_phase
    changed = False
    fine = list(bnd.fine)
    for j in rows:
        closed = np.any(np.isfinite(forb[j, :, :, 1]), axis=1)  # (n_phase,)
        for sign in signs:
            phi = np.rad2deg(np.angle(bnd.nominal_response[j])) - 90.0 * r + \
                (180.0 if sign < 0 else 0.0)
            i0 = int(round((np.mod(phi, 360.0) - 360.0 - bnd.phase_deg[0]) / step)) % n_phase
            if not closed[i0]:
                continue
            # the contour's phase span around φ∞ (a run of phase nodes, circular)
            run = [i0]
            for direction in (1, -1):
                i = (i0 + direction) % n_phase
                while closed[i] and i != i0 and len(run) < n_phase:
                    run.append(i)
                    i = (i + direction) % n_phase
            # (a contour closed all round the chart is met from both directions: each
            # phase node once)
            for i in dict.fromkeys(run):
                iv = forb[j, i]
                finite = np.flatnonzero(np.isfinite(iv[:, 1]))
                if finite.size == 0:  # already open upwards (the other sign's pass)
                    continue
                k = int(finite[0])
                iv[k, 1] = np.inf  # the lowest closed interval, open upwards
                iv[k + 1:] = np.nan
            changed = True
            if bnd.fine:
                fine[j] = None  # (above the root box: the coarse grid decides)
    return replace(bnd, forbidden=forb, fine=tuple(fine)) if changed else bnd


# the nominal closed loop's dense check in the global stage: at most this many of the
# check grid's frequencies
_NOMINAL_CHECK_POINTS = 1000


def nominal_check(problem: Problem) -> NominalCheck:
    """The specs other than tracking on the nominal plant's closed loop, over the
    check grid (every k-th point, at most _NOMINAL_CHECK_POINTS) and the design
    frequencies: what the global stage requires of every seed."""
    w = problem.check_omega
    w = np.union1d(w[::max(1, int(math.ceil(w.size / _NOMINAL_CHECK_POINTS)))],
                   problem.design_omega)
    resp = problem.plant.response(problem.plant.nominal_values()[None, :], w)
    p0 = (resp.num / resp.den)[0]
    limits = tuple((SPEC_KEY[sp.kind], np.asarray(sp.upper_mag(w), float), sp.active(w))
                   for sp in problem.specs if sp.kind != "tracking" and not sp.is_general)
    nominal = problem.plant.nominal_values()[None, :]
    general = tuple((tuple(t[0] for t in sp.terms.at(problem.plant, nominal, w, p0[None, :])),
                     np.asarray(sp.upper_mag(w), float), sp.active(w))
                    for sp in problem.specs if sp.is_general)
    return NominalCheck(w, p0, limits, general)


def _global(problem: Problem, structure: ControllerStructure, signs: list[int], bnd: Bounds,
            opts: SynthOptions, say, margin_db: float | None = None) -> GlobalResult:
    plant = _stability_poly(problem, problem.plant.nominal_values(), structure)
    return global_stage(structure, signs, bnd, plant, problem.root_range,
                        GlobalOptions(n_points=opts.global_points, n_seeds=opts.global_seeds,
                                      margin_db=opts.margin_db if margin_db is None
                                      else margin_db, seed=opts.seed),
                        zeta=LoopShapeOptions().zeta,
                        shift=opts.stability_shift * float(problem.design_omega.min()),
                        progress=say, nominal=nominal_check(problem))


def _bound_rounds(problem: Problem, prep: Prepared, structure: ControllerStructure,
                  opts: SynthOptions, budget: _Budget, timings: dict, solver_stats: dict,
                  say) -> BoundStage:
    """Stage 2: the NLP on the bounds from the global stage's seeds, verified
    densely; while something fails, add the worst frequencies and plants (the
    unstable ones get Routh conditions of their own) and solve again from the
    last solutions. A refinement that runs away (failures at ever higher
    frequencies while khf grows) gets the frequency range its failures reach
    and a fresh global stage, once; a second runaway ends the stage."""
    tpl = prep.templates
    bnd = _roll_off(prep.bounds, problem, structure, prep.signs)
    extra_plants: list[np.ndarray] = []
    unstable_rows: list[np.ndarray] = []
    rounds: list[dict] = []
    ls_opts = LoopShapeOptions(margin_db=opts.margin_db, n_starts=opts.n_starts,
                               seed=opts.seed, n_jobs=opts.n_jobs, hops=opts.hops)
    out = BoundStage(structure, None, None, [], tpl, bnd, unstable_rows, rounds)
    ranked = None  # (Candidate, Report, failures) ranked best so far
    margin = opts.margin_db
    warm: list[tuple[int, np.ndarray]] = []
    restarted = False
    rescreens = 0
    # polishes handed over from a bound round: a second one from a later round's G
    # where the first did not certify (it may have ended on a rounding-level path;
    # the refined bounds give another start, or another basin)
    handovers = 0
    fresh = True  # this round starts from the global stage (round 0, or a restart)
    extended_low = False  # bounds were added below the lowest design frequency
    low_note = None  # (lowest design frequency, lowest added, what failed below it)
    n_phase = bnd.phase_deg.size
    hand = _hand_starts(problem, structure, prep.signs)
    for rnd in range(opts.max_rounds):
        # (round 0 always runs: without it there is no design to return)
        if rnd > 0 and budget.spent("bound rounds"):
            say(f"time limit reached ({budget.seconds:g} s): bound rounds stop")
            break
        stab = [_stability_poly(problem, problem.plant.nominal_values(), structure)] + \
            [_stability_poly(problem, row, structure) for row in unstable_rows]
        fields = bound_fields(bnd, phase_step_deg=opts.field_phase_step_deg, dilation_deg=0.0)
        t0 = time.perf_counter()
        search = partial(shape_loop, structure, prep.signs, fields, bnd.nominal_response, stab,
                         w_range=(problem.design_omega.min(), problem.design_omega.max()),
                         root_range=problem.root_range, progress=say)
        ls_round = replace(ls_opts, margin_db=margin)
        screened_now = fresh
        if fresh:
            g = _global(problem, structure, prep.signs, bnd, opts, say,
                        min(margin, opts.margin_db))
            if hand:
                # the spec's hand designs of this structure: their root sets by the
                # global stage's exact cost, among its seeds
                t0 = time.perf_counter()
                own = _refine_warm(problem, structure, bnd, hand, opts,
                                   min(margin, opts.margin_db))
                say(f"  hand designs of this structure as starts: {len(hand)}, "
                    f"{len(own)} with a feasible stabilizing gain on the bounds" +
                    (f" (best {20 * own[0].log10_khf:.2f} dB)" if own else ""))
                g = replace(g, seeds=tuple(sorted(g.seeds + tuple(own),
                                                  key=lambda d: d.log10_khf)),
                            seconds=g.seconds + time.perf_counter() - t0)
            out.globals.append(g)
            timings["global stage"] = timings.get("global stage", 0.0) + g.seconds
            # the screen's nearest stabilizable sets (when it found no seed) only where
            # the spec brings no design of the structure: with the hand design's
            # basin among the starts, hops from theirs lose it (toolbox example 10,
            # 16 hops: 2 of 6 seeds end in a basin 23 dB higher; bench_hops.py)
            seeds = [(s.sign, s.x) for s in g.seeds] + warm + hand + \
                ([] if hand else [(s.sign, s.x) for s in g.near])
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
            n_hops = _hop_budget(opts.hops, structure) if few else 0
            cands = search(replace(ls_round, n_starts=opts.n_starts if few else 0,
                                   hops=n_hops, hop_patience=n_hops,
                                   hop_swap=0.5 if few else 0.0, seed=opts.seed + rnd),
                           warm=seeds, reference_log10=ref)
            fresh = False
        else:
            cands = search(replace(ls_round, n_starts=0, seed=opts.seed + rnd, hops=4),
                           warm=warm)
        if not any(c.feasible for c in cands) and not budget.spent("bound rounds"):
            # hard problems (open-loop unstable plants, tight tracking) leave most
            # starts without a stabilizing gain, or the refined bounds cut every warm
            # start off: widen the search once
            n_more = 4 * max(opts.n_starts, 3) if rnd == 0 else max(opts.n_starts, 6)
            say(f"  no feasible start: searching again from {n_more} fresh starts")
            cands += search(replace(ls_round, n_starts=n_more, seed=opts.seed + 1000 + rnd,
                                    hops=2 * _hop_budget(opts.hops, structure)))
        timings["loop shaping"] = timings.get("loop shaping", 0.0) + time.perf_counter() - t0
        solver_stats["starts"] += len(cands)
        solver_stats["iterations"] += sum(c.iterations for c in cands)
        feas = sorted([c for c in cands if c.feasible], key=lambda c: c.log10_khf)
        if screened_now:
            pool = list(out.globals[-1].seeds)
        else:
            # the warm starts' root sets on the refined bounds, by the global
            # stage's exact cost (no smoothing)
            t0 = time.perf_counter()
            pool = _refine_warm(problem, structure, bnd, warm, opts, min(margin, opts.margin_db))
            timings["global stage"] = timings.get("global stage", 0.0) + \
                time.perf_counter() - t0
        if not feas and pool and (screened_now or rescreens >= _RESCREENS):
            # the NLP on the smoothed bound fields lost every start, but each seed
            # meets the exact bounds with a stabilizing gain by construction: the
            # best goes on to the dense check and the polish (toolbox example 4's
            # seeds: 851 feasible root sets, no NLP start feasible)
            say("  no NLP start feasible: going on from the global stage's best seeds")
            feas = [_seed_candidate(structure, s, k) for k, s in enumerate(pool)]
        elif feas and pool:
            # a seed far cheaper than every NLP result: the smoothed fields (2°
            # phase cells) hide an allowed window of the exact bounds that the seed
            # uses (a narrow template's fine phase grid, Bounds.fine); it competes
            lead = [_seed_candidate(structure, s, k) for k, s in enumerate(pool)
                    if s.log10_khf < feas[0].log10_khf - _SEED_LEAD_DB / 20.0]
            if lead:
                say(f"  the global stage's best seed ({20 * lead[0].log10_khf:.2f} dB) is "
                    f"{20 * (feas[0].log10_khf - lead[0].log10_khf):.2f} dB below the NLP's "
                    "best: the seeds compete")
                feas = sorted(lead + feas, key=lambda c: c.log10_khf)
        solver_stats["feasible"] += len(feas)
        info = {"round": rnd, "structure": structure.describe(),
                "frequencies": int(bnd.omega.size), "plants": int(tpl.n_plants),
                "stability_plants": len(stab), "starts": len(cands), "feasible": len(feas)}
        rounds.append(info)
        if not feas and not screened_now and rescreens < _RESCREENS:
            # the refined bounds cut off every warm start (the last G exploited a
            # gap between the design frequencies that the dense check found): a
            # fresh global stage on them
            rescreens += 1
            info["result"] = "no warm start met the refined bounds: a fresh global stage"
            say(f"round {rnd}: no warm start feasible; a fresh global stage on the "
                "refined bounds")
            fresh = True
            continue
        if not feas and ranked is None and n_phase < _FINER_PHASES * opts.n_phase:
            # nothing met the bounds yet: between phase nodes they forbid the union of
            # both nodes' sets, which can be more conservative than the problem's
            # room, and the margin may be more than it has (toolbox example 10's hand
            # design is forbidden by 0.035 dB on the 0.5° grid, allowed by 0.014 dB
            # on 0.125°): the same frequencies on a finer grid, a margin of
            # _FINER_MARGIN_DB, and a fresh global stage
            if budget.spent("bound rounds"):
                info["result"] = "no start met the bounds; the time limit stopped the rounds"
                break
            n_phase *= _FINER_PHASES
            margin = min(margin, _FINER_MARGIN_DB)
            info["result"] = f"no start met the bounds: bounds on {n_phase} phases"
            say(f"round {rnd}: no feasible start; bounds again on a {360 / n_phase:g}° "
                "phase grid and a fresh global stage")
            t0 = time.perf_counter()
            bnd = _roll_off(compute_bounds(prep.shaping, tpl, n_phase=n_phase, n_jobs=1),
                            problem, structure, prep.signs)
            timings["bounds"] += time.perf_counter() - t0
            fresh = True
            continue
        if not feas:
            info["result"] = "no start met the bounds at the design frequencies"
            say(f"round {rnd}: no feasible start ({len(cands)} starts)")
            if low_note is not None and ranked is not None:
                w_design, w_added, what = low_note
                out.diagnosis.append(
                    f"below the lowest design frequency ({w_design:.3g} rad/s) the best "
                    f"controller of the structure failed ({what}); with bounds added down "
                    f"to {w_added:.3g} rad/s no controller of the structure met them (a fresh "
                    f"global stage and {len(cands)} NLP starts): the specs ask more there "
                    "than the structure gives in its root box (a tracking band that "
                    "closes towards DC, a disturbance bound at low frequency); the design "
                    "returned is the best one found before, and fails as listed")
            break  # (after round 0: the previous best is kept)
        best = feas[0]
        info["khf"] = float(10 ** best.log10_khf)
        say(f"round {rnd}: {len(feas)}/{len(cands)} starts feasible, best khf "
            f"{10 ** best.log10_khf:.6g} ({20 * best.log10_khf:.2f} dB); verifying …")
        t0 = time.perf_counter()
        g_design = Design(best.zpk, None, problem=problem.name, name="synth")
        g_report = verify_continuous(problem, g_design, time_domain=False, n_jobs=opts.n_jobs,
                                     box_search=False)
        timings["verification"] = timings.get("verification", 0.0) + time.perf_counter() - t0
        failures = _failures(problem, g_report)
        info["failures"] = [f[0] for f in failures]
        info["failure_omega"] = _failure_frequency(failures)
        if ranked is None or _rank(failures, best) < _rank(ranked[2], ranked[0]):
            ranked = (best, g_report, failures)
        if not failures:
            say(f"  G certified on {g_report.n_plants} plants × {g_report.omega.size} "
                "frequencies")
            break
        say("  fails: " + "; ".join(_describe_failure(*f) for f in failures))
        start = (best, g_report) if _small_excess(g_report, failures, opts) else None
        if start is None and opts.polish and handovers < 2:
            # the best start is no optimum of the problem (its loop breaks far between
            # the design frequencies, or destabilizes plants of the family): the next
            # distinct feasible start may be a near one (toolbox_1 with a capped
            # barrier: 108.47 dB with 1,311 unstable loops, then 110.41 dB at +4.7 dB)
            nxt = next((c for c in feas[1:] if best.log10_khf + _DISTINCT < c.log10_khf
                        <= best.log10_khf + _NEXT_DB / 20.0), None)
            if nxt is not None:
                t0 = time.perf_counter()
                rep2 = verify_continuous(problem, Design(nxt.zpk, None, problem=problem.name,
                                              name="synth"),
                              time_domain=False, n_jobs=opts.n_jobs, box_search=False)
                timings["verification"] += time.perf_counter() - t0
                fail2 = _failures(problem, rep2)
                say(f"  the next start, {20 * nxt.log10_khf:.2f} dB: " +
                    ("certified" if not fail2 else
                     "fails: " + "; ".join(_describe_failure(*f) for f in fail2)))
                if _rank(fail2, nxt) < _rank(ranked[2], ranked[0]):
                    ranked = (nxt, rep2, fail2)
                if not fail2:
                    break
                if _small_excess(rep2, fail2, opts):
                    start = (nxt, rep2)
        if start is not None and opts.polish and handovers < 2:
            # close enough: the polish on the sampled loops refines from here (its
            # own rounds add the failing frequencies) faster than more bound rounds
            handovers += 1
            say("  small excess only: polishing from this G")
            t0 = time.perf_counter()
            cand, cand_report = start
            out.early = _polish_on_samples(problem, structure, cand,
                                           Design(cand.zpk, None, problem=problem.name),
                                           False, tpl, unstable_rows, opts, budget, say,
                                           report=cand_report)
            timings["polish"] = timings.get("polish", 0.0) + time.perf_counter() - t0
            if out.early is not None:
                ranked = (cand, out.early[1], [])
                break
            say("  the polish did not certify: back to the bounds stage")
        # refine: frequencies, plants, stability constraints
        new_w = _new_frequencies(problem, g_report, bnd.omega, opts.max_new_frequencies)
        below = _below_design(new_w, bnd.omega, opts.frequencies_per_decade)
        if below.size:
            # a failure below every design frequency: the loop is unbounded down
            # there, and one frequency a round only moves the failing peak within
            # that range (a low-frequency resonance of the controller, round after
            # round); bound the whole range down to it at once
            new_w = np.union1d(new_w, below)
            msg = (f"  failure below the lowest design frequency: {below.size} frequencies "
                   f"down to {below.min():.3g} rad/s")
            if not extended_low:  # the landscape changed: look at the whole box again
                extended_low = fresh = True
                msg += " and a fresh global stage"
                low_note = (float(bnd.omega.min()), float(below.min()),
                            _failures_below(problem, g_report, float(bnd.omega.min())))
            say(msg)
        runaway = _runaway(rounds)
        if runaway:
            top = max(r["failure_omega"] for r in rounds[-3:])
            msg = (f"the refinement runs away: failures moved from "
                   f"{rounds[-3]['failure_omega']:.4g} to {top:.4g} rad/s while khf grew "
                   f"from {20 * math.log10(rounds[-3]['khf']):.2f} to "
                   f"{20 * math.log10(rounds[-1]['khf']):.2f} dB")
            info["runaway"] = msg
            if restarted:
                say(f"  {msg} again: this structure stops here")
                out.diagnosis.append(msg + "; with the frequency range it needs and a fresh "
                                     "global stage it ran away again")
                break
            # the loop needs bounds over the whole range its failures reach: a
            # frequency set up to a decade above them, and a fresh global stage
            restarted = True
            reach = np.logspace(math.log10(bnd.omega.max()), math.log10(10.0 * top),
                                max(2, int(4 * math.log10(10.0 * top / bnd.omega.max())) + 1))
            new_w = np.union1d(new_w, reach[1:])
            say(f"  {msg}: bounds up to {10 * top:.3g} rad/s and a fresh global stage")
            fresh = True
        new_rows = _failing_plants(problem, g_report, tpl.parameters)[1]
        if g_report.n_unstable:
            worst = g_report.unstable_indices[np.argsort(
                -g_report.max_pole_real[g_report.unstable_indices])][:3]
            unstable_rows.extend(g_report.parameters[i] for i in worst)
        extra_plants.extend(new_rows)
        if not new_w.size and not new_rows and not g_report.n_unstable:
            if margin >= 1.0:
                say("  nothing left to refine")
                break
            # the failure sits at a design frequency and a template plant: the
            # smooth bound field was not conservative enough there; widen the margin
            margin = min(1.0, 2.0 * margin)
            say(f"  failure at a design frequency: margin raised to {margin:.2f} dB")
        values_now = np.vstack([prep.values] + [r[None, :] for r in extra_plants]) \
            if extra_plants else prep.values
        t0 = time.perf_counter()
        tpl = compute_templates(problem, np.union1d(bnd.omega, new_w), values=values_now,
                                n_jobs=opts.n_jobs)
        bnd = _roll_off(compute_bounds(prep.shaping, tpl, n_phase=n_phase, n_jobs=1),
                        problem, structure, prep.signs)
        timings["bounds"] += time.perf_counter() - t0
        warm = [(c.sign, c.x) for c in feas[:3]]
    if ranked is not None:
        out.best, out.report, out.failures = ranked
    out.templates, out.bounds = tpl, bnd
    return out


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


def _hop_budget(hops: int, structure: ControllerStructure) -> int:
    """Basin-hopping rounds where the screen found fewer than two basins: ``hops``
    per two root coordinates (at least ``hops``). There the NLP's hops are the
    search, and the basins grow in number with the dimension: toolbox example 10
    (9 root coordinates, an open-loop unstable plant whose stabilizing root sets
    are too thin a sliver of the box for any of the screen's 8,192 to meet the
    bounds) reaches its best basin from 4 hops for 3 of seeds 0 to 5, from 16 for
    all 6 (``python benchmarks/bench_hops.py``). The same count is the hops'
    patience (``LoopShapeOptions.hop_patience``): which basin 16 hops reach also
    depends on the start's last bits (11 of 18 seed and rounding variants;
    ``bench_hops.py --perturb 3``)."""
    dim = Parametrization(structure, 1).n - 1
    return hops * max(1, dim // 2)


def _failures_below(problem: Problem, report: Report, w_low: float) -> str:
    """Each check's (and the spread's) worst excess below ``w_low`` [rad/s] where it
    exceeds, described (G's check: tracking by its spread, F = 1 says nothing)."""
    curves = [(c.spec, c.excess_by_frequency) for c in report.checks if c.kind != "tracking"]
    if report.spread is not None and problem.tracking_spec is not None:
        sp = report.spread
        curves.append(("tracking spread", np.where(problem.tracking_spec.active(report.omega),
                                                   sp["family_db"] - sp["allowed_db"],
                                                   -np.inf)))
    parts = []
    for name, exc in curves:
        e = np.where((report.omega < w_low) & np.isfinite(exc), exc, -np.inf)
        j = int(np.argmax(e))
        if e[j] > problem.verification.tolerance_db:
            parts.append(f"{name} by {e[j]:+.4f} dB at ω = {report.omega[j]:.3g} rad/s")
    return "; ".join(parts) or "by less than the tolerance"


def _small_excess(report: Report, failures: list, opts: SynthOptions) -> bool:
    """A dense check that fails by little enough for the polish to take over: no
    unstable closed loop, every excess within ``opts.polish_handover_db``."""
    return opts.polish and not report.n_unstable and \
        max(f[1] for f in failures) <= opts.polish_handover_db


def _hand_starts(problem: Problem, structure: ControllerStructure, signs: list[int]
                 ) -> list[tuple[int, np.ndarray]]:
    """(sign, x) of the spec's hand designs whose controller has exactly this
    structure and an allowed sign, its roots moved into the root box."""
    lo, hi = Parametrization(structure, 1).bounds(*problem.root_range,
                                                  LoopShapeOptions().zeta)
    out = []
    for h in problem.hand_designs:
        v = Parametrization.vector_of(structure, h.controller)
        if v is not None and v[0] in signs:
            out.append((v[0], np.clip(v[1], lo, hi)))
    return out


def _refine_warm(problem: Problem, structure: ControllerStructure, bnd: Bounds,
                 warm: list[tuple[int, np.ndarray]], opts: SynthOptions,
                 margin_db: float) -> list:
    """The global stage's refinement from the warm starts' root sets on ``bnd``."""
    if not warm:
        return []
    plant = _stability_poly(problem, problem.plant.nominal_values(), structure)
    return refine_seeds(structure, warm, bnd, plant, problem.root_range,
                        GlobalOptions(margin_db=margin_db, seed=opts.seed),
                        zeta=LoopShapeOptions().zeta,
                        shift=opts.stability_shift * float(problem.design_omega.min()),
                        nominal=nominal_check(problem))


def _seed_candidate(structure: ControllerStructure, seed, k: int) -> Candidate:
    """A global-stage seed as a bound-round candidate (it meets the bounds at the
    design frequencies with the global stage's margin, and its gain stabilizes the
    nominal loop)."""
    zpk = Parametrization(structure, seed.sign).to_zpk(np.asarray(seed.x, float))
    return Candidate(zpk=zpk, x=np.asarray(seed.x, float), sign=seed.sign,
                     log10_khf=float(seed.log10_khf), status="global stage seed",
                     min_margin_db=0.0, nominal_stable=True, iterations=0, seconds=0.0,
                     start=k)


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


def _run_once(problem: Problem, opts: SynthOptions, progress: Callable[[str], None] | None,
              budget: _Budget) -> Synthesis:
    """The method, stage by stage: prepare (templates, bounds) → for each structure:
    global stage and bound rounds → polish on the sampled loops → prefilter →
    certificate (dense check and worst case over the parameter box)."""
    say = progress or (lambda s: None)
    timings: dict[str, float] = {"loop shaping": 0.0, "verification": 0.0}
    solver_stats = {"starts": 0, "feasible": 0, "iterations": 0}
    t_start = time.perf_counter()
    prep = _prepare(problem, opts, timings, say)
    stage = BoundStage(prep.structures[0], None, None, [], prep.templates, prep.bounds, [], [])
    rounds: list[dict] = []
    for structure in ([] if prep.hopeless else prep.structures):
        got = _bound_rounds(problem, prep, structure, opts, budget, timings, solver_stats, say)
        rounds += got.rounds
        if stage.best is None or (got.best is not None and
                                  _rank(got.failures, got.best) < _rank(stage.failures,
                                                                        stage.best)):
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
    diagnosis = _diagnosis(prep, stage, report, budget, pol is not None)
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
            budget: _Budget, timings: dict, say
            ) -> tuple[Design, Report, PrefilterFit | None, Polished | None]:
    """Stages 3–5: polish on the sampled loops, prefilter, certificate."""
    if stage.early is not None:
        design, report, pol = stage.early
        return design, _certify(problem, design, report, opts, timings, say), None, pol
    g = stage.best.zpk if stage.best is not None else ZPK(1.0)
    ranked = None if stage.best is None else (stage.best, stage.report, stage.failures)
    design, report, f_fit = _prefilter_and_verify(problem, g, ranked, opts, timings, say)
    pol = None
    if opts.polish and stage.certified and not budget.spent("polish"):
        t0 = time.perf_counter()
        polished = _polish_on_samples(problem, stage.structure, stage.best, design,
                                      report.certified, stage.templates, stage.unstable_rows,
                                      opts, budget, say, report=stage.report)
        timings["polish"] = timings.get("polish", 0.0) + time.perf_counter() - t0
        if polished is not None:
            design, report, pol = polished
    return design, _certify(problem, design, report, opts, timings, say), f_fit, pol


def _certify(problem: Problem, design: Design, report: Report, opts: SynthOptions,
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


def _box_additions(problem: Problem, box, with_f: bool, tol: float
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


def _diagnosis(prep: Prepared, stage: BoundStage, report: Report, budget: _Budget,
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
        out += [_describe_failure(*f) for f in stage.failures]
    out += stage.diagnosis
    if report.certified:
        return []
    if not out:
        for c in report.checks:
            if not c.passed:
                out.append(f"{c.spec} exceeds its bound by {c.worst_excess_db:+.3f} dB "
                           f"at ω = {c.at_frequency:.4g} rad/s")
        out += _prefilter_misfit(prep.shaping, report)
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


def _prefilter_misfit(problem: Problem, report: Report) -> list[str]:
    """When tracking fails although G's spread holds (a prefilter magnitude fits
    the band at every frequency) the prefilter's structure is what fails: say so,
    and whether it was grown."""
    tracking = problem.tracking_spec
    if tracking is None or report.spread is None or problem.prefilter is None:
        return []
    check = report.check(tracking.name)
    if check.passed or report.spread["worst_db"] > problem.verification.tolerance_db:
        return []
    f = problem.prefilter
    how = ("stated in [prefilter], so not grown: one with more roots may fit" if f.given
           else "the default, grown as far as it goes: a [prefilter] with more roots may fit")
    return [f"the band G leaves for a prefilter holds at every frequency (its spread "
            f"{report.spread['worst_db']:+.3g} dB), but F of the structure {f.describe()} "
            f"does not follow it ({how})"]


def _prefilter_and_verify(problem: Problem, g: ZPK, best_overall, opts: SynthOptions,
                          timings: dict, say) -> tuple[Design, Report, PrefilterFit | None]:
    """Fit F in the band G leaves (if the problem tracks) and verify G with it."""
    f_fit = None
    f = None
    t0 = time.perf_counter()
    if problem.has_tracking and best_overall is not None:
        rep = best_overall[1]
        say("prefilter: fitting F inside the admissible band …")
        f_fit = fit_prefilter_grown(problem, rep.omega, rep.spread["t_max"],
                                    rep.spread["t_min"], problem.prefilter, seed=opts.seed)
        _say_grown(f_fit, say)
        f = f_fit.zpk
        say(f"  {_clearance_text(f_fit.clearance_db)} ({f_fit.status})")
    timings["prefilter"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    design = Design(g, f, problem=problem.name, name="synth")
    # (G's own check, F = 1, gives G with F at once: F enters tracking alone)
    report = (best_overall is not None and with_prefilter(problem, design, best_overall[1])) \
        or verify_continuous(problem, design, time_domain=False, n_jobs=opts.n_jobs,
                             box_search=False)
    if f_fit is not None:
        design, report, f_fit = _refit_between_fit_points(problem, design, report, f_fit,
                                                          best_overall[1], opts, say)
    timings["verification"] += time.perf_counter() - t0
    return design, report, f_fit


def _refit_between_fit_points(problem: Problem, design: Design, report: Report,
                              f_fit: PrefilterFit, g_report: Report, opts: SynthOptions, say
                              ) -> tuple[Design, Report, PrefilterFit]:
    """F is fitted on a subset of the band's frequencies; where tracking then
    exceeds its bound between them (by any amount: the synthesizer aims at ≤ 0 dB,
    not only within tolerance_db) while the fit had room, fit F again on every band
    frequency of G's report and keep whichever design verifies with the smaller
    tracking excess, certification first."""
    check = report.check(problem.tracking_spec.name)
    if check.worst_excess_db <= _POLISH_TARGET_DB or f_fit.clearance_db <= 0:
        return design, report, f_fit
    say(f"  tracking exceeds its bound by {check.worst_excess_db:+.2g} dB between fit "
        "points: refitting on every band frequency")
    fit = fit_prefilter(problem, g_report.omega, g_report.spread["t_max"],
                        g_report.spread["t_min"], f_fit.structure, n_points=10_000,
                        seed=opts.seed)
    again = Design(design.controller_zpk, fit.zpk, problem=problem.name, name="synth")
    rep = with_prefilter(problem, again, g_report) or \
        verify_continuous(problem, again, time_domain=False, n_jobs=opts.n_jobs, box_search=False)
    if (rep.certified, -rep.check(problem.tracking_spec.name).worst_excess_db) > \
            (report.certified, -check.worst_excess_db):
        return again, rep, replace(fit, tried=f_fit.tried)
    return design, report, f_fit


def _polish_on_samples(problem: Problem, structure: ControllerStructure, start: Candidate,
                       design: Design, certified: bool, tpl: Templates,
                       unstable_rows: list[np.ndarray], opts: SynthOptions, budget: _Budget,
                       say, report: Report | None = None
                       ) -> tuple[Design, Report, Polished] | None:
    """Reshape G with every spec imposed on the sampled closed loops
    (:func:`loopshape.polish_on_samples`), refined by the dense check like the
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
    stab = [_stability_poly(problem, problem.plant.nominal_values(), structure)] + \
        [_stability_poly(problem, row, structure) for row in unstable_rows]
    state = {"omega": tpl.omega, "values": tpl.parameters, "stab": stab, "tpl": tpl,
             "n_grid": int(tpl.parameters.shape[0]),
             "iterations": opts.polish_iterations, "budget": budget}
    if report is not None:
        _sample_failures(problem, structure, report, state, opts, False, -_NEAR_PEAK_DB)
        state["screen"] = _screen_rows(report)  # (the start's own dense check)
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
        f_fit = fit_prefilter_grown(problem, g_rep.omega, g_rep.spread["t_max"],
                                    g_rep.spread["t_min"], problem.prefilter, seed=opts.seed)
        _say_grown(f_fit, say)
        say(f"  polish: {_clearance_text(f_fit.clearance_db)}")
        f = f_fit.zpk
    cand = Design(pol.zpk, f, problem=problem.name, name="synth")
    # (without a prefilter the design is the polished G, which g_rep checked)
    rep = g_rep if f is None else with_prefilter(problem, cand, g_rep) or \
        verify_continuous(problem, cand, time_domain=False, n_jobs=opts.n_jobs, box_search=False)
    if f_fit is not None and not rep.n_unstable:
        cand, rep, f_fit = _refit_between_fit_points(problem, cand, rep, f_fit, g_rep, opts,
                                                     say)
    # held only within tolerance_db (a fitted F a little outside the band) is not
    # held: CONTRACT's "<= 0 means held", and the box search asks it too
    # (dycops_dcmotor_fourth_order: F clearance -0.001 dB, tracking +0.0008 dB)
    strict = rep.certified and not _failures(problem, rep, tracking=True,
                                             tol=_POLISH_TARGET_DB)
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
    dc_box = _dc_gain_box(problem, structure, state["values"], room)
    if dc_box is None and problem.tracking_spec.band[0] < state["omega"].min() and \
            g_rep.omega.min() < state["omega"].min():
        # the band reaches below the sampled frequencies (towards DC): sample the
        # lowest verified frequency as well
        state["omega"] = np.union1d(state["omega"], [g_rep.omega.min()])
        state["tpl"] = compute_templates(problem, state["omega"], values=state["values"],
                                         n_jobs=opts.n_jobs)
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
        state["iterations"] = int(share * opts.polish_iterations)
        found = attempt(xg, xf, lbf, ubf, khf0)
        if found is not None and state["iterations"] > _FREE_F_AGAIN * opts.polish_iterations:
            # the refinement kept F fixed; with work left (same budget), free F once
            # more on every sample the refinement has gathered
            say("  polish: work budget left: G and F again, F free, from the certified "
                "design")
            # at most a quarter of the budget: an improvement is small when it comes
            # (fip_step's ran 189 s and ended 11 dB worse)
            state["iterations"] = min(state["iterations"], opts.polish_iterations // 4)
            pj = found[2]
            again = attempt(pj.x, np.clip(pj.x_prefilter, lbf, ubf), lbf, ubf, pj.log10_khf)
            found = again or found
    return found


def _clearance_text(db: float) -> str:
    """The fitted prefilter's room in the tracking band G leaves, in words."""
    if db >= 0:
        return f"the prefilter F fits the tracking band the controller leaves ({db:.3f} dB inside)"
    return (f"the prefilter F of this structure does not fit the tracking band the controller "
            f"leaves ({-db:.3f} dB outside it at worst)")


def _say_grown(fit: PrefilterFit, say) -> None:
    """Say which default prefilter structures were tried before the fitted one."""
    if len(fit.tried) > 1:
        say("  prefilter structures tried: " + "; ".join(
            f"{st.describe()} {c:+.3f} dB" for st, c in fit.tried))


# A refinement round that corrects the last polish solution keeps every parameter
# within this much of it (log10 of a root or the gain, or ζ): a small correction
# is all it needs, and over the whole range IPOPT sometimes left for a far worse
# basin (toolbox_1 and fip_paper did, by 5 and 44 dB, while this was written)
_LOCAL_STEP = 0.1
_LOCAL_DB = 0.5  # ... when it fails by at most this much (no unstable closed loop)

# The polish refines until every excess is at most 0 dB (CONTRACT: "≤ 0 means held"),
# not only within the problem's tolerance_db, which is there for printed hand designs.
_POLISH_TARGET_DB = 0.0


def _polish_rounds(problem: Problem, structure: ControllerStructure, sign: int,
                   x0: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, room: float,
                   state: dict, opts: SynthOptions, say, prefilter: tuple | None = None
                   ) -> tuple[Polished, Report] | None:
    """Polish G (and F: ``prefilter`` = (DCParametrization, xf0, lbf, ubf)) and refine
    the sampled frequencies/plants until the dense check passes: of G alone (every
    non-tracking spec, the spread, stability), or of G and F (every spec).
    ``state`` carries the sampled frequencies, plants and stability plants between
    calls, and the deadline."""
    shift = opts.stability_shift * float(problem.design_omega.min())

    def solve(x_start, lo, hi, prefilter):
        return polish_on_samples(problem, structure, sign, x_start, state["tpl"], state["stab"],
                                 lo, hi, margin_db=state.get("margin", opts.polish_margin_db),
                                 tracking_margin_db=room, stability_shift=shift,
                                 max_iter=150 if prefilter is None else 300,
                                 shape_prefilter=prefilter, always=state.get("always"),
                                 prune_db=opts.polish_prune_db,
                                 prune_far_db=opts.polish_prune_far_db,
                                 boundary_rows=state.get("n_grid"), n_jobs=opts.n_jobs,
                                 max_iter_total=state["iterations"],
                                 max_seconds=state["budget"].left())

    local = False  # re-solve within _LOCAL_STEP of the last solution
    near_only = False  # ... and not again over the whole range when that fails
    kept = None  # a certified result IPOPT left short of an optimum, gone on from
    # IPOPT stopping short of the samples' limits (its iteration limit, a failed
    # restoration) says nothing of the problem: the polish goes on from there, or
    # starts again near the round's start, this many times (each a round, its
    # iterations from the budget), instead of ending on a rounding-level path
    # (toolbox_ex5_acc: its round-0 polish from the same G, the start moved by 10⁻⁶
    # relative, ends with an unstable nominal loop for 2 of 30 moves)
    restarts_left = 2
    for rnd in range(opts.polish_rounds):
        if state["iterations"] <= 0:
            say(f"  polish: work budget ({opts.polish_iterations} IPOPT iterations) spent")
            return kept
        if state["budget"].spent("polish"):
            say("  polish: time limit reached")
            return kept
        near = None  # the step around x0 this round's solution was confined to
        tried_near = local  # (this round solved within the step, whatever came after)
        if local:
            near = (np.maximum(lbx, x0 - _LOCAL_STEP), np.minimum(ubx, x0 + _LOCAL_STEP))
            pol = solve(x0, *near, prefilter)
            if not pol.feasible and not near_only:
                say("  polish: not met near the last solution; again over the whole range")
                state["iterations"] -= pol.iterations  # (both solves are the round's work)
                pol, near = solve(x0, lbx, ubx, prefilter), None
        else:
            pol = solve(x0, lbx, ubx, prefilter)
        near_only = False
        state["iterations"] -= pol.iterations
        if pol.status == "Maximum_WallTime_Exceeded":
            state["budget"].spent("polish")  # (IPOPT stopped at the user's limit)
        what = "" if prefilter is None else " (G and F)" if np.any(prefilter[2] < prefilter[3]) \
            else " (G, F fixed)"
        say(f"polish {rnd}{what}: {pol.n_points} sampled "
            f"points, khf {10 ** pol.log10_khf:.6g} ({20 * pol.log10_khf:.2f} dB), "
            f"{pol.status}, {pol.iterations} iterations, {pol.seconds:.1f} s")
        if not pol.feasible:
            say(f"  polish: sampled constraints not met (slack {pol.max_violation_db:.3g} dB"
                + ("" if pol.nominal_stable else ", nominal loop unstable") + ")")
            if pol.converged or not restarts_left or rnd + 1 >= opts.polish_rounds:
                return kept  # (converged with slack: the samples' limits are not met)
            restarts_left -= 1
            if pol.nominal_stable and pol.max_violation_db <= _LOCAL_DB:
                say(f"  polish: IPOPT stopped short ({pol.status}); going on from there")
                x0, local = pol.x, True
                if prefilter is not None:
                    prefilter = (prefilter[0], pol.x_prefilter) + tuple(prefilter[2:])
            elif not tried_near:
                # it wandered off (an unstable loop, or far outside the limits): from
                # the round's start again, confined to the step around it
                say(f"  polish: IPOPT stopped short ({pol.status}) far from the samples' "
                    "limits; again from this round's start, within a step of it")
                local = near_only = True
            else:
                return kept  # (confined to the step already)
            continue
        with_f = prefilter is not None
        design = Design(pol.zpk, pol.prefilter, problem=problem.name, name="synth")
        rep, screened = _polish_check(problem, design, state, opts, with_f)
        failures = _failures(problem, rep, tracking=with_f, tol=_POLISH_TARGET_DB)
        if not failures:
            # the samples hold: search the parameter box between them (the dense
            # check searched it already)
            box = rep.box if rep.box is not None else search_box(problem, design, rep)
            rows, omegas = _box_additions(problem, box, with_f, _POLISH_TARGET_DB)
            have = state["values"]
            always = state.get("always", np.zeros(0, int))
            known = [int(np.flatnonzero(m)[0]) for m in
                     (np.all(np.isclose(have, r[None, :]), axis=1) for r in rows) if m.any()]
            rows = [r for r in rows if not np.any(np.all(np.isclose(have, r[None, :]), axis=1))]
            new_known = np.setdiff1d(np.array(known, int), always)
            omegas = [w for w in omegas
                      if np.min(np.abs(np.log(state["omega"] / w))) > 1e-9]
            if not rows and not omegas and not new_known.size:
                worst = max((c.excess_db for c in box.specs), default=-math.inf)
                if 0.0 < worst <= _PEAK_GAP_DB and state.get("box_regrown", 0) < 2:
                    # it fails by a little where it has sampled already (between
                    # the sampled plants of a template's boundary): the margin
                    # grows by that much and the polish goes on from here
                    state["box_regrown"] = state.get("box_regrown", 0) + 1
                    _grow_margin(state, opts, worst)
                    say(f"  box search: exceeds by {worst:+.4f} dB where it has sampled "
                        "already; the polish's margin grows by that much")
                    x0, local = pol.x, True
                    if with_f:
                        prefilter = (prefilter[0], pol.x_prefilter, pol.x_prefilter,
                                     pol.x_prefilter)
                    continue
                if _box_additions(problem, box, with_f, problem.verification.tolerance_db)[0]:
                    say("  polish: the box search fails where it has sampled already")
                    # (a certified result gone on from beats one that fails)
                    return kept or (pol, rep)
                # (a solution on a side of the step that is not the root box's)
                edge = near is not None and bool(np.any(
                    ((pol.x <= near[0] + 1e-6) & (near[0] > lbx + 1e-6)) |
                    ((pol.x >= near[1] - 1e-6) & (near[1] < ubx - 1e-6))))
                if (not pol.converged or edge) and rnd + 1 < opts.polish_rounds and \
                        (kept is None or pol.log10_khf < kept[0].log10_khf - _GOING_ON):
                    # certified where IPOPT stopped short (its iteration limit, a failed
                    # restoration), or on the edge of the step it was confined to, not at
                    # an optimum: go on from there while khf still falls
                    # (toolbox_ex5_acc stopped at -73.50 dB for one seed, -73.61 for
                    # another; from starts moved by 10⁻⁶ relative, at -69.46 dB on the
                    # edge of its steps of 0.1 in log10 k, 2 dB, and at -68.87 dB where
                    # IPOPT's restoration failed)
                    kept = (pol, rep)
                    say(f"  polish: certified where IPOPT stopped short ({pol.status}); "
                        "going on from there" if not edge else
                        "  polish: certified on the edge of its step; going on from there")
                    x0, local = pol.x, True
                    continue
                return _lower(kept, (pol, rep))
            # (a peak between the check frequencies, or a plant between the samples)
            say(f"  box search: exceeds between the samples (worst at ω = "
                f"{box_worst_omega(box):.4g} rad/s): {len(rows)} plants and {len(omegas)} "
                "frequencies sampled too")
            n_have = have.shape[0]
            if rows:
                state["values"] = np.vstack([have] + [r[None, :] for r in rows])
            state["always"] = np.union1d(np.union1d(always, new_known),
                                         np.arange(n_have, n_have + len(rows))).astype(int)
            if omegas:
                state["omega"] = np.union1d(state["omega"], omegas)
            if box.poles is not None and not box.poles.stable and rows:
                state["stab"].append(_stability_poly(problem, rows[-1], structure))
            state["tpl"] = compute_templates(problem, state["omega"], values=state["values"],
                                             n_jobs=opts.n_jobs)
            x0, local = pol.x, True
            if with_f:
                prefilter = (prefilter[0], pol.x_prefilter, pol.x_prefilter, pol.x_prefilter)
            continue
        say("  fails: " + "; ".join(_describe_failure(*f) for f in failures))
        worst_fail = max(f[1] for f in failures)
        if worst_fail <= _PEAK_GAP_DB:
            # a peak between the samples, next to them: the samples alone chase it
            # a round at a time as it moves (toolbox-1: +0.003, then +0.002 dB at
            # 190.4, then 189.3 rad/s); the margin grows by what it fell short
            _grow_margin(state, opts, worst_fail)
        if not _sample_failures(problem, structure, rep, state, opts, with_f,
                                _POLISH_TARGET_DB):
            # nothing left to sample: a design held within tolerance_db is kept (on
            # the whole dense check, not only on its screen)
            if screened:
                rep, _ = _polish_check(problem, design, {}, opts, with_f)
            return kept if _failures(problem, rep, tracking=with_f) else \
                _lower(kept, (pol, rep))
        if with_f:
            # G and F together: go on from this round's solution with F fixed (F fits
            # there; the failures left between the samples are small, and G alone,
            # with its exact Hessian, corrects them in a fraction of the time)
            x0, local = pol.x, True
            prefilter = (prefilter[0], pol.x_prefilter, pol.x_prefilter, pol.x_prefilter)
        elif not rep.n_unstable and max(f[1] for f in failures) <= _LOCAL_DB:
            # G alone, failing by a little: a small correction of this round's
            # solution (a re-solve from the first start, or over the whole range,
            # may wander to another basin)
            x0, local = pol.x, True
        else:
            local = False
    return kept


def _polish_check(problem: Problem, design: Design, state: dict, opts: SynthOptions,
                  with_f: bool) -> tuple[Report, bool]:
    """The dense check of a polish round's design, box search included, and False;
    or, when it fails on the screen (``state["screen"]``: the plants where the last
    dense check was worst at some frequency), the screen's check and True. A round
    that still fails where the last one did costs a fraction of the dense check
    (toolbox-2: 0.03 s against 0.5 s, three rounds of four); a failure on the screen
    is one of the dense check (its plants are verification samples)."""
    rows = state.get("screen")
    if rows is not None:
        quick = verify_continuous(problem, design, values=rows, time_domain=False,
                                  n_jobs=opts.n_jobs,
                       box_search=False)
        if _failures(problem, quick, tracking=with_f, tol=_POLISH_TARGET_DB):
            return quick, True
    rep = verify_continuous(problem, design, time_domain=False, n_jobs=opts.n_jobs)
    state["screen"] = _screen_rows(rep)
    return rep, False


# the screen is skipped when it would hold more than this share of the dense check's
# plants (it would save little)
_SCREEN_SHARE = 0.25


def _screen_rows(rep: Report) -> np.ndarray | None:
    """Parameter rows of the plants where ``rep`` found a spec's worst case at some
    frequency (the spread's extremes, the unstable loops and the nominal too), or
    None when they are more than _SCREEN_SHARE of its plants."""
    idx = [c.worst_plant_by_frequency[np.isfinite(c.excess_by_frequency)]
           for c in rep.checks if c.worst_plant_by_frequency is not None]
    if rep.spread is not None and "t_rows" in rep.spread:
        idx.append(rep.spread["t_rows"].ravel())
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
# frequencies sampled on either side of each peak, 0.008 decade apart: a resonance
# peak moves as the polish reshapes G (toolbox-1: 213.6 -> 193.7 -> 191.5 rad/s,
# 0.05 decade, over three rounds with two)
_NEIGHBOURS = 6


def _grow_margin(state: dict, opts: SynthOptions, by_db: float) -> None:
    """The polish's margin (``state["margin"]``, from ``opts.polish_margin_db``)
    grows by ``by_db``: a failure between samples that the samples cannot reach."""
    state["margin"] = state.get("margin", opts.polish_margin_db) + by_db


def _sample_failures(problem: Problem, structure: ControllerStructure, rep: Report,
                     state: dict, opts: SynthOptions, with_f: bool, peak_db: float) -> bool:
    """Sample what the dense check ``rep`` found for the polish's next round: the
    peaks of every spec's excess above ``peak_db`` (with _NEIGHBOURS on either side), the
    worst plant of every failing check (at every frequency from then on, on its
    template's boundary or not), and the worst unstable plants' Routh
    conditions. False when there was nothing new to sample."""
    new_w = _new_frequencies(problem, rep, state["omega"], opts.max_new_frequencies,
                             neighbours=_NEIGHBOURS, tracking=with_f, tol=peak_db)
    always = state.get("always", np.zeros(0, int))
    known, new_rows = _failing_plants(problem, rep, state["values"], tracking=with_f,
                                      tol=_POLISH_TARGET_DB)
    known = np.setdiff1d(known, always)
    n_have = state["values"].shape[0]
    state["always"] = np.union1d(always, np.concatenate(
        [known, np.arange(n_have, n_have + len(new_rows))])).astype(int)
    if rep.n_unstable:
        worst = rep.unstable_indices[np.argsort(
            -rep.max_pole_real[rep.unstable_indices])][:3]
        state["stab"] += [_stability_poly(problem, rep.parameters[i], structure)
                          for i in worst]
    if not new_w.size and not new_rows and not known.size and not rep.n_unstable:
        return False
    state["omega"] = np.union1d(state["omega"], new_w)
    if new_rows:
        state["values"] = np.vstack([state["values"]] + [r[None, :] for r in new_rows])
    state["tpl"] = compute_templates(problem, state["omega"], values=state["values"],
                                     n_jobs=opts.n_jobs)
    return True


def _describe_failure(name: str, excess: float, omega: float) -> str:
    if name.startswith("closed-loop stability"):
        count = name[len("closed-loop stability"):].strip(" ()").split()[0]
        return (f"{count} closed loops of the verification set are unstable (largest pole "
                f"real part {excess:+.4g})")
    return f"{name} exceeds its bound by {excess:+.3f} dB at ω = {omega:.4g} rad/s"


def _rank(failures: list, cand: Candidate) -> tuple:
    return (len(failures), sum(max(0.0, f[1]) for f in failures), cand.log10_khf)


def _structures(base: ControllerStructure) -> list[ControllerStructure]:
    """The given structure, then (with max_order) larger ones: a lead/lag pair
    (zero + pole) at a time, then a complex pole pair."""
    out = [base]
    if base.max_order is None:
        return out
    s = base
    while s.n_poles + 1 <= base.max_order:
        s = replace(s, real_zeros=s.real_zeros + 1, real_poles=s.real_poles + 1)
        out.append(s)
    return out


def _dc_gain_box(problem: Problem, structure: ControllerStructure, values: np.ndarray,
                 room_db: float) -> tuple[float, float] | None:
    """(lo, hi) of log10 F(0) when tracking at DC is F(0) alone, else None.

    With a band from 0 and a loop with an integrator for every plant (T(0) = 1),
    tracking at s = 0 asks lower(0) ≤ F(0) ≤ upper(0): a box on F's DC gain
    (``room_db`` inside each end when the band allows) rather than sampled rows.
    """
    spec = problem.tracking_spec
    if spec is None or spec.band[0] > 0:
        return None
    polys = _plant_polynomials(problem, np.atleast_2d(values))
    if polys is None:
        return None
    kn = trailing_zeros(polys[0])
    kd = trailing_zeros(polys[1])
    if int(np.min(kd + structure.integrators - kn)) < 1:
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = float(spec.lower_mag(np.zeros(1))[0])
        hi = float(spec.upper_mag(np.zeros(1))[0])
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        return None
    m = min(room_db, 0.2 * 20 * math.log10(hi / lo))
    return math.log10(lo) + m / 20.0, math.log10(hi) - m / 20.0


def controller_signs(problem: Problem, structure: ControllerStructure
                     ) -> tuple[list[int], str]:
    """The signs of G to search, and why when "auto" settles on one.

    G's roots all lie in the left half plane, so its numerator and denominator
    (integrators divided out) have positive coefficients. With L strictly proper,
    the characteristic function c(s) = d(s) + sign(G)·|K|·n(s)·e^(−sτ) of the
    nominal loop (common factors s cancelled) is real on the positive real axis
    and has the sign of a, the plant denominator's leading coefficient, as
    s → +∞. Where c(0) cannot have that sign, c has a real root s > 0. That
    settles the sign in two cases:

    - the loop keeps an integrator: c(0) has the sign of sign(G)·b, with b the
      plant numerator's lowest nonzero coefficient;
    - L(0) is finite and a disturbance spec whose band starts at 0 asks
      |S(0)| = 1/|1 + L(0)| < 1: then L(0) > 0 or L(0) < −2, and of those only the
      one with c(0) of the sign of a is stable, which again asks sign(G)·b·a > 0.

    In either case only sign(G) = sign(a·b) can stabilize the nominal loop;
    otherwise (or for a plant without polynomial form) both signs are searched."""
    if problem.controller.sign != "auto":
        return [int(problem.controller.sign)], ""
    nominal = problem.plant.nominal_values()
    try:
        plant = _stability_poly(problem, nominal, structure)
    except NotImplementedError:
        return [1, -1], ""
    if isinstance(plant, NyquistPlant):  # measured: no polynomials to read signs from
        return [1, -1], ""
    pn, pd, cancel = plant
    kn = int(trailing_zeros(pn[None, :])[0])
    kd = int(trailing_zeros(pd[None, :])[0])
    integrators_left = kd + structure.integrators - cancel
    relative_degree = (pd.size - 1 + structure.n_poles) - (pn.size - 1 + structure.n_zeros)
    if relative_degree < 1:
        return [1, -1], ""
    b, a = pn[pn.size - 1 - kn], pd[0]
    sign = 1 if a * b > 0 else -1
    if integrators_left >= 1:
        why = "the nominal loop keeps an integrator"
    elif cancel == kn:  # L(0) finite and nonzero
        why = _dc_sensitivity_spec(problem, b / pd[pd.size - 1 - kd] if kn == kd else None)
        if not why:
            return [1, -1], ""
    else:
        return [1, -1], ""
    return [sign], (f"sign {sign:+d} (\"auto\"): {why}, so sign {-sign:+d} would leave a "
                    "closed-loop pole on the positive real axis")


def _dc_sensitivity_spec(problem: Problem, p_dc: float | None) -> str:
    """Why a spec asks |S(0)| < 1 of the nominal loop, or "" if none does
    (``p_dc``: the nominal plant's DC gain, None where it is 0 or infinite)."""
    zero = np.zeros(1)
    for spec in problem.specs:
        if spec.band[0] > 0:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            w0 = float(spec.upper_mag(zero)[0])
        if spec.kind == "output_disturbance":
            s0 = w0
        elif spec.kind == "input_disturbance" and p_dc is not None:
            s0 = w0 / abs(p_dc)
        else:
            continue
        if np.isfinite(s0) and s0 < 1.0:
            return f"the {spec.name} spec asks |S(0)| <= {s0:.3g} < 1"
    return ""


def _plant_polynomials(problem: Problem, values: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray] | None:
    """The plant rows' (num, den); a state-space family's from its poles and zeros
    (:func:`qftsynth.model.statespace.transfer_polynomials`: the NLP's Routh conditions
    need a polynomial; everything that certifies uses the matrices)."""
    polys = problem.plant.polynomials(values)
    if polys is None:
        mats = problem.plant.state_space(values)
        if mats is not None:
            from ..model.statespace import transfer_polynomials

            polys = transfer_polynomials(*mats)
    return polys


def _stability_poly(problem: Problem, row: np.ndarray, structure: ControllerStructure
                    ) -> tuple[np.ndarray, np.ndarray, int] | NyquistPlant:
    """(num, den, s-factors cancelled in L) of one plant, Padé for a delay; for a
    measured plant its case as a :class:`~qftsynth.lti.nyquist.NyquistPlant` (no
    polynomials: loop shaping and the global stage judge its closed loop by the
    Nyquist criterion on the measured frequencies)."""
    if isinstance(problem.plant, MeasuredPlant):
        return problem.plant.nyquist_plant(np.asarray(row, float))
    polys = _plant_polynomials(problem, np.asarray(row, float)[None, :])
    if polys is None:
        raise NotImplementedError("synthesis needs a polynomial plant family")
    pn, pd = polys
    delay = problem.plant.delays(np.asarray(row, float)[None, :])
    if delay[0] > 0:
        from ..lti.tf import polymul_rows

        dn, dd = pade_coefficients(delay, 6)
        pn = polymul_rows(pn, dn)
        pd = polymul_rows(pd, dd)
    pn = np.trim_zeros(pn[0], "f")
    pd = np.trim_zeros(pd[0], "f")
    kn = int(trailing_zeros(pn[None, :])[0])
    kd = int(trailing_zeros(pd[None, :])[0])
    cancel = min(kn, kd + structure.integrators)
    return pn, pd, cancel


def _failures(problem: Problem, report: Report, tracking: bool = False,
              tol: float | None = None) -> list[tuple[str, float, float]]:
    """What fails: every closed loop must be stable, and every spec hold (excess at
    most ``tol``, by default the problem's ``tolerance_db``). With ``tracking``
    False the design is G alone: tracking is then the spread (a prefilter can
    fit), not the tracking check itself."""
    tol = problem.verification.tolerance_db if tol is None else tol
    out = [(c.spec, c.worst_excess_db, c.at_frequency) for c in report.checks
           if (tracking or c.kind != "tracking") and c.worst_excess_db > tol]
    if not tracking and report.spread is not None and report.spread["worst_db"] > tol:
        out.append(("tracking spread", report.spread["worst_db"], report.spread["at_frequency"]))
    if report.n_unstable:
        i = int(report.unstable_indices[np.argmax(report.max_pole_real[report.unstable_indices])])
        out.append((f"closed-loop stability ({report.n_unstable} unstable)",
                    float(report.max_pole_real[i]), math.nan))
    return out


def _below_design(new_w: np.ndarray, have: np.ndarray, per_decade: float) -> np.ndarray:
    """Log-spaced frequencies (``per_decade``) from a fifth of a decade below the
    lowest of ``new_w`` up to the lowest of ``have``, when ``new_w`` reaches below
    ``have`` (empty otherwise)."""
    if not new_w.size or new_w.min() >= have.min() or per_decade <= 0:
        return np.zeros(0)
    lo, hi = math.log10(new_w.min()) - 0.2, math.log10(have.min())
    n = max(2, int(round((hi - lo) * per_decade)) + 1)
    return np.logspace(lo, hi, n)[:-1]


def _new_frequencies(problem: Problem, report: Report, have: np.ndarray, limit: int,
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
        curves.append(np.where(active, sp["family_db"] - sp["allowed_db"], -np.inf))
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


def _failing_plants(problem: Problem, report: Report, have: np.ndarray,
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
