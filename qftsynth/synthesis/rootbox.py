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

__all__ = ["enclosure", "phase_enclosure", "relative_magnitude", "relative_dc", "factor_widths",
           "union_keep", "intersect_keep", "PAD_DB", "PAD_RAD"]

PAD_RAD = 1e-9      # rounding cover of the phase enclosure [rad]
PAD_DB = 1e-9       # and of the magnitude enclosure and table ends [dB]


def enclosure(structure: ControllerStructure, omega: np.ndarray, lo: np.ndarray,
              hi: np.ndarray, omega_hi: np.ndarray | None = None, ref: float | None = None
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

    ref : ω_r [rad/s]: the magnitudes are |G(jω)/G(jω_r)| (:func:`relative_magnitude`).
    """
    if ref is not None:
        p_lo, p_hi = phase_enclosure(structure, omega, lo, hi, omega_hi)
        return (p_lo, p_hi, *relative_magnitude(structure, omega, lo, hi, ref, omega_hi))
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


def phase_enclosure(structure: ControllerStructure, omega: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray, omega_hi: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The phase ranges of :func:`enclosure` alone (B, F) each [rad]."""
    sl = Parametrization(structure, 1).slices()
    wl = np.asarray(omega, float)[None, :]
    wh = wl if omega_hi is None else np.asarray(omega_hi, float)[None, :]
    p_lo = np.zeros((lo.shape[0], wl.size))
    p_hi = np.zeros((lo.shape[0], wl.size))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for name, sgn in (("rz", 1.0), ("rp", -1.0)):
            for i in range(sl[name].start - 1, sl[name].stop - 1):
                al, ah = 10.0 ** lo[:, i:i + 1], 10.0 ** hi[:, i:i + 1]
                f_l, f_h = np.arctan2(wl, ah), np.arctan2(wh, al)
                p_lo, p_hi = (p_lo + f_l, p_hi + f_h) if sgn > 0 else (p_lo - f_h, p_hi - f_l)
        for name, sgn in (("cz", 1.0), ("cp", -1.0)):
            for i in range(sl[name].start - 1, sl[name].stop - 1, 2):
                f_l, f_h = _pair_factor(wl, wh, lo[:, i:i + 2], hi[:, i:i + 2])[:2]
                p_lo, p_hi = (p_lo + f_l, p_hi + f_h) if sgn > 0 else (p_lo - f_h, p_hi - f_l)
    r = structure.integrators
    return p_lo - 0.5 * np.pi * r - PAD_RAD, p_hi - 0.5 * np.pi * r + PAD_RAD


def relative_magnitude(structure: ControllerStructure, omega: np.ndarray, lo: np.ndarray,
                       hi: np.ndarray, ref: float, omega_hi: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Range [dB] of |G(jω)/G(jω_r)| (ω_r = ``ref``) over boxes of root coordinates,
    (B, F) each: the loop's magnitude at ω relative to its magnitude at ω_r.

    Every root moves |G| at all frequencies together; :func:`enclosure` takes each
    frequency alone, so a root far above the frequencies (which shifts every |G(jω)|
    by the same amount) widens every magnitude range by its whole effect. Relative
    to ω_r that shift cancels. A real factor's ratio (ω² + a²)/(ω_r² + a²) is
    monotone in a (either way) and rises with ω: its range is at the corners,
    exactly. A pair's ratio is a Möbius function of ζ² (monotone) at fixed ωn and ω,
    and its stationary points in ωn² (and ω²) are the roots of a quadratic
    (:func:`_pair_relative_at`, :func:`_pair_relative_over`): exact too. Integrators
    give 20·r·log10(ω/ω_r) exactly.
    """
    param = Parametrization(structure, 1)
    sl = param.slices()
    b = lo.shape[0]
    wl = np.asarray(omega, float)[None, :]
    wh = wl if omega_hi is None else np.asarray(omega_hi, float)[None, :]
    wr = np.full((1, 1), float(ref))
    d_lo = np.zeros((b, wl.size))
    d_hi = np.zeros((b, wl.size))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for name, sgn in (("rz", 1.0), ("rp", -1.0)):
            for i in range(sl[name].start - 1, sl[name].stop - 1):
                f_l, f_h = _real_relative(wl, wh, wr, lo[:, i:i + 1], hi[:, i:i + 1])
                d_lo, d_hi = (d_lo + f_l, d_hi + f_h) if sgn > 0 else \
                    (d_lo - f_h, d_hi - f_l)
        for name, sgn in (("cz", 1.0), ("cp", -1.0)):
            for i in range(sl[name].start - 1, sl[name].stop - 1, 2):
                f_l, f_h = _pair_relative_at(wl, wr, lo[:, i:i + 2], hi[:, i:i + 2]) \
                    if omega_hi is None else \
                    _pair_relative_over(wl, wh, wr, lo[:, i:i + 2], hi[:, i:i + 2])
                d_lo, d_hi = (d_lo + f_l, d_hi + f_h) if sgn > 0 else \
                    (d_lo - f_h, d_hi - f_l)
        r = structure.integrators
        if r:
            d_lo = d_lo - 20.0 * r * np.log10(wh / wr)
            d_hi = d_hi - 20.0 * r * np.log10(wl / wr)
    pad_l = PAD_DB * (1.0 + np.abs(d_lo))
    pad_h = PAD_DB * (1.0 + np.abs(d_hi))
    return d_lo - pad_l, d_hi + pad_h


def relative_dc(structure: ControllerStructure, lo: np.ndarray, hi: np.ndarray,
                ref: float) -> tuple[np.ndarray, np.ndarray]:
    """Range [dB] over boxes (B,) of G's low-frequency asymptote's magnitude
    relative to |G(jω_r)|: ∏a·∏ωn² (the factors' values at s = 0, integrators taken
    as 1/ω^r: their 20·r·log10 ω_r) over |G(jω_r)|/khf. A real factor's a²/(ω_r² + a²)
    rises with a; a pair's ωn⁴/|ωn² − ω_r² + 2jζωnω_r|² = 1/h(s, ζ), s = ω_r/ωn, is
    exact at its extremes as in :func:`_pair_factor`."""
    sl = Parametrization(structure, 1).slices()
    wr = float(ref)
    c_lo = np.full(lo.shape[0], 20.0 * structure.integrators * np.log10(wr))
    c_hi = c_lo.copy()
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for name, sgn in (("rz", 1.0), ("rp", -1.0)):
            for i in range(sl[name].start - 1, sl[name].stop - 1):
                a2l, a2h = 10.0 ** (2.0 * lo[:, i]), 10.0 ** (2.0 * hi[:, i])
                f_l = 10.0 * np.log10(a2l / (wr * wr + a2l))
                f_h = 10.0 * np.log10(a2h / (wr * wr + a2h))
                c_lo, c_hi = (c_lo + f_l, c_hi + f_h) if sgn > 0 else (c_lo - f_h, c_hi - f_l)
        for name, sgn in (("cz", 1.0), ("cp", -1.0)):
            for i in range(sl[name].start - 1, sl[name].stop - 1, 2):
                s_l, s_h = wr / 10.0 ** hi[:, i], wr / 10.0 ** lo[:, i]
                z_l, z_h = lo[:, i + 1], hi[:, i + 1]
                s_star = np.clip(np.sqrt(np.maximum(0.0, 1.0 - 2.0 * z_l * z_l)), s_l, s_h)
                h_min = _h(s_star, z_l)
                h_max = np.maximum(_h(s_l, z_h), _h(s_h, z_h))
                f_l, f_h = -10.0 * np.log10(h_max), -10.0 * np.log10(h_min)
                c_lo, c_hi = (c_lo + f_l, c_hi + f_h) if sgn > 0 else (c_lo - f_h, c_hi - f_l)
    return c_lo - PAD_DB * (1.0 + np.abs(c_lo)), c_hi + PAD_DB * (1.0 + np.abs(c_hi))


def _real_relative(wl, wh, wr, lo, hi):
    """Range [dB] of (ω² + a²)/(ω_r² + a²), log10 a in [lo, hi] (B, 1), ω in [wl, wh]."""
    a2 = 10.0 ** (2.0 * np.concatenate([lo, hi], axis=1))[:, :, None]   # (B, 2, 1)
    den = wr[:, :, None] ** 2 + a2

    def at(w):
        return 10.0 * np.log10((w[:, None, :] ** 2 + a2) / den)

    return at(wl).min(axis=1), at(wh).max(axis=1)


def _pair_relative_at(w, wr, lo, hi):
    """Range [dB] of |(jω)² + 2ζωn·jω + ωn²| / |the same at ω_r| over the box
    (log10 ωn, ζ) in [lo, hi] (B, 2) at the frequencies w (1, F), exactly. With
    v = ωn², t = ζ², a = ω², b = ω_r² its square is P(v, a)/P(v, b), P(v, a) =
    v² − 2(1 − 2t)·a·v + a²; at fixed v it is monotone in t (a Möbius function), so
    its extremes over the box are those over v at t's two ends, and at fixed t
    d/dv log(P(v, a)/P(v, b)) = 0 where (1 − 2t)v² − (a + b)v + (1 − 2t)ab = 0: the
    extremes over v are at the ends of its range or at those roots."""
    a, b = w * w, wr * wr                                  # (1, F), (1, 1)
    v_l, v_h = 10.0 ** (2.0 * lo[:, :1]), 10.0 ** (2.0 * hi[:, :1])   # (B, 1)
    out_l = np.full((lo.shape[0], w.shape[1]), np.inf)
    out_h = np.full((lo.shape[0], w.shape[1]), -np.inf)
    for zeta in (lo[:, 1:2], hi[:, 1:2]):
        t = zeta * zeta
        c = 1.0 - 2.0 * t

        def f(v, t=t, c=c):
            return 10.0 * np.log10((v * v - 2.0 * c * a * v + a * a) /
                                   (v * v - 2.0 * c * b * v + b * b))

        disc = (a + b) ** 2 - 4.0 * c * c * a * b
        q = (a + b) + np.sqrt(np.maximum(disc, 0.0))        # > 0; the roots q/2c, 2c·ab/q
        cands = [np.broadcast_to(v_l, out_l.shape), np.broadcast_to(v_h, out_l.shape)]
        for v in (q / (2.0 * c), 2.0 * c * a * b / q):
            v = np.where((disc >= 0.0) & np.isfinite(v), v, v_l)
            cands.append(np.clip(v, v_l, v_h))
        vals = np.stack([f(v) for v in cands])
        out_l = np.minimum(out_l, vals.min(axis=0))
        out_h = np.maximum(out_h, vals.max(axis=0))
    return out_l, out_h


def _pair_relative_over(wl, wh, wr, lo, hi):
    """:func:`_pair_relative_at` over the frequency intervals [wl, wh] (1, F), exactly:
    at fixed t the ratio's logarithm is smooth in (v, a = ω²); its v-derivative is
    (a − b)·((1 − 2t)v² − (a + b)v + (1 − 2t)ab) over a positive factor and its
    a-derivative vanishes only at a = (1 − 2t)v, so a stationary point inside is
    either on a = b, where the ratio is 1 (0 dB: added where the interval holds ω_r),
    or needs (1 − 2t)² = 1 (t = 0, or t = 1 with a = −v < 0). The other extremes
    lie on the rectangle's edges: at a's two ends (:func:`_pair_relative_at`) or at
    v's, where only P(v, a) moves with a, least at a = (1 − 2t)v."""
    lo_l, hi_l = _pair_relative_at(wl, wr, lo, hi)
    lo_h, hi_h = _pair_relative_at(wh, wr, lo, hi)
    out_l, out_h = np.minimum(lo_l, lo_h), np.maximum(hi_l, hi_h)
    a_l, a_h, b = wl * wl, wh * wh, wr * wr
    for zeta in (lo[:, 1:2], hi[:, 1:2]):
        t = zeta * zeta
        c = 1.0 - 2.0 * t
        for v in (10.0 ** (2.0 * lo[:, :1]), 10.0 ** (2.0 * hi[:, :1])):
            den = v * v - 2.0 * c * b * v + b * b
            for a in (a_l, a_h, np.clip(c * v, a_l, a_h)):
                f = 10.0 * np.log10((v * v - 2.0 * c * a * v + a * a) / den)
                out_l, out_h = np.minimum(out_l, f), np.maximum(out_h, f)
    holds = (a_l <= b) & (b <= a_h)
    return np.where(holds, np.minimum(out_l, 0.0), out_l), \
        np.where(holds, np.maximum(out_h, 0.0), out_h)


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
    mag_l, mag_h = _pair_magnitude(wl, wh, ul, uh, zl, zh)
    z_top = np.where(ul >= 1.0, zh, zl)
    z_bot = np.where(uh > 1.0, zl, zh)
    return _pair_phase(uh, z_bot), _pair_phase(ul, z_top), mag_l, mag_h


def _pair_magnitude(wl, wh, ul, uh, zl, zh):
    """Magnitude range [dB] of the pair over u = ωn/ω in [ul, uh], ζ in [zl, zh]: least
    at u² = 1 − 2ζ² (ζ least), largest at an end of u (ζ largest)."""
    ustar = np.clip(np.sqrt(np.maximum(0.0, 1.0 - 2.0 * zl * zl)), ul, uh)
    return (40.0 * np.log10(wl) + 10.0 * np.log10(_h(ustar, zl)),
            40.0 * np.log10(wh) + 10.0 * np.log10(np.maximum(_h(ul, zh), _h(uh, zh))))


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
