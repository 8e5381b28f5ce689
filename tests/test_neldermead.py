"""The lockstep Nelder–Mead against scipy's, start by start.

Reference: scipy.optimize.minimize(method="Nelder-Mead") with the same bounds,
initial simplex and tolerances; the two implement the same steps, so on a
smooth function each start must follow the same path: the same number of
evaluations and the same end point.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from qftsynth.synthesis.neldermead import nelder_mead_batch


def _rosenbrock(x: np.ndarray) -> np.ndarray:
    x = np.atleast_2d(x)
    return np.sum(100.0 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1.0 - x[:, :-1]) ** 2, axis=1)


def test_each_start_follows_scipys_path():
    rng = np.random.default_rng(0)
    d = 4
    lo, hi = -2.0 * np.ones(d), 1.5 * np.ones(d)
    x0 = rng.uniform(-2.0, 1.5, size=(6, d))
    x0[0, 1] = 1.5  # on the box's edge: the simplex steps inward there
    calls = []

    def f(rows):
        calls.append(rows.shape[0])
        return _rosenbrock(rows)

    xs, fs, total = nelder_mead_batch(f, x0, lo, hi, maxfev=5000)
    assert total == sum(calls)
    assert len(calls) < total / 3  # batched: far fewer calls than evaluations
    nfev = 0
    for i in range(x0.shape[0]):
        eye = np.eye(d)
        up = np.clip(x0[i] + 0.2 * eye, lo, hi)
        same = np.all(up == x0[i], axis=1)
        simplex = np.vstack([x0[i], np.where(same[:, None], np.clip(x0[i] - 0.2 * eye, lo, hi),
                                             up)])
        res = minimize(lambda x: _rosenbrock(x)[0], x0[i], method="Nelder-Mead",
                       bounds=list(zip(lo, hi, strict=True)),
                       options={"maxfev": 5000, "xatol": 1e-3, "fatol": 1e-5,
                                "initial_simplex": simplex})
        np.testing.assert_allclose(xs[i], res.x, rtol=0, atol=1e-12)
        assert fs[i] == res.fun
        nfev += res.nfev
    assert total == nfev


def test_evaluation_limit_and_box():
    x0 = np.array([[3.0, -3.0], [0.5, 0.5]])
    lo, hi = np.array([-1.0, -1.0]), np.array([2.0, 2.0])
    seen = []

    def f(rows):
        seen.append(rows.copy())
        return np.sum((rows - 5.0) ** 2, axis=1)  # the minimum is outside the box

    xs, fs, total = nelder_mead_batch(f, x0, lo, hi, maxfev=40)
    rows = np.vstack(seen)
    assert np.all(rows >= lo) and np.all(rows <= hi)
    # each start stops at its limit (the last step may finish a shrink: +d)
    assert total <= 2 * (40 + 2)
    np.testing.assert_allclose(xs, [[2.0, 2.0], [2.0, 2.0]], atol=0.05)
