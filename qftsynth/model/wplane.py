"""The w-plane: a sampled-data problem as an exactly equivalent continuous one.

The bilinear map w = (2/T)·(z − 1)/(z + 1) takes the unit circle z = e^{jωT}
onto the imaginary axis w = jν with ν = (2/T)·tan(ωT/2), and the inside of the
unit circle onto the left half plane. So for every plant sample and controller

* the loop, and every closed-loop magnitude, at z = e^{jωT} equals the w-plane
  transfer functions' at w = jν, and
* a closed loop has every pole inside the unit circle exactly when its w-plane
  characteristic polynomial is Hurwitz.

A sampled problem written in w is therefore a continuous QFT problem that the
templates, bounds, global stage, NLP, polish, dense check and box search solve
and verify unchanged, with the frequencies moved to ν and the spec weights
(continuous functions of s = jω, CONTRACT §5) evaluated at ω(ν) (Horowitz and
Liao 1986; Yaniv, "Quantitative Feedback Design of Linear and Nonlinear
Control Systems", §8). The Nyquist frequency ω = π/T is ν = ∞.

Roots map as w_c = (2/T)(c − 1)/(c + 1): z = 1 (an integrator) to w = 0, real
roots in (−1, 1) to the negative real axis, pairs inside the unit circle to
pairs in the left half plane, z = −1 to w = ∞. A z-controller with r more poles
than zeros (integrators included) is, in w, a controller of the same counts
times (1 − wT/2)^r (r zeros at w = +2/T). Its gain at the Nyquist frequency is

    |G(−1)| = lim_{w→∞} |G_w(w)| = K_w·(T/2)^r,

K_w the high-frequency gain of the searched part: minimizing |G(−1)| is the
continuous synthesizer's khf in w. The fixed factor (1 − wT/2)^r is folded into
the w-plant (``fold``), and the weights of the specs that see G or P apart
from the loop are corrected by |1 − jνT/2|^r so that every constraint stays the
same (L, T, S unchanged; |P/(1+L)| and |G/(1+L)| by the factor).

References
----------
Horowitz, I., Liao, Y.-K. (1986). Quantitative feedback design for sampled-data
systems. Int. J. Control 44(3), 665-675.
Yaniv, O. (1999). Quantitative Feedback Design of Linear and Nonlinear Control
Systems. Kluwer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..lti.poly import leading_trim
from ..lti.tf import ZPK, polymul_rows
from .plant import PlantFamily, PlantResponse
from .sampled import SampledPlant

__all__ = ["nu_of", "omega_of", "bilinear_rows", "zpk_z_to_w", "zpk_w_to_z", "WPlant",
           "WarpedWeight", "nyquist_gain"]

#: roots closer than this to z = −1 (relative) map to w = ∞
_AT_MINUS_ONE = 1e-12


def nu_of(omega: np.ndarray | float, period: float) -> np.ndarray:
    """ν = (2/T)·tan(ωT/2) [rad/s]: ω in [0, π/T) to [0, ∞) (π/T itself to inf)."""
    omega = np.asarray(omega, float)
    with np.errstate(over="ignore"):
        nu = (2.0 / period) * np.tan(0.5 * omega * period)
    return np.where(omega >= math.pi / period * (1 - 1e-15), np.inf, nu)


def omega_of(nu: np.ndarray | float, period: float) -> np.ndarray:
    """ω = (2/T)·atan(νT/2) [rad/s], the inverse of :func:`nu_of`."""
    return (2.0 / period) * np.arctan(0.5 * np.asarray(nu, float) * period)


def bilinear_rows(coeffs: np.ndarray, period: float) -> np.ndarray:
    """Rows p(z) (descending powers of z, width m + 1) as rows in w of the same
    width: Σ_k p_k·(1 + aw)^k·(1 − aw)^{m−k}, a = T/2, i.e. p(z(w))·(1 − aw)^m.
    A ratio of two rows of the same width maps to the same ratio in w."""
    coeffs = np.atleast_2d(np.asarray(coeffs, float))
    m = coeffs.shape[1] - 1
    a = 0.5 * period
    basis = np.zeros((m + 1, m + 1))
    for i in range(m + 1):  # row i: the coefficient of z^{m−i}
        b = np.ones(1)
        for _ in range(m - i):
            b = np.convolve(b, [a, 1.0])
        for _ in range(i):
            b = np.convolve(b, [-a, 1.0])
        basis[i] = b
    return coeffs @ basis


def _factor(c: complex, a: float) -> tuple[complex, complex | None]:
    """z − c = N(w)/(1 − aw): N's leading coefficient and its root (None: c = −1,
    N = 2, no root)."""
    if abs(1.0 + c) <= _AT_MINUS_ONE * max(1.0, abs(c)):
        return 2.0, None
    return a * (1.0 + c), (c - 1.0) / (a * (1.0 + c))


def zpk_z_to_w(g: ZPK, period: float, fold: int = 0) -> ZPK:
    """G(z) (roots in z) as G_w(w) = G(z(w)) / (1 − wT/2)^fold (roots in w)."""
    a = 0.5 * period
    gain = complex(g.gain)
    zeros, poles = [], []
    for c in g.zeros:
        k, r = _factor(complex(c), a)
        gain *= k
        if r is not None:
            zeros.append(r)
    for c in g.poles:
        k, r = _factor(complex(c), a)
        gain /= k
        if r is not None:
            poles.append(r)
    e = g.poles.size - g.zeros.size - fold  # the power of (1 − aw) left
    if e > 0:
        zeros += [1.0 / a] * e
        gain *= (-a) ** e
    elif e < 0:
        poles += [1.0 / a] * (-e)
        gain /= (-a) ** (-e)
    return ZPK(float(gain.real), _clean(zeros), _clean(poles))


def zpk_w_to_z(g: ZPK, period: float, fold: int = 0) -> ZPK:
    """G_w(w) (roots in w) times (1 − wT/2)^fold as G(z) (roots in z): the inverse
    of :func:`zpk_z_to_w`."""
    a = 0.5 * period
    gain = complex(g.gain)
    zeros, poles = [], []
    for roots, out, sign in ((g.zeros, zeros, 1), (g.poles, poles, -1)):
        for w in roots:
            if abs(1.0 - a * w) <= _AT_MINUS_ONE * max(1.0, abs(a * w)):
                # w − 2/T = −(1/a)·(1 − aw): a root at z = ∞, i.e. a power of (1 − aw)
                gain *= (-1.0 / a) ** sign
                fold += sign
                continue
            gain *= ((1.0 - a * w) / a) ** sign  # w − w_i = ((1 − a·w_i)/a)(z − c_i)/(z + 1)
            out.append((1.0 + a * w) / (1.0 - a * w))
    gain *= 2.0 ** fold  # (1 − aw) = 2/(z + 1)
    e = len(poles) - len(zeros) - fold  # the power of (z + 1) left
    if e > 0:
        zeros += [-1.0] * e
    elif e < 0:
        poles += [-1.0] * (-e)
    return ZPK(float(gain.real), _clean(zeros), _clean(poles))


def _clean(roots: list) -> np.ndarray:
    """Roots with the round-off imaginary parts of real ones removed and the
    conjugate pairs made exact."""
    r = np.asarray(roots, complex)
    if r.size == 0:
        return r
    real = np.abs(r.imag) <= 1e-12 * np.maximum(1.0, np.abs(r))
    r = np.where(real, r.real + 0j, r)
    upper = r[r.imag > 0]
    return np.concatenate([r[r.imag == 0], upper, upper.conj()])


def nyquist_gain(g: ZPK) -> float:
    """|G(−1)| of a z-domain controller (CONTRACT §5's high_frequency_gain)."""
    at_z = np.abs(g.zeros + 1.0) <= _AT_MINUS_ONE
    at_p = np.abs(g.poles + 1.0) <= _AT_MINUS_ONE
    surplus = int(at_p.sum()) - int(at_z.sum())  # roots at z = −1 cancel pairwise
    if surplus > 0:
        return math.inf
    if surplus < 0 or g.gain == 0:
        return 0.0
    rest = ZPK(g.gain, g.zeros[~at_z], g.poles[~at_p])
    num, den = rest.num_den_at(np.array([-1.0 + 0j]))
    return float(np.abs(num[0] / den[0]))


class WPlant(PlantFamily):
    """A sampled plant family (:class:`~qftsynth.model.sampled.SampledPlant`) in the
    w-plane, times (1 − wT/2)^fold: polynomials in w, responses at w = jν
    (``omega`` arguments are ν)."""

    def __init__(self, sampled: SampledPlant, fold: int = 0) -> None:
        self.sampled = sampled
        self.parameters = sampled.parameters
        self.period = sampled.period
        self.fold = int(fold)

    def _fold_poly(self) -> np.ndarray:
        out = np.ones(1)
        for _ in range(self.fold):
            out = np.convolve(out, [-0.5 * self.period, 1.0])
        return out

    def polynomials(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nz, dz = self.sampled.polynomials(values)
        nw, dw = np.zeros_like(nz), np.zeros_like(dz)
        # each row at its own degree: mapping a row padded with leading zeros would
        # add a common factor (1 − wT/2) to its numerator and denominator, a root
        # at w = 2/T (z = ∞) of every closed loop's characteristic polynomial
        deg, _ = leading_trim(dz)
        width = dz.shape[1]
        for d in np.unique(deg):
            rows = np.flatnonzero(deg == d)
            cut = width - 1 - int(d)
            nw[rows, cut:] = bilinear_rows(nz[rows, cut:], self.period)
            dw[rows, cut:] = bilinear_rows(dz[rows, cut:], self.period)
        # P(0) = 0: P_d(1) = 0 exactly, so the w-numerator's constant term is 0 (it
        # holds only to rounding; the check cancels w against an integrator of G)
        nw[self.sampled.zero_at_one(values), -1] = 0.0
        if self.fold:
            nw = polymul_rows(nw, self._fold_poly())
            dw = np.pad(dw, ((0, 0), (self.fold, 0)))
        return nw, dw

    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int = 1
                 ) -> PlantResponse:
        """P_w(jν)·(1 − jνT/2)^fold for ν = ``omega`` (= P_d(e^{jω(ν)T}) times the
        factor), from the z-domain rows (exact at any ν, ∞ excluded)."""
        nu = np.asarray(omega, float)
        resp = self.sampled.response(values, omega_of(nu, self.period))
        num = resp.num
        if self.fold:
            num = num * (1.0 - 0.5j * self.period * nu[None, :]) ** self.fold
        return PlantResponse(num, resp.den)

    def lti(self, values: np.ndarray):
        import control

        from ..lti.tf import strip_leading_zeros

        nw, dw = self.polynomials(np.atleast_2d(values)[:1])
        return control.tf(strip_leading_zeros(nw[0]), strip_leading_zeros(dw[0]))

    def validate(self, values: np.ndarray) -> None:
        self.sampled.validate(values)


@dataclass(frozen=True)
class WarpedWeight(ZPK):
    """A spec weight W(s), given in continuous time at s = jω, read in the
    w-plane: ``freqresp(ν)`` = W(jω(ν))·|1 − jνT/2|^power (the magnitude
    correction of a folded factor; only |W| enters a spec). Its roots are W's
    own (they place frequency ranges, where ν ≈ ω far below π/T)."""

    period: float = 1.0
    power: int = 0

    def freqresp(self, omega: np.ndarray) -> np.ndarray:
        nu = np.asarray(omega, float)
        base = ZPK(self.gain, self.zeros, self.poles)
        out = base.freqresp(omega_of(nu, self.period))
        if self.power:
            out = out * np.abs(1.0 - 0.5j * self.period * nu) ** self.power
        return out
