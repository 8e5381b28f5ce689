"""Dense verification: the certificate of a design.

Evaluates every spec on the dense check grid for a plant set denser than the
design templates, computes the closed-loop poles of every verified plant
(after cancelling exact common factors of L = PG at s = 0), and, for
tracking problems, the step responses of the family. ``certified`` is true
only when every spec holds everywhere checked AND every closed loop is stable
(CONTRACT §2). Nothing here uses the bounds: it is an independent check.

Takes: Problem and Design.  Returns: :class:`Report`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..lti.poly import pade_coefficients
from ..lti.steps import StepResult, step_batch, step_batch_ss
from ..lti.tf import ZPK, polymul_rows
from ..model.design import Design
from ..model.margins import SYNTHESIS_RADIUS, LoopMargins
from ..model.measured import MeasuredPlant, measured_notes
from ..model.plant import sample_parameters
from ..model.problem import Problem
from ..model.steptargets import TARGET_KINDS, target_excess
from .certificate import (
    Report,
    SpecCheck,
    StepSummary,
    TrackingSpread,
    finite_or_none,
    step_figure_text,
)
from .closedloop import (
    PADE_ORDER,
    closed_loop_poles,
    largest_real_part,
    loop_polynomials,
    nyquist_stability,
    state_space_loops,
)
from .simulate import step_horizon
from .sweep import Sweep, join_margins, sweep_plants
from .worstcase import BoxSearch, BoxSearchOptions, box_notes, search_box, search_step_targets

__all__ = ["Report", "SpecCheck", "StepSummary", "verification_samples",
           "with_step_responses", "with_step_search", "step_figures", "family_step_curves",
           "step_target_checks", "step_figure_text", "step_horizon", "verify_continuous",
           "resonance_frequencies", "check_plants"]


def verification_samples(problem: Problem) -> tuple[np.ndarray, int, str]:
    """The verification plant set: grid + seeded random + nominal.

    See :class:`~qftsynth.VerificationSampling` for the default.
    """
    plant = problem.plant
    cases = plant.cases()
    if cases is not None:  # a measured family: every case, nothing between them
        nominal_index = int(np.flatnonzero(np.all(cases == plant.nominal_values(), axis=1))[0])
        return cases, nominal_index, f"every measured case ({cases.shape[0]} plants)"
    n_unc = len(plant.uncertain)
    nominal = plant.nominal_values()
    if n_unc == 0:
        return nominal[None, :], 0, "fixed plant (no uncertainty)"
    ver = problem.verification
    design_pts = problem.sampling.resolved_points(n_unc) \
        if problem.sampling.method == "grid" else None
    k = ver.grid_points(n_unc, design_pts)
    parts = [sample_parameters(plant.parameters, "grid", k)]
    if ver.random:
        parts.append(sample_parameters(plant.parameters, "random", ver.random, ver.seed))
    parts.append(nominal[None, :])
    values = np.concatenate(parts)
    desc = (f"grid {k}^{n_unc} = {k ** n_unc} + {ver.random} random (seed {ver.seed}) "
            f"+ nominal = {values.shape[0]} plants")
    return values, values.shape[0] - 1, desc


def verify_continuous(problem: Problem, design: Design, *, omega: np.ndarray | None = None,
                      values: np.ndarray | None = None, time_domain: bool = True,
                      n_jobs: int = 1, keep_curves: int = 60, box_search: bool | None = None,
                      box_options: BoxSearchOptions | None = None) -> Report:
    """:func:`qftsynth.verify` of a continuous design on a continuous problem (the
    parameters are :func:`qftsynth.verify`'s; a sampled problem is reduced to one of
    these by :func:`qftsynth.analysis.digital.verify_digital`).

    The stages: the plants and the check grid; the closed loops' stability (which
    may add frequencies to a default grid); every spec on the sampled plants; the
    tracking spread; the step responses and their targets; the search over the
    parameter box."""
    measured = isinstance(problem.plant, MeasuredPlant)
    if box_search is None:
        box_search = values is None
    default_grid = omega is None and not measured
    omega = _check_grid(problem, omega, measured)
    values, nominal_index, sampling = check_plants(problem, values)
    g = design.controller_zpk
    f, notes = _prefilter_of(problem, g, design.prefilter_zpk)

    loops = loop_polynomials(problem, values, g)
    verdict = nyquist_stability(problem, values, g)
    max_real, cl_poles, more = _family_stability(problem, values, g, loops, verdict)
    notes += more
    slowest = None
    if default_grid:
        omega, slowest, more = _extended_grid(problem, omega, g, f, cl_poles)
        notes += more

    sweep = sweep_plants(problem, values, nominal_index, omega, g, f, keep_curves, n_jobs)
    checks, envelopes, more = _spec_checks(problem, values, omega, sweep)
    notes += more
    spread = _tracking_spread(problem, omega, sweep)

    unstable = np.flatnonzero(~(max_real < 0.0))
    step, step_checks, more = _time_domain(problem, values, nominal_index, g, f, unstable,
                                           keep_curves, loops, time_domain)
    notes += more
    certified = all(c.passed for c in (*checks, *step_checks) if c.counts) and \
        unstable.size == 0
    report = Report(problem=problem.name, design=design.name, certified=certified,
                    checks=checks, omega=omega, parameters=values,
                    names=problem.plant.names, nominal_index=nominal_index, sampling=sampling,
                    n_unstable=int(unstable.size), unstable_indices=unstable,
                    max_pole_real=max_real, spread=spread, envelopes=envelopes,
                    curves={"indices": np.asarray(sweep.curve_rows), **sweep.curves},
                    step=step, notes=tuple(notes), step_checks=step_checks, nyquist=verdict,
                    grid_slowest=slowest)
    return _with_box_search(problem, design, report, box_search, measured, box_options)


def _check_grid(problem: Problem, omega: np.ndarray | None, measured: bool) -> np.ndarray:
    """The check frequencies [rad/s]: those given, else the spec's check and design
    frequencies (a measured family: its measured frequencies only, CONTRACT §7)."""
    if omega is None and measured:
        omega = problem.check_omega
    elif omega is None:
        omega = np.union1d(problem.check_omega, problem.design_omega)
    return np.asarray(omega, dtype=float)


def check_plants(problem: Problem, values: np.ndarray | None
                  ) -> tuple[np.ndarray, int, str]:
    """(parameter rows, the nominal plant's row, how they were chosen): the
    verification samples, or the rows given with the nominal plant added if absent."""
    if values is None:
        return verification_samples(problem)
    values = np.atleast_2d(np.asarray(values, dtype=float))
    nominal = problem.plant.nominal_values()
    match = np.flatnonzero(np.all(values == nominal[None, :], axis=1))
    if match.size:
        nominal_index = int(match[0])
    else:
        values = np.vstack([values, nominal[None, :]])
        nominal_index = values.shape[0] - 1
    return values, nominal_index, f"{values.shape[0]} given plants"


def _prefilter_of(problem: Problem, g: ZPK, f: ZPK | None) -> tuple[ZPK | None, list[str]]:
    """The prefilter checked (F = 1 for tracking without one) and the notes on it and on
    an improper controller."""
    notes: list[str] = []
    if problem.has_tracking and f is None:
        f = ZPK.constant(1.0)
        notes.append(NO_PREFILTER)
    if not g.is_proper:
        # F·G/(1 + PG) is what a reference step drives u through: F's own roll-off may
        # make it proper
        rel = g.relative_degree + (f.relative_degree if f is not None else 0)
        notes.append(f"controller is improper ({-g.relative_degree} more zeros than poles)"
                     + (": its control effort for a step is not bounded (an impulse at t = 0)"
                        if rel < 0 else "; the prefilter's roll-off keeps the control effort "
                        "of a reference step bounded"))
    return f, notes


def _family_stability(problem: Problem, values: np.ndarray, g: ZPK, loops: tuple | None,
                      verdict) -> tuple[np.ndarray, list | None, list[str]]:
    """(largest pole real part per plant, the closed-loop poles per plant or None, notes):
    from the Nyquist ``verdict`` of a measured family, else from the poles."""
    if verdict is not None:
        return verdict.sigma(), None, list(measured_notes(problem.plant, verdict))
    max_real, note, cl_poles = _closed_loop_stability(problem, values, g, loops)
    return max_real, cl_poles, [note] if note else []


def _extended_grid(problem: Problem, omega: np.ndarray, g: ZPK, f: ZPK | None,
                   cl_poles: list | None) -> tuple[np.ndarray, float | None, list[str]]:
    """The default check grid with the resonance frequencies of lightly damped
    closed-loop poles above it and the slow frequencies below it (a band reaching
    towards DC), the slowest dynamics (:func:`_slowest`), and notes on what was added."""
    notes = []
    if cl_poles is not None:
        extra = resonance_frequencies(cl_poles, omega.max())
        if extra.size:
            omega = np.union1d(omega, extra)
            notes.append(f"{extra.size} frequencies above the check grid added at lightly "
                         "damped closed-loop poles (their resonance peaks)")
    slowest = _slowest(problem, g, f, cl_poles)
    low = _slow_frequencies(problem, slowest, omega.min())
    if low.size:
        omega = np.union1d(omega, low)
        notes.append(f"{low.size} frequencies below the check grid added, down to "
                     f"{low[0]:.3g} rad/s: a spec's band starts below the grid, and "
                     "responses are flat only two decades below the slowest closed-loop "
                     "pole or root of G, F or a bound")
    return omega, slowest, notes


def _spec_checks(problem: Problem, values: np.ndarray, omega: np.ndarray, sweep: Sweep
                 ) -> tuple[tuple[SpecCheck, ...], dict, list[str]]:
    """One SpecCheck per spec from the sweep (margins specs: their worst margins), the
    envelopes for the figures, and a note for each spec with no frequency in its band."""
    checks = []
    envelopes = {}
    notes = []
    for sp in problem.specs:
        active = sp.active(omega)
        exc = np.where(active, sweep.worst[sp.name], -np.inf)
        if np.any(active):
            j = int(np.argmax(exc))
            w_db = float(exc[j])
            at = float(omega[j])
            params = {k: float(v) for k, v in zip(problem.plant.names,
                                                   values[sweep.worst_idx[sp.name][j]],
                                                   strict=True)}
        else:
            w_db, at, params = -math.inf, math.nan, {}
            notes.append(f"spec '{sp.name}' has no check frequency inside its band")
        passed = bool(w_db <= problem.verification.tolerance_db) and not math.isnan(w_db)
        check = SpecCheck(sp.name, sp.kind, passed, w_db, at, params, exc,
                          sweep.worst_idx[sp.name], informational=sp.derived_band)
        if sp.kind == "margins":
            check = _margins_check(problem, sp, check, join_margins(sweep.margin_parts[sp.name]),
                                   values, omega)
        checks.append(check)
        envelopes[sp.name] = {"max": sweep.env_max[sp.name], "min": sweep.env_min[sp.name],
                              "bound": np.abs(sp.bound.freqresp(omega)),
                              "lower": None if sp.lower is None
                              else np.abs(sp.lower.freqresp(omega)),
                              "active": active}
    return tuple(checks), envelopes, notes


def _tracking_spread(problem: Problem, omega: np.ndarray, sweep: Sweep
                     ) -> TrackingSpread | None:
    """The family's spread max|T|/min|T| against the tracking band's upper/lower,
    which no prefilter changes (None without a tracking spec)."""
    tracking = problem.tracking_spec
    if tracking is None:
        return None
    t_max, t_min = sweep.t_max, sweep.t_min
    active = tracking.active(omega)
    with np.errstate(divide="ignore", invalid="ignore"):
        fam = 20 * np.log10(t_max / t_min)
    allowed = 20 * np.log10(tracking.upper_mag(omega) / tracking.lower_mag(omega))
    exc = np.where(active, fam - allowed, -np.inf)
    j = int(np.argmax(exc))
    return TrackingSpread(family_db=fam, allowed_db=allowed, worst_db=float(exc[j]),
                          at_frequency=float(omega[j]) if np.any(active) else math.nan,
                          t_max=t_max, t_min=t_min, t_rows=sweep.t_rows)


def _time_domain(problem: Problem, values: np.ndarray, nominal_index: int, g: ZPK,
                 f: ZPK | None, unstable: np.ndarray, keep_curves: int, loops: tuple | None,
                 time_domain: bool
                 ) -> tuple[StepSummary | None, tuple[SpecCheck, ...], list[str]]:
    """A tracking problem's step responses and the rows of its step targets (none
    without ``time_domain``: then a note that the targets went unchecked)."""
    tracking = problem.tracking_spec
    notes: list[str] = []
    step = None
    step_checks: tuple[SpecCheck, ...] = ()
    if time_domain and tracking is not None:
        step = _family_steps(problem, values, nominal_index, g, f, unstable, keep_curves, notes,
                             loops)
        step_checks = step_target_checks(problem, values, step, unstable,
                                         problem.verification.tolerance_db)
    elif tracking is not None and tracking.step is not None:
        notes.append(STEP_TARGETS_SKIPPED)
    return step, step_checks, notes


def _with_box_search(problem: Problem, design: Design, report: Report, box_search: bool,
                     measured: bool, box_options: BoxSearchOptions | None) -> Report:
    """``report`` with the search over the parameter box (its step targets too) and
    its notes; ``certified`` then needs the box to hold as well."""
    if box_search and measured:
        return replace(report, notes=report.notes + (
            "box search skipped: a measured family has no parameter box (its plants are "
            "the measured cases, nothing lies between them)",))
    if not box_search:
        return report
    box = search_box(problem, design, report, options=box_options)
    box = with_step_search(problem, design, report, box, box_options)
    return replace(report, box=box, certified=report.certified and box.held,
                   notes=report.notes + tuple(box_notes(box)))


def with_step_search(problem: Problem, design: Design, report: Report, box: BoxSearch,
                     options: BoxSearchOptions | None = None) -> BoxSearch:
    """``box`` with the step targets searched over the parameter box as well, from the
    worst plants of ``report``'s step responses (a continuous loop; a sampled one's
    reduction searches its own)."""
    if not report.step_checks or box.steps or problem.digital is not None:
        return box
    steps = search_step_targets(problem, report, step_figures(problem, design),
                                options=options)
    return replace(box, steps=steps, step_window_s=float(report.step.t[-1])
                   if report.step is not None else None)


def family_step_curves(problem: Problem, g: ZPK, values: np.ndarray
                       ) -> StepSummary | None:
    """Every plant's closed-loop step response with F = 1 (T_i = L_i/(1 + L_i)), all
    curves kept, as the verification simulates them: the input of a prefilter
    shaped against step targets (:mod:`qftsynth.synthesis.stepshape`). None when they cannot
    be simulated (measured plants, no polynomial form) or every loop is unstable;
    otherwise ``plant_rows`` gives each curve's row of ``values``."""
    values = np.atleast_2d(values)
    loops = loop_polynomials(problem, values, g)
    max_real, _, _ = _closed_loop_stability(problem, values, g, loops)
    unstable = np.flatnonzero(~(max_real < 0.0))
    nominal = int(np.argmin(np.sum((values - problem.plant.nominal_values()) ** 2, axis=1)))
    return _family_steps(problem, values, nominal, g, ZPK.constant(1.0), unstable,
                         values.shape[0], [], loops)


def step_figures(problem: Problem, design: Design):
    """``figures(rows)`` for :func:`qftsynth.analysis.worstcase.search_step_targets`: each step
    target's excess [dB] (continuous in the parameters,
    :func:`qftsynth.model.steptargets.target_excess`) and figure, for parameter rows (m,
    n_parameters), simulated exactly as the verification simulates its plants."""
    g = design.controller_zpk
    f = design.prefilter_zpk if design.prefilter_zpk is not None else ZPK.constant(1.0)
    targets = problem.tracking_spec.step
    kinds = [k for k in TARGET_KINDS if k != "step_rise_time" or targets.rise_time is not None]

    t_end = step_horizon(problem)
    fnum, fden = f.num_den()

    def figures(rows: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        rows = np.atleast_2d(rows)
        m = rows.shape[0]
        out = {k: (np.full(m, np.inf), np.full(m, np.inf)) for k in kinds}
        loops = loop_polynomials(problem, rows, g)
        max_real, _, _ = _closed_loop_stability(problem, rows, g, loops)
        pos = np.flatnonzero(max_real < 0.0)
        if pos.size == 0:
            return out
        if loops is None:  # a state-space family: from its closed-loop matrices
            y = _state_space_steps(problem, rows[pos], g, f, t_end, pos.size,
                                   targets.settling_band)[0]
        else:  # y alone (the verification also simulates u), as _family_steps does
            num_l, den_l, _ = loops
            y = step_batch(polymul_rows(num_l[pos], fnum),
                           polymul_rows(den_l[pos] + num_l[pos], fden), t_end,
                           keep=pos.size, tol=targets.settling_band)
        excess = target_excess(y.t, y.curves, y.final, targets)
        values = {"step_overshoot": y.overshoot_pct / 100.0,
                  "step_settling_time": y.settling_time, "step_rise_time": y.rise_time,
                  "step_final_value": np.abs(y.final - 1.0)}
        for k in kinds:
            out[k][0][pos] = excess[k]
            out[k][1][pos] = np.where(np.isnan(values[k]), np.inf, values[k])
        return out

    return figures


def _margins_check(problem: Problem, spec, disc: SpecCheck, lm: LoopMargins,
                   values: np.ndarray, omega: np.ndarray) -> SpecCheck:
    """The margins row: the family's worst gain margin (least |GM| in dB) and worst
    phase margin, each against its requirement.

    ``worst_excess_db`` is the larger of the gain-margin shortfall (required minus
    worst |GM|, dB) and the phase-margin shortfall in dB, 20·log10(sin(PM_req/2) /
    sin(PM/2)): the ratio of the required to the achieved distance |1 + L| =
    2·sin(PM/2) of the gain crossover from −1 (+inf for PM <= 0). Both <= 0 means
    held. The per-frequency excess (for the refinement and the box search's starts)
    is the synthesis disc's, raised at each failing crossing to its shortfall.
    """
    names = problem.plant.names
    gm_req, pm_req = spec.gain_margin_db, spec.phase_margin_deg
    exc = disc.excess_by_frequency.copy()
    idx = disc.worst_plant_by_frequency.copy()
    gm_abs = np.abs(lm.gain_margin_db)
    i_g = int(np.argmin(gm_abs))
    worst_gm = float(lm.gain_margin_db[i_g])
    gm_short = -math.inf if gm_req is None else float(gm_req - gm_abs[i_g])
    with np.errstate(invalid="ignore", divide="ignore"):
        pm_short_db = np.where(lm.phase_margin_deg > 0,
                               20.0 * np.log10(math.sin(math.radians(pm_req or 90.0) / 2.0) /
                                               np.sin(np.radians(np.minimum(
                                                   lm.phase_margin_deg, 180.0)) / 2.0)),
                               np.inf)
    i_p = int(np.argmin(lm.phase_margin_deg))
    worst_pm = float(lm.phase_margin_deg[i_p])
    pm_short = -math.inf if pm_req is None else float(pm_req - worst_pm)
    pm_db = -math.inf if pm_req is None else float(pm_short_db[i_p])
    # each plant's shortfall at its crossing frequency (the refinement adds those)
    for short, w_at in ((None if gm_req is None else gm_req - gm_abs, lm.gain_omega),
                        (None if pm_req is None else pm_short_db, lm.phase_omega)):
        if short is None:
            continue
        for i in np.flatnonzero((short > 0) & np.isfinite(w_at)):
            # both grid points that bracket the crossing: one of them may be a design
            # frequency already, where the disc holds and the crossing still fails
            j1 = int(np.clip(np.searchsorted(omega, w_at[i]), 0, omega.size - 1))
            for j in {max(j1 - 1, 0), j1}:
                if short[i] > exc[j]:
                    exc[j], idx[j] = short[i], i
    worst = max(gm_short, pm_db)
    use_gain = gm_short >= pm_db
    at_row, at_w = (i_g, lm.gain_omega[i_g]) if use_gain else (i_p, lm.phase_omega[i_p])
    params = {k: float(v) for k, v in zip(names, values[at_row], strict=True)}
    tol = problem.verification.tolerance_db
    c, r = spec.margin_disc
    info = {
        "required_gain_margin_db": gm_req, "required_phase_margin_deg": pm_req,
        "worst_gain_margin_db": worst_gm,
        "gain_margin_at_frequency": float(lm.gain_omega[i_g]),
        "gain_margin_at_parameters": {k: float(v) for k, v in zip(names, values[i_g],
                                                                  strict=True)},
        "gain_margin_shortfall_db": gm_short if gm_req is not None else None,
        "worst_phase_margin_deg": worst_pm,
        "phase_margin_at_frequency": float(lm.phase_omega[i_p]),
        "phase_margin_at_parameters": {k: float(v) for k, v in zip(names, values[i_p],
                                                                   strict=True)},
        "phase_margin_shortfall_deg": pm_short if pm_req is not None else None,
        "synthesis_disc": {"center": -c, "radius": SYNTHESIS_RADIUS * r,
                           "worst_excess_db": finite_or_none(disc.worst_excess_db)},
    }
    return replace(disc, passed=bool(worst <= tol), worst_excess_db=float(worst),
                   at_frequency=float(at_w), at_parameters=params, excess_by_frequency=exc,
                   worst_plant_by_frequency=idx, margins=info)


def with_step_responses(problem: Problem, design: Design, report: Report, *,
                        keep_curves: int = 60) -> Report:
    """``report`` (a :func:`verify` of ``design`` made with ``time_domain=False``)
    with the family's step responses added, as ``verify`` would have computed
    them: for the same plants, the stable ones only. The synthesizer checks many
    candidates in the frequency domain and simulates only the one it returns."""
    if report.step is not None or problem.tracking_spec is None:
        return report
    g = design.controller_zpk
    f = design.prefilter_zpk
    values = report.parameters
    notes: list[str] = []
    unstable = np.asarray(report.unstable_indices, int)
    step = _family_steps(problem, values, report.nominal_index, g, f, unstable, keep_curves,
                         notes, loop_polynomials(problem, values, g))
    checks = step_target_checks(problem, values, step, unstable,
                                problem.verification.tolerance_db)
    kept = tuple(n for n in report.notes if n != STEP_TARGETS_SKIPPED)
    out = replace(report, step=step, notes=kept + tuple(notes), step_checks=checks,
                  certified=report.certified and all(c.passed for c in checks))
    if report.box is not None and checks:
        box = with_step_search(problem, design, out, report.box)
        out = replace(out, box=box, certified=out.certified and box.held)
    return out


def with_prefilter(problem: Problem, design: Design, report: Report) -> Report | None:
    """``verify(problem, design, time_domain=False, box_search=False)`` on ``report``'s
    plants, from ``report``: that check of ``design``'s controller alone (no
    prefilter, so tracking with F = 1, on the default grid; its box search, if it
    ran one, is left out), without evaluating the plants again.

    F enters only the tracking spec, as |F(jω)|·|T_i(jω)|: at each frequency the
    worst plant is the one of the largest |T| (against the upper bound) or of the
    smallest (the lower), both in ``report.spread``, and every other check, the
    closed-loop poles and the spread are F's alone. The figures are those
    :func:`verify` computes, to the last bit (the same products of the same
    numbers; tested against it). None, for :func:`verify` to do instead, when F
    would change the check grid (a root of F slower than every closed-loop pole and
    root of G and the bounds), when |F(jω)| is 0 or not finite at a check
    frequency, or when ``report`` is not such a check."""
    f = design.prefilter_zpk
    tracking = problem.tracking_spec
    if f is None or tracking is None or report.spread is None or report.step is not None \
            or NO_PREFILTER not in report.notes or report.grid_slowest is None \
            or report.nyquist is not None or problem.digital is not None \
            or design.sampling_period is not None:
        return None
    slowest = _slowest(problem, design.controller_zpk, f, None)
    if slowest is not None and slowest < report.grid_slowest:
        return None
    omega = report.omega
    af = np.abs(f.freqresp(omega))
    if not np.all(np.isfinite(af) & (af > 0)):
        return None
    t_max, t_min, t_rows = report.spread.t_max, report.spread.t_min, report.spread.t_rows
    active = tracking.active(omega)
    tol = problem.verification.tolerance_db
    checks = []
    for c in report.checks:
        if c.kind != "tracking":
            checks.append(c)
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            hi = (t_max * af) / tracking.upper_mag(omega)
            lo = tracking.lower_mag(omega) / (t_min * af)
            ratio = np.where(np.isnan(np.fmax(hi, lo)), np.inf, np.fmax(hi, lo))
            val = 20.0 * np.log10(ratio)
        # where a plant's |T| is undefined or infinite the check is +inf whatever F
        # is, at that plant (verify's first such plant, kept from report)
        undefined = np.isinf(c.excess_by_frequency) & (c.excess_by_frequency > 0)
        exc = np.where(active, np.where(undefined, np.inf, val), -np.inf)
        idx = np.where(undefined, c.worst_plant_by_frequency,
                       np.where(hi >= lo, t_rows[0], t_rows[1]))
        idx = np.where(active, idx, 0)  # (verify's row outside the band)
        j = int(np.argmax(exc))
        w_db = float(exc[j])
        params = {k: float(v) for k, v in zip(problem.plant.names, report.parameters[idx[j]],
                                               strict=True)}
        checks.append(replace(c, passed=bool(w_db <= tol) and not math.isnan(w_db),
                              worst_excess_db=w_db, at_frequency=float(omega[j]),
                              at_parameters=params,
                              excess_by_frequency=exc, worst_plant_by_frequency=idx))
    envelopes = dict(report.envelopes)
    curves = dict(report.curves)
    for sp in problem.specs:
        if sp.kind == "tracking":
            envelopes[sp.name] = {**envelopes[sp.name], "max": t_max * af, "min": t_min * af}
            curves[sp.name] = report.curves[sp.name] * af[None, :]
    certified = all(c.passed for c in checks if c.counts) and report.n_unstable == 0
    notes = report.notes
    if report.box is not None:  # (verify appends the box search's notes last)
        notes = notes[:len(notes) - len(box_notes(report.box))]
    return replace(report, design=design.name, checks=tuple(checks), envelopes=envelopes,
                   curves=curves, certified=certified, box=None,
                   notes=tuple(n for n in notes if n != NO_PREFILTER))


def resonance_frequencies(poles: list, omega_max: float, zeta_max: float = 0.7,
                           limit: int = 200) -> np.ndarray:
    """Frequencies above ``omega_max`` where a closed loop may peak: |p| and Im p of
    every stable pole with damping below ``zeta_max`` (at most ``limit``, log-spread),
    each with neighbours ±2 %. The check grid ends a decade beyond the design
    frequencies; a loop crossing over beyond it would otherwise hide its peak."""
    if not len(poles):
        return np.zeros(0)
    r = np.concatenate([np.asarray(p, complex).ravel() for p in poles])
    r = r[(r.imag > 0) & (r.real < 0)]
    r = r[-r.real / np.abs(r) < zeta_max]
    w = np.unique(np.concatenate([np.abs(r), r.imag]))
    w = w[w > omega_max]
    if w.size > limit:
        w = w[np.round(np.linspace(0, w.size - 1, limit)).astype(int)]
    return np.unique(np.concatenate([w * 0.98, w, w * 1.02])) if w.size else w


def _slowest(problem: Problem, g: ZPK, f: ZPK | None, poles: list | None) -> float | None:
    """The smallest nonzero magnitude among the closed-loop poles, the roots of G and
    F and of the spec bounds [rad/s] (None when there is none)."""
    roots = [g.zeros, g.poles]
    if f is not None:
        roots += [f.zeros, f.poles]
    for sp in problem.specs:
        for tf in (sp.bound, sp.lower):
            if tf is not None:
                roots += [tf.zeros, tf.poles]
    if poles is not None:
        roots += list(poles)
    mags = np.abs(np.concatenate([np.asarray(r, dtype=complex).ravel() for r in roots]))
    mags = mags[mags > 0]
    return float(mags.min()) if mags.size else None


def _slow_frequencies(problem: Problem, slowest: float | None, omega_min: float,
                      per_decade: int = 40, decades: float = 2.0, reach: float = 1e-6
                      ) -> np.ndarray:
    """Frequencies below ``omega_min`` for the specs whose band starts below it.

    The check grid starts a decade below the design frequencies, but a band such as
    [0, 1000] also covers everything beneath. Below the slowest dynamics of the
    closed loops, of G and F and of the spec bounds (``slowest``, :func:`_slowest`)
    every response is flat, so checking down to ``decades`` below the slowest of
    them covers DC. A controller dipole near s = 0 (a slow closed-loop pole) would
    otherwise hide a steady-state error there. The extension never reaches below
    ``reach``·``omega_min``.
    """
    band_lo = min((sp.band[0] for sp in problem.specs), default=omega_min)
    if band_lo >= omega_min:
        return np.zeros(0)
    if slowest is None:
        slowest = omega_min
    end = max(slowest * 10.0 ** -decades, omega_min * reach, band_lo)
    if end >= omega_min / 1.0001:
        return np.zeros(0)
    n = max(2, int(np.ceil(np.log10(omega_min / end) * per_decade)))
    return np.logspace(np.log10(end), np.log10(omega_min), n, endpoint=False)


NO_PREFILTER = "no prefilter given: tracking checked with F = 1"
STEP_TARGETS_SKIPPED = ("step targets not checked (verified without time-domain responses): "
                        "'certified' covers the frequency-domain specs only")


def _closed_loop_stability(problem: Problem, values: np.ndarray, g: ZPK,
                           loops: tuple | None) -> tuple[np.ndarray, str, list | None]:
    """(largest pole real part per plant, a note, the closed-loop poles per plant or None)."""
    poles, polynomial = closed_loop_poles(problem, values, g, loops)
    if not polynomial:
        return largest_real_part(poles), ("closed-loop poles from python-control state-space "
                                          "feedback (callable plant)"), None
    note = ""
    if loops is None:  # a state-space family: eigenvalues of the closed-loop matrices
        note = "closed-loop poles: eigenvalues of the closed-loop state matrix (state-space plant)"
        if np.any(problem.plant.delays(values) > 0):
            note += (f"; time delay as its Padé approximant of order {PADE_ORDER} for the "
                     "poles and step responses")
        return largest_real_part(poles), note, poles
    if np.any(problem.plant.delays(values) > 0):
        note = (f"time delay approximated by a Padé approximant of order {PADE_ORDER} for "
                "the closed-loop poles and step responses")
    return largest_real_part(poles), note, poles


def _family_steps(problem: Problem, values: np.ndarray, nominal_index: int, g: ZPK,
                  f: ZPK | None, unstable: np.ndarray, keep: int, notes: list[str],
                  loops: tuple | None) -> StepSummary | None:
    if isinstance(problem.plant, MeasuredPlant):
        notes.append("step responses skipped: they cannot be simulated from measured "
                     "frequency responses")
        return None
    state_space = loops is None and problem.plant.state_space(values[:1]) is not None
    if loops is None and not state_space:
        notes.append("step responses skipped: the plant family has no polynomial form")
        return None
    stable = np.setdiff1d(np.arange(values.shape[0]), unstable)
    if stable.size == 0:
        notes.append("step responses skipped: every closed loop is unstable")
        return None
    order = np.concatenate([[nominal_index] if nominal_index in stable else [],
                            stable[stable != nominal_index]]).astype(int)
    t_end = step_horizon(problem)
    targets = problem.tracking_spec.step
    band = targets.settling_band if targets is not None else 0.05
    if state_space:
        y, (peak_u, u_end, curves_u, u_bounded) = _state_space_steps(
            problem, values[order], g, f, t_end, min(keep, order.size), band)

        def again(pos: np.ndarray) -> np.ndarray:
            return _state_space_steps(problem, values[order[pos]], g, f, t_end, pos.size,
                                      band)[0].curves

        return _with_worst_curves(_step_summary(
            y, peak_u, u_end, curves_u, u_bounded, order.size > 0 and order[0] == nominal_index,
            t_end, band, order), again)
    num_l, den_l, common = loops
    fz = f if f is not None else ZPK.constant(1.0)
    fnum, fden = fz.num_den()
    char = den_l[order] + num_l[order]
    y = step_batch(polymul_rows(num_l[order], fnum), polymul_rows(char, fden), t_end,
                   keep=min(keep, order.size), tol=band)
    # u/r = F·G/(1+PG): its own numerator G_num·P_den over the UNcancelled characteristic
    # polynomial, so that a plant zero at s = 0 shows up as the unbounded effort it causes.
    u_bounded = g.relative_degree + fz.relative_degree >= 0
    if u_bounded:
        rows = order
        c = common[rows]
        width = char.shape[1] + int(c.max())
        char_full = np.zeros((rows.size, width))
        for k in np.unique(c):
            sel = np.flatnonzero(c == k)
            padded = np.pad(char[sel], ((0, 0), (0, int(k))))  # times s^k
            char_full[sel, width - padded.shape[1]:] = padded
        gp = g.num_den()
        polys = problem.plant.polynomials(values[rows])
        pd = polys[1]
        delay = problem.plant.delays(values[rows])
        if np.any(delay > 0):
            pd = polymul_rows(pd, pade_coefficients(delay, PADE_ORDER)[1])
        u_num = polymul_rows(polymul_rows(pd, gp[0]), fnum)
        u_den = polymul_rows(char_full, fden)
        u = step_batch(u_num, u_den, t_end, keep=min(keep, order.size))
        peak_u, u_end, curves_u = u.peak_abs, u.end, u.curves
        # a pole of u/r at s = 0 (the loop's cancelled s-factor, e.g. a plant zero at
        # s = 0 against controller integrators) makes u ramp without bound for a step
        ramps = (c > 0) & (u_num[:, -1] != 0.0)
        if np.any(ramps):
            u_bounded = False
            notes.append(f"control effort grows without bound for a step on {int(ramps.sum())} "
                         "of the stable plants (u/r has a pole at s = 0: a plant zero at s = 0 "
                         "cancelled against controller integrators); peak |u| is over the "
                         "window only")
    else:
        peak_u = np.full(order.size, np.inf)
        u_end = np.full(order.size, np.nan)
        curves_u = np.zeros((0, y.t.size))
    def again(pos: np.ndarray) -> np.ndarray:
        return step_batch(polymul_rows(num_l[order[pos]], fnum),
                          polymul_rows(char[pos], fden), t_end, keep=pos.size, tol=band).curves

    return _with_worst_curves(_step_summary(
        y, peak_u, u_end, curves_u, u_bounded, bool(order.size and order[0] == nominal_index),
        t_end, band, order), again)


def _with_worst_curves(step: StepSummary, simulate) -> StepSummary:
    """``step`` with the response of the worst plant of each figure (overshoot,
    settling time, rise time), simulated again by ``simulate(positions)`` -> curves
    (the kept curves are a sample; a figure's worst plant is seldom among them)."""
    figures = {"step_overshoot": step.overshoot_pct, "step_settling_time": step.settling_time,
               "step_rise_time": step.rise_time}
    pos = {k: int(np.argmax(np.where(np.isnan(v), np.inf, v)))
           for k, v in figures.items() if v is not None and v.size}
    if not pos:
        return step
    unique = np.array(sorted(set(pos.values())), dtype=int)
    curves = simulate(unique)
    worst = {k: (int(step.plant_rows[p]), curves[int(np.searchsorted(unique, p))])
             for k, p in pos.items()}
    return replace(step, worst_curves=worst)


def _step_summary(y, peak_u, u_end, curves_u, u_bounded: bool, nominal_first: bool,
                  t_end: float, band: float, order: np.ndarray) -> StepSummary:
    note = f"window 0 … {t_end:.4g} s, 2000 samples, zero-order-hold exact"
    return StepSummary(
        t=y.t, overshoot_pct=y.overshoot_pct, settling_time=y.settling_time, peak_u=peak_u,
        u_end=u_end, final=y.final, curves_y=y.curves, curves_u=curves_u,
        nominal_overshoot_pct=float(y.overshoot_pct[0]) if nominal_first else math.nan,
        nominal_settling_time=float(y.settling_time[0]) if nominal_first else math.nan,
        nominal_peak_u=float(peak_u[0]) if nominal_first else math.nan,
        u_bounded=u_bounded, note=note, rise_time=y.rise_time, settling_band=band,
        plant_rows=order)


def step_target_checks(problem: Problem, values: np.ndarray, step: StepSummary | None,
                       unstable: np.ndarray, tolerance_db: float) -> tuple[SpecCheck, ...]:
    """One row per step target of the tracking spec, over the family's responses.

    ``worst_excess_db`` = 20·log10(worst/target) over the stable plants' responses
    (overshoot as a fraction of each response's own final value, settling into the
    targets' band, 10–90 % rise); a family with unstable loops, or with no
    responses, fails every row (+inf).
    """
    spec = problem.tracking_spec
    if spec is None or spec.step is None:
        return ()
    targets = spec.step
    rows = [("overshoot", "step_overshoot", targets.overshoot),
            ("settling time", "step_settling_time", targets.settling_time)]
    if targets.rise_time is not None:
        rows.append(("rise time", "step_rise_time", targets.rise_time))
    # a response settles into the band about the reference, not about any value it
    # happens to end at: the final value within the settling band of 1
    rows.append(("final value", "step_final_value", targets.settling_band))
    out = []
    nan_curve = np.full(1, -np.inf)
    for label, kind, target in rows:
        if step is None or step.plant_rows is None or step.plant_rows.size == 0:
            value, at = math.inf, {}
        else:
            figures = {"step_overshoot": step.overshoot_pct / 100.0,
                       "step_settling_time": step.settling_time,
                       "step_rise_time": step.rise_time,
                       "step_final_value": np.abs(step.final - 1.0)}[kind]
            figures = np.where(np.isnan(figures), np.inf, figures)
            k = int(np.argmax(figures))
            value = float(figures[k])
            at = {n: float(v) for n, v in zip(problem.plant.names,
                                              values[step.plant_rows[k]], strict=True)}
        if unstable.size:
            value = math.inf
        excess = 20.0 * math.log10(value / target) if value > 0 else -math.inf
        passed = bool(excess <= tolerance_db)
        out.append(SpecCheck(f"{spec.name}: {label}", kind, passed, excess, math.nan, at,
                             nan_curve, None, value, target))
    return tuple(out)


def _state_space_steps(problem: Problem, values: np.ndarray, g: ZPK, f: ZPK | None,
                       t_end: float, keep: int, band: float = 0.05):
    """Step responses y and u of F·T and F·G·S for stable rows of a state-space
    family, from the closed loops' matrices (no polynomials): (y StepResult,
    (peak |u|, u(t_end), kept u curves, u bounded)), rows in the order given."""
    n = values.shape[0]
    ys: dict[str, list] = {"y": [], "u": []}
    rows_all = []
    for rows, cl in state_space_loops(problem, values, g):
        kept = int(np.sum(rows < keep))  # rows ascend: the group's kept rows come first
        for out in ("y", "u"):
            sys = cl.step_system(out, "r", f)
            ys[out].append(step_batch_ss(sys.a, sys.b, sys.c, sys.d, t_end, keep=kept,
                                         tol=band))
        rows_all.append(rows)
    y, u = (_merge_rows(ys[k], rows_all, n, keep) for k in ("y", "u"))
    return y, (u.peak_abs, u.end, u.curves, True)


def _merge_rows(parts: list, rows: list, n: int, keep: int):
    """StepResults of row groups back in one, in the rows' order."""
    if len(parts) == 1:
        return parts[0]
    merged = {k: np.empty(n) for k in ("final", "peak", "peak_abs", "end", "settling_time",
                                       "rise_time")}
    curves = np.zeros((min(keep, n), parts[0].t.size))
    for part, r in zip(parts, rows, strict=True):
        for k in merged:
            merged[k][r] = getattr(part, k)
        kept = r[r < keep]
        curves[kept] = part.curves[:kept.size]
    return StepResult(parts[0].t, merged["final"], merged["peak"], merged["peak_abs"],
                      merged["end"], merged["settling_time"], curves, merged["rise_time"])


