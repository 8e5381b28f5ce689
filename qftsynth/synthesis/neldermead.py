"""Nelder–Mead descents of many starts in lockstep, one batched cost call per step.

The global stage refines a handful of root sets by Nelder–Mead on a cost that
is cheap per row only when many rows are evaluated at once (a single row costs
about 30 times its share of a batch: numpy's per-call overhead). scipy's
``minimize(method="Nelder-Mead")`` evaluates one point at a time, so here the
simplices of every start advance together: each step evaluates the reflected
points of all simplices in one call, then the expansions and contractions of
those that need one in a second, then the shrinks in a third.

The method is the one scipy implements (Lagarias, Reeds, Wright, Wright 1998
for the steps; reflection 1, expansion 2, contraction 0.5, shrink 0.5), with
every trial point clipped into the box as scipy does with ``bounds``, and
scipy's stopping test (every vertex within ``xatol`` of the best in every
coordinate and within ``fatol`` of it in cost, or ``maxfev`` evaluations).

Takes: a batched cost f(rows) -> costs and the starts. Returns: the best vertex
of each simplex and its cost.

References
----------
Nelder, J. A., Mead, R. (1965). A simplex method for function minimization.
Comput. J. 7(4), 308-313.
Lagarias, J. C., Reeds, J. A., Wright, M. H., Wright, P. E. (1998). Convergence
properties of the Nelder-Mead simplex method in low dimensions. SIAM J. Optim.
9(1), 112-147.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["nelder_mead_batch", "initial_simplex"]

_RHO, _CHI, _PSI, _SIGMA = 1.0, 2.0, 0.5, 0.5


def initial_simplex(x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, step: float
                    ) -> np.ndarray:
    """Each start's simplex, x0 and x0 + step·e_i clipped into the box (x0 − step·e_i
    where the clip leaves x0 unchanged): (m, d) starts -> (m, d + 1, d)."""
    x0 = np.atleast_2d(x0)
    eye = np.eye(x0.shape[1])[None]
    up = np.clip(x0[:, None, :] + step * eye, lo, hi)
    down = np.clip(x0[:, None, :] - step * eye, lo, hi)
    same = np.all(up == x0[:, None, :], axis=2)
    return np.concatenate([x0[:, None, :], np.where(same[:, :, None], down, up)], axis=1)


def nelder_mead_batch(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, lo: np.ndarray,
                      hi: np.ndarray, *, maxfev: int, step: float = 0.2, xatol: float = 1e-3,
                      fatol: float = 1e-5) -> tuple[np.ndarray, np.ndarray, int]:
    """Minimize f from each row of ``x0`` inside the box [lo, hi].

    Parameters
    ----------
    f : callable, rows (k, d) -> costs (k,), finite (map infeasible to a large value)
    x0 : ndarray (m, d), the starts
    lo, hi : ndarray (d,), the box
    maxfev : cost evaluations per start (its simplex's first d + 1 included)
    step : the initial simplex is x0 and x0 + step·e_i (clipped; where the clip
        leaves x0 unchanged, x0 − step·e_i)

    Returns
    -------
    x (m, d), cost (m,) : each start's best vertex; evaluations (int) in all.
    """
    x0 = np.clip(np.atleast_2d(np.asarray(x0, float)), lo, hi)
    m, d = x0.shape
    if m == 0 or d == 0:
        return x0, (f(x0) if m else np.zeros(0)), m
    sim = initial_simplex(x0, lo, hi, step)
    fs = f(sim.reshape(-1, d)).reshape(m, d + 1)
    nfev = np.full(m, d + 1)
    total = m * (d + 1)
    active = np.ones(m, dtype=bool)
    r = np.arange(m)
    while True:
        order = np.argsort(fs, axis=1, kind="stable")
        sim = np.take_along_axis(sim, order[:, :, None], axis=1)
        fs = np.take_along_axis(fs, order, axis=1)
        done = ((np.max(np.abs(sim[:, 1:] - sim[:, :1]), axis=(1, 2)) <= xatol)
                & (np.max(np.abs(fs[:, 1:] - fs[:, :1]), axis=1) <= fatol)) | (nfev >= maxfev)
        active &= ~done
        a = np.flatnonzero(active)
        if a.size == 0:
            break
        xbar = sim[a, :-1].mean(axis=1)
        worst = sim[a, -1]
        xr = np.clip((1 + _RHO) * xbar - _RHO * worst, lo, hi)
        fr = f(xr)
        nfev[a] += 1
        total += a.size
        f0, f_second, f_worst = fs[a, 0], fs[a, -2], fs[a, -1]
        expand = fr < f0
        accept_r = ~expand & (fr < f_second)
        outside = ~expand & ~accept_r & (fr < f_worst)
        inside = ~expand & ~accept_r & ~outside
        # the second trial point: an expansion, or an outside or inside contraction
        trial = np.where(expand[:, None], (1 + _RHO * _CHI) * xbar - _RHO * _CHI * worst,
                         np.where(outside[:, None],
                                  (1 + _PSI * _RHO) * xbar - _PSI * _RHO * worst,
                                  (1 - _PSI) * xbar + _PSI * worst))
        need = expand | outside | inside
        ft = np.full(a.size, np.inf)
        if need.any():
            ft[need] = f(np.clip(trial[need], lo, hi))
            nfev[a[need]] += 1
            total += int(need.sum())
        trial = np.clip(trial, lo, hi)
        new_x = np.where((expand & (ft < fr))[:, None], trial, xr)
        new_f = np.where(expand & (ft < fr), ft, fr)
        take_c = (outside & (ft <= fr)) | (inside & (ft < f_worst))
        new_x = np.where(take_c[:, None], trial, new_x)
        new_f = np.where(take_c, ft, new_f)
        replace = expand | accept_r | take_c
        sim[a[replace], -1] = new_x[replace]
        fs[a[replace], -1] = new_f[replace]
        shrink = a[~replace]
        if shrink.size:
            best = sim[shrink, :1]
            sim[shrink, 1:] = best + _SIGMA * (sim[shrink, 1:] - best)
            sim[shrink, 1:] = np.clip(sim[shrink, 1:], lo, hi)
            fs[shrink, 1:] = f(sim[shrink, 1:].reshape(-1, d)).reshape(shrink.size, d)
            nfev[shrink] += d
            total += shrink.size * d
    return sim[r, 0], fs[r, 0], total
