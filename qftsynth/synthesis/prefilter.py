"""Prefilter F(s): fitted inside the admissible tracking band.

With the controller fixed, the family's closed loops T_i = L_i/(1+L_i) are
known on the dense grid; F must satisfy, at every frequency of the tracking
band, max_i lower/|T_i| ≤ |F| ≤ min_i upper/|T_i|. The fit is a small NLP
(casadi/IPOPT) over F's log-scaled roots and gain that maximizes the smallest
clearance μ [dB] from both edges of the band; μ > 0 means F fits with room.
Each of its starts first gets its zeros and gain from a convex program given
its poles (:func:`convex_numerator`, cvxpy with clarabel): with the poles
fixed, |F(jω)|² is linear in the coefficients of |N(jω)|², a polynomial in ω²,
so the band is a set of linear inequalities on them.

Takes: Problem, the family's |T| envelope (from a verification Report), the
prefilter structure.  Returns: :class:`PrefilterFit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..lti.tf import ZPK
from ..model.problem import PrefilterStructure, Problem
from .parametrization import Parametrization, parameters_of

__all__ = ["PrefilterFit", "admissible_band", "convex_numerator", "fit_prefilter",
           "fit_prefilter_grown", "prefilter_root_range"]


@dataclass(frozen=True)
class PrefilterFit:
    """Result of the prefilter fit.

    Attributes
    ----------
    zpk : ZPK
    clearance_db : float
        Smallest distance of |F| from the band edges on the fit grid (> 0: inside).
    omega : ndarray [rad/s]
    lo_db, hi_db : ndarray
        The admissible band of |F| on ``omega``.
    status : str
    structure : PrefilterStructure
        The structure fitted.
    tried : tuple of (PrefilterStructure, clearance_db)
        Every structure tried by :func:`fit_prefilter_grown`, in order.
    """

    zpk: ZPK
    clearance_db: float
    omega: np.ndarray
    lo_db: np.ndarray
    hi_db: np.ndarray
    status: str
    structure: PrefilterStructure | None = None
    tried: tuple = ()


def admissible_band(problem: Problem, omega: np.ndarray, t_max: np.ndarray,
                    t_min: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(omega_band, lo_db, hi_db): |F| must lie in [lower/min|T|, upper/max|T|]."""
    spec = problem.tracking_spec
    active = spec.active(omega)
    w = omega[active]
    lo = 20 * np.log10(spec.lower_mag(w) / t_min[active])
    hi = 20 * np.log10(spec.upper_mag(w) / t_max[active])
    return w, lo, hi


def prefilter_root_range(problem: Problem) -> tuple[float, float]:
    """(lowest, highest) |root| of F [rad/s]: a hundredth of the lowest band frequency
    of the problem's check grid up to 10⁴ times the band's top (F's zero sat on a
    100× limit). The grid, not a report's frequencies: verification extends those
    below the grid towards DC, and F's range must not follow."""
    omega = np.union1d(problem.check_omega, problem.design_omega)
    w_band = omega[problem.tracking_spec.active(omega)]
    if w_band.size == 0:
        w_band = omega
    top = problem.tracking_spec.band[1]
    top = max(top if math.isfinite(top) else w_band.max(), w_band.max())
    return max(w_band.min(), 1e-12) / 100.0, top * 1e4


def convex_numerator(omega: np.ndarray, lo_db: np.ndarray, hi_db: np.ndarray,
                     poles: np.ndarray, n_zeros: int) -> ZPK | None:
    """F = N/D with D's roots ``poles`` fixed and N of degree ``n_zeros`` chosen to
    sit inside the band lo ≤ |F(jω)| ≤ hi [dB] with the largest relative room.

    |N(jω)|² = P(ω²) = Σ c_k ω^(2k), so with t the room,
    lo²·|D|²·(1 + t) ≤ P(ω²) ≤ hi²·|D|²·(1 − t) at every ω is linear in (c, t):
    a linear program (cvxpy, clarabel), rows and columns scaled to order one.
    P ≥ 0 is also imposed on a wide grid of ω² beyond the band. N is the
    spectral factor of P with every zero in the left half-plane, so that
    |N(jω)|² = P(ω²). Returns None when the program fails or N would have a zero
    on the imaginary axis. (Room t > 0 means F fits; t is a ratio, not dB.)
    """
    import cvxpy as cp

    w = np.asarray(omega, float)
    poles = np.asarray(poles, complex)
    ws = float(np.exp(np.mean(np.log(w))))  # frequency scale: x = (ω/ws)²
    x = (w / ws) ** 2
    # ln |D(jω)|², and the band's ends as ln of |N(jω)|² = |F|²·|D|²
    ln_d2 = np.sum(np.log(np.abs(1j * w[:, None] - poles[None, :]) ** 2), axis=1)
    ln_lo = lo_db / 10.0 * math.log(10.0) + ln_d2
    ln_hi = hi_db / 10.0 * math.log(10.0) + ln_d2
    ln_mid = 0.5 * (ln_lo + ln_hi)
    k = np.arange(n_zeros + 1)
    # P(ω²) = Σ c_k ws^(2k) x^k; with rows divided by exp(ln_mid) and column k by its
    # largest entry, the unknowns b_k are of order one
    ln_a = k[None, :] * np.log(x)[:, None] - ln_mid[:, None]
    col = ln_a.max(axis=0)
    a = np.exp(ln_a - col[None, :])
    # P ≥ 0 on ω² four decades either side of the band (each row scaled to a top of one)
    x_wide = np.logspace(np.log10(x.min()) - 4, np.log10(x.max()) + 4, 200)
    ln_pos = k[None, :] * np.log(x_wide)[:, None] - col[None, :]
    pos = np.exp(ln_pos - ln_pos.max(axis=1, keepdims=True))
    b = cp.Variable(n_zeros + 1)
    t = cp.Variable()
    lo_r = np.exp(ln_lo - ln_mid)
    hi_r = np.exp(ln_hi - ln_mid)
    cons = [a @ b >= cp.multiply(lo_r, 1 + t), a @ b <= cp.multiply(hi_r, 1 - t),
            pos @ b >= 0, t <= 1, t >= -1]
    prob = cp.Problem(cp.Maximize(t), cons)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError:
        return None
    if prob.status not in ("optimal", "optimal_inaccurate") or b.value is None:
        return None
    # c_k (coefficients in ω^(2k)) from b_k, in logs: c_k = b_k · e^(-col_k) / ws^(2k)
    ln_c_scale = -col - 2.0 * k * math.log(ws)
    bk = np.asarray(b.value, float)
    if bk[-1] <= 0:
        return None
    # N(s)N(-s) = P(-s²): in u = s/ws its coefficients are b_k e^(-col_k) (-1)^k on
    # u^(2k) (all divided by e^(-col_n), which leaves the roots as they are)
    q = np.zeros(2 * n_zeros + 1)
    q[2 * k] = bk * np.exp(-col + col[-1]) * (-1.0) ** k  # ascending powers of u
    roots = np.roots(q[::-1]) * ws if n_zeros else np.zeros(0, complex)
    left = roots[roots.real < 0]
    if left.size != n_zeros or np.any(np.abs(roots.real) < 1e-9 * np.abs(roots)):
        return None
    # |N(jω)| = sqrt(c_n)·Π|jω - z|: the gain of N is sqrt(c_n)
    gain = math.exp(0.5 * (math.log(bk[-1]) + ln_c_scale[-1]))
    return ZPK(gain, left.astype(complex), poles)


def fit_prefilter(problem: Problem, omega: np.ndarray, t_max: np.ndarray, t_min: np.ndarray,
                  structure: PrefilterStructure | None = None, *, n_points: int = 160,
                  seed: int = 0, n_starts: int = 6) -> PrefilterFit:
    """Fit F of ``structure`` inside the admissible band, maximizing the clearance.

    Parameters
    ----------
    problem : Problem
    omega, t_max, t_min : ndarray, shape (n_freq,)
        Dense grid [rad/s] and the family's max/min |T(jω)| on it.
    structure : PrefilterStructure, optional
        Default ``problem.prefilter``.
    n_points : int
        Band frequencies used in the fit (log-spaced subset, ends included).
    """
    import casadi as ca

    structure = structure or problem.prefilter or PrefilterStructure()
    w_all, lo_all, hi_all = admissible_band(problem, omega, t_max, t_min)
    if w_all.size == 0:
        raise ValueError("tracking band contains no grid frequency")
    pick = np.unique(np.round(np.linspace(0, w_all.size - 1, min(n_points, w_all.size))
                              ).astype(int))
    w, lo, hi = w_all[pick], lo_all[pick], hi_all[pick]
    cs = structure.as_controller()
    param = Parametrization(cs, 1)
    n = param.n
    xs = ca.SX.sym("x", n + 1)  # [...param, mu]
    mags, _ = param.loop_sx(xs[:n], w, np.zeros(w.size), np.zeros(w.size))
    mag = ca.vertcat(*mags)
    mu = xs[n]
    g = ca.vertcat(mag - lo - mu, hi - mag - mu)
    nlp = {"x": xs, "f": -mu, "g": g}
    solver = ca.nlpsol("prefilter", "ipopt", nlp, {
        "ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.max_iter": 800,
        "ipopt.tol": 1e-9})
    lbx, ubx = param.bounds(*prefilter_root_range(problem), (0.2, 1.5))
    lbx = np.append(lbx, -60.0)
    ubx = np.append(ubx, 60.0)
    centre = 0.5 * (lo + hi)
    rng = np.random.default_rng(seed)
    sl = param.slices()
    best = None
    spec = problem.tracking_spec
    model_poles = np.abs(np.concatenate([spec.lower.poles, spec.bound.poles]))
    model_poles = model_poles[model_poles > 0]
    base_w = np.median(model_poles) if model_poles.size else w_all.max()
    for k in range(n_starts):
        x0 = np.zeros(n + 1)
        if k == 0:
            spread = np.log10(base_w) + np.linspace(-0.3, 0.3, max(1, n - 1))
            x0[1:n] = spread[: n - 1] if n > 1 else []
        else:
            x0[1:n] = rng.uniform(np.log10(base_w) - 1.0, np.log10(base_w) + 1.0, n - 1)
        for name in ("cz", "cp"):
            idx = np.arange(sl[name].start, sl[name].stop)
            x0[idx[1::2]] = 0.8
        # gain: match the band centre at the lowest band frequency
        x0[0] = 0.0
        f0 = param.to_zpk(x0[:n])
        x0[0] = (centre[0] - 20 * np.log10(np.abs(f0.freqresp(w[:1]))[0])) / 20.0
        x0[:n] = np.clip(x0[:n], lbx[:n], ubx[:n])
        x0[:n] = _convex_start(param, x0[:n], w, lo, hi, lbx[:n], ubx[:n])
        fz = param.to_zpk(x0[:n])
        x0[n] = float(np.min(np.minimum(20 * np.log10(np.abs(fz.freqresp(w))) - lo,
                                        hi - 20 * np.log10(np.abs(fz.freqresp(w))))))
        x0[n] = np.clip(x0[n], -59, 59)
        try:
            res = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=0.0, ubg=np.inf)
            x = np.asarray(res["x"]).reshape(-1)
            status = str(solver.stats().get("return_status"))
        except RuntimeError as exc:
            x, status = x0, f"error: {exc}"
        zpk = param.to_zpk(x[:n])
        m_all = 20 * np.log10(np.abs(zpk.freqresp(w_all)))
        clearance = float(np.min(np.minimum(m_all - lo_all, hi_all - m_all)))
        if best is None or clearance > best.clearance_db:
            best = PrefilterFit(zpk, clearance, w_all, lo_all, hi_all, status, structure)
    return best


def _convex_start(param: Parametrization, x0: np.ndarray, w: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> np.ndarray:
    """x0 with its zeros and gain from :func:`convex_numerator` given its poles, when
    that fits the band better and has the structure's zeros (real or complex as
    the structure says); else x0."""
    f0 = param.to_zpk(x0)
    fc = convex_numerator(w, lo, hi, f0.poles, f0.zeros.size)
    if fc is None:
        return x0
    try:
        xc = np.clip(parameters_of(param, fc), lbx, ubx)
    except ValueError:
        return x0  # the band asks for zeros of another kind

    def room(x):
        m = 20 * np.log10(np.abs(param.to_zpk(x).freqresp(w)))
        return float(np.min(np.minimum(m - lo, hi - m)))

    return xc if room(xc) > room(x0) else x0


def fit_prefilter_grown(problem: Problem, omega: np.ndarray, t_max: np.ndarray,
                        t_min: np.ndarray, structure: PrefilterStructure | None = None, *,
                        seed: int = 0, n_points: int = 160) -> PrefilterFit:
    """:func:`fit_prefilter` over ``structure.growth()``: the smallest structure that
    fits (clearance ≥ −tolerance), else the one that came closest. A given
    ``[prefilter]`` is the only structure tried; the default grows."""
    structure = structure or problem.prefilter or PrefilterStructure(given=False)
    tol = problem.verification.tolerance_db
    best = None
    tried = []
    for st in structure.growth():
        fit = fit_prefilter(problem, omega, t_max, t_min, st, seed=seed, n_points=n_points)
        tried.append((st, fit.clearance_db))
        if best is None or fit.clearance_db > best.clearance_db + 1e-6:
            best = fit
        if fit.clearance_db >= -tol:
            break
    return replace(best, tried=tuple(tried))
