"""Batched polynomial helpers for families of small LTI systems.

Verification handles thousands of closed loops at once: their characteristic
polynomials and roots are computed here in batches with numpy (their step
responses in :mod:`qftsynth.lti.steps`).

Takes: coefficient arrays (n_systems, degree + 1), descending powers.
Returns: roots, companion realizations, Padé coefficients.
"""

from __future__ import annotations

import math

import numpy as np

from .tf import strip_leading_zeros

__all__ = [
    "trailing_zeros",
    "batched_roots",
    "pade_coefficients",
    "leading_trim",
    "companion",
    "strip_rows",
]


def trailing_zeros(coeffs: np.ndarray) -> np.ndarray:
    """Number of exactly-zero trailing coefficients per row (factors of s)."""
    nz = coeffs != 0.0
    rev = nz[:, ::-1]
    first = np.argmax(rev, axis=1)
    first[~nz.any(axis=1)] = coeffs.shape[1]
    return first


def leading_trim(coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Effective degree per row (first nonzero coefficient) and the rows."""
    nz = coeffs != 0.0
    first = np.argmax(nz, axis=1)
    first[~nz.any(axis=1)] = coeffs.shape[1] - 1
    return coeffs.shape[1] - 1 - first, first


def companion(coeffs: np.ndarray) -> np.ndarray:
    """Companion matrices of monic-normalized rows (n, d+1) -> (n, d, d)."""
    n, d1 = coeffs.shape
    d = d1 - 1
    monic = coeffs[:, 1:] / coeffs[:, :1]
    comp = np.zeros((n, d, d))
    comp[:, 0, :] = -monic
    if d > 1:
        comp[:, np.arange(1, d), np.arange(d - 1)] = 1.0
    return comp


def batched_roots(coeffs: np.ndarray) -> list[np.ndarray]:
    """Roots of each row polynomial (descending powers), via batched eigenvalues of
    companion matrices (LAPACK balances them). Rows may have different degrees.
    """
    coeffs = np.atleast_2d(np.asarray(coeffs, dtype=float))
    deg, first = leading_trim(coeffs)
    out: list[np.ndarray] = [np.zeros(0, complex)] * coeffs.shape[0]
    for d in np.unique(deg):
        rows = np.flatnonzero(deg == d)
        if d <= 0:
            for r in rows:
                out[r] = np.zeros(0, complex)
            continue
        sub = np.stack([coeffs[r, first[r]:] for r in rows])
        vals = np.linalg.eigvals(companion(sub))
        for r, v in zip(rows, vals, strict=True):
            out[r] = v
    return out


def pade_coefficients(delay: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Padé approximant of e^{-sT} for each T, as (num, den) rows (n, order+1).

    c_k = (2N−k)! N! / ((2N)! k! (N−k)!); num_k = (−T)^k c_k, den_k = T^k c_k
    (ascending powers), returned in descending powers.
    """
    delay = np.asarray(delay, dtype=float).reshape(-1)
    n = order
    c = np.array([math.factorial(2 * n - k) * math.factorial(n) /
                  (math.factorial(2 * n) * math.factorial(k) * math.factorial(n - k))
                  for k in range(n + 1)])
    k = np.arange(n + 1)
    tk = delay[:, None] ** k[None, :]
    num_asc = c[None, :] * tk * (-1.0) ** k[None, :]
    den_asc = c[None, :] * tk
    return num_asc[:, ::-1], den_asc[:, ::-1]


def strip_rows(coeffs: np.ndarray) -> list[np.ndarray]:
    return [strip_leading_zeros(r) for r in np.atleast_2d(coeffs)]
