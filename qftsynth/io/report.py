"""Reports on disk: report.md and the figures of a check, bounds files.

Takes: Problem, Design, Report (and Bounds/Templates).  Writes: files in an
output folder; returns the paths written.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from ..analysis.certificate import Report, fmt_db, step_figure_text
from ..analysis.closedloop import PADE_ORDER, state_space_loops
from ..lti.poly import pade_coefficients, trailing_zeros
from ..lti.steps import step_batch, step_batch_ss
from ..lti.tf import polymul_rows
from ..model.design import Design, hand_design, jsonable
from ..model.measured import MeasuredPlant
from ..model.problem import ROOT_DECADES, PrefilterStructure, Problem
from ..model.steptargets import derive_tracking_models
from ..mpl import pyplot
from ..qft.bounds import Bounds
from ..qft.templates import Templates, plant_samples
from ..synthesis.prefilter import admissible_band

__all__ = ["write_check_report", "write_bounds", "write_synthesis_report", "markdown_report",
           "markdown_table", "save_figures", "box_section", "disturbance_responses",
           "tracking_model_steps", "design_frequency_lines"]


def save_figures(out: Path, problem: Problem, design: Design | None, report: Report | None,
                 bounds: Bounds, templates: Templates, prefix: str = "", *,
                 templates_title: str | None = None) -> list[Path]:
    """Nichols chart (bounds + loop), templates, closed-loop magnitudes, and the
    family's step responses (tracking) and disturbance responses (disturbance
    specs; the output disturbance for a problem with neither)."""
    from . import plots, timeplots

    plt = pyplot()
    paths = []
    given = problem.design_omega
    fig, ax = plt.subplots(figsize=(9, 7))
    plots.plot_templates(templates, ax=ax, given_omega=given, title=templates_title)
    paths.append(_save(fig, out / f"{prefix}templates.png"))
    loop = None
    if design is not None:
        w = report.omega if report is not None else problem.check_omega
        p0 = problem.loop_plant.response(problem.plant.nominal_values()[None, :], w).value[0]
        l0 = p0 * design.controller_response(w)  # (at z = e^{jωT} for a digital design)
        mag, ph = 20 * np.log10(np.abs(l0)), np.rad2deg(np.unwrap(np.angle(l0)))
        loop = (w, mag, ph)
    fig, ax = plt.subplots(figsize=(10, 7))
    plots.plot_nichols(bounds, loop=loop, ax=ax, given_omega=given,
                       title=f"{problem.name}: bounds" + (f" and loop of '{design.name}'"
                                                          if design else ""))
    paths.append(_save(fig, out / f"{prefix}nichols.png"))
    if report is not None:
        for c in report.checks:
            fig, (ax, ax_exc) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True,
                                             gridspec_kw={"height_ratios": [2.2, 1]})
            plots.plot_closed_loop(report, c.spec, ax=ax, excess_ax=ax_exc)
            paths.append(_save(fig, out / f"{prefix}closed_loop_{_file_part(c.spec)}.png"))
        if report.step is not None:
            title = None
            if problem.digital is not None:
                st = report.step
                title = (f"Family step responses of the sampled loop at T = "
                         f"{problem.digital.period:g} s, the continuous output\n"
                         f"({st.overshoot_pct.size} stable plants; max overshoot "
                         f"{np.nanmax(st.overshoot_pct):.1f} %, at the samples "
                         f"{np.nanmax(st.overshoot_samples_pct):.1f} %)")
            axes = timeplots.plot_steps(report, title=title,
                                        targets=tracking_model_steps(problem, report))
            paths.append(_save(axes[0].figure, out / f"{prefix}step_responses.png"))
        if design is not None:
            responses = disturbance_responses(problem, design, report)
            if responses:
                fig, axes = plt.subplots(len(responses), 1, squeeze=False,
                                         figsize=(9, 3.2 * len(responses) + 0.8))
                timeplots.plot_disturbance_steps(responses, axes=list(axes[:, 0]),
                                                 title=f"{problem.name}: responses to a "
                                                 f"unit step disturbance ('{design.name}')")
                paths.append(_save(fig, out / f"{prefix}disturbance_responses.png"))
    return paths


def tracking_model_steps(problem: Problem, report: Report
                         ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Step responses of the tracking spec's upper and lower models on the window
    of the family's step responses (label -> (t [s], y)); empty without them."""
    spec = problem.tracking_spec
    if spec is None or report.step is None:
        return {}
    t = report.step.t
    out = {}
    for label, model in (("upper tracking model's step response", spec.bound),
                         ("lower tracking model's step response", spec.lower)):
        if model is None or not model.is_proper or np.any(model.poles.real >= 0):
            continue
        num, den = model.num_den()
        r = step_batch(num[None, :], den[None, :], float(t[-1]), t.size, keep=1)
        out[label] = (r.t, r.curves[0])
    return out


_DISTURBANCES = {
    "output_disturbance": "output disturbance (a unit step d added to the plant output): "
                          "y/d = 1/(1+L)",
    "input_disturbance": "input disturbance (a unit step d added to the plant input): "
                         "y/d = P/(1+L)",
}


def disturbance_responses(problem: Problem, design: Design, report: Report, *,
                          n_t: int = 1500) -> list[dict]:
    """The plant output's response to a unit step disturbance, for the plants whose
    closed-loop curves the report kept (nominal first; stable loops only).

    One entry per disturbance spec type of the problem (output, input); the
    output disturbance alone for a problem with neither and without a tracking
    spec, so that every problem gets a time response. Each entry: ``t`` [s],
    ``y`` (n_curves, n_t), ``label``, ``n_stable``. Empty when the plant has no
    polynomial form or no kept loop is stable.
    """
    if problem.digital is not None:
        return []  # (a sampled loop's disturbance responses: qftsynth.analysis.simulate)
    kinds = [k for k in _DISTURBANCES if any(s.kind == k for s in problem.specs)]
    if not kinds and not problem.has_tracking:
        kinds = ["output_disturbance"]
    if not kinds:
        return []
    stable = report.max_pole_real < 0.0
    rows = np.unique(np.asarray(report.curves.get("indices", []), dtype=int))
    rows = rows[stable[rows]]
    nom = report.nominal_index
    if stable[nom]:
        rows = np.concatenate([[nom], rows[rows != nom]]).astype(int)
    if rows.size == 0:
        return []
    values = report.parameters[rows]
    polys = problem.plant.polynomials(values)
    if polys is None:
        return _disturbance_state_space(problem, design, values, kinds, int(stable.sum()), n_t)
    pn, pd = polys
    delay = problem.plant.delays(values)
    if np.any(delay > 0):
        dn, dd = pade_coefficients(delay, PADE_ORDER)
        pn, pd = polymul_rows(pn, dn), polymul_rows(pd, dd)
    gn, gd = design.controller_zpk.num_den()
    a, b = polymul_rows(pd, gd), polymul_rows(pn, gn)
    width = max(a.shape[1], b.shape[1])
    char = _pad_left(a, width) + _pad_left(b, width)
    t_end = _disturbance_horizon(char, problem)
    out = []
    for kind in kinds:
        num = _pad_left(a if kind == "output_disturbance" else polymul_rows(pn, gd), width)
        num, den = _cancel_s(num, char)
        first = step_batch(num, den, t_end, n_t, keep=rows.size)
        # the window: three times the time after which every kept curve stays
        # within 2 % of its largest deviation from its final value
        t_settle = _settled(first.t, first.curves, first.final)
        t_win = min(t_end, max(3.0 * t_settle, t_end / 200.0))
        r = step_batch(num, den, t_win, n_t, keep=rows.size) if t_win < t_end else first
        out.append({"t": r.t, "y": r.curves, "label": _DISTURBANCES[kind],
                    "n_stable": int(stable.sum())})
    return out


def _disturbance_state_space(problem: Problem, design: Design, values: np.ndarray,
                             kinds: list[str], n_stable: int, n_t: int) -> list[dict]:
    """:func:`disturbance_responses` of a state-space family: y/d from the closed
    loops' matrices (no polynomials); [] for a family with neither form."""
    groups = state_space_loops(problem, values, design.controller_zpk)
    if groups is None:
        return []
    decay = np.concatenate([-p.real[p.real < 0] for _, cl in groups for p in cl.poles()])
    cap = 1000.0 / float(problem.design_omega.min())
    t_end = float(min(cap, 8.0 / decay.min())) if decay.size else cap
    out = []
    for kind in kinds:
        source = "d_out" if kind == "output_disturbance" else "d_in"
        first, final = _state_space_steps(groups, values.shape[0], source, t_end, n_t)
        t = np.linspace(0.0, t_end, n_t)
        # the window as disturbance_responses chooses it
        t_win = min(t_end, max(3.0 * _settled(t, first, final), t_end / 200.0))
        curves = _state_space_steps(groups, values.shape[0], source, t_win, n_t)[0] \
            if t_win < t_end else first
        out.append({"t": np.linspace(0.0, t_win, n_t), "y": curves,
                    "label": _DISTURBANCES[kind], "n_stable": n_stable})
    return out


def _state_space_steps(groups: list, n: int, source: str, t_end: float, n_t: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(y curves (n, n_t), final values (n,)) of the unit step at input ``source``."""
    curves = np.zeros((n, n_t))
    final = np.empty(n)
    for rows, cl in groups:
        sys = cl.step_system("y", source)
        r = step_batch_ss(sys.a, sys.b, sys.c, sys.d, t_end, n_t, keep=rows.size)
        curves[rows], final[rows] = r.curves, r.final
    return curves, final


def _pad_left(a: np.ndarray, width: int) -> np.ndarray:
    return np.pad(a, ((0, 0), (width - a.shape[1], 0)))


def _cancel_s(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """num/den row by row with their common factors s divided out."""
    k = np.minimum(trailing_zeros(num), trailing_zeros(den))
    num, den = num.copy(), den.copy()
    for i in np.flatnonzero(k):
        m = int(k[i])
        num[i] = np.concatenate([np.zeros(m), num[i, :-m]])
        den[i] = np.concatenate([np.zeros(m), den[i, :-m]])
    return num, den


def _disturbance_horizon(char: np.ndarray, problem: Problem) -> float:
    """Eight time constants of the slowest closed-loop pole of the given plants [s]
    (at most 1000 / the lowest design frequency)."""
    decay = []
    for row in np.atleast_2d(char):
        roots = np.roots(np.trim_zeros(row, "f"))
        decay.append(-roots.real[roots.real < 0])
    decay = np.concatenate(decay) if decay else np.zeros(0)
    cap = 1000.0 / float(problem.design_omega.min())
    return float(min(cap, 8.0 / decay.min())) if decay.size else cap


def _settled(t: np.ndarray, curves: np.ndarray, final: np.ndarray) -> float:
    """Time after which every curve stays within 2 % of its largest deviation
    from its final value (the end of the window when one never does)."""
    fin = np.where(np.isfinite(final[:curves.shape[0]]), final[:curves.shape[0]],
                   curves[:, -1])
    dev = np.abs(curves - fin[:, None])
    band = 0.02 * dev.max(axis=1, keepdims=True)
    outside = dev > band
    last = np.where(outside.any(axis=1), outside.shape[1] - 1 -
                    np.argmax(outside[:, ::-1], axis=1), 0)
    return float(t[min(int(last.max()) + 1, t.size - 1)])


def _file_part(name: str) -> str:
    """A spec name as part of a file name (a [[specs]] name may hold any character)."""
    return re.sub(r"[^A-Za-z0-9_.#+-]", "_", name)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def markdown_report(problem: Problem, design: Design, report: Report, *,
                    figures: list[Path] = (), title: str | None = None,
                    extra_sections: list[str] = ()) -> str:
    g = design.controller_zpk
    measured = isinstance(problem.plant, MeasuredPlant)
    lines = [f"# {title or f'qftsynth check: {problem.name} / {design.name}'}", ""]
    if problem.description:
        lines += [problem.description, ""]
    box_claim = (", and no worse case found over the parameter box"
                 if report.box is not None else "")
    if measured:
        box_claim = (" (by the Nyquist criterion), for every measured case at the measured "
                     "frequencies, nothing known between them")
    steps = " and every step target on the step responses" if report.step_checks else ""
    claim = (f"every spec on the dense grid{steps} for every verified plant, and every closed "
             f"loop stable{box_claim}")
    if report.certified:
        lines += ["## Verdict", "", f"**CERTIFIED**: {claim}.", ""]
    else:
        lines += ["## Verdict", "", f"**NOT CERTIFIED**: {claim} — does not hold. What fails:",
                  ""] + [f"- {x}" for x in failure_lines(problem, report)] + [""]
    if design.sampling_period is not None:
        t = design.sampling_period
        lines += ["## Design", "",
                  f"- digital, sampling period T = {t:g} s (Nyquist frequency π/T = "
                  f"{math.pi / t:.6g} rad/s), z-plane roots",
                  f"- G(z) = {g.describe('z')}",
                  f"- gain at the Nyquist frequency |G(−1)| = "
                  f"{design.high_frequency_gain:.6g} ({design.khf_db:.2f} dB)"]
        var = "z"
    else:
        lines += ["## Design", "",
                  f"- G(s) = {g.describe()}",
                  f"- G(s) in time-constant form = {g.describe_time_constant()}",
                  f"- high-frequency gain khf = {g.gain:.6g} ({design.khf_db:.2f} dB)"]
        var = "s"
    bound = design.extra.get("khf_lower_bound")
    if isinstance(bound, dict) and bound.get("statement"):
        lines.append(f"- lower bound: {bound['statement']}")
    if design.prefilter_zpk is not None:
        lines.append(f"- F({var}) = {design.prefilter_zpk.describe(var)}")
    elif problem.has_tracking:
        lines.append(f"- F({var}): none given, checked with F = 1")
    lines += ["", "## Verification set", "",
              f"- plants: {report.sampling}",
              f"- frequencies: {report.omega.size} points, {report.omega.min():.4g} … "
              f"{report.omega.max():.4g} rad/s: "
              + ("the measured frequencies; nothing is known between them" if measured else
                 "the check grid and the design frequencies"
                 + (", plus the additions listed in the notes" if any(
                    "check grid added" in n for n in report.notes) else "")),
              f"- a spec is held when its worst excess is ≤ "
              f"{problem.verification.tolerance_db:g} dB", "",
              "## Specs", ""]
    rows = []
    for c, spec in zip(report.checks, problem.specs, strict=True):
        rows.append((c.spec, spec.meaning, f"{c.worst_excess_db:+.4f}", f"{c.at_frequency:.4g}",
                     _where(problem, c.at_parameters), _held(c)))
    for c in report.step_checks:
        rows.append((c.spec, f"family step responses: {_target_cell(report, c)}",
                     f"{c.worst_excess_db:+.4f}", "", _where(problem, c.at_parameters),
                     _held(c)))
    lines += markdown_table(("spec", "meaning", "worst excess (dB)", "at ω (rad/s)",
                             "at parameters", "held"), rows)
    informational = [c for c in report.checks if getattr(c, "informational", False)]
    if informational:
        names = ", ".join(f"'{c.spec}'" for c in informational)
        lines += ["", f"The step targets are the spec: their rows decide the verdict. The "
                  f"tracking band of {names} is derived from them, the tool's means to meet "
                  "them (a guide for the synthesis), shown for information only and not part "
                  "of the certificate."]
    tracking = problem.tracking_spec
    if tracking is not None and tracking.step is not None:
        lines += ["", "Tracking bounds derived from the step targets "
                  "(docs/spec.md, \"Step targets\"):", ""]
        lines += [f"- {x}" for x in derive_tracking_models(tracking.step).lines()]
    lines += _margins_lines(report)
    if report.spread is not None:
        sp = report.spread
        lines += ["", "Tracking spread, which no prefilter changes: the family's "
                  "max|T|/min|T| (T = L/(1+L), over the plants at each ω) against the band's "
                  f"width upper/lower: worst excess {sp.worst_db:+.3f} dB at "
                  f"ω = {sp.at_frequency:.4g} rad/s — "
                  + ("a prefilter can place the family inside the band."
                     if sp.worst_db <= problem.verification.tolerance_db else
                     "no prefilter places the family inside the derived band (for "
                     "information: the step targets decide)."
                     if any(getattr(c, "informational", False) for c in report.checks) else
                     "**no prefilter can fix it** (the loop must change).")]
    lines += ["", "## Closed-loop stability of the family", ""]
    if report.nyquist is not None:
        lines += nyquist_lines(problem, report)
    else:
        lines += stability_lines(problem, report)
    lines += box_section(problem, report)
    if report.step is not None:
        lines += step_lines(problem, report)
    if report.notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in report.notes]
    lines += list(extra_sections)
    if figures:
        lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figures]
    return "\n".join(lines) + "\n"


def failure_lines(problem: Problem, report: Report) -> list[str]:
    """What keeps a design from being certified, each named in the user's terms: the
    spec (its name and what it bounds) and by how much, the step targets against
    their values, the unstable closed loops, what the box search found beyond."""
    tol = problem.verification.tolerance_db
    out = []
    for c, spec in zip(report.checks, problem.specs, strict=True):
        if c.passed or getattr(c, "informational", False):
            continue
        where = _where(problem, c.at_parameters)
        out.append(f"spec '{c.spec}' ({spec.meaning}): exceeded by {_db(c.worst_excess_db)} dB "
                   f"at ω = {c.at_frequency:.4g} rad/s" + (f" for {where}" if where else ""))
    for c in report.step_checks:
        if c.passed:
            continue
        where = _where(problem, c.at_parameters)
        out.append(f"step target '{c.spec}': {_target_cell(report, c)}"
                   + (f", for {where}" if where else ""))
    if report.n_unstable:
        out.append(f"closed-loop stability: {report.n_unstable} of {report.n_plants} verified "
                   "plants have an unstable closed loop")
    box = report.box
    if box is not None:
        for c in list(box.specs) + list(getattr(box, "steps", ())):
            if c.held or getattr(c, "informational", False) or c.sampled_excess_db > tol:
                continue  # (a failure of the samples is listed above)
            out.append(f"over the parameter box, spec '{c.spec}': {_db(c.excess_db)} dB at "
                       f"{_params_text(problem, c.parameters) or 'the fixed plant'}, where every "
                       "verified plant held")
        p = box.poles
        if p is not None and not p.stable and p.sampled_max_real < 0:
            out.append(f"over the parameter box, an unstable closed loop (pole real part "
                       f"{p.max_real:.4g} 1/s) at {_params_text(problem, p.parameters)}, where "
                       "every verified closed loop is stable")
    return out or ["(no single check fails: see the tables below)"]


def stability_lines(problem: Problem, report: Report) -> list[str]:
    """The closed-loop poles of the family: how they were found, the nominal loop,
    the largest pole (in z for a sampled loop) and the most unstable plant."""
    stab = report.stability_dict()
    sigma = float(np.max(report.max_pole_real))
    if problem.digital is not None:
        t = problem.digital.period
        how = "(eigenvalues of the sampled loop in z: stable when every |z| < 1)"
        largest = (f"- largest closed-loop pole magnitude |z| = {math.exp(sigma * t):.6g} "
                   f"(as an s-plane pole's real part, ln|z|/T = {sigma:.4g} 1/s)")
    else:
        how = ("(eigenvalues of the closed-loop state matrix: nothing cancelled)"
               if problem.plant.state_space(report.parameters[:1]) is not None else
               "(roots of the characteristic polynomial, a factor s common to P and G "
               "cancelled first)")
        largest = f"- largest closed-loop pole real part: {sigma:.4g} 1/s"
    lines = [f"- {report.n_unstable} of {report.n_plants} verified plants have an unstable "
             f"closed loop {how}",
             f"- nominal closed loop stable: {'yes' if stab['nominal_stable'] else '**no**'}",
             largest]
    if report.n_unstable:
        i = int(report.unstable_indices[np.argmax(report.max_pole_real[report.unstable_indices])])
        params = _where(problem, report.parameters_at(i))
        lines.append(f"- most unstable plant: {params or 'the plant (no uncertain parameter)'}")
    return lines


def _margins_lines(report: Report) -> list[str]:
    """The worst gain and phase margin of the family, per margins spec."""
    out = []
    for c in report.checks:
        m = c.margins
        if m is None:
            continue
        disc = m["synthesis_disc"]
        out += ["", f"Margins '{c.spec}' (crossings of every verified plant's loop, refined "
                "between the grid points):", ""]
        for what, key, unit, req in (("gain margin", "gain_margin", "dB",
                                      m["required_gain_margin_db"]),
                                     ("phase margin", "phase_margin", "deg",
                                      m["required_phase_margin_deg"])):
            worst = m[f"worst_{key}_{unit.lower()}"]
            at = m[f"{key}_at_frequency"]
            text = ("inf (no crossing)" if worst is None or not math.isfinite(worst)
                    else f"{worst:.3f} {unit} at ω = {at:.4g} rad/s")
            need = f" (required >= {req:g} {unit})" if req is not None else " (not required)"
            out.append(f"- worst {what}: {text}{need}")
        disc_db = math.nan if disc["worst_excess_db"] is None else disc["worst_excess_db"]
        out.append(f"- synthesis region avoided: |L + {-disc['center']:.4g}| < "
                   f"{disc['radius']:.4g}; the loops' worst excess over it "
                   f"{_db(disc_db)} dB (conservative: the margins decide)")
    return out


def box_section(problem: Problem, report: Report) -> list[str]:
    """Lines of the section "Worst case over the parameter box" (a box search's result)."""
    lines = ["", "## Worst case over the parameter box", ""]
    if isinstance(problem.plant, MeasuredPlant):
        return lines + ["Not searched: a measured family has no parameter box. The "
                        "certificate covers the measured cases at the measured frequencies "
                        "only; nothing is known between them."]
    box = report.box
    if box is None:
        return lines + ["Not searched: this check ran without the search over the parameter "
                        "box (`verify(..., box_search=False)` in Python); the certificate "
                        "covers the verified plants and check frequencies only."]
    rigorous = any(c.proof is not None for c in box.specs)
    ranges = ", ".join(f"{p.name} ∈ [{p.min:.4g}, {p.max:.4g}]"
                       for p in problem.plant.parameters if p.uncertain)
    lines += [f"Searched: {ranges or 'no uncertain parameter (frequency only)'}, and ω "
              f"between the check frequencies, {report.omega.min():.4g} … "
              f"{report.omega.max():.4g} rad/s within each spec's band; {box.method}; "
              f"{box.evaluations} evaluations in {box.seconds:.2f} s. Every value below was "
              "evaluated at a point of the box: an excess above "
              f"{box.tolerance_db:g} dB is a counterexample.", ""]
    header = ("spec", "worst found (dB)", "at ω (rad/s)", "at parameters",
              "samples' worst (dB)", "beyond the samples (dB)", "held") + \
        (("proof",) if rigorous else ())
    rows = []
    for c in list(box.specs) + ([box.spread] if box.spread is not None else []):
        where = _params_text(problem, c.parameters)
        if c.parameters_min is not None:
            where = f"max |T|: {where}; min |T|: {_params_text(problem, c.parameters_min)}"
        name = c.spec if c.kind != "tracking_spread" else \
            "tracking spread max|T|/min|T| against upper/lower (no prefilter changes it)"
        rows.append((name, _db(c.excess_db), f"{c.omega:.4g}", where,
                     _db(c.sampled_excess_db), f"{c.beyond_samples_db:+.2e}", _held(c))
                    + ((_proof_cell(c.proof, c.upper_bound_db, c.boxes),) if rigorous else ()))
    for c in getattr(box, "steps", ()):  # step targets over the box (no frequency)
        value = getattr(c, "value", None)
        sampled = getattr(c, "sampled_value", None)
        found = _db(c.excess_db) + (f" ({_step_value(report, c.kind, value, box=True)})"
                                    if value is not None else "")
        rows.append((c.spec, found, "", _params_text(problem, c.parameters),
                     _db(c.sampled_excess_db) + (f" ({_step_value(report, c.kind, sampled)})"
                                                 if sampled is not None else ""),
                     f"{c.beyond_samples_db:+.2e}" if math.isfinite(c.beyond_samples_db)
                     else "", _held(c)) + (("",) if rigorous else ()))
    if box.poles is not None:
        p = box.poles
        rows.append(("closed-loop poles", f"largest real part {p.max_real:.4g} 1/s "
                     f"(pole {p.pole.real:.4g}{p.pole.imag:+.4g}j)", "",
                     _params_text(problem, p.parameters), f"{p.sampled_max_real:.4g} 1/s",
                     f"{p.max_real - p.sampled_max_real:+.2e} 1/s",
                     "yes" if p.stable else "**no**")
                    + ((_proof_cell(p.proof, None, p.boxes),) if rigorous else ()))
    lines += markdown_table(header, rows)
    tol = box.tolerance_db
    counted = [c for c in (*box.specs, *getattr(box, "steps", ()))
               if not getattr(c, "informational", False)]
    worse = [c for c in counted if not c.held and c.sampled_excess_db <= tol]
    poles_worse = box.poles is not None and not box.poles.stable and \
        box.poles.sampled_max_real < 0
    lines.append("")
    if worse or poles_worse:
        parts = [f"{c.spec} {_db(c.excess_db)} dB "
                 + (f"at ω = {c.omega:.4g} rad/s " if math.isfinite(c.omega) else
                    f"({_step_value(report, c.kind, c.value, box=True)}) "
                    if getattr(c, "value", None) is not None else "")
                 + f"({_params_text(problem, c.parameters) or 'the fixed plant'}) where every "
                 f"sample held ({c.sampled_excess_db:+.2e} dB)" for c in worse]
        if poles_worse:
            parts.append(f"an unstable closed loop ({box.poles.max_real:.4g} 1/s) at "
                         f"{_params_text(problem, box.poles.parameters)} where every verified "
                         "closed loop is stable")
        lines.append("**The box search found what the samples did not show**: "
                     + "; ".join(parts) + ".")
    elif box.held:
        beyond = [c.beyond_samples_db for c in counted if math.isfinite(c.beyond_samples_db)]
        closer = max(beyond, default=0.0)
        lines.append("Nothing found over the box exceeds a bound"
                     + (": the worst cases found are those of the samples, or within the "
                        "tolerance of them." if closer <= tol else
                        f", though the box search found cases up to {closer:.3g} dB closer to "
                        "a bound than any sample.")
                     + (" Every spec and the closed-loop stability are PROVEN over the box "
                        "by interval bounds (rigorous mode)." if box.proven else ""))
    else:
        lines.append("The samples already fail; the box search shows how far the worst case "
                     "goes (column 'beyond the samples').")
    info = [c for c in box.specs if getattr(c, "informational", False) and not c.held]
    if info:
        lines += ["", "The tracking band derived from the step targets ("
                     + ", ".join(f"'{c.spec}' {_db(c.excess_db)} dB" for c in info)
                  + ") is exceeded; it is shown for information, the step-target rows "
                  "decide."]
    return lines


def markdown_table(header: tuple[str, ...], rows: list[tuple]) -> list[str]:
    """The lines of a markdown table: every cell's ``|`` escaped (a spec's formula
    such as ``|L/(1+L)| <= W`` stays in its cell), every row as many cells as
    the header (a row of another length is a bug: ValueError)."""
    n = len(header)
    bad = [r for r in rows if len(r) != n]
    if bad:
        raise ValueError(f"table row of {len(bad[0])} cells under a header of {n}: {bad[0]}")
    return [_table_row(header), "|" + "---|" * n] + [_table_row(r) for r in rows]


def _table_row(cells) -> str:
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


def _cell(x) -> str:
    """One table cell's text: on one line, each ``|`` escaped (once)."""
    text = " ".join(str(x).splitlines()).replace("\\|", "|")
    return text.replace("|", "\\|").strip()


def _held(c) -> str:
    """A check row's held column: yes, **no**, or "for information" for a row that
    is not part of the certificate (the band derived from step targets)."""
    if getattr(c, "informational", False):
        return "for information"
    return "yes" if (c.passed if hasattr(c, "passed") else c.held) else "**no**"


def _proof_cell(proof: str | None, upper_db: float | None, boxes: int) -> str:
    if proof is None:
        return ""
    bound = f" (excess ≤ {_db(upper_db)} dB)" if upper_db is not None else ""
    return f"{proof}{bound}, {boxes} sub-boxes"


def _target_cell(report: Report, c) -> str:
    what = {"step_overshoot": "overshoot", "step_settling_time": "settling time",
            "step_rise_time": "10–90 % rise time",
            "step_final_value": "final value"}[c.kind]
    target = step_figure_text(c.kind, c.target)
    if c.value is not None and math.isfinite(c.value):
        return f"worst {what} {_step_value(report, c.kind, c.value)}, target ≤ {target}"
    return f"worst {what}: {_step_value(report, c.kind, c.value)}; target ≤ {target}"


def _step_value(report: Report, kind: str, x: float | None, *, box: bool = False) -> str:
    """A step-target figure (overshoot in %, a time in ms or s); an infinite one
    says why: unstable closed loops, or the window it did not settle (or rise) in.
    ``box``: a figure the box search found at a point of its own."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if math.isfinite(x):
        return step_figure_text(kind, x)
    window = (f"the 0 … {float(report.step.t[-1]):.4g} s window" if report.step is not None
              else "the window")
    if box:
        return ("∞ (unbounded, or an unstable closed loop there)" if kind == "step_overshoot"
                else f"∞ (not {'settled' if kind == 'step_settling_time' else 'risen to 90 %'}"
                f" within {window}, or an unstable closed loop there)")
    if report.n_unstable:
        return (f"∞ ({report.n_unstable} of {report.n_plants} verified closed loops unstable"
                + (")" if report.step is not None else ": no step responses)"))
    if report.step is None:
        return "∞ (no step responses)"
    if kind == "step_overshoot":
        return "∞ (unbounded)"
    if kind == "step_rise_time":
        return f"not risen to 90 % within {window}"
    return f"not settled within {window}"


def _db(x: float) -> str:
    """Excess [dB] with its digits: :func:`fmt_db` with four decimals, tiny values
    (near a bound) with three significant digits."""
    return fmt_db(x, 4, 2)


def _params_text(problem: Problem, params: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:.5g}" for k, v in params.items() if _uncertain(problem, k))


def _where(problem: Problem, params: dict[str, float]) -> str:
    """A verified plant for a table: its uncertain parameters, or a measured case's label."""
    if isinstance(problem.plant, MeasuredPlant) and "case" in params:
        return f"case '{problem.plant.label_of(params['case'])}'"
    return ", ".join(f"{k}={v:.4g}" for k, v in params.items() if _uncertain(problem, k))


def nyquist_lines(problem: Problem, report: Report) -> list[str]:
    """The closed-loop stability lines of a measured family (Nyquist verdict per case)."""
    v = report.nyquist
    plant = problem.plant
    labels = [plant.label_of(row) for row in report.parameters]
    unstable = np.flatnonzero(v.known & (v.rhp_poles != 0))
    unknown = np.flatnonzero(~v.known)
    lines = [f"- judged by the Nyquist criterion on the measured frequencies (closed-loop "
             f"RHP poles Z = N + P_ol, with the declared unstable_poles = "
             f"{plant.unstable_poles} and integrators = {plant.integrators}); no poles are "
             "known",
             f"- {int(np.sum(v.stable))} of {v.known.size} cases stable, {unstable.size} "
             f"unstable, {unknown.size} unknown",
             f"- nominal case '{labels[report.nominal_index]}': "
             f"{v.describe(report.nominal_index)}",
             f"- largest |L| above the highest measured frequency (bound; must be < 1): "
             f"{float(np.max(v.high_magnitude)):.3g}"]
    for i in unstable[:10]:
        lines.append(f"- case '{labels[i]}': {v.describe(i)}")
    for i in unknown[:10]:
        lines.append(f"- case '{labels[i]}': {v.describe(i)}")
    return lines


def _uncertain(problem: Problem, name: str) -> bool:
    return any(p.name == name and p.uncertain for p in problem.plant.parameters)


def _t(report: Report, x: float) -> str:
    """A settling time [s], or the window it did not settle in."""
    if math.isfinite(x):
        return f"{x:.4g} s"
    if math.isnan(x):
        return "n/a"
    return f"not settled within the 0 … {float(report.step.t[-1]):.4g} s window"


def _u(x: float) -> str:
    return "unbounded" if not math.isfinite(x) else f"{x:.4g}"


def step_lines(problem: Problem, report: Report) -> list[str]:
    """The section "Step responses of the family": the window, the nominal plant's
    and the family's worst figures, and what the control effort does at the end."""
    st = report.step
    band = f"{100 * st.settling_band:g} %"
    n = st.overshoot_pct.size
    lines = ["", "## Step responses of the family", "", f"- {st.note}"]
    if math.isfinite(st.nominal_overshoot_pct):
        lines.append(f"- nominal: overshoot {st.nominal_overshoot_pct:.2f} %, {band} settling "
                     f"time {_t(report, st.nominal_settling_time)}, peak |u| "
                     f"{_u(st.nominal_peak_u)}")
    else:
        lines.append("- nominal: its closed loop is unstable, no step response")
    rise = ""
    if st.rise_time is not None and st.rise_time.size:
        r = np.where(np.isnan(st.rise_time), np.inf, st.rise_time)
        worst = float(np.max(r))
        rise = (", 10–90 % rise time up to " + (f"{worst:.4g} s" if math.isfinite(worst) else
                f"not risen to 90 % within the 0 … {float(st.t[-1]):.4g} s window"))
    settle = np.where(np.isnan(st.settling_time), np.inf, st.settling_time)
    who = (f"all {n} verified plants" if n == report.n_plants else
           f"the {n} of {report.n_plants} verified plants with a stable closed loop")
    lines.append(f"- family ({who}): overshoot up to {np.nanmax(st.overshoot_pct):.2f} %, {band} "
                 f"settling time up to {_t(report, float(np.max(settle)))}{rise}, peak |u| "
                 f"up to {_u(float(np.nanmax(st.peak_u)))}")
    if st.overshoot_samples_pct is not None:
        lines.append(f"- at the sampling instants alone: overshoot up to "
                     f"{np.nanmax(st.overshoot_samples_pct):.2f} % (the rest is between "
                     "the samples)")
    effort = _effort_line(problem, report)
    if effort:
        lines.append(f"- {effort}")
    return lines


def _effort_line(problem: Problem, report: Report) -> str:
    """What the control effort of the drawn plants does at the end of the window,
    when most of them share it: still changing (and why, where a plant zero at
    s = 0 is the reason), or settled at its largest value; "" otherwise."""
    st = report.step
    u = st.curves_u
    if not st.u_bounded or u.size == 0 or not np.any(np.abs(st.final) > 0):
        return ""
    peak = np.max(np.abs(u), axis=1)
    tail = u[:, st.t >= 0.9 * st.t[-1]]
    moving = np.ptp(tail, axis=1) > 0.01 * np.maximum(peak, 1e-300)
    window = f"the 0 … {float(st.t[-1]):.4g} s window"
    m = u.shape[0]
    if np.mean(moving) > 0.5:
        growing = moving & (np.abs(u[:, -1]) >= 0.999 * peak)
        zero = _plant_zero_at_dc(problem, report, np.flatnonzero(moving))
        k = int(moving.sum())
        if zero is not None and np.all(zero) and np.mean(growing[moving]) > 0.5:
            return (f"|u| is still growing at the end of {window} for {k} of the {m} drawn "
                    "plants: each of them has a plant zero at s = 0, so a constant output "
                    "needs a ramping input")
        return (f"|u| is still changing at the end of {window} for {k} of the {m} drawn "
                "plants (by more than 1 % of its peak over the last tenth of the window): "
                "its final value is not shown")
    at_peak = np.abs(u[:, -1]) >= 0.999 * peak
    if np.mean(at_peak) > 0.5:
        return (f"for {int(at_peak.sum())} of the {m} drawn plants the largest |u| is its "
                "final, steady value (u does not overshoot it)")
    return ""


def _plant_zero_at_dc(problem: Problem, report: Report, kept: np.ndarray
                      ) -> np.ndarray | None:
    """Per drawn plant (positions in ``report.step.curves_u``), whether the plant has
    a zero at s = 0; None when its polynomials are not known."""
    rows = report.step.plant_rows
    if rows is None:
        return None
    polys = problem.plant.polynomials(report.parameters[np.asarray(rows)[kept]])
    if polys is None:
        return None
    num = np.atleast_2d(polys[0])
    return np.abs(num[:, -1]) <= 1e-12 * np.max(np.abs(num), axis=1)


def write_check_report(out: Path, problem: Problem, design: Design, report: Report,
                       bounds: Bounds, templates: Templates) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    figures = save_figures(out, problem, design, report, bounds, templates)
    md = markdown_report(problem, design, report, figures=figures)
    (out / "report.md").write_text(md)
    (out / "check.json").write_text(json.dumps(jsonable(design.to_dict(report)), indent=2)
                                    + "\n")
    return [out / "report.md", out / "check.json", *figures]


def write_bounds(out: Path, problem: Problem, bounds: Bounds, templates: Templates
                 ) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    (out / "bounds.json").write_text(json.dumps(bounds.to_dict()) + "\n")
    paths.append(out / "bounds.json")
    np.savez_compressed(out / "bounds.npz", omega=bounds.omega, phase_deg=bounds.phase_deg,
                        forbidden_db=bounds.forbidden, spec_names=np.array(bounds.spec_names),
                        spec_forbidden_db=bounds.spec_forbidden, spec_active=bounds.spec_active,
                        template_response=templates.response,
                        template_parameters=templates.parameters,
                        parameter_names=np.array(templates.names),
                        nominal_index=templates.nominal_index)
    paths.append(out / "bounds.npz")
    paths += save_figures(out, problem, None, None, bounds, templates)
    from . import plots

    plt = pyplot()
    for name in bounds.spec_names:
        s_idx = bounds.spec_names.index(name)
        if not bounds.spec_active[s_idx].any():
            continue
        fig, ax = plt.subplots(figsize=(9, 7))
        plots.plot_nichols(bounds, spec=name, ax=ax)
        paths.append(_save(fig, out / f"nichols_{_file_part(name)}.png"))
    return paths


def root_range_notes(problem: Problem, g, root_range: tuple[float, float] | None = None
                     ) -> list[str]:
    """Notes on controller roots at the ends of the search range (``root_range``,
    default the problem's root box)."""
    if problem.digital is not None:  # z-plane roots: no box in rad/s
        return []
    w_lo, w_hi = root_range or problem.root_range
    notes = []
    for what, roots in (("zero", g.zeros), ("pole", g.poles)):
        for r in np.abs(np.asarray(roots, complex)):
            if r == 0:
                continue
            if r >= 0.99 * w_hi:
                notes.append(f"a {what} sits at the top of the search range ({r:.4g} rad/s)"
                             + (": it acts as a gain there, and khf would fall further "
                                "with it moved out (fewer zeros would do)" if what == "zero"
                                else ""))
            elif r <= 1.01 * w_lo:
                notes.append(f"a {what} sits at the bottom of the search range "
                             f"({r:.4g} rad/s)")
    return notes


def write_synthesis_report(out: Path, problem: Problem, result) -> list[Path]:
    """design.json, report.md and the figures of a synthesis run."""
    from ..analysis.verify import verify

    out.mkdir(parents=True, exist_ok=True)
    design = result.design
    report = result.report
    design.save(out / "design.json", report)
    tpl_line, tpl_title = template_text(problem, result.templates)
    figures = save_figures(out, problem, design, report, result.bounds, result.templates,
                           templates_title=tpl_title)
    sections = ["", "## Synthesis", "",
                f"- structure searched: {problem.controller.describe()}"
                + (f" (grown up to order {problem.controller.max_order})"
                   if problem.controller.max_order else ""),
                f"- structure of the result: {result.structure.describe()}",
                *prefilter_structure_lines(problem, design),
                f"- design templates: {tpl_line}",
                *design_frequency_lines(problem, design.extra, result.bounds.omega),
                *search_lines(problem, result)]
    if "polish_iterations" in result.solver:
        sections.append("- polished on the sampled closed loops: IPOPT iterations "
                        f"{result.solver['polish_iterations']}")
    box = design.extra.get("root_range")
    sections += [f"- {note}" for note in
                 root_range_notes(problem, design.controller_zpk, tuple(box) if box else None)]
    rep = result.report
    if design.prefilter_zpk is not None and rep.spread is not None:
        # of the final F in the band the final G leaves, on the check grid
        w, lo, hi = admissible_band(problem, rep.omega, rep.spread.t_max,
                                    rep.spread.t_min)
        m = 20 * np.log10(np.abs(design.prefilter_response(w)))
        sections.append("- prefilter F inside the band the controller leaves for it (the "
                        "tracking bounds less the family's spread): least distance from the "
                        f"band's edges {float(np.min(np.minimum(m - lo, hi - m))):+.4f} dB "
                        "(negative: outside)")
    rows = []
    for r in result.rounds:
        khf = r.get("khf")
        rows.append((r["round"], r["frequencies"], r["plants"], r["stability_plants"],
                     r["starts"], r["feasible"],
                     f"{khf:.4g} ({20 * math.log10(abs(khf)):.2f} dB)" if khf else "–",
                     ", ".join(r.get("failures", [])) or r.get("result", "none")))
    sections += ["", *markdown_table(("round", "design frequencies", "template plants",
                                      "plants with stability conditions", "starts",
                                      "starts that met the bounds", "best khf",
                                      "still failing on the dense check"), rows)]
    sections += ["", "Wall time per stage:", "",
                 *markdown_table(("stage", "seconds"),
                                 [(k, f"{v:.1f}") for k, v in result.timings.items()])]
    if result.diagnosis:
        sections += ["", "## Diagnosis", ""] + [f"- {d}" for d in result.diagnosis]
    if problem.hand_designs:
        rows = [("synthesized", f"{design.high_frequency_gain:.4g}", f"{design.khf_db:.2f}",
                 "yes" if report.certified else "no",
                 f"{report.n_unstable} of {report.n_plants}")]
        for h in problem.hand_designs:
            hd = hand_design(problem, h)
            hr = verify(problem, hd, time_domain=False)
            rows.append((h.name, f"{hd.high_frequency_gain:.4g}", f"{hd.khf_db:.2f}",
                         "yes" if hr.certified else "no", f"{hr.n_unstable} of {hr.n_plants}"))
        gain = "|G(−1)|" if problem.digital is not None else "khf"
        sections += ["", "## Comparison with the hand designs", "",
                     *markdown_table(("design", gain, f"{gain} (dB)", "certified",
                                      "unstable closed loops"), rows)]
    md = markdown_report(problem, design, report, figures=figures,
                         title=f"qftsynth synth: {problem.name}", extra_sections=sections)
    (out / "report.md").write_text(md)
    return [out / "design.json", out / "report.md", *figures]


def template_text(problem: Problem, templates: Templates) -> tuple[str, str]:
    """How the design templates were sampled: (report line, figure title), with
    the plants the refinement added counted apart from the spec's sampling."""
    base, _, how = plant_samples(problem)
    added = templates.n_plants - base.shape[0]
    if added < 0:  # (templates of another sampling than the spec's)
        how, added = templates.sampling, 0
    more = f", plus {added} plants added by refinement rounds" if added > 0 else ""
    return (f"{templates.n_plants} plants ({how}{more})",
            f"Plant templates ({templates.n_plants} plants: {how}{more})")


def design_frequency_lines(problem: Problem, extra: dict, bound_omega: np.ndarray
                           ) -> list[str]:
    """Report lines: the design frequencies the user gave, those the synthesizer
    added and why (``design_frequencies_added`` of the design), and those the
    refinement rounds added (the rest of the final bounds' frequencies)."""
    def fmt(ws) -> str:
        return ", ".join(f"{w:.4g}" for w in ws)

    given = np.asarray(extra.get("design_frequencies_given", problem.design_omega), float)
    added = extra.get("design_frequencies_added") or {}
    bound_omega = np.asarray(bound_omega, dtype=float)
    known = np.concatenate([given] + [np.asarray(v, float) for v in added.values()])

    def is_known(w: float) -> bool:
        return known.size > 0 and bool(np.min(np.abs(np.log(known / w))) < 1e-9)

    refined = [float(w) for w in bound_omega if not is_known(float(w))]
    lines = [f"- design frequencies: bounds at {bound_omega.size} frequencies, of which",
             f"  - given in the spec ([frequencies] design): {given.size} ({fmt(given)}) rad/s"]
    for why, ws in added.items():
        lines.append(f"  - added by the synthesizer, {why}: {len(ws)} ({fmt(ws)}) rad/s")
    if refined:
        lines.append(f"  - added by the refinement rounds, where the dense check failed: "
                     f"{len(refined)} ({fmt(refined)}) rad/s")
    else:
        lines.append("  - added by the refinement rounds: none")
    return lines


def search_lines(problem: Problem, result) -> list[str]:
    """Report lines: the controller signs searched, the global stage, and the NLP
    starts as they ran (round by round), the time limit."""
    from ..synthesis.structure import controller_signs

    extra = result.design.extra
    if not result.rounds:
        return ["- no search: the specs as given forbid every loop at some frequency (see "
                "the diagnosis)"]
    lines = []
    try:
        signs, why = controller_signs(problem, problem.controller)
    except Exception:  # noqa: BLE001 - a description only; the synthesis already ran
        signs, why = [], ""
    if why:  # "sign +1 ("auto"): ..."
        lines.append(f"- controller sign searched: {why}")
    elif signs:
        text = " and ".join(f"{s:+d}" for s in signs)
        reason = ("given as [controller] sign" if problem.controller.sign != "auto" else
                  "\"auto\": neither sign could be ruled out")
        lines.append(f"- controller sign{'s' if len(signs) > 1 else ''} searched: {text} "
                     f"({reason})")
    for g in extra.get("global_stage", []):
        best = g.get("best_db")
        lines.append(f"- global stage (a screen over the controller's roots): {g['screened']} "
                     f"root sets screened, {g['feasible']} with a stabilizing gain that meets "
                     "the bounds"
                     + (f", best {best:.2f} dB" if best is not None and
                        math.isfinite(best) else ""))
    box, default = extra.get("root_range"), extra.get("root_range_default")
    if box and problem.digital is None:
        if problem.controller.root_range:
            how = "given as [controller] root_range"
        elif default:
            how = ("widened a decade at each end: no controller met the bounds with its "
                   f"roots in the default [{default[0]:.4g}, {default[1]:.4g}] rad/s")
        else:
            how = f"the design frequencies widened {10 ** ROOT_DECADES:g}× on either side"
        lines.append(f"- controller root box: [{box[0]:.4g}, {box[1]:.4g}] rad/s ({how})")
    per_round = [r.get("starts", 0) for r in result.rounds]
    lines.append(f"- local optimizations of the controller (NLP starts): "
                 f"{result.solver.get('starts', 0)} in {len(per_round)} bound "
                 f"round{'s' if len(per_round) != 1 else ''}"
                 + (f" ({', '.join(str(n) for n in per_round)}; see the table)"
                    if len(per_round) > 1 else "")
                 + f", of which {result.solver.get('feasible', 0)} met the bounds; IPOPT "
                 f"iterations: {result.solver.get('iterations', 0)}")
    limit = extra.get("time_limit_s")
    cut = extra.get("cut_short") or []
    if limit:
        lines.append(f"- time limit {limit:g} s: "
                     + (f"cut short: {', '.join(cut)}" if cut else "not reached"))
    return lines


def prefilter_structure_lines(problem, design) -> list[str]:
    """The prefilter structure searched and found (the default may have grown)."""
    f = design.prefilter_zpk
    if problem.prefilter is None or f is None:
        return []
    found = PrefilterStructure.of(f).describe()
    searched = problem.prefilter.describe() + ("" if problem.prefilter.given else
                                               " (the default; grown when it cannot "
                                               "follow the admissible band)")
    return [f"- prefilter structure searched: {searched}",
            f"- prefilter structure of the result: {found}"]

