"""The quadratic-inequality method: forbidden |L0| of every plant and plant pair.

For a nominal-loop phase ψ and a template point t_i = P_i/P0 = τ_i e^{jθ_i}, a
closed-loop spec becomes a quadratic inequality in the nominal loop magnitude
l = |L0(jω)|::

    a·l² + 2·b·l + c ≥ 0     (allowed)

whose roots give the forbidden magnitude interval(s) of that plant; the bound at
(ω, ψ) is the union over plants (tracking: over ordered plant pairs). The
kernels use the structure of each case: a per-plant spec depends on the phase
only through cos(ψ + θ_i) (so a stability bound costs about ten array passes
per plant·phase), and the plants are split by the signs of their coefficients
into classes each with its cheapest kernel; a tracking pair's quadratic, made
monic, has separable coefficients. Everything is vectorized over (phase, plant)
in blocks of ``intervals.BLOCK_ELEMENTS`` elements, in place in reused buffers.

Takes: a template at one frequency (τ, θ, |P_i|, |P0|), or a general spec's terms,
the phase grid ψ [rad] and the spec's level. Returns: the union of the forbidden
intervals, shape (n_phase, k_max, 2), linear magnitude, NaN-padded.

References
----------
Chait, Y., Yaniv, O. (1993). Multi-input/single-output computer-aided control
design using the quantitative feedback theory. Int. J. Robust Nonlinear
Control 3(1), 47–54.
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT). QFT Publications.
"""

from __future__ import annotations

import numpy as np

from . import intervals
from .intervals import (
    forbidden_convex,
    quadratic_forbidden,
    union_intervals,
    union_nan,
    union_rows,
)

__all__ = [
    "general_quadratic",
    "general_bound",
    "per_plant_bound",
    "tracking_pair_bound",
]


def _coefficients(kind: str, tau: np.ndarray, cos_t: np.ndarray, w: float,
                  p_abs: np.ndarray, p0_abs: float):
    """(a, b, c) of the allowed quadratic for per-plant specs; shapes broadcast
    (n_phase, n_plants)."""
    w2 = w * w
    if kind == "stability":
        return tau * tau * (w2 - 1.0), w2 * tau * cos_t, np.full_like(cos_t, w2)
    if kind == "output_disturbance":
        return tau * tau, tau * cos_t, np.full_like(cos_t, 1.0 - 1.0 / w2)
    if kind == "input_disturbance":
        return w2 * tau * tau, w2 * tau * cos_t, w2 - p_abs * p_abs
    if kind == "control_effort":
        return w2 * tau * tau - 1.0 / (p0_abs * p0_abs), w2 * tau * cos_t, \
            np.full_like(cos_t, w2)
    raise ValueError(kind)


def general_quadratic(terms: tuple[np.ndarray, ...], w: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, K, c) of the allowed quadratic of a general spec, per template plant.

    With G = L0/P0, L0 = l·e^{jψ}, and (A, b, C, d) = (A, B/P0, C, D/P0) of a plant,
    |A + B·G|² <= W²·|C + D·G|² reads a·l² + 2·Re(K·e^{jψ})·l + c >= 0 with

        a = W²|d|² − |b|²,  K = W²·conj(C)·d − conj(A)·b,  c = W²|C|² − |A|².

    (A = 0, B = D = P, C = 1 gives the stability quadratic τ²(W²−1) l² +
    2W²τ cos(ψ + θ) l + W² of :func:`_coefficients`.)
    """
    a_, b_, c_, d_ = (np.asarray(t, dtype=complex) for t in terms)
    w2 = w * w
    qa = w2 * np.abs(d_) ** 2 - np.abs(b_) ** 2
    k = w2 * np.conj(c_) * d_ - np.conj(a_) * b_
    qc = w2 * np.abs(c_) ** 2 - np.abs(a_) ** 2
    return qa, k, qc


def general_bound(terms: tuple[np.ndarray, ...], w: float, psi: np.ndarray, k_max: int
                   ) -> np.ndarray:
    """Union over template plants of a general spec's forbidden |L0| (linear), every
    root case of the quadratic (:func:`general_quadratic`); the phase enters only
    through cos(ψ + ∠K)."""
    qa, k, qc = general_quadratic(terms, w)
    bad = np.flatnonzero(~(np.isfinite(qa) & np.isfinite(k) & np.isfinite(qc)))
    if bad.size:
        raise ValueError(f"general bound: the terms of template point {int(bad[0])} are "
                         "not finite")
    k_abs, k_arg = np.abs(k), np.angle(k)

    def make(rs: slice, cs: slice):
        cos_t = np.cos(psi[rs, None] + k_arg[None, cs])
        return qa[None, cs], k_abs[None, cs] * cos_t, qc[None, cs]

    return _blocked_union(make, psi.size, qa.size, k_max)


def per_plant_bound(kind: str, w: float, tau: np.ndarray, theta: np.ndarray,
                    p_abs: np.ndarray, p0_abs: float, psi: np.ndarray, k_max: int
                    ) -> np.ndarray:
    """Union over template plants of a per-plant spec's forbidden |L0| (linear).

    Parameters
    ----------
    kind : {"stability", "output_disturbance", "input_disturbance", "control_effort"}
    w : float
        The spec's bound |W(jω)|.
    tau, theta : ndarray, shape (n_plants,)
        |P_i/P0| and ∠(P_i/P0) [rad] at ω.
    p_abs : ndarray, shape (n_plants,)
        |P_i(jω)| (input disturbance).
    p0_abs : float
        |P0(jω)| (control effort).
    psi : ndarray, shape (n_phase,) [rad]
    k_max : int

    Returns
    -------
    ndarray, shape (n_phase, k_max, 2), linear magnitude, NaN-padded.
    """
    alpha, gamma = _plant_form(kind, w, tau, p_abs, p0_abs)
    # classes of plants by the signs of (α, γ); the union over all is the union of the
    # classes' unions (exact), each computed by the cheapest kernel that fits it
    convex = (alpha > 0) & (gamma > 0)
    below = (alpha > 0) & (gamma < 0) & (alpha * gamma < -1e-9)
    tables = []
    if np.all(convex):  # the common case: no copies of the template
        return _per_plant_convex(alpha, gamma, tau, theta, psi, k_max)
    if np.any(convex):
        idx = np.flatnonzero(convex)
        tables.append(_per_plant_convex(alpha[idx], gamma[idx], tau[idx], theta[idx], psi,
                                        k_max))
    if np.any(below):
        idx = np.flatnonzero(below)
        tables.append(_per_plant_below(alpha[idx], gamma[idx], tau[idx], theta[idx], psi,
                                       k_max))
    rest = ~(convex | below)
    if np.any(rest):
        idx = np.flatnonzero(rest)
        tables.append(_per_plant_general(kind, w, tau[idx], theta[idx], p_abs[idx], p0_abs,
                                         psi, k_max))
    if len(tables) == 1:
        return tables[0]
    return union_rows(tables, k_max)


def _plant_form(kind: str, w: float, tau: np.ndarray, p_abs: np.ndarray, p0_abs: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(α_i, γ_i) of the allowed quadratic in x = |L_i| = τ_i·l:

    α x² + 2 x cos(ψ + θ_i) + γ >= 0

    (the coefficients of :func:`_coefficients` divided by the one of 2x). The
    forbidden set of a plant depends on the phase only through cos(ψ + θ_i).
    """
    ones = np.ones_like(tau)
    if kind == "stability":  # |L| <= w |1 + L|
        return ones * (1.0 - 1.0 / (w * w)), ones
    if kind == "output_disturbance":  # 1 <= w |1 + L|
        return ones, ones * (1.0 - 1.0 / (w * w))
    if kind == "input_disturbance":  # |P| <= w |1 + L|
        return ones, 1.0 - (p_abs / w) ** 2
    if kind == "control_effort":  # |L0/P0| <= w |1 + L|, i.e. |L|/(τ|P0|) <= w |1 + L|
        return 1.0 - 1.0 / (w * tau * p0_abs) ** 2, ones
    raise ValueError(kind)


def _block_shape(n_cols: int) -> tuple[int, int]:
    """(rows, cols) of a (phase x column) block of about BLOCK_ELEMENTS elements."""
    cols = max(1, min(n_cols, intervals.BLOCK_ELEMENTS))
    return max(1, intervals.BLOCK_ELEMENTS // cols), cols


def _per_plant_convex(alpha: np.ndarray, gamma: np.ndarray, tau: np.ndarray,
                      theta: np.ndarray, psi: np.ndarray, k_max: int) -> np.ndarray:
    """Plants with α > 0 and γ > 0 (e.g. stability with W > 1).

    With u = −cos(ψ + θ) and r = √(αγ), the forbidden x-interval exists iff u > r:
    x ∈ (γ/t, t/α), t = u + √(u² − r²) (no cancellation: both terms are positive).
    Computed in place in reused buffers (fresh temporaries of this size cost page
    faults, more than the arithmetic); entries without an interval are NaN.
    """
    n, n_phase = tau.size, psi.size
    rows, cols = _block_shape(n)
    r2 = alpha * gamma
    g = gamma / tau  # lo = g / t   (l = x / τ)
    h = 1.0 / (alpha * tau)  # hi = h · t
    sin_th, cos_th = np.sin(theta), np.cos(theta)
    sin_ps, cos_ps = np.sin(psi), np.cos(psi)
    buf = np.empty((4, rows * cols))
    out = np.full((n_phase, k_max, 2), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        for r0 in range(0, n_phase, rows):
            rs = slice(r0, min(n_phase, r0 + rows))
            nr = rs.stop - rs.start
            parts = []
            for c0 in range(0, n, cols):
                cs = slice(c0, min(n, c0 + cols))
                size = nr * (cs.stop - cs.start)
                u, t, lo, hi = (b[:size].reshape(nr, -1) for b in buf)
                np.multiply(sin_ps[rs, None], sin_th[None, cs], out=u)
                np.multiply(cos_ps[rs, None], cos_th[None, cs], out=t)
                np.subtract(u, t, out=u)  # u = −cos(ψ + θ)
                np.maximum(u, 0.0, out=u)  # u <= 0 never forbids: make u² − r² < 0
                np.multiply(u, u, out=t)
                np.subtract(t, r2[None, cs], out=t)
                np.sqrt(t, out=t)  # NaN where u < r: no interval
                np.add(t, u, out=t)
                np.divide(g[None, cs], t, out=lo)
                np.multiply(t, h[None, cs], out=hi)
                parts.append(union_nan(lo, hi, k_max, work=u))
                if len(parts) >= 32:
                    parts = [union_rows(parts, k_max)]
            out[rs] = parts[0] if len(parts) == 1 else union_rows(parts, k_max)
    return out


def _per_plant_below(alpha: np.ndarray, gamma: np.ndarray, tau: np.ndarray,
                     theta: np.ndarray, psi: np.ndarray, k_max: int) -> np.ndarray:
    """Plants with α > 0 > γ (e.g. disturbance rejection below the 0 dB line).

    The roots have opposite signs at every phase: each plant forbids (0, x₊) with
    x₊ = (u + √(u² − αγ))/α, so the union is (0, max_i x₊/τ_i): no sorting.
    """
    n, n_phase = tau.size, psi.size
    rows, cols = _block_shape(n)
    m = -alpha * gamma
    h = 1.0 / (alpha * tau)
    sin_th, cos_th = np.sin(theta), np.cos(theta)
    sin_ps, cos_ps = np.sin(psi), np.cos(psi)
    buf = np.empty((2, rows * cols))
    top = np.full(n_phase, -np.inf)
    for r0 in range(0, n_phase, rows):
        rs = slice(r0, min(n_phase, r0 + rows))
        nr = rs.stop - rs.start
        for c0 in range(0, n, cols):
            cs = slice(c0, min(n, c0 + cols))
            size = nr * (cs.stop - cs.start)
            u, t = (b[:size].reshape(nr, -1) for b in buf)
            np.multiply(sin_ps[rs, None], sin_th[None, cs], out=u)
            np.multiply(cos_ps[rs, None], cos_th[None, cs], out=t)
            np.subtract(u, t, out=u)  # u = −cos(ψ + θ)
            np.multiply(u, u, out=t)
            np.add(t, m[None, cs], out=t)
            np.sqrt(t, out=t)
            np.add(t, u, out=t)  # u + √(u² + |αγ|) > 0
            np.multiply(t, h[None, cs], out=t)
            np.maximum(top[rs], np.max(t, axis=1), out=top[rs])
    out = np.full((n_phase, k_max, 2), np.nan)
    out[:, 0, 0] = 0.0
    out[:, 0, 1] = top
    return out


def _per_plant_general(kind: str, w: float, tau: np.ndarray, theta: np.ndarray,
                       p_abs: np.ndarray, p0_abs: float, psi: np.ndarray, k_max: int
                       ) -> np.ndarray:
    """Any signs: the (a, b, c) quadratic of :func:`_coefficients`, every root case."""
    cos_psi, sin_psi = np.cos(psi), np.sin(psi)
    cos_th, sin_th = np.cos(theta), np.sin(theta)

    def make(rs: slice, cs: slice):
        cos_t = cos_psi[rs, None] * cos_th[None, cs] - sin_psi[rs, None] * sin_th[None, cs]
        return _coefficients(kind, tau[None, cs], cos_t, w, p_abs[None, cs], p0_abs)

    return _blocked_union(make, psi.size, tau.size, k_max)


def _blocked_union(make, n_phase: int, n_cols: int, k_max: int) -> np.ndarray:
    """Union over columns of forbidden sets, computed in cache-sized blocks.

    ``make(rows, cols)`` returns (a, b, c) broadcastable to (n_rows, n_cols) for
    a block of phases and a block of plants (or pairs). Blocks of about 10⁵
    elements keep every temporary in cache (a 10× speed-up over whole arrays)
    and bound memory for any template size.
    """
    col_block = min(n_cols, intervals.BLOCK_ELEMENTS)
    row_block = max(1, intervals.BLOCK_ELEMENTS // max(1, col_block))
    out = np.full((n_phase, k_max, 2), np.nan)
    for r0 in range(0, n_phase, row_block):
        rs = slice(r0, min(n_phase, r0 + row_block))
        parts = []
        for c0 in range(0, n_cols, col_block):
            a, b, c = make(rs, slice(c0, min(n_cols, c0 + col_block)))
            parts.append(_forbidden_union(a, b, c, k_max))
            if len(parts) >= 32:
                parts = [union_rows(parts, k_max)]
        out[rs] = parts[0] if len(parts) == 1 else union_rows(parts, k_max)
    return out


def _forbidden_union(a: np.ndarray, b: np.ndarray, c: np.ndarray, k_max: int) -> np.ndarray:
    """Union over the last axis of each entry's forbidden set; linear magnitude."""
    a, b, c = np.broadcast_arrays(a, b, c)
    n_phase = a.shape[0]
    if np.all(a > 0):
        if a.size == 0:
            return union_intervals(a, a, k_max)
        # (NaN for an empty entry: what union_intervals would turn +inf into)
        return union_nan(*forbidden_convex(a, b, c, empty=np.nan), k_max)
    lo, hi = quadratic_forbidden(a, b, c, db=False)
    if np.all(lo[..., 1] == np.inf):
        return union_intervals(lo[..., 0], hi[..., 0], k_max)
    return union_intervals(lo.reshape(n_phase, -1), hi.reshape(n_phase, -1), k_max)


def tracking_pair_bound(tau: np.ndarray, theta: np.ndarray, psi: np.ndarray, delta: float,
                    k_max: int) -> np.ndarray:
    """Union over ordered pairs (i, k), i ≠ k, of {l : |T_i|/|T_k| > δ}.

    |T_i|² ≤ δ²|T_k|² with L_i = l·τ_i e^{j(ψ+θ_i)} is
    τ_i²τ_k²(δ²−1) l² + 2 τ_iτ_k(δ²τ_k cos_i − τ_i cos_k) l + (δ²τ_k² − τ_i²) ≥ 0.
    """
    if tau.size < 2 or delta < 1.0:
        out = np.full((psi.size, k_max, 2), np.nan)
        if tau.size >= 1 and delta < 1.0:
            # the pair (i, i): |T|/|T| = 1 > δ everywhere (the pair quadratics of
            # distinct plants forbid everything too, but for identical plants they
            # left a gap of 0.2 mdB where the loop passes through −1, T = ∞)
            out[:, 0, 0] = 0.0
            out[:, 0, 1] = np.inf
        return out
    if delta > 1.0:
        return _tracking_monic(tau, theta, psi, delta, k_max)
    return _tracking_general(tau, theta, psi, delta, k_max)


def _tracking_monic(tau: np.ndarray, theta: np.ndarray, psi: np.ndarray, delta: float,
                    k_max: int) -> np.ndarray:
    """δ > 1: the pair quadratic divided by its (positive) leading coefficient is
    l² + 2βl + κ with separable β = p_i − q_k and κ = g_i − h_k:

    p = δ²/(δ²−1)·cos(ψ+θ)/τ,  q = p/δ²,  g = δ²/((δ²−1) τ²),  h = g/δ².

    Forbidden: l in (κ/l₊, l₊), l₊ = −β + √(β² − κ), where real and l₊ > 0. The
    union is taken in y = √l (monotone), where both conditions become NaNs of a
    square root: y₊ = √(l₊), y₋ = √(max(κ, 0))/y₊ = √(max(lower root, 0)).
    """
    n, n_phase = tau.size, psi.size
    d2 = delta * delta
    big_p = d2 / (d2 - 1.0)
    cos_all = np.cos(psi[:, None] + theta[None, :])  # (n_phase, n)
    p_all = cos_all * (big_p / tau)[None, :]
    q_all = p_all / d2
    g = big_p / (tau * tau)
    h = g / d2
    # blocks of (phases × first plants i × all second plants k)
    i_block = max(1, min(n, intervals.BLOCK_ELEMENTS // (8 * n)))
    r_block = max(1, intervals.BLOCK_ELEMENTS // (i_block * n))
    buf = np.empty((3, r_block * i_block * n))
    out = np.full((n_phase, k_max, 2), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        for r0 in range(0, n_phase, r_block):
            rs = slice(r0, min(n_phase, r0 + r_block))
            nr = rs.stop - rs.start
            q_r = q_all[rs, None, :]
            parts = []
            for i0 in range(0, n, i_block):
                isl = slice(i0, min(n, i0 + i_block))
                ni = isl.stop - isl.start
                kappa = g[isl, None] - h[None, :]  # (ni, n), phase-independent
                # i == k: (l + cos/τ)² + sin²/τ² >= 0 never forbids; κ = inf keeps the
                # tangent case cos = −1 from leaving a zero-width piece
                kappa[np.arange(ni), np.arange(i0, i0 + ni)] = np.inf
                root_k = np.sqrt(np.maximum(kappa, 0.0))
                size = nr * ni * n
                beta, d, y = (b[:size].reshape(nr, ni, n) for b in buf)
                np.subtract(p_all[rs, isl, None], q_r, out=beta)
                np.multiply(beta, beta, out=d)
                np.subtract(d, kappa[None], out=d)
                np.sqrt(d, out=d)  # NaN: no real root
                np.subtract(d, beta, out=d)  # l₊
                np.sqrt(d, out=d)  # y₊; NaN also where l₊ < 0
                np.divide(root_k[None], d, out=y)  # y₋
                # rounding must not invert a near-tangent pair; fmin, since κ = 0 with
                # l₊ = 0 (τ_i = δ·τ_k exactly) gives y₋ = 0/0: a NaN lo beside a real hi
                # would break the union's count of ends (it lost the pair (0, l₊) of
                # another plant: hypothesis found it)
                np.fmin(y, d, out=y)
                parts.append(union_nan(y.reshape(nr, -1), d.reshape(nr, -1), k_max,
                                        work=beta))
                if len(parts) >= 32:
                    parts = [union_rows(parts, k_max)]
            out[rs] = parts[0] if len(parts) == 1 else union_rows(parts, k_max)
    out *= out  # back from y = √l to l (NaN padding stays NaN)
    return out


def _tracking_general(tau: np.ndarray, theta: np.ndarray, psi: np.ndarray, delta: float,
                      k_max: int) -> np.ndarray:
    """Any δ (δ ≤ 1 forbids everything: then every sign case of the quadratic occurs)."""
    n = tau.size
    n_phase = psi.size
    d2 = delta * delta
    cos_all = np.cos(psi[:, None] + theta[None, :])  # (n_phase, n)
    i_block = max(1, min(n, intervals.BLOCK_ELEMENTS // (8 * n)))
    r_block = max(1, intervals.BLOCK_ELEMENTS // (i_block * n))
    tk = tau[None, :]
    out = np.full((n_phase, k_max, 2), np.nan)
    for r0 in range(0, n_phase, r_block):
        rs = slice(r0, min(n_phase, r0 + r_block))
        rows = rs.stop - rs.start
        ck = cos_all[rs, None, :]
        parts = []
        for i0 in range(0, n, i_block):
            isl = slice(i0, min(n, i0 + i_block))
            ti = tau[isl, None]
            titk = ti * tk
            a = (titk * titk * (d2 - 1.0)).reshape(1, -1)
            c = (d2 * tk * tk - ti * ti).reshape(1, -1)
            ci = cos_all[rs, isl, None]
            b = (titk[None] * (d2 * tk[None] * ci - ti[None] * ck)).reshape(rows, -1)
            parts.append(_forbidden_union(a, b, c, k_max))
            if len(parts) >= 32:
                parts = [union_rows(parts, k_max)]
        out[rs] = parts[0] if len(parts) == 1 else union_rows(parts, k_max)
    return out
