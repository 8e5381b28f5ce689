"""Sampled-data problems solved and verified through their w-plane equivalent.

A problem with ``digital`` set (CONTRACT §5) is turned into the continuous
problem it is exactly equivalent to in the w-plane (:mod:`qftsynth.model.wplane`):
the plant family becomes the w-form of each sample's ZOH equivalent, every
frequency ω becomes ν = (2/T)·tan(ωT/2), and each spec keeps its weight,
evaluated at ω(ν). The dense check, the stability test and the box search of
the continuous tool then answer for z = e^{jωT} and |z| < 1; their frequencies
are mapped back to ω, and every closed loop's poles are also found directly in
z, as the eigenvalues of the closed loop in state space (:func:`z_poles_max_ss`);
these decide a plant's stability (they keep their digits where a short period
crowds the poles near z = 1, which the polynomial tests do not).

Takes: Problem with ``digital``; Design with z-plane roots.
Returns: continuous w-problems, w-designs, and Reports in ω.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..lti.tf import ZPK, polymul_rows
from ..model.design import Design
from ..model.problem import Problem, Spec
from ..model.sampled import SampledPlant
from ..model.wplane import WarpedWeight, WPlant, nu_of, omega_of, zpk_z_to_w

__all__ = ["sampled_plant", "w_problem", "w_design", "verify_digital",
           "z_poles_max_ss", "omega_mapper"]

# the Nyquist frequency itself is ν = ∞: the w-problem checks this close below it
_NYQUIST_SHARE = 1.0 - 1e-7


def sampled_plant(problem: Problem) -> SampledPlant:
    """The ZOH equivalent of the problem's plant family at its period (the one
    ``problem.loop_plant`` keeps, with its remembered rows)."""
    plant = problem.loop_plant
    if not isinstance(plant, SampledPlant):
        raise ValueError("not a sampled-data problem (Problem.digital is None)")
    return plant


def _to_nu(omega: np.ndarray, period: float, share: float = _NYQUIST_SHARE) -> np.ndarray:
    omega = np.minimum(np.asarray(omega, float), math.pi / period * share)
    return nu_of(omega, period)


def _warp(w: ZPK | None, period: float, power: int) -> WarpedWeight | None:
    if w is None:
        return None
    return WarpedWeight(w.gain, w.zeros, w.poles, period=period, power=power)


def w_problem(problem: Problem, fold: int = 0, fold_prefilter: int = 0,
              nyquist_share: float = _NYQUIST_SHARE) -> Problem:
    """The continuous problem in w equivalent to the sampled ``problem``.

    fold : the controller's (1 − wT/2)^fold factor moved into the plant (a
        z-structure with fold more poles than zeros is then searched in w with
        its own counts); |P/(1+L)| and |G/(1+L)| weights are corrected by
        |1 − jνT/2|^{±fold} so that every spec says the same.
    fold_prefilter : likewise for F in the tracking spec.
    nyquist_share : frequencies are checked up to this share of π/T (ν = ∞ at π/T).
    """
    d = problem.digital
    if d is None:
        raise ValueError("w_problem needs a sampled-data problem (Problem.digital)")
    t = d.period
    power = {"input_disturbance": fold, "control_effort": -fold,
             "tracking": -fold_prefilter}
    specs = []
    for sp in problem.specs:
        k = power.get(sp.kind, 0)
        lo, hi = sp.band
        band = (float(_to_nu(lo, t, nyquist_share)) if lo > 0 else 0.0,
                math.inf if hi >= d.nyquist * nyquist_share
                else float(_to_nu(hi, t, nyquist_share)))
        # (step targets stay with their band: the derived band is reported for
        # information, the targets decide, checked in z)
        specs.append(Spec(sp.kind, _warp(sp.bound, t, k), _warp(sp.lower, t, k), band, sp.name,
                          step=sp.step))
    return Problem(
        name=problem.name, plant=WPlant(sampled_plant(problem), fold), specs=tuple(specs),
        design_omega=_to_nu(problem.design_omega, t, nyquist_share),
        check_omega=_to_nu(problem.check_omega, t, nyquist_share),
        sampling=problem.sampling, verification=problem.verification,
        controller=problem.controller, prefilter=problem.prefilter, hand_designs=(),
        description=problem.description, source=problem.source)


def w_design(problem: Problem, design: Design) -> Design:
    """A z-plane design as the w-plane design of the same loop (no fold)."""
    t = problem.digital.period
    f = design.prefilter_zpk
    return Design(zpk_z_to_w(design.controller_zpk, t),
                  None if f is None else zpk_z_to_w(f, t), problem=design.problem,
                  name=design.name, extra=design.extra)


def z_poles_max_ss(problem: Problem, values: np.ndarray, g: ZPK) -> np.ndarray:
    """Largest |z| of each closed loop's poles, as eigenvalues of the closed loop in
    state space: each plant's exact ZOH discretization (matrix exponential, its
    delays as states), G(z) as a cascade of sections, the computation delay as
    states. Better conditioned than the roots of the expanded characteristic
    polynomial when T is short against the loop's time constants (every pole then
    crowds near z = 1); the mode a plant zero at s = 0 cancels against an
    integrator of G (an eigenvalue at z = 1) is left out, as the polynomial tests
    cancel it."""
    from ..lti.poly import leading_trim
    from ..lti.ss import discrete_ss
    from .simulate import lift, lifted_closed_loop, linear_rows

    d = problem.digital
    num, den = problem.plant.polynomials(values)
    delay = problem.plant.delays(values)
    width = den.shape[1]
    if num.shape[1] < width:
        num = np.pad(num, ((0, 0), (width - num.shape[1], 0)))
    deg, _ = leading_trim(den)
    g_ss = discrete_ss(g)
    cancel = sampled_plant(problem).zero_at_one(values) & bool(np.any(g.poles == 1.0))
    out = np.empty(values.shape[0])
    for dd in np.unique(deg):
        sel = np.flatnonzero(deg == dd)
        cut = width - 1 - int(dd)
        rows = linear_rows(num[sel, cut:], den[sel, cut:], delay[sel], d.period,
                            d.anti_aliasing)
        a_bar, _, _ = lifted_closed_loop(lift(rows, 1), g_ss, None, d.computation_delay)
        lam = np.linalg.eigvals(a_bar[:, :-1, :-1])  # without the step's constant state
        for i, r in enumerate(sel):
            ev = lam[i]
            if cancel[r] and ev.size:
                ev = np.delete(ev, np.argmin(np.abs(ev - 1.0)))
            out[r] = float(np.max(np.abs(ev))) if ev.size else 0.0
    return out


def verify_digital(problem: Problem, design: Design, **kwargs):
    """:func:`qftsynth.verify` of a z-plane design on a sampled problem:
    the specs on the dense grid up to π/T at z = e^{jωT}, every verified closed
    loop's poles inside the unit circle (found both in w and directly in z), the
    box search in the w-plane. The Report's frequencies are in ω [rad/s];
    ``max_pole_real`` holds ln(max |z|)/T per plant (the real part of the
    equivalent s = ln(z)/T: < 0 inside the unit circle)."""
    from .check import verify_continuous

    time_domain = kwargs.pop("time_domain", True)
    keep = kwargs.get("keep_curves", 60)
    wp = w_problem(problem)
    omega = kwargs.pop("omega", None)
    if omega is not None:
        omega = _to_nu(omega, problem.digital.period)
    rep = verify_continuous(wp, w_design(problem, design), omega=omega, time_domain=False, **kwargs)
    t = problem.digital.period
    to_omega = omega_mapper(t)
    # the z-plane test: the closed loop's eigenvalues in state space (accurate also
    # where a short period crowds every pole near z = 1); the w-plane polynomial
    # test of the continuous check is compared with it, and where they disagree
    # the state-space test decides (its reference: high-precision roots, tests)
    zmax = z_poles_max_ss(problem, rep.parameters, design.controller_zpk)
    with np.errstate(divide="ignore"):
        sigma = np.log(zmax) / t
    z_unstable = ~(zmax < 1.0 - 1e-12)
    w_unstable = np.zeros(rep.n_plants, bool)
    w_unstable[np.asarray(rep.unstable_indices, int)] = True
    differ = np.flatnonzero(z_unstable != w_unstable)
    unstable = np.flatnonzero(z_unstable)
    notes = list(rep.notes)
    notes.append(f"sampled-data loop at T = {t:g} s (pi/T = {math.pi / t:.6g} rad/s): "
                 "checked in the w-plane; closed-loop poles as eigenvalues in z (max |z| "
                 f"{float(np.max(zmax)):.6g})")
    if differ.size:
        notes.append(f"{differ.size} plants whose stability the w-plane polynomial test "
                     "judges otherwise than the eigenvalues in z (the eigenvalues decide: "
                     f"{int(np.sum(z_unstable[differ]))} of them unstable)")
    checks = tuple(replace(c, at_frequency=float(to_omega(c.at_frequency))) for c in rep.checks)
    spread = rep.spread
    if spread is not None:
        spread = replace(spread, at_frequency=float(to_omega(spread.at_frequency)))
    box = rep.box
    if box is not None:
        box = _box_in_omega(box, to_omega, t, float(np.max(sigma)))
    certified = all(c.passed for c in checks if c.counts) and unstable.size == 0 and \
        (box is None or box.held)
    out = replace(rep, omega=to_omega(rep.omega), checks=checks, spread=spread, box=box,
                  max_pole_real=sigma, n_unstable=int(unstable.size),
                  unstable_indices=unstable, certified=certified, notes=tuple(notes))
    if time_domain:
        out = with_hybrid_steps(problem, design, out, keep_curves=keep)
        if out.box is not None and out.step_checks:
            from .worstcase import search_step_targets

            steps = search_step_targets(problem, out, hybrid_step_figures(problem, design))
            box = replace(out.box, steps=steps, step_window_s=float(out.step.t[-1])
                          if out.step is not None else None)
            out = replace(out, box=box, certified=out.certified and box.held)
    return out


def hybrid_step_figures(problem: Problem, design: Design):
    """``figures(rows)`` of :func:`qftsynth.analysis.worstcase.search_step_targets` for a sampled
    loop: each step target's excess [dB] and figure from the hybrid simulation (the
    continuous output between the samples), as :func:`with_hybrid_steps` computes it."""
    from ..model.steptargets import TARGET_KINDS, target_excess
    from .simulate import hybrid_steps, step_horizon

    g, f = design.controller_zpk, design.prefilter_zpk
    targets = problem.tracking_spec.step
    kinds = [k for k in TARGET_KINDS if k != "step_rise_time" or targets.rise_time is not None]
    t_end = step_horizon(problem)
    period = problem.digital.period
    n_k = max(2, int(math.ceil(t_end / period - 1e-9)))
    substeps = int(np.clip(math.ceil(2000 / n_k), 4, 20))

    def figures(rows: np.ndarray) -> dict:
        rows = np.atleast_2d(rows)
        m = rows.shape[0]
        out = {k: (np.full(m, np.inf), np.full(m, np.inf)) for k in kinds}
        stable = z_poles_max_ss(problem, rows, g) < 1.0 - 1e-12
        if not np.any(stable):
            return out
        sel = np.flatnonzero(stable)
        final = closed_loop_dc(problem, rows[sel], g, f)
        hs = hybrid_steps(problem, rows[sel], g, f, t_end, final, substeps=substeps,
                          keep=sel.size, band=targets.settling_band)
        excess = target_excess(hs.t, hs.curves_y, final, targets)
        values = {"step_overshoot": hs.overshoot_pct / 100.0,
                  "step_settling_time": hs.settling_time,
                  "step_final_value": np.abs(final - 1.0)}
        if "step_rise_time" in kinds:
            from ..lti.steps import rise_times

            values["step_rise_time"] = rise_times(hs.t, hs.curves_y, final)
        for k in kinds:
            out[k][0][sel] = excess[k]
            out[k][1][sel] = np.where(np.isnan(values[k]), np.inf, values[k])
        return out

    return figures


def closed_loop_dc(problem: Problem, values: np.ndarray, g: ZPK, f: ZPK | None) -> np.ndarray:
    """y/r at z = 1 of each sampled closed loop F·G·P_d/(1 + G·P_d): the step
    response's final value, exact (common (z − 1) factors of the numerator and
    the characteristic polynomial cancelled first, e.g. a plant zero at s = 0
    against an integrator of G)."""
    nz, dz = sampled_plant(problem).polynomials(values)
    gn, gd = g.num_den()
    fz = f if f is not None else ZPK.constant(1.0)
    fn, fd = fz.num_den()
    char_a, char_b = polymul_rows(dz, gd), polymul_rows(nz, gn)
    w = max(char_a.shape[1], char_b.shape[1])
    char = np.pad(char_a, ((0, 0), (w - char_a.shape[1], 0))) + \
        np.pad(char_b, ((0, 0), (w - char_b.shape[1], 0)))
    num = polymul_rows(polymul_rows(nz, gn), fn)
    den = polymul_rows(char, fd)
    out = np.empty(values.shape[0])
    for i in range(values.shape[0]):
        a, b = np.trim_zeros(num[i], "f"), np.trim_zeros(den[i], "f")
        for _ in range(b.size):
            va, vb = np.sum(a), np.sum(b)
            if abs(va) > 1e-9 * np.sum(np.abs(a)) or abs(vb) > 1e-9 * np.sum(np.abs(b)) \
                    or a.size < 2 or b.size < 2:
                break
            a, b = np.polydiv(a, [1.0, -1.0])[0], np.polydiv(b, [1.0, -1.0])[0]
        vb = np.sum(b)
        out[i] = np.sum(a) / vb if vb != 0 else np.nan
    return out


def with_hybrid_steps(problem: Problem, design: Design, report, *, keep_curves: int = 60):
    """``report`` with the family's step responses of the sampled-data loop (tracking
    problems): the continuous plant output between the samples too, from
    :func:`qftsynth.analysis.simulate.hybrid_steps` (exact per sub-step, the ZOH input
    held), for the plants whose closed loop is stable; overshoot and settling of
    the continuous output, and the overshoot the samples alone show."""
    from ..lti.steps import rise_times
    from .certificate import StepSummary
    from .check import step_target_checks
    from .simulate import hybrid_steps, step_horizon

    if report.step is not None or problem.tracking_spec is None:
        return report
    n = report.n_plants
    unstable = np.asarray(report.unstable_indices, int)
    stable = np.setdiff1d(np.arange(n), unstable)
    if stable.size == 0:
        return replace(report, notes=report.notes + (
            "step responses skipped: every closed loop is unstable",))
    nominal_index = report.nominal_index
    order = np.concatenate([[nominal_index] if nominal_index in stable else [],
                            stable[stable != nominal_index]]).astype(int)
    t_end = step_horizon(problem)
    period = problem.digital.period
    n_k = max(2, int(math.ceil(t_end / period - 1e-9)))
    substeps = int(np.clip(math.ceil(2000 / n_k), 4, 20))
    values = report.parameters[order]
    g, f = design.controller_zpk, design.prefilter_zpk
    final = closed_loop_dc(problem, values, g, f)
    targets = problem.tracking_spec.step
    band = targets.settling_band if targets is not None else 0.05
    # a rise-time target needs every response's curve (the crossings are taken from it)
    keep = order.size if targets is not None and targets.rise_time is not None else \
        min(keep_curves, order.size)
    hs = hybrid_steps(problem, values, g, f, t_end, final, substeps=substeps, keep=keep,
                      band=band)
    rise = rise_times(hs.t, hs.curves_y, final) if keep == order.size else None
    nominal = order.size > 0 and order[0] == nominal_index
    diff = hs.overshoot_pct - hs.overshoot_samples_pct
    inter = float(np.nanmax(diff)) if np.any(np.isfinite(diff)) else math.nan
    note = (f"sampled-data loop: window 0 … {t_end:.4g} s, {n_k} periods of T = {period:g} s, "
            f"the continuous output on {substeps} points per period (exact between the "
            f"samples); overshoot between the samples up to {inter:.3g} percentage points "
            "above what the samples show")
    step = StepSummary(
        t=hs.t, overshoot_pct=hs.overshoot_pct, settling_time=hs.settling_time,
        peak_u=hs.peak_u, u_end=hs.u_end, final=final, curves_y=hs.curves_y,
        curves_u=hs.curves_u,
        nominal_overshoot_pct=float(hs.overshoot_pct[0]) if nominal else math.nan,
        nominal_settling_time=float(hs.settling_time[0]) if nominal else math.nan,
        nominal_peak_u=float(hs.peak_u[0]) if nominal else math.nan,
        u_bounded=bool(np.all(np.isfinite(hs.peak_u))), note=note,
        overshoot_samples_pct=hs.overshoot_samples_pct, rise_time=rise, settling_band=band,
        plant_rows=order)
    checks = step_target_checks(problem, report.parameters, step, unstable,
                                problem.verification.tolerance_db)
    if keep > keep_curves:
        step = replace(step, curves_y=step.curves_y[:keep_curves],
                       curves_u=step.curves_u[:keep_curves])
    return replace(report, step=step, step_checks=checks,
                   certified=report.certified and all(c.passed for c in checks))


def omega_mapper(period: float):
    def to_omega(nu):
        nu = np.asarray(nu, float)
        return np.where(np.isnan(nu), np.nan, omega_of(nu, period))
    return to_omega


def _s_of_w(p: complex, period: float) -> complex:
    """The pole p found in w as the equivalent s = ln(z)/T, z = (1 + pT/2)/(1 − pT/2):
    its real part is ln|z|/T (< 0 inside the unit circle)."""
    a = 0.5 * period
    if p == 1.0 / a:
        return complex(math.inf)
    z = (1.0 + a * p) / (1.0 - a * p)
    return complex(np.log(z)) / period if z != 0 else complex(-math.inf)


def _box_in_omega(box, to_omega, period: float, sampled_sigma: float):
    """The box search's frequencies (found in ν) in ω, and its worst closed-loop pole
    (found in w) as ln(z)/T, the measure the sampled check reports."""
    def local(ms):
        return tuple(replace(m, omega=float(to_omega(m.omega))) for m in ms)

    specs = tuple(replace(c, omega=float(to_omega(c.omega)),
                          sampled_omega=float(to_omega(c.sampled_omega)),
                          local_maxima=local(c.local_maxima)) for c in box.specs)
    out = replace(box, specs=specs)
    if getattr(box, "spread", None) is not None:
        s = box.spread
        out = replace(out, spread=replace(s, omega=float(to_omega(s.omega)),
                                          sampled_omega=float(to_omega(s.sampled_omega)),
                                          local_maxima=local(s.local_maxima)))
    if box.poles is not None:
        p = box.poles
        s = _s_of_w(complex(p.pole), period)
        out = replace(out, poles=replace(p, pole=s, max_real=max(s.real, 0.0) if p.max_real >= 0
                                         else min(s.real, -1e-300),
                                         sampled_max_real=sampled_sigma))
    return out


