"""Stacks of small matrices: inverses and products by closed forms.

numpy's batched ``linalg.inv`` and ``matmul`` handle a stack of n × n matrices one
LAPACK or BLAS call per matrix; for the 2 × 2 to 4 × 4 matrices of a multi-loop
plant at every plant and frequency (millions of them) that call is most of the
cost. These do the same arithmetic as whole-array operations.

Takes: complex arrays (…, n, n).  Returns: arrays of the same stack shape.
"""

from __future__ import annotations

import numpy as np

__all__ = ["inv_small", "inv_lu", "matmul_small"]


def inv_small(m: np.ndarray, *, nan_where_singular: bool = True) -> np.ndarray:
    """Inverses of a stack of matrices (…, n, n): closed forms for n ≤ 3 (the adjugate
    over the determinant), numpy's LU inverse above; NaN where a matrix is singular
    (its determinant exactly zero, or LAPACK's factorization breaks down). With
    ``nan_where_singular=False`` a zero determinant of a closed form is divided by
    as it is (inf and NaN entries, as the division gives them)."""
    m = np.asarray(m)
    n = m.shape[-1]
    with np.errstate(all="ignore"):
        if n == 1:
            out, det = 1.0 / m, m[..., 0, 0]
        elif n == 2:
            a, b, c, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
            det = a * d - b * c
            out = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) \
                / det[..., None, None]
        elif n == 3:
            cof = np.empty(m.shape, np.result_type(m, complex))
            for i in range(3):
                for j in range(3):
                    r = [x for x in range(3) if x != i]
                    c = [x for x in range(3) if x != j]
                    cof[..., j, i] = (-1) ** (i + j) * (
                        m[..., r[0], c[0]] * m[..., r[1], c[1]]
                        - m[..., r[0], c[1]] * m[..., r[1], c[0]])
            det = np.sum(m[..., 0, :] * cof[..., :, 0], axis=-1)
            out = cof / det[..., None, None]
        else:
            return inv_lu(m)
    if not nan_where_singular:
        return out
    return np.where((det == 0)[..., None, None], np.nan, out)


def inv_lu(m: np.ndarray) -> np.ndarray:
    """Inverses of a stack of matrices by numpy's LU (a LAPACK call per matrix), NaN for
    a matrix whose factorization breaks down. For n ≤ 3 :func:`inv_small`'s adjugate
    is faster (200,000 complex matrices, the machine quiet: n = 2 0.024 s against
    0.059 s, n = 3 0.079 s against 0.119 s; ``python
    benchmarks/bench_check_threads.py``)."""
    try:
        return np.linalg.inv(m)
    except np.linalg.LinAlgError:
        out = np.full(m.shape, np.nan, np.result_type(m, complex))
        for idx in np.ndindex(*m.shape[:-2]):
            try:
                out[idx] = np.linalg.inv(m[idx])
            except np.linalg.LinAlgError:
                pass
        return out


def matmul_small(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for stacks of small matrices (inner dimension ≤ 4), as broadcast sums;
    ``@`` itself above."""
    if a.shape[-1] > 4:
        return a @ b
    out = a[..., :, :1] * b[..., :1, :]
    for t in range(1, a.shape[-1]):
        out = out + a[..., :, t:t + 1] * b[..., t:t + 1, :]
    return out
