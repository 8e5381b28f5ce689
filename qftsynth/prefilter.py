"""Prefilter F(s): fitted inside the admissible tracking band.

With the controller fixed, the family's closed loops T_i = L_i/(1+L_i) are
known on the dense grid; F must satisfy, at every frequency of the tracking
band, max_i lower/|T_i| ≤ |F| ≤ min_i upper/|T_i|. The fit is a small NLP
(casadi/IPOPT) over F's log-scaled roots and gain that maximizes the smallest
clearance μ [dB] from both edges of the band; μ > 0 means F fits with room.

Takes: Problem, the family's |T| envelope (from a verification Report), the
prefilter structure.  Returns: :class:`PrefilterFit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .loopshape import Parametrization
from .problem import PrefilterStructure, Problem
from .tf import ZPK

__all__ = ["PrefilterFit", "admissible_band", "fit_prefilter", "fit_prefilter_grown",
           "prefilter_root_range"]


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
