"""Gain and phase margins: the synthesis region and the family's worst margins.

A ``margins`` spec asks every plant's loop L = P·G for a gain margin GM [dB]
and a phase margin PM [deg]. Two computations serve it:

* :func:`margin_disc` gives the closed region around −1 that the loops avoid
  in synthesis: the disc |L + c| < r with c² − r² = 1, the smallest of the
  discs that the inversion L → 1/L̄ maps onto themselves (on the Nichols chart,
  an oval symmetric about 0 dB and −180°) that contains both the segment
  [−g, −1/g] of the negative real axis (g = 10^(GM/20)) and the arc of the unit
  circle within ±PM of −1. A loop outside it at every frequency crosses −180°
  only below −GM or above +GM dB, and crosses 0 dB only more than PM away from
  −180°: both margins. As a spec, |L + c| >= r is the general spec
  A = 1, B = 0, C = c, D = P, W = 1/r.
* :func:`loop_margins` computes each plant's margins from L(jω) on a frequency
  grid, every crossing refined by bisection between the grid points that
  bracket it, with python-control's conventions: the gain margin of the −180°
  crossing whose |log GM| is least (negative in dB when the loop crosses −180°
  above 0 dB), the phase margin of the gain crossover whose |PM| is least,
  PM = (∠L mod 360°) − 180°; inf without such a crossing.

Takes: margins [dB, deg]; a Problem, controller and parameter rows.
Returns: (c, r); per-plant margins and crossing frequencies.

References
----------
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT). QFT
Publications (stability margins as a closed region around −1 on the Nichols
chart). Åström, K. J., Murray, R. M. (2008). Feedback Systems, §9.3 (gain
margin, phase margin, and the M- and S-circles they imply).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import SpecError
from ..lti.tf import ZPK
from .general import FamilyTF, GeneralTerms

__all__ = ["margin_disc", "margin_terms", "m_circle_equivalent", "LoopMargins",
           "loop_margins", "margin_grid"]

# bisection steps in log ω per crossing: 2^-50 of a grid step
_BISECTIONS = 50
# rows evaluated together at their distinct frequencies
_CHUNK = 32
# the margins grid reaches this many decades beyond the check grid on either side
# (at this many points a decade): a crossing just outside it would go unseen
_MARGIN_DECADES = 2.0
_MARGIN_PER_DECADE = 50


def margin_grid(omega: np.ndarray, spec) -> tuple[np.ndarray, np.ndarray]:
    """The frequencies [rad/s] where a margins spec's crossings are sought: the check
    grid ``omega`` (increasing) widened by two decades on either side at 50 points a
    decade, within the spec's band. Returns (inside, extra): the mask of ``omega``
    in the band and the added frequencies (both ends: the union is increasing)."""
    lo, hi = float(omega.min()), float(omega.max())
    k = int(_MARGIN_DECADES * _MARGIN_PER_DECADE)
    below = lo * np.logspace(-_MARGIN_DECADES, 0, k, endpoint=False)
    above = hi * np.logspace(0, _MARGIN_DECADES, k + 1)[1:]
    extra = np.concatenate([below, above])
    return spec.active(omega), extra[spec.active(extra)]


def margin_disc(gain_margin_db: float | None, phase_margin_deg: float | None
                ) -> tuple[float, float]:
    """(c, r) of the disc |L + c| < r the loops avoid in synthesis (module docstring).

    c = max((g + 1/g)/2, 1/cos PM), r = √(c² − 1), a missing margin left out of
    the maximum; the disc then guarantees the other margin too: GM = 20·log10(c + r)
    and PM = arccos(1/c).

    Raises
    ------
    SpecError
        Neither margin given, a margin not finite or not > 0, PM >= 90° (no disc
        around −1 that contains the arc then excludes L = 0).
    """
    if gain_margin_db is None and phase_margin_deg is None:
        raise SpecError("a margins spec needs gain_margin_db, phase_margin_deg or both")
    c = 1.0
    if gain_margin_db is not None:
        gm = gain_margin_db
        if isinstance(gm, bool) or not isinstance(gm, int | float) or not math.isfinite(gm) \
                or gm <= 0:
            raise SpecError(f"gain_margin_db must be a finite number > 0 dB, got {gm!r}",
                            key="gain_margin_db")
        if gm > 60:
            raise SpecError(f"gain_margin_db {gm:g} dB is more than 60 dB: a loop that "
                            "stays that far from 0 dB at -180 deg is not a sensible spec",
                            key="gain_margin_db")
        g = 10.0 ** (gm / 20.0)
        c = max(c, 0.5 * (g + 1.0 / g))
    if phase_margin_deg is not None:
        pm = phase_margin_deg
        if isinstance(pm, bool) or not isinstance(pm, int | float) or not math.isfinite(pm) \
                or pm <= 0 or pm >= 180:
            raise SpecError(f"phase_margin_deg must be a finite number in (0, 180) degrees, "
                            f"got {pm!r}", key="phase_margin_deg")
        if pm >= 90:
            raise SpecError(f"phase_margin_deg {pm:g} >= 90 deg cannot be made into a "
                            "bound: a region around -1 that holds the unit circle within "
                            "90 deg of -1 also holds L = 0 (use at most 89 deg)",
                            key="phase_margin_deg")
        c = max(c, 1.0 / math.cos(math.radians(pm)))
    return c, math.sqrt(c * c - 1.0)


#: the synthesis disc's radius over the exact one: loops kept outside the larger disc
#: at the sampled frequencies keep their margins between them too (toolbox_1 with
#: 6 dB / 40° on the exact disc: a gain crossover slipped to PM 39.81° between two
#: check frequencies, round after round). For 6 dB / 40° it is worth 0.9° of PM.
SYNTHESIS_RADIUS = 1.02


def margin_terms(c: float) -> GeneralTerms:
    """|1/(c + L)| <= 1/r as the general spec A = 1, B = 0, C = c, D = P."""
    return GeneralTerms(FamilyTF(gain=1.0), FamilyTF(gain=0.0), FamilyTF(gain=float(c)),
                        FamilyTF.the_plant()).bind(())


def m_circle_equivalent(gain_margin_db: float | None, phase_margin_deg: float | None
                        ) -> float:
    """The largest M of the classic M-circle |L/(1+L)| <= M that guarantees both
    margins, GM >= 20·log10(1 + 1/M) and PM >= 2·arcsin(1/(2M)) (for comparison:
    below 1, i.e. GM > 6.02 dB or PM > 60°, no loop with high gain meets it)."""
    m = math.inf
    if gain_margin_db is not None:
        m = min(m, 1.0 / (10.0 ** (gain_margin_db / 20.0) - 1.0))
    if phase_margin_deg is not None:
        m = min(m, 1.0 / (2.0 * math.sin(math.radians(phase_margin_deg) / 2.0)))
    return m


@dataclass(frozen=True)
class LoopMargins:
    """Margins of each plant's loop.

    gain_margin_db, phase_margin_deg : ndarray, shape (n,)
        python-control's conventions (module docstring); inf without a crossing.
    gain_omega, phase_omega : ndarray, shape (n,) [rad/s]
        The crossing of each (NaN without one).
    """

    gain_margin_db: np.ndarray
    gain_omega: np.ndarray
    phase_margin_deg: np.ndarray
    phase_omega: np.ndarray


def _loop_points(problem, g: ZPK, values: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """L(jω_i) of row i at its own ω_i, shape (m,)."""
    out = np.empty(values.shape[0], dtype=complex)
    plant = problem.loop_plant
    for start in range(0, values.shape[0], _CHUNK):
        sl = slice(start, start + _CHUNK)
        w, inverse = np.unique(omega[sl], return_inverse=True)
        resp = plant.response(values[sl], w, n_jobs=1)
        i = np.arange(inverse.size)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[sl] = resp.num[i, inverse] / resp.den[i, inverse]
    with np.errstate(divide="ignore", invalid="ignore"):
        return out * g.freqresp(omega)


def _refine(problem, g: ZPK, values: np.ndarray, rows: np.ndarray, lo: np.ndarray,
            hi: np.ndarray, sign_of) -> np.ndarray:
    """Bisection in log ω of the sign change of ``sign_of(L)`` on [lo, hi] of each row."""
    if rows.size == 0:
        return np.zeros(0)
    a, b = np.log(lo), np.log(hi)
    s_a = sign_of(_loop_points(problem, g, values[rows], lo))
    for _ in range(_BISECTIONS):
        mid = 0.5 * (a + b)
        s_m = sign_of(_loop_points(problem, g, values[rows], np.exp(mid)))
        same = s_m == s_a
        a = np.where(same, mid, a)
        b = np.where(same, b, mid)
    return np.exp(0.5 * (a + b))


def loop_margins(problem, g: ZPK, values: np.ndarray, omega: np.ndarray,
                 loop: np.ndarray) -> LoopMargins:
    """Gain and phase margins of every row's loop from L on a grid, crossings refined.

    Parameters
    ----------
    problem : Problem
    g : ZPK
    values : ndarray, shape (n, n_parameters)
    omega : ndarray, shape (n_freq,) [rad/s], increasing
    loop : ndarray of complex, shape (n, n_freq)
        L(jω) = P(jω)·G(jω) of each row on ``omega``.

    Returns
    -------
    LoopMargins

    Notes
    -----
    Only crossings inside [omega[0], omega[-1]] are seen, and two crossings
    between the same grid points cancel: the grid must be dense where L nears −1
    (the check grid is).
    """
    n = values.shape[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = np.abs(loop)
    # phase crossover: Im L changes sign, Re L < 0 at the refined point
    im = np.sign(loop.imag)
    r, k = np.nonzero((im[:, :-1] * im[:, 1:] < 0) &
                      ((loop.real[:, :-1] < 0) | (loop.real[:, 1:] < 0)))
    w180 = _refine(problem, g, values, r, omega[k], omega[k + 1], lambda z: np.sign(z.imag))
    l180 = _loop_points(problem, g, values[r], w180) if r.size else np.zeros(0, complex)
    keep = l180.real < 0
    r, w180, l180 = r[keep], w180[keep], l180[keep]
    with np.errstate(divide="ignore"):
        gm = -20.0 * np.log10(np.abs(l180))
    # an exact −180° grid point (Im L = 0 with Re L < 0) is a crossing of its own
    r0, k0 = np.nonzero((loop.imag == 0) & (loop.real < 0))
    with np.errstate(divide="ignore"):
        gm = np.concatenate([gm, -20.0 * np.log10(mag[r0, k0])])
    r = np.concatenate([r, r0])
    w180 = np.concatenate([w180, omega[k0]])
    gain_margin = np.full(n, np.inf)
    gain_omega = np.full(n, np.nan)
    order = np.argsort(-np.abs(gm))  # least |GM| written last wins
    gain_margin[r[order]] = gm[order]
    gain_omega[r[order]] = w180[order]
    # gain crossover: |L| - 1 changes sign
    up = np.sign(mag - 1.0)
    r, k = np.nonzero(up[:, :-1] * up[:, 1:] < 0)
    wc = _refine(problem, g, values, r, omega[k], omega[k + 1],
                 lambda z: np.sign(np.abs(z) - 1.0))
    lc = _loop_points(problem, g, values[r], wc) if r.size else np.zeros(0, complex)
    r0, k0 = np.nonzero(mag == 1.0)
    r = np.concatenate([r, r0])
    wc = np.concatenate([wc, omega[k0]])
    lc = np.concatenate([lc, loop[r0, k0]])
    pm = np.remainder(np.angle(lc, deg=True), 360.0) - 180.0
    phase_margin = np.full(n, np.inf)
    phase_omega = np.full(n, np.nan)
    order = np.argsort(-np.abs(pm))
    phase_margin[r[order]] = pm[order]
    phase_omega[r[order]] = wc[order]
    return LoopMargins(gain_margin, gain_omega, phase_margin, phase_omega)
