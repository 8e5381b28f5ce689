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
from dataclasses import dataclass, field, replace

import numpy as np

from .closedloop import (
    PADE_ORDER,
    closed_loop_magnitudes,
    closed_loop_poles,
    largest_real_part,
    loop_polynomials,
    nyquist_stability,
    spec_keys,
    spec_ratio,
)
from .design import Design
from .errors import SpecError
from .lti import pade_coefficients, step_batch
from .measured import MeasuredPlant, measured_notes
from .nyquist import NyquistVerdict
from .plant import sample_parameters
from .problem import Problem
from .tf import ZPK, polymul_rows
from .worstcase import BoxSearch, BoxSearchOptions, box_notes, search_box

__all__ = ["Report", "SpecCheck", "StepSummary", "verify", "verification_samples",
           "with_step_responses"]



@dataclass(frozen=True)
class SpecCheck:
    """Result of one spec on the dense grid.

    ``worst_excess_db`` is the largest 20·log10(value/bound) over plants and
    frequencies in the band (for a lower bound, bound/value): ≤ 0 means held.
    ``excess_by_frequency`` (n_freq,) is the worst over plants at each check
    frequency (-inf outside the band) and ``worst_plant_by_frequency`` (n_freq,)
    the row of ``Report.parameters`` where it occurs: the box search starts there.
    """

    spec: str
    kind: str
    passed: bool
    worst_excess_db: float
    at_frequency: float
    at_parameters: dict[str, float]
    excess_by_frequency: np.ndarray = field(repr=False)
    worst_plant_by_frequency: np.ndarray | None = field(default=None, repr=False)

    def to_dict(self) -> dict:
        return {"spec": self.spec, "type": self.kind, "passed": self.passed,
                "worst_excess_db": _finite_or_none(self.worst_excess_db),
                "at_frequency": _finite_or_none(self.at_frequency),
                "at_parameters": self.at_parameters}


@dataclass(frozen=True)
class StepSummary:
    """Step responses of the family (tracking problems).

    Arrays have one entry per verified plant with a stable closed loop.
    """

    t: np.ndarray
    overshoot_pct: np.ndarray
    settling_time: np.ndarray
    peak_u: np.ndarray
    u_end: np.ndarray
    final: np.ndarray
    curves_y: np.ndarray
    curves_u: np.ndarray
    nominal_overshoot_pct: float
    nominal_settling_time: float
    nominal_peak_u: float
    u_bounded: bool
    note: str = ""
    overshoot_samples_pct: np.ndarray | None = None
    """Sampled-data loops: the overshoot seen at the sampling instants only
    (``overshoot_pct`` is the continuous output's, between the samples too)."""


@dataclass(frozen=True)
class Report:
    """Verification of one design.

    Attributes
    ----------
    problem : str
    design : str
    certified : bool
    checks : tuple of SpecCheck
    omega : ndarray, shape (n_freq,) [rad/s]
    parameters : ndarray, shape (n_plants, n_parameters)
    names : tuple of str
    nominal_index : int
    sampling : str
    n_unstable : int
    unstable_indices : ndarray of int
    max_pole_real : ndarray, shape (n_plants,)
        Largest real part of each closed loop's poles.
    spread : dict or None
        Tracking only: per-frequency ``family_db`` (max|T_i|/min|T_i|) and
        ``allowed_db`` (upper/lower), and the worst excess.
    envelopes : dict
        Per spec, per frequency: ``max``/``min`` of the constrained magnitude
        over plants and the ``bound`` (for plots).
    curves : dict
        Per spec: constrained magnitude of a few plants (for plots).
    step : StepSummary or None
    notes : tuple of str
    box : BoxSearch or None
        The worst case over the parameter box (None when ``verify`` ran with
        ``box_search=False``, and for a measured family, which has no box);
        ``certified`` includes it.
    nyquist : NyquistVerdict or None
        A measured family: the Nyquist verdict of every verified case (then
        ``max_pole_real`` is its stand-in, −inf stable, +inf unstable or unknown).
    """

    problem: str
    design: str
    certified: bool
    checks: tuple[SpecCheck, ...]
    omega: np.ndarray
    parameters: np.ndarray
    names: tuple[str, ...]
    nominal_index: int
    sampling: str
    n_unstable: int
    unstable_indices: np.ndarray
    max_pole_real: np.ndarray
    spread: dict | None
    envelopes: dict
    curves: dict
    step: StepSummary | None
    notes: tuple[str, ...] = ()
    box: BoxSearch | None = None
    nyquist: NyquistVerdict | None = None

    @property
    def certified_on_samples(self) -> bool:
        """Every spec held on the dense grid and every verified closed loop stable
        (the sampled certificate, without the box search)."""
        return all(c.passed for c in self.checks) and self.n_unstable == 0

    @property
    def n_plants(self) -> int:
        return self.parameters.shape[0]

    @property
    def family_stable(self) -> bool:
        return self.n_unstable == 0

    def check(self, spec: str) -> SpecCheck:
        for c in self.checks:
            if c.spec == spec:
                return c
        raise KeyError(spec)

    def stability_dict(self) -> dict:
        worst = int(np.argmax(self.max_pole_real)) if self.max_pole_real.size else 0
        return {
            "plants": self.n_plants,
            "unstable": self.n_unstable,
            "nominal_stable": bool(self.nominal_index not in set(self.unstable_indices)),
            "max_pole_real_part": _finite_or_none(float(self.max_pole_real.max()))
            if self.max_pole_real.size else None,
            "at_parameters": self.parameters_at(worst),
        }

    def sampling_dict(self) -> dict:
        return {"plants": self.n_plants, "sampling": self.sampling,
                "frequencies": int(self.omega.size),
                "omega_min": float(self.omega.min()), "omega_max": float(self.omega.max())}

    def parameters_at(self, index: int) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self.names, self.parameters[index], strict=True)}

    def table(self) -> str:
        """Plain-text table: spec, worst excess, where, plants unstable."""
        rows = [("spec", "type", "worst excess dB", "at ω rad/s", "held")]
        for c in self.checks:
            rows.append((c.spec, c.kind, _fmt_db(c.worst_excess_db), _fmt(c.at_frequency),
                         "yes" if c.passed else "NO"))
        if self.spread is not None:
            rows.append(("(spread)", "tracking, F-independent", _fmt_db(self.spread["worst_db"]),
                         _fmt(self.spread["at_frequency"]),
                         "yes" if self.spread["worst_db"] <= 0 else "NO"))
        rows.append(("closed loop", "stability of every plant",
                     f"{self.n_unstable} of {self.n_plants} unstable", "",
                     "yes" if self.n_unstable == 0 else "NO"))
        widths = [max(len(r[i]) for r in rows) for i in range(5)]
        lines = []
        for k, r in enumerate(rows):
            lines.append("  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)).rstrip())
            if k == 0:
                lines.append("  ".join("-" * w for w in widths))
        return "\n".join(lines)


def _fmt(x: float) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.4g}"


def _fmt_db(x: float) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if math.isinf(x):
        return "+inf" if x > 0 else "-inf"
    if x != 0 and abs(x) < 1e-3:
        return f"{x:+.1e}"
    return f"{x:+.3f}"


def _finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def verification_samples(problem: Problem) -> tuple[np.ndarray, int, str]:
    """The verification plant set: grid + seeded random + nominal.

    See :class:`~qftsynth.problem.VerificationSampling` for the default.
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


def verify(problem: Problem, design: Design, *, omega: np.ndarray | None = None,
           values: np.ndarray | None = None, time_domain: bool = True, n_jobs: int = 1,
           keep_curves: int = 60, box_search: bool | None = None,
           box_options: BoxSearchOptions | None = None) -> Report:
    """Verify a design on the dense grid and the dense plant set.

    Parameters
    ----------
    problem : Problem
    design : Design
        A tracking problem's design without a prefilter is checked with F = 1.
    omega : ndarray, optional
        Check frequencies [rad/s]; default ``problem.check_omega`` ∪ design frequencies.
    values : ndarray, shape (n, n_parameters), optional
        Plant parameter samples; default :func:`verification_samples`.
    time_domain : bool
        Compute family step responses (tracking problems).
    n_jobs : int
        joblib workers for callable plants.
    keep_curves : int
        Plants whose curves are kept for plots.
    box_search : bool, optional
        True: after the sampled check, search the parameter box (and ω between the
        check frequencies) for the worst case of every spec and of closed-loop
        stability (:func:`qftsynth.worstcase.search_box`); ``certified`` then also
        needs that nothing found exceeds. False: the sampled certificate only
        (faster). Default: True, unless ``values`` is given (a chosen plant set is
        then verified as given).
    box_options : BoxSearchOptions, optional

    Returns
    -------
    Report
    """
    if problem.digital is not None or design.sampling_period is not None:
        _same_period(problem, design)
        from .digital import verify_digital

        return verify_digital(problem, design, omega=omega, values=values, n_jobs=n_jobs,
                              time_domain=time_domain, keep_curves=keep_curves,
                              box_search=box_search, box_options=box_options)
    measured = isinstance(problem.plant, MeasuredPlant)
    if box_search is None:
        box_search = values is None
    default_grid = omega is None and not measured
    if omega is None and measured:  # the measured frequencies only (CONTRACT §7)
        omega = problem.check_omega
    elif omega is None:
        omega = np.union1d(problem.check_omega, problem.design_omega)
    omega = np.asarray(omega, dtype=float)
    if values is None:
        values, nominal_index, sampling = verification_samples(problem)
    else:
        values = np.atleast_2d(np.asarray(values, dtype=float))
        nominal = problem.plant.nominal_values()
        match = np.flatnonzero(np.all(values == nominal[None, :], axis=1))
        if match.size:
            nominal_index = int(match[0])
        else:
            values = np.vstack([values, nominal[None, :]])
            nominal_index = values.shape[0] - 1
        sampling = f"{values.shape[0]} given plants"
    n = values.shape[0]
    g = design.controller_zpk
    f = design.prefilter_zpk
    notes: list[str] = []
    if problem.has_tracking and f is None:
        f = ZPK.constant(1.0)
        notes.append("no prefilter given: tracking checked with F = 1")
    if not g.is_proper:
        notes.append(f"controller is improper ({-g.relative_degree} more zeros than poles): "
                     "its control effort for a step is not bounded (an impulse at t = 0)")

    loops = loop_polynomials(problem, values, g)
    verdict = nyquist_stability(problem, values, g)
    if verdict is not None:
        max_real, cl_poles = verdict.sigma(), None
        notes += measured_notes(problem.plant, verdict)
    else:
        max_real, stability_note, cl_poles = _closed_loop_stability(problem, values, g, loops)
        if stability_note:
            notes.append(stability_note)
    if default_grid and cl_poles is not None:
        extra = _resonance_frequencies(cl_poles, omega.max())
        if extra.size:
            omega = np.union1d(omega, extra)
            notes.append(f"{extra.size} frequencies above the check grid added at lightly "
                         "damped closed-loop poles (their resonance peaks)")
    if default_grid:
        low = _slow_frequencies(problem, g, f, cl_poles, omega.min())
        if low.size:
            omega = np.union1d(omega, low)
            notes.append(f"{low.size} frequencies below the check grid added, down to "
                         f"{low[0]:.3g} rad/s: a spec's band starts below the grid, and "
                         "responses are flat only two decades below the slowest closed-loop "
                         "pole or root of G, F or a bound")

    rng = np.random.default_rng(0)
    keep = np.unique(np.concatenate([[nominal_index],
                                     rng.choice(n, size=min(n, keep_curves), replace=False)]))
    s = 1j * omega
    gn, gd = g.num_den_at(s)
    fr = f.freqresp(omega) if f is not None else None

    specs = problem.specs
    worst = {sp.name: np.full(omega.size, -np.inf) for sp in specs}
    worst_idx = {sp.name: np.zeros(omega.size, dtype=int) for sp in specs}
    env_max = {sp.name: np.full(omega.size, -np.inf) for sp in specs}
    env_min = {sp.name: np.full(omega.size, np.inf) for sp in specs}
    curves = {sp.name: [] for sp in specs}
    t_max = np.full(omega.size, -np.inf)
    t_min = np.full(omega.size, np.inf)
    step_rows = max(1, 400_000 // max(1, omega.size))
    keys = spec_keys(specs)
    curve_rows = []
    for start in range(0, n, step_rows):
        stop = min(n, start + step_rows)
        resp = problem.plant.response(values[start:stop], omega, n_jobs=n_jobs)
        mags = closed_loop_magnitudes(resp.num, resp.den, gn[None, :], gd[None, :], keys)
        t_max = np.fmax(t_max, mags["T"].max(axis=0))
        t_min = np.fmin(t_min, mags["T"].min(axis=0))
        local_keep = keep[(keep >= start) & (keep < stop)] - start
        curve_rows.extend(local_keep + start)
        for sp in specs:
            # (the worst plant by the ratio: the logarithm of the maxima only)
            mag, ratio = spec_ratio(sp, mags, fr, omega)
            idx = np.argmax(ratio, axis=0)
            with np.errstate(divide="ignore"):
                val = 20.0 * np.log10(ratio[idx, np.arange(omega.size)])
            val = np.where(sp.active(omega), val, -np.inf)
            better = val > worst[sp.name]
            worst[sp.name] = np.where(better, val, worst[sp.name])
            worst_idx[sp.name] = np.where(better, idx + start, worst_idx[sp.name])
            env_max[sp.name] = np.fmax(env_max[sp.name], mag.max(axis=0))
            env_min[sp.name] = np.fmin(env_min[sp.name], mag.min(axis=0))
            curves[sp.name].append(mag[local_keep])

    checks = []
    envelopes = {}
    for sp in specs:
        active = sp.active(omega)
        exc = np.where(active, worst[sp.name], -np.inf)
        if np.any(active):
            j = int(np.argmax(exc))
            w_db = float(exc[j])
            at = float(omega[j])
            params = {k: float(v) for k, v in zip(problem.plant.names,
                                                   values[worst_idx[sp.name][j]], strict=True)}
        else:
            w_db, at, params = -math.inf, math.nan, {}
            notes.append(f"spec '{sp.name}' has no check frequency inside its band")
        passed = bool(w_db <= problem.verification.tolerance_db) and not math.isnan(w_db)
        checks.append(SpecCheck(sp.name, sp.kind, passed, w_db, at, params, exc,
                                worst_idx[sp.name]))
        envelopes[sp.name] = {"max": env_max[sp.name], "min": env_min[sp.name],
                              "bound": np.abs(sp.bound.freqresp(omega)),
                              "lower": None if sp.lower is None
                              else np.abs(sp.lower.freqresp(omega)),
                              "active": active}
        curves[sp.name] = np.concatenate(curves[sp.name], axis=0) if curves[sp.name] else \
            np.zeros((0, omega.size))

    spread = None
    tracking = problem.tracking_spec
    if tracking is not None:
        active = tracking.active(omega)
        with np.errstate(divide="ignore", invalid="ignore"):
            fam = 20 * np.log10(t_max / t_min)
        allowed = 20 * np.log10(tracking.upper_mag(omega) / tracking.lower_mag(omega))
        exc = np.where(active, fam - allowed, -np.inf)
        j = int(np.argmax(exc))
        spread = {"family_db": fam, "allowed_db": allowed, "worst_db": float(exc[j]),
                  "at_frequency": float(omega[j]) if np.any(active) else math.nan,
                  "t_max": t_max, "t_min": t_min}

    unstable = np.flatnonzero(~(max_real < 0.0))
    step = None
    if time_domain and tracking is not None:
        step = _family_steps(problem, values, nominal_index, g, f, unstable, keep_curves, notes,
                             loops)
    certified = all(c.passed for c in checks) and unstable.size == 0
    report = Report(problem=problem.name, design=design.name, certified=certified,
                    checks=tuple(checks), omega=omega, parameters=values,
                    names=problem.plant.names, nominal_index=nominal_index, sampling=sampling,
                    n_unstable=int(unstable.size), unstable_indices=unstable,
                    max_pole_real=max_real, spread=spread, envelopes=envelopes,
                    curves={"indices": np.asarray(curve_rows), **curves}, step=step,
                    notes=tuple(notes), nyquist=verdict)
    if box_search and measured:
        return replace(report, notes=report.notes + (
            "box search skipped: a measured family has no parameter box (its plants are "
            "the measured cases, nothing lies between them)",))
    if not box_search:
        return report
    box = search_box(problem, design, report, options=box_options)
    return replace(report, box=box, certified=certified and box.held,
                   notes=report.notes + tuple(box_notes(box)))


def _same_period(problem: Problem, design: Design) -> None:
    """A digital design on its own period's problem only (CONTRACT §5)."""
    t_p = problem.digital.period if problem.digital is not None else None
    t_d = design.sampling_period
    if t_d is None and t_p is not None:
        raise SpecError(f"design '{design.name}' has no sampling_period; the problem is "
                        f"sampled at T = {t_p:g} s (give the design in z with "
                        f"sampling_period = {t_p:g})", key="sampling_period")
    if t_p is None:
        raise SpecError(f"design '{design.name}' is digital (sampling_period = {t_d:g} s) but "
                        "the problem has no [sampling] table", key="sampling_period")
    if abs(t_d - t_p) > 1e-12 * t_p:
        raise SpecError(f"design '{design.name}' was made at sampling_period = {t_d:g} s, the "
                        f"problem samples at {t_p:g} s", key="sampling_period")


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
    step = _family_steps(problem, values, report.nominal_index, g, f,
                         np.asarray(report.unstable_indices, int), keep_curves, notes,
                         loop_polynomials(problem, values, g))
    return replace(report, step=step, notes=report.notes + tuple(notes))


def _resonance_frequencies(poles: list, omega_max: float, zeta_max: float = 0.7,
                           limit: int = 200) -> np.ndarray:
    """Frequencies above ``omega_max`` where a closed loop may peak: |p| and Im p of
    every stable pole with damping below ``zeta_max`` (at most ``limit``, log-spread),
    each with neighbours ±2 %. The check grid ends a decade beyond the design
    frequencies; a loop crossing over beyond it would otherwise hide its peak."""
    found = []
    for r in poles:
        r = r[(r.imag > 0) & (r.real < 0)]
        if r.size:
            zeta = -r.real / np.abs(r)
            r = r[zeta < zeta_max]
            found.append(np.concatenate([np.abs(r), r.imag]))
    if not found:
        return np.zeros(0)
    w = np.unique(np.concatenate(found))
    w = w[w > omega_max]
    if w.size > limit:
        w = w[np.round(np.linspace(0, w.size - 1, limit)).astype(int)]
    return np.unique(np.concatenate([w * 0.98, w, w * 1.02])) if w.size else w


def _slow_frequencies(problem: Problem, g: ZPK, f: ZPK | None, poles: list | None,
                      omega_min: float, per_decade: int = 40, decades: float = 2.0,
                      reach: float = 1e-6) -> np.ndarray:
    """Frequencies below ``omega_min`` for the specs whose band starts below it.

    The check grid starts a decade below the design frequencies, but a band such as
    [0, 1000] also covers everything beneath. Below the slowest dynamics of the
    closed loops, of G and F and of the spec bounds every response is flat, so
    checking down to ``decades`` below the slowest of them covers DC. A controller
    dipole near s = 0 (a slow closed-loop pole) would otherwise hide a steady-state
    error there. The extension never reaches below ``reach``·``omega_min``.
    """
    band_lo = min((sp.band[0] for sp in problem.specs), default=omega_min)
    if band_lo >= omega_min:
        return np.zeros(0)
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
    slowest = float(mags.min()) if mags.size else omega_min
    end = max(slowest * 10.0 ** -decades, omega_min * reach, band_lo)
    if end >= omega_min / 1.0001:
        return np.zeros(0)
    n = max(2, int(np.ceil(np.log10(omega_min / end) * per_decade)))
    return np.logspace(np.log10(end), np.log10(omega_min), n, endpoint=False)


def _closed_loop_stability(problem: Problem, values: np.ndarray, g: ZPK,
                           loops: tuple | None) -> tuple[np.ndarray, str, list | None]:
    """(largest pole real part per plant, a note, the closed-loop poles per plant or None)."""
    poles, polynomial = closed_loop_poles(problem, values, g, loops)
    if not polynomial:
        return largest_real_part(poles), ("closed-loop poles from python-control state-space "
                                          "feedback (callable plant)"), None
    note = ""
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
    if loops is None:
        notes.append("step responses skipped: the plant family has no polynomial form")
        return None
    num_l, den_l, common = loops
    stable = np.setdiff1d(np.arange(values.shape[0]), unstable)
    if stable.size == 0:
        notes.append("step responses skipped: every closed loop is unstable")
        return None
    order = np.concatenate([[nominal_index] if nominal_index in stable else [],
                            stable[stable != nominal_index]]).astype(int)
    fz = f if f is not None else ZPK.constant(1.0)
    fnum, fden = fz.num_den()
    char = den_l[order] + num_l[order]
    t_end = _step_horizon(problem)
    y = step_batch(polymul_rows(num_l[order], fnum), polymul_rows(char, fden), t_end,
                   keep=min(keep, order.size))
    # u/r = F·G/(1+PG): its own numerator G_num·P_den over the UNcancelled characteristic
    # polynomial, so that a plant zero at s = 0 shows up as the unbounded effort it causes.
    u_bounded = g.is_proper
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
    nominal_pos = 0 if order.size and order[0] == nominal_index else None
    note = f"window 0 … {t_end:.4g} s, 2000 samples, zero-order-hold exact"
    return StepSummary(
        t=y.t, overshoot_pct=y.overshoot_pct, settling_time=y.settling_time, peak_u=peak_u,
        u_end=u_end, final=y.final, curves_y=y.curves, curves_u=curves_u,
        nominal_overshoot_pct=float(y.overshoot_pct[0]) if nominal_pos is not None else math.nan,
        nominal_settling_time=float(y.settling_time[0]) if nominal_pos is not None else math.nan,
        nominal_peak_u=float(peak_u[0]) if nominal_pos is not None else math.nan,
        u_bounded=u_bounded, note=note)


def _step_horizon(problem: Problem) -> float:
    """Three times the slower 5 % settling time of the tracking models."""
    spec = problem.tracking_spec
    times = []
    for model in (spec.bound, spec.lower):
        if model.poles.size == 0 or np.any(model.poles.real >= 0):
            continue
        slow = float(np.min(-model.poles.real))
        num, den = model.num_den()
        r = step_batch(num[None, :], den[None, :], 12.0 / slow, 4000)
        if math.isfinite(r.settling_time[0]):
            times.append(float(r.settling_time[0]))
    if not times:
        return 10.0 / float(problem.design_omega.min())
    return 3.0 * max(times)
