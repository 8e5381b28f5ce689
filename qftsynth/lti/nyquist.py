"""Closed-loop stability from frequency-response data: the Nyquist criterion.

A measured plant (:mod:`qftsynth.model.measured`) has no poles to compute. Its
closed loop under negative unity feedback is judged from the loop
L(jω) = P(jω)·G(jω) on the measured frequencies alone: the number of
closed-loop poles in the right half plane is

    Z = N + P_ol,

N the net clockwise encirclements of −1 by L(s) along the Nyquist contour
(up the jω axis from −j∞ to +j∞, a small half circle to the right of each
pole at s = 0, and the large half circle through the right half plane),
P_ol the open-loop poles of L in the open right half plane (the plant's
declared ``unstable_poles`` plus the controller's own).

N is counted as the change of arg(1 + L) along the contour:

* ω from 0⁺ to ∞: the phase of 1 + L(jω) unwrapped over the measured
  frequencies (each step between neighbours taken as the smaller of the two
  ways round, i.e. 1 + L is assumed to turn by less than 180° between two
  measured frequencies);
* ω from −∞ to 0⁻: the same change again (L(−jω) is the conjugate of L(jω));
* the half circle of radius ε → 0 around m poles of L at s = 0: L behaves as
  K0/s^m, a clockwise arc of m·180° at infinite magnitude;
* the asymptote's phase at 0⁺ is −m·90° (+180° for K0 < 0): the multiple of
  90° of that parity nearest to the phase of 1 + L at the lowest frequency of
  the grid;
* above the highest frequency |L| is taken to stay below 1 (the data reach
  past crossover) so that 1 + L neither encircles nor reaches the origin
  there, and L(∞) is real.

For measured plants under a known controller (:func:`measured_verdict`) the
grid is extended: below the lowest measured frequency ω_1 the controller is
evaluated exactly and the plant is held on its own low-frequency asymptote
P(jω_1)·(ω_1/ω)^m_P (a controller lag below the data is then counted
right), and above ω_N the bound on |L| is |P(jω_N)|·max |G(jω)| over ω ≥ ω_N
(the plant's magnitude taken not to rise above its last measured value).

The count is certain only under these assumptions; a row is flagged
*unknown* (not certified) when the data contradict them: |L| ≥ 1 at the
highest measured frequency, |L| ≤ 1 at the lowest one while L has poles at
s = 0 (a crossover below the data), a phase at the lowest frequency more than
80° from its asymptote, or 1 + L = 0 at a measured frequency (a closed-loop
pole on the jω axis). Nothing at all is known between the measured
frequencies.

Takes: loop responses (n, n_freq) at increasing ω > 0, open-loop RHP poles,
poles at s = 0.  Returns: :class:`NyquistVerdict`; :class:`NyquistPlant` holds a
nominal measured plant for the synthesizer's stability checks.

References
----------
Nyquist, H. (1932). Regeneration theory. Bell System Technical Journal 11(1).
Skogestad, S., Postlethwaite, I. (2005). Multivariable Feedback Control,
2nd ed., Wiley, §4.9.3 (the generalized Nyquist theorem, SISO case, and the
indentation around poles on the imaginary axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .tf import ZPK

__all__ = ["NyquistVerdict", "NyquistPlant", "nyquist_verdict", "measured_verdict",
           "measured_loop", "contour_frequencies", "loop_rhp_poles", "loop_integrators",
           "gain_pieces"]

# the phase of 1 + L at the lowest measured frequency may lie this far from the
# asymptote the loop is assumed to follow below it [deg]
_LOW_PHASE_GAP_DEG = 80.0
# |1 + L| at or below this (relative to 1 + |L|) is a closed-loop pole on the jω axis
_ON_AXIS = 1e-9


@dataclass(frozen=True)
class NyquistVerdict:
    """Closed-loop stability of each loop by the Nyquist criterion.

    Attributes
    ----------
    rhp_poles : ndarray of int, shape (n,)
        Z = N + P_ol, the closed-loop poles in the right half plane (meaningful
        where ``known``).
    encirclements : ndarray of int, shape (n,)
        N, net clockwise encirclements of −1.
    open_loop_rhp : ndarray of int, shape (n,)
        P_ol used.
    known : ndarray of bool, shape (n,)
        The data satisfy the count's assumptions (see the module docstring).
    reasons : tuple of str, length n
        Why a row is unknown ("" where known).
    high_magnitude : ndarray, shape (n,)
        |L| at the highest measured frequency (must be < 1).
    """

    rhp_poles: np.ndarray
    encirclements: np.ndarray
    open_loop_rhp: np.ndarray
    known: np.ndarray
    reasons: tuple[str, ...]
    high_magnitude: np.ndarray

    @property
    def stable(self) -> np.ndarray:
        """Known and Z = 0, shape (n,)."""
        return self.known & (self.rhp_poles == 0)

    def sigma(self) -> np.ndarray:
        """A stand-in for the largest closed-loop pole real part, shape (n,): −inf
        where stable, +inf where unstable or unknown (``value < 0`` is the
        stability test, as for :func:`qftsynth.analysis.closedloop.largest_real_part`)."""
        return np.where(self.stable, -np.inf, np.inf)

    def describe(self, index: int) -> str:
        """One row's verdict in words."""
        if not self.known[index]:
            return f"unknown ({self.reasons[index]})"
        z = int(self.rhp_poles[index])
        return "stable" if z == 0 else f"unstable ({z} closed-loop pole{'s' if z > 1 else ''} " \
                                        "in the right half plane)"


def nyquist_verdict(loop: np.ndarray, omega: np.ndarray, *, open_loop_rhp: int | np.ndarray,
                    integrators: int | np.ndarray, high_magnitude: np.ndarray | None = None
                    ) -> NyquistVerdict:
    """Closed-loop RHP poles of 1 + L = 0 from L(jω) on a frequency grid.

    Parameters
    ----------
    loop : ndarray of complex, shape (n, n_freq) or (n_freq,)
        L(jω) of each loop at ``omega``.
    omega : ndarray, shape (n_freq,) [rad/s]
        Increasing, > 0, at least 2.
    open_loop_rhp : int or ndarray of int, shape (n,)
        P_ol: poles of L in the open right half plane.
    integrators : int or ndarray of int, shape (n,)
        m: poles of L at s = 0 net of zeros there (≤ 0: L(0) finite).
    high_magnitude : ndarray, shape (n,), optional
        A bound on |L| above the highest frequency (must be < 1); default |L| at
        the highest frequency.

    Returns
    -------
    NyquistVerdict

    Notes
    -----
    With A(ω) the continuous phase of 1 + L(jω) on (0, ∞), A(0⁺) = θ0 (the
    asymptote's phase, or a multiple of 180° for m = 0) and A(∞) a multiple
    of 360°, the change of arg(1 + L) along the contour is
    Δ = 2·(A(∞) − θ0) − m·180°, and N = −Δ/360°.
    """
    loop = np.atleast_2d(np.asarray(loop, dtype=complex))
    omega = np.asarray(omega, dtype=float).reshape(-1)
    if omega.size < 2 or loop.shape[1] != omega.size or np.any(np.diff(omega) <= 0) or \
            omega[0] <= 0:
        raise ValueError("nyquist_verdict needs L at >= 2 increasing frequencies > 0")
    n = loop.shape[0]
    p_ol = np.broadcast_to(np.asarray(open_loop_rhp, dtype=int), (n,))
    m = np.maximum(np.broadcast_to(np.asarray(integrators, dtype=int), (n,)), 0)
    f = 1.0 + loop
    phase = np.unwrap(np.angle(f), axis=1)
    a0, a_end = phase[:, 0], phase[:, -1]
    half = np.pi / 2.0
    # θ0 ∈ {−m·90° + k·180°}: the one nearest the phase at the lowest frequency
    theta0 = -m * half + np.pi * np.round((a0 + m * half) / np.pi)
    a_inf = 2.0 * np.pi * np.round(a_end / (2.0 * np.pi))
    delta = 2.0 * (a_inf - theta0) - m * np.pi
    encircle = np.round(-delta / (2.0 * np.pi)).astype(int)
    z = encircle + p_ol
    mag = np.abs(loop)
    high = mag[:, -1] if high_magnitude is None else \
        np.broadcast_to(np.asarray(high_magnitude, float), (n,))
    reasons = []
    with np.errstate(invalid="ignore"):
        on_axis = np.min(np.abs(f) / (1.0 + mag), axis=1) <= _ON_AXIS
    gap = np.rad2deg(np.abs(a0 - theta0))
    for i in range(n):
        why = []
        if not np.all(np.isfinite(loop[i])):
            why.append("L is not finite at a measured frequency")
        if not high[i] < 1.0:
            why.append(f"|L| may reach {high[i]:.3g} >= 1 above the highest measured "
                       f"frequency {omega[-1]:.4g} rad/s: the data end before crossover")
        if m[i] >= 1 and not mag[i, 0] > 1.0:
            why.append(f"|L| = {mag[i, 0]:.3g} <= 1 at the lowest frequency "
                       f"{omega[0]:.4g} rad/s with {m[i]} pole(s) at s = 0: a crossover "
                       "below it")
        if gap[i] > _LOW_PHASE_GAP_DEG:
            why.append(f"the phase of 1 + L at {omega[0]:.4g} rad/s is {gap[i]:.0f}° from its "
                       "low-frequency asymptote")
        if on_axis[i]:
            why.append("1 + L = 0 at a measured frequency (a closed-loop pole on the jω axis)")
        reasons.append("; ".join(why))
    known = np.array([not r for r in reasons], dtype=bool)
    return NyquistVerdict(rhp_poles=z, encirclements=encircle, open_loop_rhp=p_ol.copy(),
                          known=known, reasons=tuple(reasons), high_magnitude=high)


def contour_frequencies(omega: np.ndarray, root_mags: np.ndarray, per_decade: int = 20
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies [rad/s] below the lowest and above the highest measured one where
    the loop is continued with the controller exact (:func:`measured_loop`): from
    three decades below the lowest of ω_1 and the controller's slowest root up to
    ω_1 (excluded), and from ω_N (excluded) to three decades above the highest of
    ω_N and its fastest root."""
    mags = np.asarray(root_mags, float).reshape(-1)
    mags = mags[np.isfinite(mags) & (mags > 0)]
    lo = min(float(omega[0]), float(mags.min()) if mags.size else math.inf) / 1e3
    hi = max(float(omega[-1]), float(mags.max()) if mags.size else 0.0) * 1e3
    n_lo = max(2, int(math.ceil(math.log10(omega[0] / lo) * per_decade)))
    n_hi = max(2, int(math.ceil(math.log10(hi / omega[-1]) * per_decade)))
    return (np.logspace(math.log10(lo), math.log10(omega[0]), n_lo, endpoint=False),
            np.logspace(math.log10(omega[-1]), math.log10(hi), n_hi + 1)[1:])


def measured_loop(p: np.ndarray, omega: np.ndarray, g_low: np.ndarray, g_data: np.ndarray,
                  g_high: np.ndarray, w_low: np.ndarray, plant_integrators: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """L = P·G of measured plants on the measured frequencies, continued below them
    with the plant on its asymptote P(jω_1)·(ω_1/ω)^m_P (m_P poles at s = 0) and the
    controller exact; and a bound on |L| above them, |P(jω_N)|·max |G| there (the
    plant's magnitude taken not to rise above its last measured value).

    Parameters
    ----------
    p : ndarray of complex, shape (n, n_freq)
        P(jω) of each plant at ``omega``.
    g_low, g_data, g_high : ndarray of complex, shapes (k_lo,) or (n, k_lo), (n_freq,)
        or (n, n_freq), (k_hi,) or (n, k_hi)
        G(jω) below, on and above the measured frequencies.
    w_low : ndarray, shape (k_lo,) [rad/s]

    Returns
    -------
    loop : ndarray of complex, shape (n, k_lo + n_freq)
    omega : ndarray, shape (k_lo + n_freq,)
    high_magnitude : ndarray, shape (n,)
    """
    p = np.atleast_2d(p)
    scale = (omega[0] / w_low) ** max(int(plant_integrators), 0)
    low = p[:, :1] * scale[None, :] * np.atleast_2d(g_low)
    loop = np.concatenate([low, p * np.atleast_2d(g_data)], axis=1)
    high = np.abs(p[:, -1]) * np.max(np.abs(np.atleast_2d(g_high)), axis=1)
    return loop, np.concatenate([w_low, omega]), high


def _root_mags(g: ZPK) -> np.ndarray:
    return np.abs(np.concatenate([g.zeros, g.poles]))


def loop_rhp_poles(g: ZPK, plant_unstable: int) -> int:
    """P_ol of L = P·G: the plant's declared RHP poles plus G's poles with Re > 0.

    A pole of G on the imaginary axis other than s = 0 has no indentation here;
    :func:`loop_integrators` counts those at s = 0.
    """
    p = np.asarray(g.poles, complex)
    return int(plant_unstable) + int(np.sum(p.real > 1e-12 * np.maximum(1.0, np.abs(p))))


def loop_integrators(g: ZPK, plant_integrators: int) -> int:
    """m of L = P·G: the plant's poles at s = 0 plus G's, minus G's zeros at s = 0."""
    return int(plant_integrators) + int(np.sum(g.poles == 0)) - int(np.sum(g.zeros == 0))


def _imaginary_axis_poles(g: ZPK) -> int:
    p = np.asarray(g.poles, complex)
    return int(np.sum((p != 0) & (np.abs(p.real) <= 1e-12 * np.maximum(1.0, np.abs(p)))))


@dataclass(frozen=True)
class NyquistPlant:
    """One measured plant for the synthesizer's stability checks (the nominal case,
    or a case whose closed loop failed): P(jω) on the measured frequencies, its
    declared RHP poles and poles at s = 0.

    omega : ndarray (n_freq,) [rad/s]; response : ndarray of complex (n_freq,);
    unstable_poles, integrators : int.
    """

    omega: np.ndarray
    response: np.ndarray
    unstable_poles: int = 0
    integrators: int = 0

    def verdict(self, g: ZPK) -> NyquistVerdict:
        """The Nyquist verdict of L = P·G (:func:`measured_verdict`)."""
        return measured_verdict(self.response[None, :], self.omega, g,
                                unstable_poles=self.unstable_poles,
                                integrators=self.integrators)

    def stable(self, g: ZPK) -> bool:
        """L = P·G known to have a stable closed loop (a pole of G on the jω axis away
        from s = 0 is never accepted)."""
        if _imaginary_axis_poles(g):
            return False
        return bool(self.verdict(g).stable[0])

    def stable_gains(self, g: ZPK, log_gains: np.ndarray) -> np.ndarray:
        """Known-stable closed loop of 10^lk·G/|gain| for each lk, shape (n_gains,)."""
        unit = ZPK(float(np.sign(g.gain)) or 1.0, g.zeros, g.poles)
        if _imaginary_axis_poles(unit):
            return np.zeros(np.size(log_gains), dtype=bool)
        w_lo, w_hi = contour_frequencies(self.omega, _root_mags(unit))
        l1, w, high = measured_loop(self.response[None, :], self.omega, unit.freqresp(w_lo),
                                    unit.freqresp(self.omega), unit.freqresp(w_hi), w_lo,
                                    self.integrators)
        k = 10.0 ** np.asarray(log_gains, float).reshape(-1)
        v = nyquist_verdict(k[:, None] * l1, w,
                            open_loop_rhp=loop_rhp_poles(unit, self.unstable_poles),
                            integrators=loop_integrators(unit, self.integrators),
                            high_magnitude=k * high[0])
        return v.stable


def measured_verdict(p: np.ndarray, omega: np.ndarray, g: ZPK, *, unstable_poles: int,
                     integrators: int) -> NyquistVerdict:
    """The Nyquist verdict of L = P·G for measured plants P (rows of ``p`` at the
    measured ``omega``) under a known controller G: the loop on the measured
    frequencies, continued below them with G exact and the plant on its
    asymptote, and |L| above them bounded by |P(jω_N)|·max |G| (see
    :func:`measured_loop`).

    Parameters
    ----------
    p : ndarray of complex, shape (n, n_freq)
    omega : ndarray, shape (n_freq,) [rad/s]
    g : ZPK
    unstable_poles, integrators : int
        The plants' open-loop RHP poles and poles at s = 0.

    Returns
    -------
    NyquistVerdict
        A controller pole on the jω axis away from s = 0 makes every row unknown.
    """
    w_lo, w_hi = contour_frequencies(omega, _root_mags(g))
    loop, w, high = measured_loop(p, omega, g.freqresp(w_lo), g.freqresp(omega),
                                  g.freqresp(w_hi), w_lo, integrators)
    v = nyquist_verdict(loop, w, open_loop_rhp=loop_rhp_poles(g, unstable_poles),
                        integrators=loop_integrators(g, integrators), high_magnitude=high)
    if _imaginary_axis_poles(g):
        why = "the controller has a pole on the jω axis away from s = 0"
        v = NyquistVerdict(v.rhp_poles, v.encirclements, v.open_loop_rhp,
                           np.zeros_like(v.known), tuple(why for _ in v.reasons),
                           v.high_magnitude)
    return v


def gain_pieces(l1: np.ndarray, omega: np.ndarray, *, open_loop_rhp: int | np.ndarray,
                integrators: int | np.ndarray, high_magnitude: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Gains k > 0 at which k·L1 has a known-stable closed loop, per loop (rows).

    The Nyquist count of k·L1 changes only where −1/k lies on the curve of L1:
    where L1(jω) crosses the negative real axis between two measured frequencies
    (found by linear interpolation of Im L1), at the lowest frequency's real part
    when L1(0) is finite, and where an assumption of the count starts or stops to
    hold (|k·L1| = 1 at the highest or the lowest measured frequency). Those
    gains split (0, ∞) into pieces; the verdict at one gain
    strictly inside each piece (:func:`nyquist_verdict`) decides it. This is the
    frequency-response counterpart of the root-locus breakpoints of
    :func:`qftsynth.synthesis.globalstage.stable_gain_pieces`.

    Parameters
    ----------
    l1 : ndarray of complex, shape (n, n_freq)
        Loops at unit gain.
    omega : ndarray, shape (n_freq,) [rad/s]
    open_loop_rhp, integrators : int or ndarray (n,)
        As for :func:`nyquist_verdict` (they do not depend on k > 0).
    high_magnitude : ndarray (n,), optional
        The bound on |L1| above the highest frequency (scaled by k).

    Returns
    -------
    edges : ndarray, shape (n, q + 1)
        0 = edges[:, 0] < … ; padding +inf.
    stable : ndarray of bool, shape (n, q)
        Piece (edges[:, j], edges[:, j + 1]) known stable (padding pieces: False).
    """
    l1 = np.atleast_2d(np.asarray(l1, complex))
    n = l1.shape[0]
    re, im = l1.real, l1.imag
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = (np.sign(im[:, :-1]) * np.sign(im[:, 1:]) <= 0) & \
            ((im[:, :-1] != 0) | (im[:, 1:] != 0))
        t = im[:, :-1] / (im[:, :-1] - im[:, 1:])
        t = np.where(np.isfinite(t), np.clip(t, 0.0, 1.0), 0.0)
        x = re[:, :-1] + t * (re[:, 1:] - re[:, :-1])
        k_cross = np.where(cross & (x < 0), -1.0 / x, np.inf)
        k_low = np.where(re[:, 0] < 0, -1.0 / re[:, 0], np.inf)
        top = np.abs(l1[:, -1]) if high_magnitude is None else \
            np.broadcast_to(np.asarray(high_magnitude, float), (n,))
        k_high = 1.0 / top
        k_first = 1.0 / np.abs(l1[:, 0])  # |k·L1| = 1 at the lowest frequency
    breaks = np.concatenate([k_cross, k_low[:, None], k_high[:, None], k_first[:, None]],
                            axis=1)
    breaks = np.where(np.isfinite(breaks) & (breaks > 0), breaks, np.inf)
    breaks = np.sort(breaks, axis=1)
    breaks[:, 1:][breaks[:, 1:] == breaks[:, :-1]] = np.inf
    breaks = np.sort(breaks, axis=1)
    width = int(np.max(np.sum(np.isfinite(breaks), axis=1), initial=0))
    breaks = breaks[:, :width]
    edges = np.concatenate([np.zeros((n, 1)), breaks, np.full((n, 1), np.inf)], axis=1)
    q = edges.shape[1] - 1
    stable = np.zeros((n, q), dtype=bool)
    for j in range(q):
        a, b = edges[:, j], edges[:, j + 1]
        real = a < b
        if not real.any():
            continue
        finite = np.isfinite(b)
        bb = np.where(finite, b, 1.0)
        test = np.where(a == 0.0, np.where(finite, bb / 10.0, 1.0),
                        np.where(finite, np.sqrt(a * bb), a * 10.0))
        rows = np.flatnonzero(real)
        p_ol = np.broadcast_to(np.asarray(open_loop_rhp, int), (n,))[rows]
        m = np.broadcast_to(np.asarray(integrators, int), (n,))[rows]
        v = nyquist_verdict(test[rows, None] * l1[rows], omega, open_loop_rhp=p_ol,
                            integrators=m, high_magnitude=test[rows] * top[rows])
        stable[rows, j] = v.stable
    return edges, stable
