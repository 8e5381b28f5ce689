"""The certificate's result types: one row per spec (SpecCheck),
the family's step responses (StepSummary), the tracking spread (TrackingSpread),
the Report."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..lti.nyquist import NyquistVerdict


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
    value: float | None = None
    """Step-target rows: the family's worst figure (overshoot as a fraction,
    times in s); ``worst_excess_db`` is then 20·log10(value/target), and
    ``excess_by_frequency`` a single −inf (the row has no frequency)."""
    target: float | None = None
    margins: dict | None = None
    """``margins`` specs: the family's worst margins (:func:`_margins_check`)."""
    informational: bool = False
    """True for the tracking band a tool derived from step targets (CONTRACT §6):
    the targets are the spec, their rows decide; this row is reported for
    information only and is not part of ``certified``."""

    @property
    def counts(self) -> bool:
        """Part of the certificate (every row but an informational one)."""
        return not self.informational

    def to_dict(self) -> dict:
        out = {"spec": self.spec, "type": self.kind, "passed": self.passed,
               "worst_excess_db": finite_or_none(self.worst_excess_db),
               "at_frequency": finite_or_none(self.at_frequency),
               "at_parameters": self.at_parameters}
        if self.informational:
            out["informational"] = True
            out["note"] = ("the tracking band derived from the step targets: the tool's "
                           "means, for information only; the step-target rows decide")
        if self.target is not None:
            out["value"] = finite_or_none(self.value)
            out["target"] = self.target
        if self.margins is not None:
            out.update({k: finite_or_none(v) if isinstance(v, float) else v
                        for k, v in self.margins.items()})
        return out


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
    rise_time: np.ndarray | None = None
    """10–90 % rise time of each response [s]."""
    settling_band: float = 0.05
    """The band ``settling_time`` is measured into (the step targets' band when
    the tracking spec has them, else 5 %)."""
    plant_rows: np.ndarray | None = None
    """The row of ``Report.parameters`` of each entry."""
    worst_curves: dict | None = None
    """Per figure, the worst plant's response: ``{kind: (row of Report.parameters,
    y(t) on t)}`` with kind "step_overshoot", "step_settling_time" and (a rise-time
    target) "step_rise_time" (for the figures; None where not simulated)."""


@dataclass(frozen=True)
class TrackingSpread:
    """The family's tracking spread, which no prefilter changes: at each check
    frequency max|T_i|/min|T_i| over the plants (T = L/(1+L)) against the tracking
    band's width upper/lower.

    Attributes
    ----------
    family_db : ndarray, shape (n_freq,) [dB]
        20·log10(max|T_i| / min|T_i|).
    allowed_db : ndarray, shape (n_freq,) [dB]
        20·log10(upper / lower) of the tracking spec.
    worst_db : float [dB]
        The largest excess ``family_db - allowed_db`` inside the band (≤ 0: a
        prefilter can place the family inside the band).
    at_frequency : float [rad/s]
        Where (NaN when no check frequency lies in the band).
    t_max, t_min : ndarray, shape (n_freq,)
        max|T_i| and min|T_i| over the plants.
    t_rows : ndarray of int, shape (2, n_freq)
        The rows of ``Report.parameters`` where ``t_max`` and ``t_min`` occur.
    """

    family_db: np.ndarray = field(repr=False)
    allowed_db: np.ndarray = field(repr=False)
    worst_db: float
    at_frequency: float
    t_max: np.ndarray = field(repr=False)
    t_min: np.ndarray = field(repr=False)
    t_rows: np.ndarray = field(repr=False)

    def __post_init__(self):
        n = np.shape(self.family_db)
        if len(n) != 1 or any(np.shape(a) != n for a in (self.allowed_db, self.t_max,
                                                          self.t_min)) \
                or np.shape(self.t_rows) != (2, *n):
            raise ValueError("TrackingSpread: family_db, allowed_db, t_max and t_min must be "
                             f"of shape (n_freq,) and t_rows (2, n_freq); got {n}, "
                             f"{np.shape(self.allowed_db)}, {np.shape(self.t_max)}, "
                             f"{np.shape(self.t_min)}, {np.shape(self.t_rows)}")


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
    spread : TrackingSpread or None
        Tracking only: the family's max|T_i|/min|T_i| against upper/lower per
        frequency, its worst excess, and the plants of max and min |T|.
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
    spread: TrackingSpread | None
    envelopes: dict
    curves: dict
    step: StepSummary | None
    notes: tuple[str, ...] = ()
    box: BoxSearch | None = None
    step_checks: tuple[SpecCheck, ...] = ()
    """One row per step target of a tracking spec (overshoot, settling time,
    rise time) over the family's step responses; part of ``certified``."""
    nyquist: NyquistVerdict | None = None
    grid_slowest: float | None = None
    """On the default check grid: the slowest closed-loop pole or root of G, F or a
    spec bound [rad/s], which sets how far below the grid a band reaching towards
    DC is checked (None off the default grid, or with nothing slower)."""

    @property
    def certified_on_samples(self) -> bool:
        """Every spec held on the dense grid, every step target on the family's
        responses, and every verified closed loop stable (the sampled
        certificate, without the box search)."""
        return all(c.passed for c in self.checks + self.step_checks if c.counts) and \
            self.n_unstable == 0

    @property
    def only_step_targets_fail(self) -> bool:
        """Not certified, and only step targets fail: every other spec holds on the
        samples and over the box, every closed loop is stable (a prefilter shaped
        against the targets may then certify the design)."""
        if self.certified:
            return False
        box = self.box
        if any(c.counts and not c.passed for c in self.checks) or self.n_unstable:
            return False
        if box is not None and (any(not c.held for c in box.specs if not c.informational)
                                or (box.poles is not None and not box.poles.stable)):
            return False
        return any(not c.passed for c in self.step_checks) or (
            box is not None and any(not c.held for c in box.steps))

    @property
    def all_checks(self) -> tuple[SpecCheck, ...]:
        """Frequency-domain rows, then step-target rows."""
        return self.checks + self.step_checks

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
            "max_pole_real_part": finite_or_none(float(self.max_pole_real.max()))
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
        rows = [("spec", "type", "worst excess dB", "at ω rad/s, or value (target)", "held")]
        for c in self.checks:
            held = "yes" if c.passed else "NO"
            rows.append((c.spec + (" (derived band)" if c.informational else ""), c.kind,
                         fmt_db(c.worst_excess_db), _fmt(c.at_frequency),
                         f"{held.lower()}, for information" if c.informational else held))
            rows.extend(_margin_rows(c))
        for c in self.step_checks:
            rows.append((c.spec, c.kind, fmt_db(c.worst_excess_db),
                         f"{step_figure_text(c.kind, c.value)} "
                         f"(≤ {step_figure_text(c.kind, c.target)})",
                         "yes" if c.passed else "NO"))
        if self.spread is not None:
            # (the spread of a band derived from step targets is as informational as it)
            derived = any(c.informational and c.kind == "tracking" for c in self.checks)
            held = "yes" if self.spread.worst_db <= 0 else "NO"
            rows.append(("(spread)", "tracking, F-independent", fmt_db(self.spread.worst_db),
                         _fmt(self.spread.at_frequency),
                         f"{held.lower()}, for information" if derived else held))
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


def step_figure_text(kind: str, x: float | None) -> str:
    """A step-target row's figure: overshoot in %, times in ms or s, ∞ for an
    unstable or unsettled loop."""
    if x is None or not math.isfinite(x):
        return ("not settled in the window" if kind != "step_overshoot" else "∞") \
            if x is not None else ""
    if kind == "step_overshoot":
        return f"{100 * x:.3g} %"
    if kind == "step_final_value":
        return f"{100 * x:.3g} % off the reference"
    return f"{1e3 * x:.4g} ms" if x < 1.0 else f"{x:.4g} s"


def _fmt(x: float) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.4g}"


def _margin_rows(c: SpecCheck) -> list[tuple[str, ...]]:
    """A margins check's worst gain and phase margin as table rows of their own."""
    m = c.margins
    if m is None:
        return []
    out = []
    if m["required_gain_margin_db"] is not None:
        gm = m["worst_gain_margin_db"]
        out.append(("  gain margin", f">= {m['required_gain_margin_db']:g} dB",
                    "inf (no -180 deg crossing)" if gm is None or math.isinf(gm)
                    else f"{gm:.3f} dB", _fmt(m["gain_margin_at_frequency"]),
                    "yes" if not m["gain_margin_shortfall_db"] > 0 else "NO"))
    if m["required_phase_margin_deg"] is not None:
        pm = m["worst_phase_margin_deg"]
        out.append(("  phase margin", f">= {m['required_phase_margin_deg']:g} deg",
                    "inf (no gain crossover)" if pm is None or math.isinf(pm)
                    else f"{pm:.3f} deg", _fmt(m["phase_margin_at_frequency"]),
                    "yes" if not m["phase_margin_shortfall_deg"] > 0 else "NO"))
    return out


def fmt_db(x: float | None, decimals: int = 3, tiny_digits: int = 1) -> str:
    """An excess or margin [dB] for a table or a line: signed, ``decimals`` after the
    point; below 10⁻³ dB (a design on its bound) in scientific form with
    ``tiny_digits``; "n/a" for None or NaN, ±inf spelled out."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if math.isinf(x):
        return "+inf" if x > 0 else "-inf"
    if x != 0 and abs(x) < 1e-3:
        return f"{x:+.{tiny_digits}e}"
    return f"{x:+.{decimals}f}"


def finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


@dataclass(frozen=True)
class BoxSearchOptions:
    """Settings of the box search.

    Attributes
    ----------
    starts : int
        Starting points per spec: the worst sample at each of the highest
        distinct peaks of the sampled excess over frequency (poles: the least
        stable distinct samples).
    max_iterations : int
        L-BFGS-B iterations per start.
    separation_decades : float
        Peaks of the sampled excess closer than this in log10 ω are one peak.
    keep : int
        Distinct local maxima kept per spec.
    step : float
        Forward-difference step in the scaled variables (each parameter and
        log ω mapped to [0, 1]).
    rigorous : bool
        After the local search, prove each spec over the whole box by interval
        bounds of its excess over (parameter × log ω) sub-boxes, bisected until
        every bound is below the tolerance (proven), a sub-box centre exceeds it
        (counterexample) or ``max_boxes`` bounds were computed (undecided); and
        prove closed-loop stability by Kharitonov's theorem on the interval hull
        of the characteristic polynomial's coefficients over parameter sub-boxes.
        Expression plants only (their coefficients have interval extensions).
    max_boxes : int
        Interval bounds computed per spec (and for the poles) in the rigorous mode.
    method : {"SLSQP", "L-BFGS-B"}
        The bounded quasi-Newton method of ``scipy.optimize``. SLSQP by
        default: SciPy's L-BFGS-B (≥ 1.15) calls BLAS on its tiny matrices, and
        OpenBLAS threads made each of its iterations about 30 times slower on
        a loaded two-core machine (4.3 ms against 0.14 ms).
    """

    starts: int = 5
    max_iterations: int = 100
    separation_decades: float = 0.05
    keep: int = 3
    step: float = 1e-7
    method: str = "SLSQP"
    rigorous: bool = False
    max_boxes: int = 20000

    def __post_init__(self) -> None:
        for name in ("starts", "max_iterations", "keep", "max_boxes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"BoxSearchOptions.{name} must be a positive integer")
        if self.method not in ("SLSQP", "L-BFGS-B"):
            raise ValueError(f"BoxSearchOptions.method must be 'SLSQP' or 'L-BFGS-B', got "
                             f"{self.method!r}")
        if not (self.separation_decades >= 0 and 0 < self.step < 1e-2):
            raise ValueError("BoxSearchOptions: separation_decades >= 0 and 0 < step < 1e-2")


@dataclass(frozen=True)
class LocalMaximum:
    """One local maximum found by the search.

    Attributes
    ----------
    value : float
        Excess [dB] (spec) or largest pole real part [1/s] (poles).
    omega : float
        [rad/s]; NaN for the poles.
    parameters : dict of str to float
        Every plant parameter (fixed ones at their value); the spread: the
        plant of the largest |T|.
    parameters_min : dict or None
        The spread only: the plant of the smallest |T|.
    """

    value: float
    omega: float
    parameters: dict[str, float]
    parameters_min: dict[str, float] | None = None

    def to_dict(self) -> dict:
        out = {"value": finite_or_none(self.value), "omega": finite_or_none(self.omega),
               "parameters": self.parameters}
        if self.parameters_min is not None:
            out["parameters_min"] = self.parameters_min
        return out


@dataclass(frozen=True)
class BoxWorstCase:
    """Worst excess of one spec found over the parameter box.

    Attributes
    ----------
    spec, kind : str
        The spec's name and type; the tracking spread has kind ``"tracking_spread"``.
    excess_db : float
        Largest excess found [dB]: 20·log10(value/bound) (lower bound: bound/value;
        spread: max|T|/min|T| over upper/lower).
    omega : float
        Where [rad/s].
    parameters : dict of str to float
        At which plant (the spread: the plant of max |T|).
    parameters_min : dict or None
        The spread only: the plant of min |T|.
    sampled_excess_db, sampled_omega : float
        The sampled check's worst, for comparison.
    sampled_parameters : dict of str to float
    evaluations : int
        Points (plant, ω) evaluated by the search.
    held : bool
        ``excess_db`` ≤ the tolerance the sampled check uses.
    local_maxima : tuple of LocalMaximum
        Distinct local maxima found, worst first.
    proof : str or None
        Rigorous mode: ``"proven"`` (the interval bounds hold everywhere within
        the tolerance), ``"counterexample"``, ``"undecided"`` (budget spent) or
        ``"unavailable"`` (no interval extension: a callable plant); None when
        not attempted.
    upper_bound_db : float or None
        Rigorous mode: an upper bound of the excess over the whole box and band
        (up to the rounding analysis of :mod:`qftsynth.interval`).
    boxes : int
        Interval bounds computed.
    """

    spec: str
    kind: str
    excess_db: float
    omega: float
    parameters: dict[str, float]
    sampled_excess_db: float
    sampled_omega: float
    sampled_parameters: dict[str, float]
    evaluations: int
    held: bool
    local_maxima: tuple[LocalMaximum, ...] = ()
    parameters_min: dict[str, float] | None = None
    proof: str | None = None
    upper_bound_db: float | None = None
    boxes: int = 0
    informational: bool = False
    """The tracking band derived from step targets: searched and reported, not part
    of :attr:`BoxSearch.held` (the targets are, :attr:`BoxSearch.steps`)."""
    value: float | None = None
    """Step targets: the worst figure found (overshoot fraction, times in s)."""
    target: float | None = None
    sampled_value: float | None = None

    @property
    def beyond_samples_db(self) -> float:
        """How much the box search found above the sampled worst [dB] (≥ 0 up to roundoff)."""
        if not (math.isfinite(self.excess_db) and math.isfinite(self.sampled_excess_db)):
            return 0.0 if self.excess_db == self.sampled_excess_db else math.inf
        return self.excess_db - self.sampled_excess_db

    def to_dict(self) -> dict:
        out = {"spec": self.spec, "type": self.kind, "held": self.held,
               "excess_db": finite_or_none(self.excess_db),
               "omega": finite_or_none(self.omega), "parameters": self.parameters,
               "sampled_excess_db": finite_or_none(self.sampled_excess_db),
               "sampled_omega": finite_or_none(self.sampled_omega),
               "sampled_parameters": self.sampled_parameters,
               "beyond_samples_db": finite_or_none(self.beyond_samples_db),
               "evaluations": self.evaluations,
               "local_maxima": [m.to_dict() for m in self.local_maxima]}
        if self.parameters_min is not None:
            out["parameters_min"] = self.parameters_min
        if self.informational:
            out["informational"] = True
        if self.target is not None:
            out.update(value=finite_or_none(self.value), target=self.target,
                       sampled_value=finite_or_none(self.sampled_value))
        if self.proof is not None:
            out.update(proof=self.proof, upper_bound_db=finite_or_none(self.upper_bound_db)
                       if self.upper_bound_db is not None else None, boxes=self.boxes)
        return out


@dataclass(frozen=True)
class PoleWorstCase:
    """Largest closed-loop pole real part found over the parameter box.

    Attributes
    ----------
    max_real : float
        [1/s]; raised to 0 for a pole within the stability tolerance of the
        imaginary axis, as the sampled check does.
    pole : complex
        The pole with that real part.
    parameters : dict of str to float
    sampled_max_real : float
        The sampled check's largest real part [1/s].
    sampled_parameters : dict of str to float
    evaluations : int
        Plants whose poles the search computed.
    stable : bool
        ``max_real`` < 0.
    local_maxima : tuple of LocalMaximum
    proof : str or None
        Rigorous mode, as for :class:`BoxWorstCase`: ``"proven"`` means every
        closed loop of the box is stable (Kharitonov).
    boxes : int
    """

    max_real: float
    pole: complex
    parameters: dict[str, float]
    sampled_max_real: float
    sampled_parameters: dict[str, float]
    evaluations: int
    stable: bool
    local_maxima: tuple[LocalMaximum, ...] = ()
    proof: str | None = None
    boxes: int = 0

    def to_dict(self) -> dict:
        return {"stable": self.stable, "max_real_part": finite_or_none(self.max_real),
                "proof": self.proof, "boxes": self.boxes,
                "pole": [float(self.pole.real), float(self.pole.imag)]
                if np.isfinite(self.pole) else None,
                "parameters": self.parameters,
                "sampled_max_real_part": finite_or_none(self.sampled_max_real),
                "sampled_parameters": self.sampled_parameters,
                "evaluations": self.evaluations,
                "local_maxima": [m.to_dict() for m in self.local_maxima]}


@dataclass(frozen=True)
class BoxSearch:
    """The worst case over the parameter box, per spec and for the closed-loop poles.

    Attributes
    ----------
    specs : tuple of BoxWorstCase
        One per spec, in the problem's order.
    spread : BoxWorstCase or None
        Tracking without a prefilter: the F-independent spread (not part of
        :attr:`held`, as in the sampled check).
    poles : PoleWorstCase or None
        None when the family has neither polynomial form nor a python-control model.
    searched : tuple of str
        The uncertain parameters searched.
    tolerance_db : float
    seconds : float
        Wall time of the search [s].
    method : str
    """

    specs: tuple[BoxWorstCase, ...]
    spread: BoxWorstCase | None
    poles: PoleWorstCase | None
    searched: tuple[str, ...]
    tolerance_db: float
    seconds: float
    method: str
    steps: tuple[BoxWorstCase, ...] = ()
    """Step targets (CONTRACT §6): each target's worst case over the box, from the
    worst verified plants (:func:`search_step_targets`); part of :attr:`held`."""
    step_window_s: float | None = None
    """The end of the step responses' window [s] (a time not reached within it is
    reported against it)."""

    @property
    def held(self) -> bool:
        """Every spec (but an informational one) and every step target held over the box,
        and no closed-loop pole found in the closed RHP."""
        return all(c.held for c in (*self.specs, *self.steps) if not c.informational) and \
            (self.poles is None or self.poles.stable)

    @property
    def proven(self) -> bool:
        """Rigorous mode: every spec and the closed-loop stability proven over the box."""
        return all(c.proof == "proven" for c in self.specs) and (
            self.poles is None or self.poles.proof == "proven")

    @property
    def evaluations(self) -> int:
        parts = [c.evaluations for c in (*self.specs, *self.steps)]
        parts += [self.spread.evaluations] if self.spread is not None else []
        parts += [self.poles.evaluations] if self.poles is not None else []
        return int(sum(parts))

    def counterexamples(self) -> list[tuple[str, LocalMaximum]]:
        """Every point found that breaks the certificate, worst first per spec: (spec
        name, local maximum above the tolerance), and ("closed_loop_poles", maximum)
        for unstable closed loops (``omega`` NaN). A synthesizer adds these plants
        (``parameters``, every parameter named) and frequencies to its samples."""
        out = [(c.spec, m) for c in self.specs for m in c.local_maxima
               if not m.value <= self.tolerance_db and not c.informational]
        if self.poles is not None:
            out += [("closed_loop_poles", m) for m in self.poles.local_maxima
                    if not m.value < 0.0]
        return out

    def spec(self, name: str) -> BoxWorstCase:
        for c in self.specs:
            if c.spec == name:
                return c
        raise KeyError(name)

    def to_dict(self) -> dict:
        return {"held": self.held, "proven": self.proven, "method": self.method,
                "searched": list(self.searched),
                "tolerance_db": self.tolerance_db, "seconds": self.seconds,
                "evaluations": self.evaluations,
                "tracking_spread": None if self.spread is None else self.spread.to_dict(),
                "step_targets": [c.to_dict() for c in self.steps],
                "closed_loop_poles": None if self.poles is None else self.poles.to_dict()}

    def lines(self) -> list[str]:
        """One line per spec (and the spread and poles): worst found over the box, where,
        against the samples."""
        out = []
        for c in (*self.specs, *(() if self.spread is None else (self.spread,))):
            where = fmt_params(c.parameters, self.searched)
            if c.parameters_min is not None and self.searched:
                low = fmt_params(c.parameters_min, self.searched)
                where = f"max |T| at {where}, min |T| at {low}"
            verdict = "held" if c.excess_db <= self.tolerance_db else "EXCEEDS"
            if c.kind == "tracking_spread":
                verdict += " (F-independent, not part of the certificate)"
            if c.informational:
                verdict += " (the band derived from the step targets: for information)"
            out.append(f"box {c.spec}: {box_db(c.excess_db)} dB at ω = {box_fmt(c.omega)} rad/s"
                       + (f" ({where})" if where else "")
                       + f"; samples {box_db(c.sampled_excess_db)} dB"
                       + f"; {verdict}" + _proof_text(c.proof, c.upper_bound_db, c.boxes))
        for c in self.steps:
            where = fmt_params(c.parameters, self.searched)
            w = self.step_window_s
            out.append(f"box {c.spec}: {_step_text(c.kind, c.value, w)} (target "
                       f"{_step_text(c.kind, c.target, w)})" + (f" at {where}" if where else "")
                       + f"; samples {_step_text(c.kind, c.sampled_value, w)}; "
                       + ("held" if c.held else "EXCEEDS"))
        if self.poles is not None:
            p = self.poles
            where = fmt_params(p.parameters, self.searched)
            out.append(f"box closed loop: largest pole real part {p.max_real:.4g} 1/s"
                       + (f" ({where})" if where else "")
                       + f"; samples {p.sampled_max_real:.4g}; "
                       + ("stable" if p.stable else "UNSTABLE")
                       + _proof_text(p.proof, None, p.boxes))
        return out

    def table(self) -> str:
        return "\n".join(self.lines())


def _step_text(kind: str, x: float | None, window: float | None = None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if not math.isfinite(x):
        if kind == "step_overshoot":
            return "unbounded"
        what = "not risen to 90 %" if kind == "step_rise_time" else "not settled"
        return f"{what} within the 0 … {window:.4g} s window" if window else \
            f"{what} within the window"
    if kind == "step_final_value":
        return f"{100 * x:.3g} % off the reference"
    return f"{100 * x:.2f} %" if kind == "step_overshoot" else f"{x:.4g} s"


def box_fmt(x: float) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.4g}"


def box_db(x: float | None) -> str:
    """An excess over the parameter box [dB]: :func:`fmt_db` with four decimals."""
    return fmt_db(x, 4)


def _proof_text(proof: str | None, upper_db: float | None, boxes: int) -> str:
    if proof is None:
        return ""
    bound = f", at most {box_db(upper_db)} dB" if upper_db is not None else ""
    return f" [rigorous: {proof}{bound}, {boxes} sub-boxes]"


def fmt_params(params: dict[str, float], names: tuple[str, ...]) -> str:
    return ", ".join(f"{k}={params[k]:.5g}" for k in names if k in params)
