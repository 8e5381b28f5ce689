"""The QFT problem: plant family, specifications, frequencies, structures.

A :class:`Problem` is what a spec file describes; it can equally be built in
code. Everything here is a frozen dataclass validated on construction.

Takes: plant family, specs, frequencies.  Returns: :class:`Problem`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import SpecError
from ..lti.tf import ZPK
from .general import GeneralTerms, known_names
from .margins import SYNTHESIS_RADIUS, margin_disc, margin_terms
from .plant import SAMPLING_METHODS, Parameter, PlantFamily, default_grid_points
from .steptargets import StepTargets, derive_tracking_models

__all__ = [
    "Spec",
    "SPEC_TYPES",
    "Sampling",
    "VerificationSampling",
    "ControllerStructure",
    "PrefilterStructure",
    "HandDesign",
    "DigitalLoop",
    "Problem",
    "as_zpk",
    "frequency_grid",
]

SPEC_TYPES = ("stability", "tracking", "output_disturbance", "input_disturbance",
              "control_effort", "margins", "general")

_SPEC_MEANING = {
    "stability": "|L/(1+L)| <= W",
    "tracking": "lower <= |F L/(1+L)| <= upper",
    "output_disturbance": "|1/(1+L)| <= |W|",
    "input_disturbance": "|P/(1+L)| <= |W|",
    "control_effort": "|G/(1+L)| <= |W|",
    "margins": "gain and phase margin of every loop",
    "general": "|(A + B G)/(C + D G)| <= |W|",
}


def as_zpk(value: object, what: str = "transfer function") -> ZPK:
    """A number, ZPK, ``control.TransferFunction`` or (num, den) pair as :class:`ZPK`."""
    if isinstance(value, ZPK):
        return value
    if isinstance(value, bool):
        raise SpecError(f"{what}: expected a number or a transfer function, got a boolean")
    if isinstance(value, int | float):
        if not math.isfinite(value):
            raise SpecError(f"{what}: must be finite, got {value}")
        return ZPK.constant(float(value))
    if isinstance(value, tuple) and len(value) == 2:
        return ZPK.from_coeffs(value[0], value[1])
    try:
        return ZPK.from_control(value)
    except Exception as exc:  # noqa: BLE001 - anything unconvertible is a bad input
        raise SpecError(f"{what}: cannot interpret {value!r} as a transfer function "
                        f"({exc})") from None


@dataclass(frozen=True)
class Spec:
    """One closed-loop specification.

    Attributes
    ----------
    kind : str
        One of ``SPEC_TYPES``.
    bound : ZPK
        W(s) (stability, disturbance, effort) or the upper tracking model.
    lower : ZPK or None
        Lower tracking model (tracking only).
    band : (float, float)
        Frequencies [rad/s] where the spec applies; ``(0, inf)`` by default.
    name : str
        Label used in tables (defaults to ``kind``, numbered if repeated).
    step : StepTargets or None
        Tracking only: the step-response targets ``bound`` and ``lower`` were
        derived from (:func:`qftsynth.model.steptargets.derive_tracking_models`);
        verification then checks the family's step responses against them too.
    terms : GeneralTerms or None
        ``general``: A, B, C, D of |(A + B·G)/(C + D·G)| <= |W|. ``margins``: its
        synthesis region as the general spec |1/(c + L)| <= 1/r
        (:func:`qftsynth.model.margins.margin_disc`), set from the margins. None otherwise.
    gain_margin_db, phase_margin_deg : float or None
        ``margins`` only: the margins every loop must have [dB], [deg] (at least one).
    """

    kind: str
    bound: ZPK
    lower: ZPK | None = None
    band: tuple[float, float] = (0.0, math.inf)
    name: str = ""
    step: StepTargets | None = None
    terms: GeneralTerms | None = None
    gain_margin_db: float | None = None
    phase_margin_deg: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in SPEC_TYPES:
            raise SpecError(f"unknown spec type '{self.kind}'; use one of {', '.join(SPEC_TYPES)}")
        self._general_terms()
        object.__setattr__(self, "bound", as_zpk(self.bound, f"{self.kind} bound"))
        if self.kind == "tracking":
            if self.lower is None:
                raise SpecError("tracking spec needs both 'upper' and 'lower'")
            object.__setattr__(self, "lower", as_zpk(self.lower, "tracking lower"))
        elif self.lower is not None:
            raise SpecError(f"{self.kind} spec takes no 'lower' bound")
        lo, hi = (float(self.band[0]), float(self.band[1]))
        if math.isnan(lo) or math.isnan(hi) or lo < 0 or lo >= hi:
            raise SpecError(f"{self.kind} band [{lo:g}, {hi:g}] must satisfy 0 <= lo < hi")
        object.__setattr__(self, "band", (lo, hi))
        for weight, label in ((self.bound, "bound" if self.kind != "tracking" else "upper"),
                              (self.lower, "lower")):
            if weight is None:
                continue
            if not weight.is_proper and not math.isfinite(hi):
                raise SpecError(f"{self.kind} {label} weight is improper (more zeros than "
                                "poles) and the band is unbounded; give a finite band")
            if weight.gain == 0.0:
                raise SpecError(f"{self.kind} {label} weight is identically zero")
        if self.kind == "stability" and self.bound.relative_degree == 0 and \
                self.bound.zeros.size == 0 and self.bound.gain < 1.0:
            raise SpecError(f"stability bound {self.bound.gain:g} < 1 cannot be met "
                            "(|L/(1+L)| -> 1 where the loop gain is high)")
        if not self.name:
            object.__setattr__(self, "name", self.kind)
        if self.step is not None and self.kind != "tracking":
            raise SpecError(f"{self.kind} spec takes no step targets (tracking only)")

    def _general_terms(self) -> None:
        """Checks and derived fields of the margins and general kinds."""
        if self.kind != "margins" and (self.gain_margin_db is not None or
                                       self.phase_margin_deg is not None):
            raise SpecError(f"{self.kind} spec takes no gain_margin_db or phase_margin_deg")
        if self.kind == "margins":
            c, r = margin_disc(self.gain_margin_db, self.phase_margin_deg)
            object.__setattr__(self, "terms", margin_terms(c))
            object.__setattr__(self, "bound", ZPK.constant(1.0 / (SYNTHESIS_RADIUS * r)))
            for key in ("gain_margin_db", "phase_margin_deg"):
                v = getattr(self, key)
                object.__setattr__(self, key, None if v is None else float(v))
        elif self.kind == "general":
            if self.terms is None:
                raise SpecError("general spec needs A, B, C and D")
            if not isinstance(self.terms, GeneralTerms):
                raise SpecError("general spec terms must be a GeneralTerms")
        elif self.terms is not None:
            raise SpecError(f"{self.kind} spec takes no A, B, C, D terms")

    @property
    def meaning(self) -> str:
        if self.kind == "margins":
            parts = [f"GM >= {self.gain_margin_db:g} dB" if self.gain_margin_db is not None
                     else "", f"PM >= {self.phase_margin_deg:g} deg"
                     if self.phase_margin_deg is not None else ""]
            c, r = self.margin_disc
            return (" and ".join(p for p in parts if p) + " for every loop (synthesis: "
                    f"|L + {c:.4g}| >= {r:.4g})")
        if self.kind == "general":
            a, b, c, d = (t.describe() for t in self.terms.terms())
            return f"|({a} + {b}·G)/({c} + {d}·G)| <= |W|"
        return _SPEC_MEANING[self.kind]

    @property
    def is_general(self) -> bool:
        """Constrains |(A + B·G)/(C + D·G)| (the general and margins kinds)."""
        return self.terms is not None

    @property
    def margin_disc(self) -> tuple[float, float] | None:
        """(c, r) of a margins spec's synthesis disc |L + c| < r, else None."""
        if self.kind != "margins":
            return None
        return margin_disc(self.gain_margin_db, self.phase_margin_deg)

    def active(self, omega: np.ndarray) -> np.ndarray:
        """Boolean mask of the frequencies inside the band."""
        omega = np.asarray(omega, dtype=float)
        return (omega >= self.band[0]) & (omega <= self.band[1])

    @property
    def derived_band(self) -> bool:
        """A tracking band the tool derived from step targets (CONTRACT §6): the
        synthesis's means, reported for information; the targets are the spec."""
        return self.kind == "tracking" and self.step is not None

    def upper_mag(self, omega: np.ndarray) -> np.ndarray:
        return np.abs(self.bound.freqresp(omega))

    def lower_mag(self, omega: np.ndarray) -> np.ndarray:
        if self.lower is None:
            raise ValueError("only tracking specs have a lower bound")
        return np.abs(self.lower.freqresp(omega))

    # convenience constructors for building problems in code
    @classmethod
    def stability(cls, bound: float | object = 1.2, band=(0.0, math.inf)) -> Spec:
        return cls("stability", as_zpk(bound), band=tuple(band))

    @classmethod
    def tracking(cls, upper: object, lower: object, band=(0.0, math.inf)) -> Spec:
        return cls("tracking", as_zpk(upper), as_zpk(lower), band=tuple(band))

    @classmethod
    def tracking_step(cls, overshoot: float, settling_time: float, *,
                      rise_time: float | None = None, settling_band: float = 0.02,
                      band=(0.0, math.inf), name: str = "") -> Spec:
        """A tracking spec from step-response targets (CONTRACT §6): the upper and
        lower models come from :func:`qftsynth.model.steptargets.derive_tracking_models`."""
        targets = StepTargets(overshoot, settling_time, rise_time, settling_band)
        models = derive_tracking_models(targets)
        return cls("tracking", models.upper, models.lower, band=tuple(band), name=name,
                   step=targets)

    @classmethod
    def output_disturbance(cls, bound: object, band=(0.0, math.inf)) -> Spec:
        return cls("output_disturbance", as_zpk(bound), band=tuple(band))

    @classmethod
    def input_disturbance(cls, bound: object, band=(0.0, math.inf)) -> Spec:
        return cls("input_disturbance", as_zpk(bound), band=tuple(band))

    @classmethod
    def control_effort(cls, bound: object, band=(0.0, math.inf)) -> Spec:
        return cls("control_effort", as_zpk(bound), band=tuple(band))

    @classmethod
    def margins(cls, gain_margin_db: float | None = None,
                phase_margin_deg: float | None = None, band=(0.0, math.inf)) -> Spec:
        """Gain margin [dB] and phase margin [deg] of every plant's loop (either may be
        None, not both)."""
        return cls("margins", ZPK.constant(1.0), band=tuple(band),
                   gain_margin_db=gain_margin_db, phase_margin_deg=phase_margin_deg)

    @classmethod
    def general(cls, A: object, B: object, C: object, D: object, bound: object,
                band=(0.0, math.inf)) -> Spec:
        """|(A + B·G)/(C + D·G)| <= |bound|.

        A..D: a number, an expression string over the plant's parameter and let
        names, a ``(num, den)`` pair of coefficient lists (numbers or expression
        strings, descending powers of s), a ``control.TransferFunction``, or
        :meth:`qftsynth.FamilyTF.the_plant` for P itself. Expressions are
        checked against the plant's names when the Problem is built.
        """
        return cls("general", as_zpk(bound), band=tuple(band),
                   terms=GeneralTerms(A, B, C, D))


@dataclass(frozen=True)
class Sampling:
    """How design templates sample the parameter box (``[templates]``).

    Default: ``grid`` with :func:`qftsynth.model.plant.default_grid_points` points per
    uncertain parameter (10 up to three parameters, about 3,000 plants beyond),
    seed 0. The nominal plant is always added.
    """

    method: str = "grid"
    points: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in SAMPLING_METHODS:
            raise SpecError(f"unknown sampling method '{self.method}'; use one of "
                            f"{', '.join(SAMPLING_METHODS)}", table="templates", key="method")
        if self.points is not None and (isinstance(self.points, bool) or
                                        not isinstance(self.points, int) or self.points < 1):
            raise SpecError("points must be a positive integer", table="templates", key="points")
        if self.method in ("grid", "edges") and self.points == 1:
            raise SpecError("grid and edges sampling need at least 2 points per parameter",
                            table="templates", key="points")

    def resolved_points(self, n_uncertain: int) -> int | None:
        if self.method == "vertices":
            return None
        if self.method == "random":
            return self.points or 1000
        return self.points or default_grid_points(n_uncertain)

    def describe(self, n_uncertain: int) -> str:
        pts = self.resolved_points(n_uncertain)
        if self.method == "grid":
            return f"grid, {pts} points per uncertain parameter"
        if self.method == "edges":
            return f"edges of the parameter box, {pts} points per edge"
        if self.method == "random":
            return f"{pts} uniform random samples (seed {self.seed})"
        return "vertices of the parameter box"


@dataclass(frozen=True)
class VerificationSampling:
    """Plant set used by :func:`qftsynth.verify` (``[verification]``).

    Default: a full grid with ``max(design points + 1, ceil(2000^(1/n)))``
    points per uncertain parameter (reduced, never below 2 = the vertices,
    while the grid would exceed 20,000 plants), plus ``random`` = 2,000 seeded
    uniform samples, plus the nominal.

    A spec is held when its worst excess is at most ``tolerance_db``
    (default 0.001 dB, i.e. 0.01 %: below the precision of any printed
    coefficient; the excess itself is always reported unrounded).
    """

    points: int | None = None
    random: int = 2000
    seed: int = 12345
    max_grid: int = 20000
    tolerance_db: float = 1e-3

    def grid_points(self, n_uncertain: int, design_points: int | None) -> int:
        if self.points is not None:
            return self.points
        if n_uncertain == 0:
            return 1
        k = max((design_points or 0) + 1, math.ceil(2000 ** (1.0 / n_uncertain) - 1e-9))
        while k > 2 and k ** n_uncertain > self.max_grid:
            k -= 1
        return k


# the default controller root box: the design frequencies widened by this many
# decades on either side (``[controller] root_range`` replaces it)
ROOT_DECADES = 2.0


@dataclass(frozen=True)
class ControllerStructure:
    """Pole-zero structure the synthesizer searches (``[controller]``).

    ``fixed``: controller elements kept as given (a notch, an actuator filter), a
    proper :class:`ZPK` or None; the synthesizer then shapes G_shaped of the counts
    above and returns G = fixed·G_shaped (:mod:`qftsynth.synthesis.fixed`). The counts,
    ``sign``, ``max_order`` and ``root_range`` are those of G_shaped.
    """

    integrators: int = 0
    real_zeros: int = 0
    real_poles: int = 0
    complex_zeros: int = 0
    complex_poles: int = 0
    sign: int | str = "auto"
    max_order: int | None = None
    # (ω_lo, ω_hi) [rad/s]: the box of every root magnitude; None: the default,
    # the design frequencies widened by ROOT_DECADES on each side
    root_range: tuple[float, float] | None = None
    # the fixed elements, G = fixed·G_shaped (not compared: a ZPK holds arrays)
    fixed: ZPK | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.fixed is not None:
            fixed = as_zpk(self.fixed, "controller fixed part")
            if fixed.gain == 0.0:
                raise SpecError("the fixed part is identically zero (gain 0)",
                                table="controller", key="fixed")
            if not fixed.is_proper:
                nz, npo = fixed.zeros.size, fixed.poles.size
                raise SpecError(f"the fixed part is improper ({nz} zero{'s' * (nz != 1)} > "
                                f"{npo} pole{'s' * (npo != 1)}): fixed controller elements "
                                "must be proper; add a roll-off pole to them",
                                table="controller", key="fixed")
            object.__setattr__(self, "fixed", fixed)
        if self.root_range is not None:
            rr = self.root_range
            ok = isinstance(rr, (tuple, list)) and len(rr) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in rr)
            if not ok or not 0 < rr[0] < rr[1]:
                raise SpecError(f"root_range must be [lo, hi] with 0 < lo < hi (rad/s), got "
                                f"{rr!r}", table="controller", key="root_range")
            object.__setattr__(self, "root_range", (float(rr[0]), float(rr[1])))
        for name in ("integrators", "real_zeros", "real_poles", "complex_zeros",
                     "complex_poles"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise SpecError(f"{name} must be a non-negative integer, got {v!r}",
                                table="controller", key=name)
        if self.sign not in ("auto", 1, -1) or isinstance(self.sign, bool):
            raise SpecError(f"sign must be \"auto\", 1 or -1, got {self.sign!r}",
                            table="controller", key="sign")
        if self.n_zeros > self.n_poles:
            raise SpecError(f"controller structure is improper: {self.n_zeros} zeros > "
                            f"{self.n_poles} poles", table="controller")
        if self.max_order is not None and (isinstance(self.max_order, bool) or
                                           not isinstance(self.max_order, int) or
                                           self.max_order < self.n_poles):
            raise SpecError(f"max_order must be an integer >= the structure's order "
                            f"{self.n_poles}", table="controller", key="max_order")

    @property
    def n_zeros(self) -> int:
        return self.real_zeros + 2 * self.complex_zeros

    @property
    def n_poles(self) -> int:
        return self.integrators + self.real_poles + 2 * self.complex_poles

    def describe(self) -> str:
        parts = []
        for n, label in ((self.integrators, "integrator"), (self.real_zeros, "real zero"),
                         (self.real_poles, "real pole"), (self.complex_zeros, "complex zero pair"),
                         (self.complex_poles, "complex pole pair")):
            if n:
                parts.append(f"{n} {label}{'s' if n > 1 else ''}")
        text = ", ".join(parts) or "static gain"
        if self.fixed is not None:
            text += f", times the fixed part {self.fixed.describe()}"
        return text


@dataclass(frozen=True)
class PrefilterStructure:
    """Prefilter structure (``[prefilter]``).

    Default for a tracking problem without a ``[prefilter]`` table: two real poles,
    with ``given`` False. The synthesizer may then grow it (a real zero, then a
    real pole, then a zero more) when two poles cannot follow the admissible band;
    a given structure is kept as it is.
    """

    real_zeros: int = 0
    real_poles: int = 2
    complex_zeros: int = 0
    complex_poles: int = 0
    given: bool = field(default=True, compare=False)

    def __post_init__(self) -> None:
        for name in ("real_zeros", "real_poles", "complex_zeros", "complex_poles"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise SpecError(f"{name} must be a non-negative integer, got {v!r}",
                                table="prefilter", key=name)
        if self.real_zeros + 2 * self.complex_zeros > self.real_poles + 2 * self.complex_poles:
            raise SpecError("prefilter structure is improper (more zeros than poles)",
                            table="prefilter")

    def as_controller(self) -> ControllerStructure:
        """The same roots as a ControllerStructure (no integrators), for the
        parametrizations shared with G."""
        return ControllerStructure(real_zeros=self.real_zeros, real_poles=self.real_poles,
                                   complex_zeros=self.complex_zeros,
                                   complex_poles=self.complex_poles)

    def describe(self) -> str:
        return self.as_controller().describe()

    @classmethod
    def of(cls, f) -> PrefilterStructure:
        """The structure (real roots and complex pairs) of a given prefilter ZPK."""
        def counts(roots):
            r = np.asarray(roots, complex)
            pair = np.abs(r.imag) > 1e-9 * np.maximum(1.0, np.abs(r))
            return int(np.sum(~pair)), int(np.sum(pair)) // 2

        rz, cz = counts(f.zeros)
        rp, cp = counts(f.poles)
        return cls(real_zeros=rz, real_poles=rp, complex_zeros=cz, complex_poles=cp)

    def growth(self) -> list[PrefilterStructure]:
        """The structures the synthesizer tries, smallest first: this one, and when it
        was not given, with a real zero, then a real pole, then a real zero more."""
        if self.given:
            return [self]
        out = [self]
        for dz, dp in ((1, 0), (1, 1), (2, 1)):
            out.append(PrefilterStructure(self.real_zeros + dz, self.real_poles + dp,
                                          self.complex_zeros, self.complex_poles,
                                          given=False))
        return out


@dataclass(frozen=True)
class HandDesign:
    """A given controller (and prefilter) to check and benchmark against; in a
    sampled-data problem both in z (``discretize``: the method that made them from
    the file's continuous ones, or None)."""

    name: str
    controller: ZPK
    prefilter: ZPK | None = None
    discretize: str | None = None


@dataclass(frozen=True)
class DigitalLoop:
    """A digital controller at period T behind a zero-order hold (``[sampling]``,
    CONTRACT §5): L(z) = G(z)·P_d(z)·z^{−d}, P_d the exact ZOH equivalent of the
    plant (times the anti-aliasing filter).

    period : T [s] > 0; computation_delay : d, whole periods;
    anti_aliasing : ZPK in s, or None.
    """

    period: float
    computation_delay: int = 0
    anti_aliasing: ZPK | None = None

    def __post_init__(self) -> None:
        t = self.period
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) \
                or t <= 0:
            raise SpecError(f"period must be a finite number of seconds > 0, got {t!r}",
                            table="sampling", key="period")
        object.__setattr__(self, "period", float(t))
        d = self.computation_delay
        if isinstance(d, bool) or not isinstance(d, int) or d < 0:
            raise SpecError(f"computation_delay must be a whole number of periods >= 0, got "
                            f"{d!r}", table="sampling", key="computation_delay")
        if self.anti_aliasing is not None:
            aa = as_zpk(self.anti_aliasing, "anti_aliasing")
            if not aa.is_proper:
                raise SpecError("anti_aliasing filter is improper (more zeros than poles)",
                                table="sampling", key="anti_aliasing")
            if np.any(aa.poles.real >= 0):
                raise SpecError("anti_aliasing filter must be stable (poles in the left half "
                                "plane)", table="sampling", key="anti_aliasing")
            object.__setattr__(self, "anti_aliasing", aa)

    @property
    def nyquist(self) -> float:
        """π/T [rad/s]."""
        return math.pi / self.period


@dataclass(frozen=True)
class Problem:
    """A QFT design problem.

    Attributes
    ----------
    name : str
    plant : PlantFamily
    specs : tuple of Spec
    design_omega : ndarray, shape (n_design,) [rad/s]
        Frequencies where bounds are computed.
    check_omega : ndarray, shape (n_check,) [rad/s]
        Dense verification grid. Default: 2,000 log-spaced points from a
        decade below the lowest to a decade above the highest design frequency.
    sampling : Sampling
        Design-template sampling.
    verification : VerificationSampling
    controller : ControllerStructure
    prefilter : PrefilterStructure or None
        None when the problem has no tracking spec.
    hand_designs : tuple of HandDesign
    digital : DigitalLoop or None
        A sampled-data problem (CONTRACT §5): ``plant`` stays the continuous
        family; every frequency lies in (0, π/T]; the check grid defaults to end
        at π/T; controller and prefilter roots are z-plane roots.
    description : str
    source : str or None
        The spec file, if loaded from one.
    """

    name: str
    plant: PlantFamily
    specs: tuple[Spec, ...]
    design_omega: np.ndarray
    check_omega: np.ndarray | None = None
    sampling: Sampling = field(default_factory=Sampling)
    verification: VerificationSampling = field(default_factory=VerificationSampling)
    controller: ControllerStructure = field(default_factory=ControllerStructure)
    prefilter: PrefilterStructure | None = None
    hand_designs: tuple[HandDesign, ...] = ()
    digital: DigitalLoop | None = None
    description: str = ""
    source: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise SpecError("problem name must be a non-empty string", key="name")
        if not isinstance(self.plant, PlantFamily):
            raise SpecError("plant must be a PlantFamily (ExpressionPlant, StateSpacePlant or "
                            "CallablePlant)")
        specs = tuple(self.specs)
        if not specs:
            raise SpecError("at least one spec is needed", table="specs")
        names: dict[str, int] = {}
        renamed = []
        for spec in specs:
            if not isinstance(spec, Spec):
                raise SpecError(f"specs must be Spec objects, got {type(spec).__name__}")
            names[spec.name] = names.get(spec.name, 0) + 1
        seen: dict[str, int] = {}
        for spec in specs:
            if names[spec.name] > 1:
                seen[spec.name] = seen.get(spec.name, 0) + 1
                spec = replace(spec, name=f"{spec.name}#{seen[spec.name]}")
            if spec.kind == "general":
                spec = replace(spec, terms=spec.terms.bind(known_names(self.plant)))
            renamed.append(spec)
        object.__setattr__(self, "specs", tuple(renamed))
        design = frequency_grid(self.design_omega, "design")
        object.__setattr__(self, "design_omega", design)
        digital = self.digital
        measured = self.plant.measured_omega() if isinstance(self.plant, PlantFamily) else None
        if digital is not None and not isinstance(digital, DigitalLoop):
            raise SpecError("digital must be a DigitalLoop", table="sampling")
        if digital is not None and measured is not None:
            raise SpecError("a measured plant cannot drive a sampled-data loop (its ZOH "
                            "equivalent needs a model); remove [sampling]", table="sampling")
        if digital is not None:
            _below_nyquist(design, digital, "frequencies", "design")
            if self.controller.root_range is not None:
                raise SpecError("root_range is for continuous controllers (a sampled "
                                "controller's roots are z-plane roots, inside the unit "
                                "circle)", table="controller", key="root_range")
        if measured is not None:
            _within_data(design, measured, "design")
        if self.check_omega is None and measured is not None:
            check = np.asarray(measured, dtype=float)  # the data's own frequencies
        elif self.check_omega is None:
            top = np.log10(design[-1]) + 1
            if digital is not None:  # up to the Nyquist frequency itself
                top = np.log10(digital.nyquist)
            check = np.logspace(np.log10(design[0]) - 1, top, 2000)
        else:
            check = frequency_grid(self.check_omega, "check")
            if measured is not None:
                _within_data(check, measured, "check")
            if digital is not None:
                _below_nyquist(check, digital, "frequencies", "check")
        object.__setattr__(self, "check_omega", check)
        if digital is not None:
            for spec in specs:
                if spec.is_general:
                    raise SpecError(f"{spec.kind} specs are not supported for sampled-data "
                                    "problems yet ([sampling] table)", table="specs",
                                    key="type")
                if math.isfinite(spec.band[1]) and spec.band[1] > digital.nyquist * (1 + 1e-12):
                    raise SpecError(f"{spec.name} band ends at {spec.band[1]:g} rad/s, above "
                                    f"the Nyquist frequency pi/T = {digital.nyquist:.6g} "
                                    "rad/s", table="specs", key="band")
        if self.prefilter is None and self.has_tracking:
            object.__setattr__(self, "prefilter", PrefilterStructure(given=False))
        if isinstance(self.plant.parameters, tuple) is False:
            raise SpecError("plant parameters must be a tuple of Parameter")
        for p in self.plant.parameters:
            if not isinstance(p, Parameter):
                raise SpecError("plant parameters must be Parameter objects")
        object.__setattr__(self, "hand_designs", tuple(self.hand_designs))
        loop_plant = self.plant
        if digital is not None:
            from .sampled import SampledPlant

            loop_plant = SampledPlant(self.plant, digital.period,
                                      computation_delay=digital.computation_delay,
                                      anti_aliasing=digital.anti_aliasing)
        object.__setattr__(self, "_loop_plant", loop_plant)

    @property
    def loop_plant(self) -> PlantFamily:
        """The plant as the controller sees it: ``plant`` itself, or for a
        sampled-data problem its ZOH equivalent P_d (responses at z = e^{jωT})."""
        return self._loop_plant

    @property
    def root_range(self) -> tuple[float, float]:
        """The box of every controller root magnitude (ω_lo, ω_hi) [rad/s]:
        ``controller.root_range``, or the design frequencies widened by
        ROOT_DECADES on either side (khf comparisons hold only within one box)."""
        if self.controller.root_range is not None:
            return self.controller.root_range
        widen = 10.0 ** ROOT_DECADES
        return float(self.design_omega.min()) / widen, float(self.design_omega.max()) * widen

    @property
    def has_tracking(self) -> bool:
        return any(s.kind == "tracking" for s in self.specs)

    @property
    def tracking_spec(self) -> Spec | None:
        for s in self.specs:
            if s.kind == "tracking":
                return s
        return None

    def hand_design(self, name: str) -> HandDesign:
        for h in self.hand_designs:
            if h.name == name:
                return h
        known = ", ".join(h.name for h in self.hand_designs) or "none"
        raise SpecError(f"no hand design named '{name}' (known: {known})",
                        file=self.source, table="hand_designs")


def _below_nyquist(omega: np.ndarray, digital: DigitalLoop, table: str, key: str) -> None:
    high = omega[omega > digital.nyquist * (1 + 1e-12)]
    if high.size:
        raise SpecError(f"{key} frequency {high[0]:g} rad/s is above the Nyquist frequency "
                        f"pi/T = {digital.nyquist:.6g} rad/s (T = {digital.period:g} s)",
                        table=table, key=key)


def _within_data(omega: np.ndarray, measured: np.ndarray, key: str) -> None:
    """Frequencies of a measured family lie within its data's range (CONTRACT §7)."""
    lo, hi = float(measured[0]), float(measured[-1])
    out = omega[(omega < lo * (1 - 1e-12)) | (omega > hi * (1 + 1e-12))]
    if out.size:
        raise SpecError(f"{key} frequency {out[0]:g} rad/s is outside the measured data's "
                        f"range [{lo:g}, {hi:g}] rad/s (nothing is known there)",
                        table="frequencies", key=key)


def frequency_grid(values: Sequence[float] | np.ndarray, what: str) -> np.ndarray:
    """``values`` [rad/s] as a sorted array without repeats; SpecError (table
    ``frequencies``, key ``what``) when empty, not finite or not > 0."""
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.size == 0:
        raise SpecError(f"{what} frequency list is empty", table="frequencies", key=what)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise SpecError(f"{what} frequencies must be finite and > 0 rad/s",
                        table="frequencies", key=what)
    return np.unique(arr)
