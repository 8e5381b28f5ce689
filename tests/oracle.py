"""Brute-force oracle for QFT bounds (slow, obvious, independent of qftsynth.qft.bounds).

At one frequency ω and one nominal-loop phase ψ, sweep the nominal loop
magnitude |L0| over a fine dB grid, form the loop of EVERY template point,
L_i = L0 · P_i/P0, evaluate the closed-loop quantity with complex arithmetic
and mark the grid points where the spec is violated:

=====================  ==============================================
stability              |L_i/(1+L_i)| > |W|
output_disturbance     |1/(1+L_i)| > |W|
input_disturbance      |P_i/(1+L_i)| > |W|
control_effort         |G/(1+L_i)| > |W|, G = L0/P0
tracking               max_i |T_i| / min_i |T_i| > |upper|/|lower|
=====================  ==============================================

No quadratic, no roots, no interval unions, nothing imported from
``qftsynth.qft.bounds``; the spec weights are evaluated here from their gain,
zeros and poles.

How wide the sweep must be follows from the triangle inequality
| |L|−1 | ≤ |1+L| ≤ |L|+1 (derivations in :func:`plant_windows`): outside the
returned window the classification cannot change, so the grid's first and
last points stand for everything below and above it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["OracleSweep", "weight_mag", "plant_windows", "sweep", "spec_levels",
           "sweep_template", "mask_intervals"]

_CHUNK_ELEMENTS = 25_000  # complex (magnitude x plant) elements per evaluation chunk


@dataclass(frozen=True)
class OracleSweep:
    """Classification of a |L0| grid at one (ω, ψ).

    mag_db : (n_mag,) [dB] grid, ascending.
    forbidden : (n_mag,) bool, True where some plant (pair) violates the spec.
    window_db : (lo, hi) [dB]; outside it the classification is constant and
        equal to ``forbidden[0]`` below and ``forbidden[-1]`` above.
    clipped : the window was cut from below to ``max_span_db`` (then nothing is
        claimed below it).
    """

    mag_db: np.ndarray
    forbidden: np.ndarray
    window_db: tuple[float, float]
    clipped: bool = False


def weight_mag(zpk, omega: float) -> float:
    """|gain · Π(jω − z) / Π(jω − p)| evaluated directly from the factors."""
    s = 1j * omega
    value = complex(zpk.gain)
    for z in np.asarray(zpk.zeros, dtype=complex):
        value *= s - z
    for p in np.asarray(zpk.poles, dtype=complex):
        value /= s - p
    return abs(value)


def _t_window(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Window of |L| where |L/(1+L)| > v can change truth value.

    |L/(1+L)| lies in [x/(x+1), x/|x−1|] for x = |L|. It is surely <= v when
    x/|x−1| <= v, i.e. outside [v/(1+v), v/(v−1)] (v > 1); it is surely > v
    when x/(x+1) > v, i.e. x > v/(1−v) (v < 1). Either way the truth value is
    constant outside [v/(1+v), v/|v−1|].
    """
    with np.errstate(divide="ignore"):
        return v / (1.0 + v), v / np.abs(v - 1.0)


def _s_window(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Window of |L| where 1/|1+L| > v can change truth value.

    1/|1+L| lies in [1/(x+1), 1/|x−1|]: surely > v when x < 1/v − 1, surely
    <= v when |x − 1| >= 1/v. Constant outside [|1/v − 1|, 1/v + 1].
    """
    return np.abs(1.0 / v - 1.0), 1.0 / v + 1.0


def plant_windows(kind: str, tau: np.ndarray, p_abs: np.ndarray, w: float,
                  delta: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Range of l = |L0| (linear) outside which the classification is constant.

    tau = |P_i/P0|, p_abs = |P_i|, w = |W(jω)|, delta = |upper|/|lower| (tracking).

    Per-plant specs return one window per plant, shape (n,): the window of
    |L_i| (above) divided by τ_i. Control effort |L0/P0|/|1+L_i| equals
    |L_i/(1+L_i)|/|P_i|: the stability form with v = w·|P_i|; input
    disturbance |P_i|/|1+L_i| is the output-disturbance form with v = w/|P_i|.

    Tracking returns one common window, shape (1,). With ρ = τmax/τmin,
    x = τmax·l and m = τmin·l:

    * m > 1: max|T| <= m/(m−1), min|T| >= m/(m+1), ratio <= (m+1)/(m−1) <= δ once
      m >= (δ+1)/(δ−1): surely allowed above l = (δ+1)/((δ−1)·τmin).
    * x < 1: ratio lies in [ρ(1−x)/(1+x), ρ(1+x)/(1−x)], which stays on one side
      of δ while x < |ρ−δ|/(ρ+δ): constant below l = |ρ−δ|/((ρ+δ)·τmax).
    """
    if kind == "tracking":
        if delta is None or delta <= 1.0:
            # ratio >= 1 >= δ everywhere: one status (forbidden for δ < 1); any window will do
            return np.array([1.0 / tau.max()]), np.array([1.0 / tau.min()])
        rho = tau.max() / tau.min()
        low = abs(rho - delta) / ((rho + delta) * tau.max())
        high = (delta + 1.0) / ((delta - 1.0) * tau.min())
        return np.array([low]), np.array([high])
    if kind == "stability":
        x_lo, x_hi = _t_window(np.full_like(tau, w))
    elif kind == "control_effort":
        x_lo, x_hi = _t_window(w * p_abs)
    elif kind == "output_disturbance":
        x_lo, x_hi = _s_window(np.full_like(tau, w))
    elif kind == "input_disturbance":
        x_lo, x_hi = _s_window(w / p_abs)
    else:
        raise ValueError(kind)
    return x_lo / tau, x_hi / tau


def _violated(kind: str, L0: np.ndarray, rel: np.ndarray, p: np.ndarray, p0: complex,
              w: float) -> np.ndarray:
    """Per-plant specs: is plant i violated at nominal loop L0? Broadcasts L0 with
    rel and p (e.g. (m, 1) with (1, n), or (1, n) with (1, n))."""
    L = L0 * rel  # the template point's loop
    one_plus_L = 1.0 + L
    # each test is |quantity| > w multiplied through by |1 + L| > 0
    if kind == "stability":  # |L/(1+L)| > w
        return np.abs(L) > w * np.abs(one_plus_L)
    if kind == "output_disturbance":  # |1/(1+L)| > w
        return 1.0 > w * np.abs(one_plus_L)
    if kind == "input_disturbance":  # |P/(1+L)| > w
        return np.abs(p) > w * np.abs(one_plus_L)
    if kind == "control_effort":  # |G/(1+L)| > w, G = L0/P0
        return np.abs(L0 / p0) > w * np.abs(one_plus_L)
    raise ValueError(kind)


def sweep(kind: str, plants: np.ndarray, p0: complex, w: float, phase_deg: float, *,
          delta: float | None = None, step_db: float = 0.01, pad_db: float = 1.0,
          max_span_db: float = 160.0, per_plant_windows: bool = True) -> OracleSweep:
    """Classify a fine |L0| grid at one phase for one spec.

    Parameters
    ----------
    kind : spec type
    plants : (n,) complex, P_i(jω) of every template point
    p0 : complex, nominal P0(jω)
    w : |W(jω)| (ignored for tracking)
    phase_deg : nominal-loop phase ψ [deg]
    delta : |upper(jω)|/|lower(jω)| (tracking)
    step_db, pad_db : grid step and padding beyond the edge window [dB]
    max_span_db : cap on the window width (the window is clipped from below)
    per_plant_windows : per-plant specs only: evaluate plant i only inside its
        own window (:func:`plant_windows`) and use its constant status outside;
        same answer, a few times faster. False evaluates every plant everywhere.
    """
    plants = np.asarray(plants, dtype=complex)
    rel = plants / p0
    tau = np.abs(rel)
    p_abs = np.abs(plants)
    x_lo, x_hi = plant_windows(kind, tau, p_abs, w, delta)
    with np.errstate(divide="ignore"):
        lo_i = 20.0 * np.log10(x_lo)
        hi_i = 20.0 * np.log10(x_hi)
    hi_db = float(np.max(hi_i))
    clipped = not math.isfinite(hi_db)  # |W| = 1 exactly: no finite window above
    if clipped:
        hi_db = float(np.max(lo_i)) + max_span_db / 2
    lo_db = float(np.min(lo_i))
    clipped = clipped or lo_db < hi_db - max_span_db
    lo_db = max(lo_db, hi_db - max_span_db)
    mag_db = np.arange(lo_db - pad_db, hi_db + pad_db + step_db, step_db)
    rot = np.exp(1j * math.radians(phase_deg))
    L0 = (10.0 ** (mag_db / 20.0) * rot)[:, None]
    out = np.empty(mag_db.size, dtype=bool)
    if kind == "tracking":
        chunk = max(1, _CHUNK_ELEMENTS // plants.size)
        for s in range(0, mag_db.size, chunk):
            one_plus_L = 1.0 + L0[s:s + chunk] * rel[None, :]
            # |T_i| = |L_i|/|1+L_i| = l·τ_i/|1+L_i|; the common factor l cancels in the ratio
            T = tau[None, :] / np.abs(one_plus_L)
            out[s:s + chunk] = T.max(axis=1) / T.min(axis=1) > delta
        return OracleSweep(mag_db, out, (lo_db, hi_db), clipped)
    if per_plant_windows and not clipped:
        # constant status of each plant below and above its own window
        below = _violated(kind, 10.0 ** ((lo_i[None, :] - pad_db) / 20.0) * rot,
                          rel[None, :], plants[None, :], p0, w)[0]
        above = _violated(kind, 10.0 ** ((hi_i[None, :] + pad_db) / 20.0) * rot,
                          rel[None, :], plants[None, :], p0, w)[0]
    else:
        lo_i = np.full(plants.size, -np.inf)
        hi_i = np.full(plants.size, np.inf)
        below = above = np.zeros(plants.size, dtype=bool)
    rows = max(1, _CHUNK_ELEMENTS // plants.size)
    for s in range(0, mag_db.size, rows):
        m_first, m_last = mag_db[s], mag_db[min(s + rows, mag_db.size) - 1]
        inside = (lo_i <= m_last) & (hi_i >= m_first)
        fixed = np.any(above[hi_i < m_first]) or np.any(below[lo_i > m_last])
        if fixed:
            out[s:s + rows] = True
            continue
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            out[s:s + rows] = False
            continue
        chunk = max(1, _CHUNK_ELEMENTS // idx.size)
        for r in range(s, min(s + rows, mag_db.size), chunk):
            stop = min(r + chunk, s + rows, mag_db.size)
            v = _violated(kind, L0[r:stop], rel[None, idx], plants[None, idx], p0, w)
            out[r:stop] = np.any(v, axis=1)
    return OracleSweep(mag_db, out, (lo_db, hi_db), clipped)


def spec_levels(spec, omega: float) -> tuple[float, float | None]:
    """(|W(jω)|, δ) for a qftsynth Spec: δ = |upper|/|lower| for tracking, else None."""
    w = weight_mag(spec.bound, omega)
    if spec.kind == "tracking":
        return w, w / weight_mag(spec.lower, omega)
    return w, None


def sweep_template(spec, templates, j: int, phase_deg: float, **kw) -> OracleSweep:
    """:func:`sweep` for a qftsynth Spec at template frequency index ``j``."""
    omega = float(templates.omega[j])
    plants = templates.response[:, j]
    p0 = templates.response[templates.nominal_index, j]
    w, delta = spec_levels(spec, omega)
    return sweep(spec.kind, plants, p0, w, phase_deg, delta=delta, **kw)


def mask_intervals(mag_db: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """Runs of True in ``mask`` as (first, last) grid magnitudes [dB]."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(int))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return [(float(mag_db[a]), float(mag_db[b])) for a, b in zip(starts, ends, strict=True)]
