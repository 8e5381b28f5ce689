"""Intervals over a box of controller roots: the loop's phase and magnitude at
each frequency (or over a frequency interval) for every root set of the box,
and unions and intersections of interval sets that only ever forbid less.

Takes: ControllerStructure, boxes of root coordinates, frequencies.
Returns: phase [rad] and magnitude [dB] intervals; interval tables.
"""

from __future__ import annotations

import numpy as np

from ..model.problem import ControllerStructure
from .parametrization import Parametrization

__all__ = ["enclosure", "factor_widths", "union_keep", "intersect_keep", "PAD_DB", "PAD_RAD"]

PAD_RAD = 1e-9      # rounding cover of the phase enclosure [rad]
PAD_DB = 1e-9       # and of the magnitude enclosure and table ends [dB]


def enclosure(structure: ControllerStructure, omega: np.ndarray, lo: np.ndarray,
              hi: np.ndarray, omega_hi: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Phase [rad] and magnitude [dB] intervals of G(jω)/khf (sign +) over boxes of
    root coordinates (the :class:`Parametrization` vector without its gain).

    lo, hi : (B, d). omega : (F,) [rad/s], or with ``omega_hi`` the frequency
    intervals [omega, omega_hi] (every ω in them). Returns (phase_lo, phase_hi,
    mag_lo, mag_hi), each (B, F). Each factor depends on its own coordinates only,
    so the sums of the factors' exact ranges are the exact ranges of the sums: a
    real zero's (jω + a) grows in magnitude with a and ω, and its phase falls with a
    and rises with ω; a pair's ω²((u² − 1) + 2jζu), u = ωn/ω, falls in phase with u
    (for every ζ) and rises or falls with ζ as u > 1 or u < 1, and its magnitude
    rises with ζ and is least in u at u² = 1 − 2ζ² (over a frequency interval the
    ω² factor and u are taken apart: an enclosure, no longer exact).
    """
    param = Parametrization(structure, 1)
    sl = param.slices()
    b = lo.shape[0]
    wl = np.asarray(omega, float)[None, :]
    wh = wl if omega_hi is None else np.asarray(omega_hi, float)[None, :]
    p_lo = np.zeros((b, wl.size))
    p_hi = np.zeros((b, wl.size))
    m_lo = np.zeros((b, wl.size))
    m_hi = np.zeros((b, wl.size))

    def add(ph_l, ph_h, mag_l, mag_h, sgn):
        nonlocal p_lo, p_hi, m_lo, m_hi
        if sgn > 0:
            p_lo, p_hi, m_lo, m_hi = p_lo + ph_l, p_hi + ph_h, m_lo + mag_l, m_hi + mag_h
        else:
            p_lo, p_hi, m_lo, m_hi = p_lo - ph_h, p_hi - ph_l, m_lo - mag_h, m_hi - mag_l

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for name, sgn in (("rz", 1.0), ("rp", -1.0)):
            for i in range(sl[name].start - 1, sl[name].stop - 1):
                add(*_real_factor(wl, wh, lo[:, i:i + 1], hi[:, i:i + 1]), sgn)
        for name, sgn in (("cz", 1.0), ("cp", -1.0)):
            for i in range(sl[name].start - 1, sl[name].stop - 1, 2):
                add(*_pair_factor(wl, wh, lo[:, i:i + 2], hi[:, i:i + 2]), sgn)
        r = structure.integrators
        if r:
            add(np.full_like(wl, 0.5 * np.pi * r), np.full_like(wl, 0.5 * np.pi * r),
                20.0 * r * np.log10(wl), 20.0 * r * np.log10(wh), -1.0)
    pad_l = PAD_DB * (1.0 + np.abs(m_lo))
    pad_h = PAD_DB * (1.0 + np.abs(m_hi))
    return p_lo - PAD_RAD, p_hi + PAD_RAD, m_lo - pad_l, m_hi + pad_h


def _real_factor(wl, wh, lo, hi):
    """Phase [rad] and magnitude [dB] ranges of jω + a, log10 a in [lo, hi] (B, 1),
    ω in [wl, wh] (1, F)."""
    al, ah = 10.0 ** lo, 10.0 ** hi
    return (np.arctan2(wl, ah), np.arctan2(wh, al), 10.0 * np.log10(wl * wl + al * al),
            10.0 * np.log10(wh * wh + ah * ah))


def _pair_factor(wl, wh, lo, hi):
    """The same for (jω)² + 2ζωn·jω + ωn², (log10 ωn, ζ) in the box [lo, hi] (B, 2)."""
    ul, uh = 10.0 ** lo[:, :1] / wh, 10.0 ** hi[:, :1] / wl
    zl, zh = lo[:, 1:2], hi[:, 1:2]
    ustar = np.clip(np.sqrt(np.maximum(0.0, 1.0 - 2.0 * zl * zl)), ul, uh)
    mag_l = 40.0 * np.log10(wl) + 10.0 * np.log10(_h(ustar, zl))
    mag_h = 40.0 * np.log10(wh) + 10.0 * np.log10(np.maximum(_h(ul, zh), _h(uh, zh)))
    z_top = np.where(ul >= 1.0, zh, zl)
    z_bot = np.where(uh > 1.0, zl, zh)
    return _pair_phase(uh, z_bot), _pair_phase(ul, z_top), mag_l, mag_h


def factor_widths(structure: ControllerStructure, omega: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray) -> np.ndarray:
    """Per box and root coordinate, how much the loop moves with it alone at the
    frequencies ``omega``: the largest over ω of its factor's phase range [deg] plus
    magnitude range [dB] (a pair's ωn with ζ at its middle, its ζ with ωn at its
    middle), shape (B, d): where to split a box."""
    sl = Parametrization(structure, 1).slices()
    w = np.asarray(omega, float)[None, :]
    out = np.zeros(lo.shape)
    if w.size == 0:
        return out

    def score(ph_l, ph_h, m_l, m_h):
        with np.errstate(invalid="ignore"):
            v = np.degrees(ph_h - ph_l) + (m_h - m_l)
        return np.nan_to_num(v, nan=0.0, posinf=1e6).max(axis=1)

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for name in ("rz", "rp"):
            for i in range(sl[name].start - 1, sl[name].stop - 1):
                out[:, i] = score(*_real_factor(w, w, lo[:, i:i + 1], hi[:, i:i + 1]))
        for name in ("cz", "cp"):
            for i in range(sl[name].start - 1, sl[name].stop - 1, 2):
                mid = 0.5 * (lo[:, i:i + 2] + hi[:, i:i + 2])
                a_lo, a_hi = lo[:, i:i + 2].copy(), hi[:, i:i + 2].copy()
                a_lo[:, 1], a_hi[:, 1] = mid[:, 1], mid[:, 1]
                out[:, i] = score(*_pair_factor(w, w, a_lo, a_hi))
                b_lo, b_hi = lo[:, i:i + 2].copy(), hi[:, i:i + 2].copy()
                b_lo[:, 0], b_hi[:, 0] = mid[:, 0], mid[:, 0]
                out[:, i + 1] = score(*_pair_factor(w, w, b_lo, b_hi))
    return out


def _h(u, z):
    """|(u² − 1) + 2jζu|²."""
    return (u * u - 1.0) ** 2 + 4.0 * z * z * u * u


def _pair_phase(u, z):
    """∠((u² − 1) + 2jζu), its limit 0 at u = ∞."""
    with np.errstate(invalid="ignore"):
        return np.where(np.isinf(u), 0.0, np.arctan2(2.0 * z * u, u * u - 1.0))


def union_keep(lo: np.ndarray, hi: np.ndarray, keep: int) -> np.ndarray:
    """The exact union of intervals per row, its ``keep`` widest pieces.

    lo, hi : (R, n), NaN (or lo >= hi) = no interval. Returns (R, keep, 2), sorted by
    lo, NaN-padded. Unlike :func:`qftsynth.qft.intervals.union_nan`, which fills the
    smallest gaps when a row has too many pieces (more forbidden), this drops the
    narrowest pieces (less forbidden): what a lower bound may do."""
    r_n, n = lo.shape
    out = np.full((r_n, keep, 2), np.nan)
    if n == 0 or r_n == 0:
        return out
    none = ~(hi > lo)  # NaN too
    lo = np.where(none, np.inf, lo)
    hi = np.where(none, -np.inf, hi)
    order = np.argsort(lo, axis=1, kind="stable")
    lo_s = np.take_along_axis(lo, order, axis=1)
    hi_s = np.take_along_axis(hi, order, axis=1)
    run = np.maximum.accumulate(hi_s, axis=1)
    valid = lo_s < np.inf
    start = valid.copy()
    start[:, 1:] &= lo_s[:, 1:] > run[:, :-1]
    last = np.ones_like(valid)
    last[:, :-1] = start[:, 1:] | ~valid[:, 1:]
    end = valid & last
    rs, cs = np.nonzero(start)
    re_, ce = np.nonzero(end)
    p_lo, p_hi = lo_s[rs, cs], run[re_, ce]
    counts = np.bincount(rs, minlength=r_n)
    if rs.size == 0:
        return out
    if counts.max() > keep:
        width = p_hi - p_lo
        o = np.lexsort((-width, rs))
        first = np.cumsum(counts) - counts
        rank = np.empty(rs.size, dtype=int)
        rank[o] = np.arange(rs.size) - first[rs[o]]
        sel = rank < keep
        rs, p_lo, p_hi = rs[sel], p_lo[sel], p_hi[sel]
        o = np.lexsort((p_lo, rs))
        rs, p_lo, p_hi = rs[o], p_lo[o], p_hi[o]
        counts = np.bincount(rs, minlength=r_n)
    first = np.cumsum(counts) - counts
    rank = np.arange(rs.size) - first[rs]
    out[rs, rank, 0] = p_lo
    out[rs, rank, 1] = p_hi
    return out


def intersect_keep(a: np.ndarray, b: np.ndarray, keep: int) -> np.ndarray:
    """Intersection of two sets of disjoint intervals (…, K, 2) each, its ``keep``
    widest pieces (…, keep, 2), sorted, NaN-padded."""
    lo = np.maximum(a[..., :, None, 0], b[..., None, :, 0])
    hi = np.minimum(a[..., :, None, 1], b[..., None, :, 1])
    shape = lo.shape[:-2]
    lo = lo.reshape(*shape, -1)
    hi = hi.reshape(*shape, -1)
    ok = hi > lo
    width = np.where(ok, hi - lo, -1.0)
    if lo.shape[-1] > keep:
        idx = np.argsort(-width, axis=-1, kind="stable")[..., :keep]
        lo = np.take_along_axis(lo, idx, axis=-1)
        hi = np.take_along_axis(hi, idx, axis=-1)
        ok = np.take_along_axis(ok, idx, axis=-1)
    lo = np.where(ok, lo, np.nan)
    hi = np.where(ok, hi, np.nan)
    order = np.argsort(np.where(ok, lo, np.inf), axis=-1, kind="stable")
    out = np.stack([np.take_along_axis(lo, order, axis=-1),
                    np.take_along_axis(hi, order, axis=-1)], axis=-1)
    if out.shape[-2] < keep:
        pad = np.full((*shape, keep - out.shape[-2], 2), np.nan)
        out = np.concatenate([out, pad], axis=-2)
    return out
