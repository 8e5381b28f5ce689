"""Fixed controller elements (``[controller] fixed``): shape the rest.

A controller G = G_fixed·G_shaped whose fixed part (a notch, an actuator
filter) is kept as given is the same loop as the controller G_shaped on the
plant P·G_fixed: L = P·G_fixed·G_shaped. :func:`absorb_fixed` returns that
problem, with every spec rewritten so that it means the same for G_shaped on
P·G_fixed as the original does for G on P:

========================  =======================================================
spec                      in the problem for G_shaped
========================  =======================================================
stability, tracking,      unchanged (functions of L = P·G alone, and of F)
output_disturbance,
margins
input_disturbance         |P·G_f/(1+L)| <= |W·G_f|: the bound times G_f
control_effort            |G_s/(1+L)| <= |W/G_f|: the bound divided by G_f (a band
                          unbounded above ends where nothing is evaluated, when
                          W/G_f is improper)
general                   |(A + B·G_f·G_s)/(C + D·G_f·G_s)|: B and D times G_f; a
                          term that is the plant P itself is kept as the new plant
                          P·G_f by scaling the numerator (denominator) by G_f and
                          the bound by the same factor
========================  =======================================================

Hand designs whose controller contains every fixed root are divided by the
fixed part (they are then starts of G_shaped like any hand design of the
structure); the others are dropped from the problem that is shaped (the
original problem keeps them for the report). :func:`compose_fixed` multiplies
a shaped design by the fixed part, and :func:`absorb_for_synthesis` and
:func:`with_fixed_part` are the two halves of the reduction around the
synthesis of G_shaped on the absorbed problem: absorb, then compose and verify
the composed design on the original problem (the certificate is that one).

A sampled-data problem is not supported (its fixed elements would be in z,
while the loop plant is formed from the continuous plant inside the problem).
A measured plant's responses are multiplied by G_f(jω) at its measured
frequencies; its open-loop right-half-plane poles and poles at s = 0 then
include the fixed part's (poles elsewhere on the jω axis are refused).

Takes: Problem with ``controller.fixed``.  Returns: Problem for G_shaped;
Design and Synthesis for G = G_fixed·G_shaped.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..analysis.verify import verify
from ..errors import SpecError
from ..lti.tf import ZPK, polymul_rows, zpk_product
from ..model.design import Design
from ..model.general import FamilyTF, GeneralTerms, known_names
from ..model.measured import FrequencyData, MeasuredPlant
from ..model.plant import PlantFamily, PlantResponse
from ..model.problem import Problem, Spec

__all__ = ["FixedSeriesPlant", "absorb_fixed", "absorbed_plant", "compose_fixed",
           "divide_fixed", "absorb_for_synthesis", "with_fixed_part", "zpk_product"]

# a root of a design matches a fixed root within this relative distance
_MATCH = 1e-6
# an improper rewritten bound's band ends this many decades above anything evaluated
_BAND_DECADES = 4.0


def divide_fixed(g: ZPK, fixed: ZPK) -> ZPK | None:
    """g / fixed when g holds every zero and pole of ``fixed`` (each matched within a
    relative 1e-6, multiplicities counted), else None."""
    zeros = _remove(g.zeros, fixed.zeros)
    poles = _remove(g.poles, fixed.poles)
    if zeros is None or poles is None:
        return None
    try:
        return ZPK(g.gain / fixed.gain, zeros, poles)
    except ValueError:  # matching broke a conjugate pair: not the fixed roots after all
        return None


def _remove(roots: np.ndarray, remove: np.ndarray) -> np.ndarray | None:
    left = list(np.asarray(roots, complex))
    for r in np.asarray(remove, complex):
        if not left:
            return None
        dist = np.abs(np.array(left) - r)
        j = int(np.argmin(dist))
        if dist[j] > _MATCH * max(1.0, abs(r)):
            return None
        left.pop(j)
    return np.array(left, dtype=complex)


def compose_fixed(design: Design, fixed: ZPK) -> Design:
    """The design with its controller times the fixed part: G = fixed·G_shaped.

    design.json then also holds ``controller_fixed`` and ``controller_shaped``
    (each in the controller's form) and ``khf_db`` of the composed G."""
    g = zpk_product(design.controller_zpk, fixed)
    extra = dict(design.extra)
    extra["controller_fixed"] = fixed.to_dict()
    extra["controller_shaped"] = design.controller_zpk.to_dict()
    out = replace(design, controller_zpk=g, extra=extra)
    if "khf_db" in extra:
        extra["khf_db"] = out.khf_db if math.isfinite(out.khf_db) else None
    return out


class FixedSeriesPlant(PlantFamily):
    """The plant family P·G_f: every plant in series after the fixed part G_f.

    Delegates to the original family and multiplies: responses (numerator and
    denominator values kept apart), polynomials (num·num_f, den·den_f), the
    python-control system (series connection) and the state-space matrices
    (the series realization, G_f's states first); the delay, the parameters and
    the names a general spec may use are the original family's.

    Parameters
    ----------
    plant : PlantFamily
        A family with a model (not a measured one: :func:`absorbed_plant`).
    fixed : ZPK
        Proper.
    """

    def __init__(self, plant: PlantFamily, fixed: ZPK) -> None:
        if not fixed.is_proper:
            raise SpecError("the fixed part is improper", table="controller", key="fixed")
        self.plant = plant
        self.fixed = fixed
        self.parameters = plant.parameters
        self._known = known_names(plant)
        self._fixed_num, self._fixed_den = fixed.num_den()

    def _env(self, values: np.ndarray) -> dict[str, np.ndarray]:
        """Parameter and let values (for general specs' expressions)."""
        env_of = getattr(self.plant, "_env", None)
        if env_of is not None:
            return env_of(values)
        values = np.atleast_2d(np.asarray(values, dtype=float))
        return {name: values[:, i] for i, name in enumerate(self.plant.names)}

    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int = 1
                 ) -> PlantResponse:
        r = self.plant.response(values, omega, n_jobs=n_jobs)
        fn, fd = self.fixed.num_den_at(1j * np.asarray(omega, dtype=float))
        return PlantResponse(r.num * fn[None, :], r.den * fd[None, :])

    def polynomials(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        polys = self.plant.polynomials(values)
        if polys is None:
            return None
        num, den = polys
        return polymul_rows(num, self._fixed_num), polymul_rows(den, self._fixed_den)

    def delays(self, values: np.ndarray) -> np.ndarray:
        return self.plant.delays(values)

    def lti(self, values: np.ndarray):
        import control

        return control.series(self.fixed.to_control(), self.plant.lti(values))

    def state_space(self, values: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        mats = self.plant.state_space(values)
        if mats is None:
            return None
        ap, bp, cp, dp = mats
        af, bf, cf, df = _realization(self.fixed)
        n, nx = ap.shape[0], ap.shape[1]
        m = af.shape[0]
        a = np.zeros((n, m + nx, m + nx))
        a[:, :m, :m] = af
        a[:, m:, :m] = bp @ cf[None, :, :]
        a[:, m:, m:] = ap
        b = np.concatenate([np.broadcast_to(bf, (n, m, 1)), bp * df[0, 0]], axis=1)
        c = np.concatenate([dp @ cf[None, :, :], cp], axis=2)
        d = dp * df[0, 0]
        return a, b, c, d

    def validate(self, values: np.ndarray) -> None:
        self.plant.validate(values)

    def cases(self) -> np.ndarray | None:
        return self.plant.cases()

    def measured_omega(self) -> np.ndarray | None:
        return self.plant.measured_omega()


def _realization(fixed: ZPK) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A (m, m), B (m, 1), C (1, m), D (1, 1)) of the proper fixed part."""
    from scipy.signal import zpk2ss

    if fixed.poles.size == 0:
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[fixed.gain]])
    a, b, c, d = zpk2ss(fixed.zeros, fixed.poles, fixed.gain)
    return (np.real(a).astype(float), np.real(b).astype(float).reshape(-1, 1),
            np.real(c).astype(float).reshape(1, -1), np.real(d).astype(float).reshape(1, 1))


def absorbed_plant(plant: PlantFamily, fixed: ZPK) -> PlantFamily:
    """The family P·G_f: a :class:`FixedSeriesPlant`, or for a measured family the
    measured responses times G_f(jω), with G_f's right-half-plane poles and poles at
    s = 0 added to the family's counts.

    Raises
    ------
    SpecError
        A measured family with a fixed pole on the jω axis other than s = 0, or a
        fixed zero at a measured frequency (the product is no longer data).
    """
    if not isinstance(plant, MeasuredPlant):
        return FixedSeriesPlant(plant, fixed)
    poles = fixed.poles
    scale = np.maximum(1.0, np.abs(poles))
    at_zero = np.abs(poles) <= 1e-12
    on_axis = (np.abs(poles.real) <= 1e-12 * scale) & ~at_zero
    if np.any(on_axis):
        raise SpecError(f"a fixed pole on the imaginary axis ({poles[on_axis][0]:.6g}) cannot "
                        "be put in series with a data plant (its Nyquist contour is indented "
                        "at s = 0 only)", table="controller", key="fixed")
    value = fixed.freqresp(plant.omega)
    if not np.all(np.isfinite(value)) or np.any(value == 0):
        raise SpecError("the fixed part is zero or infinite at a measured frequency: the data "
                        "plant times it is not a measured response; move the fixed root off "
                        "the measured frequencies", table="controller", key="fixed")
    data = FrequencyData(plant.omega, plant.data.response * value[None, :], plant.labels,
                         plant.data.source)
    rhp = int(np.sum((poles.real > 1e-12 * scale) & ~at_zero))
    return MeasuredPlant(data, unstable_poles=plant.unstable_poles + rhp,
                         integrators=plant.integrators + int(np.sum(at_zero)),
                         nominal_case=plant.labels[plant.nominal_index])


def absorb_fixed(problem: Problem) -> Problem:
    """The problem for the shaped part G_shaped of G = G_fixed·G_shaped (module
    docstring): plant P·G_fixed, specs rewritten to mean the same, hand designs that
    hold the fixed roots divided by them (the others dropped), no fixed part.

    Parameters
    ----------
    problem : Problem
        With ``problem.controller.fixed`` (a problem without one is returned as is).

    Returns
    -------
    Problem

    Raises
    ------
    SpecError
        A sampled-data problem (not supported yet), or a general spec whose
        numerator (or denominator) holds the plant P in both of its terms.
    """
    fixed = problem.controller.fixed
    if fixed is None:
        return problem
    if problem.digital is not None:
        raise SpecError("fixed controller elements are not supported for sampled-data "
                        "problems ([sampling]) yet", table="controller", key="fixed")
    top = _top_frequency(problem)
    specs = tuple(_absorbed_spec(sp, fixed, top) for sp in problem.specs)
    hands = []
    for h in problem.hand_designs:
        g = divide_fixed(h.controller, fixed)
        if g is not None:
            hands.append(replace(h, controller=g))
    return replace(problem, plant=absorbed_plant(problem.plant, fixed), specs=specs,
                   hand_designs=tuple(hands), controller=replace(problem.controller,
                                                                 fixed=None))


def _top_frequency(problem: Problem) -> float:
    """Far above every frequency the synthesizer and the check evaluate [rad/s]."""
    highest = max(float(np.max(problem.check_omega)), float(np.max(problem.design_omega)),
                  problem.root_range[1])
    return highest * 10.0 ** _BAND_DECADES


def _absorbed_spec(spec: Spec, fixed: ZPK, top: float) -> Spec:
    if spec.kind == "input_disturbance":
        return _with_bound(spec, zpk_product(spec.bound, fixed), top)
    if spec.kind == "control_effort":
        return _with_bound(spec, zpk_product(spec.bound, fixed, -1), top)
    if spec.kind == "general":
        terms = spec.terms
        a, power_n = _scaled_pair(terms.A, terms.B, fixed, spec, "A", "B")
        c, power_d = _scaled_pair(terms.C, terms.D, fixed, spec, "C", "D")
        new = GeneralTerms(a[0], a[1], c[0], c[1])
        return _with_bound(replace(spec, terms=new),
                           zpk_product(spec.bound, fixed, power_n - power_d), top)
    return spec  # stability, tracking, output_disturbance, margins: functions of L, F


def _scaled_pair(x: FamilyTF, y: FamilyTF, fixed: ZPK, spec: Spec, kx: str, ky: str
                 ) -> tuple[tuple[FamilyTF, FamilyTF], int]:
    """(x·f^k, y·f^(k+1)) for the pair x + y·G_f·G_s, and k: 0, or 1 when x is the plant
    (x·G_f is then the new plant P·G_f)."""
    if x.plant and y.plant:
        raise SpecError(f"{spec.name}: {kx} and {ky} are both the plant P; with fixed "
                        "controller elements this spec cannot be rewritten for the shaped "
                        "part (write one of them out)", table="specs", key=kx)
    k = 1 if x.plant else 0
    return (_times(x, fixed, k), _times(y, fixed, k + 1)), k


def _times(term: FamilyTF, fixed: ZPK, power: int) -> FamilyTF:
    """term·fixed^power; the plant P times G_f is the new loop plant itself."""
    if term.plant:
        if power != 1:
            raise AssertionError("the plant term is scaled by G_f exactly once")
        return term
    return replace(term, base=zpk_product(term.base, fixed, power), _exprs=None)


def _with_bound(spec: Spec, bound: ZPK, top: float) -> Spec:
    band = spec.band
    if not bound.is_proper and not math.isfinite(band[1]):
        # W/G_f grows with ω where G_f rolls off: the spec asks less and less there, as
        # the original does; it is evaluated nowhere near `top`
        band = (band[0], top)
    return replace(spec, bound=bound, band=band)


def absorb_for_synthesis(problem: Problem, opts, say):
    """The reduction's first half: the problem whose controller is G_shaped alone (the
    plant in series with the fixed elements, :func:`absorb_fixed`) and the options
    for it (a ``start`` design that holds the fixed roots divided by them).

    Parameters
    ----------
    problem : Problem
        With ``controller.fixed``.
    opts : SynthOptions
    say : callable(str)

    Returns
    -------
    (Problem, SynthOptions)
    """
    fixed = problem.controller.fixed
    shaped_problem = absorb_fixed(problem)
    start = getattr(opts, "start", None)
    if start is not None:
        g = divide_fixed(start.controller_zpk, fixed)
        if g is not None:
            opts = replace(opts, start=replace(start, controller_zpk=g))
        else:
            say("start: its controller does not hold the fixed elements; it is used as a "
                "start of the shaped part as it is")
    dropped = len(problem.hand_designs) - len(shaped_problem.hand_designs)
    say(f"fixed controller elements {fixed.describe()}: shaping "
        f"{shaped_problem.controller.describe()} for the plant in series with them"
        + (f" ({dropped} hand design{'s' if dropped > 1 else ''} without the fixed elements "
           "not used as starts)" if dropped else ""))
    return shaped_problem, opts


def with_fixed_part(problem: Problem, result, opts, say):
    """The reduction's second half: the shaped synthesis ``result`` composed with the
    fixed part (:func:`compose_fixed`) and verified on the original ``problem``
    (:func:`qftsynth.verify`, the box search included): the returned Synthesis's
    design and report are the composed design's, its ``structure`` the shaped
    structure with the fixed part.

    Parameters
    ----------
    problem : Problem
        With ``controller.fixed``.
    result : Synthesis
        Of the problem :func:`absorb_for_synthesis` returned.
    opts : SynthOptions
    say : callable(str)

    Returns
    -------
    Synthesis
    """
    fixed = problem.controller.fixed
    design = compose_fixed(result.design, fixed)
    say("fixed controller elements: verifying G = G_fixed·G_shaped on the original problem")
    report = verify(problem, design, n_jobs=opts.n_jobs)
    structure = replace(result.structure, fixed=fixed)
    extra = dict(design.extra)
    extra["certified"] = bool(report.certified)
    if "structure" in extra:
        extra["structure"] = structure.describe()
    diagnosis = list(result.diagnosis)
    if result.report.certified and not report.certified:
        failed = [c.spec for c in report.checks + report.step_checks
                  if not c.passed and not getattr(c, "informational", False)]
        line = ("the shaped part was certified for the plant in series with the fixed "
                "elements, but G = G_fixed·G_shaped fails on the original problem"
                + (f" ({', '.join(failed)})" if failed else ""))
        diagnosis.append(line)
        extra["diagnosis"] = [*extra.get("diagnosis", []), line]
    design = replace(design, extra=extra)
    return replace(result, design=design, report=report, diagnosis=diagnosis,
                   structure=structure)
