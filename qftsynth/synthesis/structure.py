"""Controller structures the synthesizer tries, the signs of their gain, and
the stability polynomial of a plant sample in closed loop with one.

Takes: Problem, ControllerStructure.  Returns: structures, signs, polynomials.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..lti.nyquist import NyquistPlant
from ..lti.poly import pade_coefficients, trailing_zeros
from ..model.measured import MeasuredPlant
from ..model.problem import ControllerStructure, Problem

__all__ = ["larger_structures", "dc_gain_box", "controller_signs", "stability_poly"]


def larger_structures(base: ControllerStructure) -> list[ControllerStructure]:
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


def dc_gain_box(problem: Problem, structure: ControllerStructure, values: np.ndarray,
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
        plant = stability_poly(problem, nominal, structure)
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


def stability_poly(problem: Problem, row: np.ndarray, structure: ControllerStructure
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
