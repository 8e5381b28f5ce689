"""Minimal realizations of small multivariable systems by orthogonal staircases.

A state-space model built entry by entry from a transfer-function matrix (one
companion block per distinct denominator of a column) may carry modes that no
input reaches or no output sees: the copies of a pole shared by several
entries. In a closed loop those copies stay where they are, so an unstable
copy would make a stable loop look unstable (and a realization through
determinants of polynomial matrices loses digits). :func:`minimal` removes
them with the controllability staircase of Van Dooren (orthogonal
transformations only, no powers of A), applied to (A, B) and then to the dual
(Aᵀ, Cᵀ).

Takes: (A, B, C, D) of one system.  Returns: the same transfer matrix with
only controllable and observable states.

References
----------
Van Dooren, P. (1981). The generalized eigenstructure problem in linear system
theory. IEEE Trans. Automat. Control 26(1), 111-129 (the staircase form).
Varga, A. (1981). Numerically stable algorithm for standard controllability
form determination. Electronics Letters 17(2), 74-75.
"""

from __future__ import annotations

import numpy as np

__all__ = ["controllable_part", "minimal", "minimal_batch", "balance_mimo", "balance_batch",
           "MINREAL_TOL"]

#: relative size below which a staircase block counts as zero (times the norm of [A B])
MINREAL_TOL = 1e-10


def controllable_part(a: np.ndarray, b: np.ndarray, c: np.ndarray, tol: float = MINREAL_TOL
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The controllable subsystem (A_c, B_c, C_c) of (A, B, C): the same transfer
    matrix C (sI − A)⁻¹ B with every uncontrollable mode removed.

    Parameters
    ----------
    a : ndarray, shape (n, n); b : (n, m); c : (p, n)
    tol : float
        A singular value below ``tol``·max(1, ‖[A B]‖) is zero.

    Returns
    -------
    a_c : (k, k), b_c : (k, m), c_c : (p, k), k ≤ n the controllable dimension.
    """
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    c = np.asarray(c, float)
    n = a.shape[0]
    if n == 0:
        return a, b, c
    scale = tol * max(1.0, float(np.linalg.norm(np.hstack([a, b]), 2)))
    q = np.eye(n)
    at, bt = a.copy(), b.copy()
    done = 0                      # states already found controllable
    block = bt                    # what reaches the states not yet found: B, then A's
    while done < n:
        u, s, _ = np.linalg.svd(block, full_matrices=True)
        rank = int(np.sum(s > scale))
        if rank == 0:
            break
        # rotate the remaining coordinates so that the reached directions come first
        t = np.eye(n)
        t[done:, done:] = u
        at = t.T @ at @ t
        bt = t.T @ bt
        q = q @ t
        start, done = done, done + rank
        block = at[done:, start:done]
        if done == n or block.size == 0:
            break
    return at[:done, :done], bt[:done], (c @ q)[:, :done]


def minimal(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
            tol: float = MINREAL_TOL) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A minimal realization of (A, B, C, D): the controllable part, then the
    observable part of that (by the staircase on the dual system).

    Parameters
    ----------
    a : ndarray, shape (n, n); b : (n, m); c : (p, n); d : (p, m)

    Returns
    -------
    (a, b, c, d) with k ≤ n states, each controllable and observable; D unchanged.
    The system is balanced first (:func:`balance_mimo`), so that the staircase's
    tolerance is relative to a well-scaled [A B] (a companion form of a Padé
    approximant has coefficients spread over a dozen decades).
    """
    a, b, c = balance_mimo(a, b, c)
    ac, bc, cc = controllable_part(a, b, c, tol)
    ao, co_t, bo_t = controllable_part(ac.T, cc.T, bc.T, tol)
    return ao.T, bo_t.T, co_t.T, np.asarray(d, float)


def balance_mimo(a: np.ndarray, b: np.ndarray, c: np.ndarray, iterations: int = 24
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Osborne's diagonal balancing of one system with any number of inputs and
    outputs: A -> D⁻¹ A D, B -> D⁻¹ B, C -> C D with D a diagonal of powers of two
    (exact), each state's row and column sums of |A| (with |B| and |C|) equalized.
    The transfer matrix is unchanged. (:func:`qftsynth.lti.steps.balance` is the
    batched SISO version.)"""
    a = np.asarray(a, float).copy()
    b = np.asarray(b, float).copy()
    c = np.asarray(c, float).copy()
    n = a.shape[0]
    if n == 0:
        return a, b, c
    off = 1.0 - np.eye(n)
    for _ in range(iterations):
        row = (np.abs(a) * off).sum(axis=1) + np.abs(b).sum(axis=1)
        col = (np.abs(a) * off).sum(axis=0) + np.abs(c).sum(axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.sqrt(col / row)
        f = np.where(np.isfinite(f) & (f > 0), f, 1.0)
        f = 2.0 ** np.round(np.log2(f))
        if np.all(f == 1.0):
            break
        a = a * f[:, None] / f[None, :]
        b = b * f[:, None]
        c = c / f[None, :]
    return a, b, c


def balance_batch(a: np.ndarray, b: np.ndarray, c: np.ndarray, iterations: int = 24
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`balance_mimo` of a stack of systems at once: a (N, n, n), b (N, n, m),
    c (N, p, n)."""
    a = np.asarray(a, float).copy()
    b = np.asarray(b, float).copy()
    c = np.asarray(c, float).copy()
    n = a.shape[1]
    if n == 0 or a.shape[0] == 0:
        return a, b, c
    off = 1.0 - np.eye(n)
    for _ in range(iterations):
        absa = np.abs(a) * off
        row = absa.sum(axis=2) + np.abs(b).sum(axis=2)
        col = absa.sum(axis=1) + np.abs(c).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.sqrt(col / row)
        f = np.where(np.isfinite(f) & (f > 0), f, 1.0)
        f = 2.0 ** np.round(np.log2(f))
        if np.all(f == 1.0):
            break
        a = a * f[:, :, None] / f[:, None, :]
        b = b * f[:, :, None]
        c = c / f[:, None, :]
    return a, b, c


def _controllable_batch(a: np.ndarray, b: np.ndarray, c: np.ndarray, tol: float
                        ) -> list[tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """:func:`controllable_part` of a stack (one batched SVD per staircase step); rows
    whose ranks differ go on separately. Returns (rows, (a_c, b_c, c_c)) per state
    count."""
    big_n, n = a.shape[0], a.shape[1]
    if n == 0 or big_n == 0:
        return [(np.arange(big_n), (a, b, c))]
    norm = np.linalg.norm(np.concatenate([a, b], axis=2), ord=2, axis=(1, 2))
    scale = tol * np.maximum(1.0, norm)
    eye = np.eye(n)
    work = [(np.arange(big_n), a, b, np.broadcast_to(eye, a.shape).copy(), 0, b)]
    finished: dict[int, list] = {}
    while work:
        rows, at, bt, q, done, block = work.pop()
        if done == n or 0 in block.shape[1:]:
            finished.setdefault(done, []).append((rows, at, bt, q))
            continue
        u, sv, _ = np.linalg.svd(block, full_matrices=True)
        rank = np.sum(sv > scale[rows][:, None], axis=1)
        for r in np.unique(rank):
            sel = np.flatnonzero(rank == r)
            if r == 0:
                finished.setdefault(done, []).append((rows[sel], at[sel], bt[sel], q[sel]))
                continue
            t = np.broadcast_to(eye, (sel.size, n, n)).copy()
            t[:, done:, done:] = u[sel]
            tt = np.swapaxes(t, 1, 2)
            at_s = tt @ at[sel] @ t
            new = done + int(r)
            work.append((rows[sel], at_s, tt @ bt[sel], q[sel] @ t, new,
                         at_s[:, new:, done:new]))
    out = []
    for k, parts in sorted(finished.items()):
        rows = np.concatenate([p[0] for p in parts])
        at = np.concatenate([p[1] for p in parts])
        bt = np.concatenate([p[2] for p in parts])
        q = np.concatenate([p[3] for p in parts])
        out.append((rows, (at[:, :k, :k], bt[:, :k], (c[rows] @ q)[:, :, :k])))
    return out


def minimal_batch(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
                  tol: float = MINREAL_TOL
                  ) -> list[tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray,
                                                    np.ndarray]]]:
    """:func:`minimal` of a stack of systems a (N, n, n), b (N, n, m), c (N, p, n),
    d (N, p, m): (rows, (a, b, c, d)) for each minimal state count found (rows index
    the stack)."""
    a, b, c = balance_batch(a, b, c)
    out = []
    for rows, (ac, bc, cc) in _controllable_batch(a, b, c, tol):
        for sub, (ao, co_t, bo_t) in _controllable_batch(
                np.swapaxes(ac, 1, 2), np.swapaxes(cc, 1, 2), np.swapaxes(bc, 1, 2), tol):
            r = rows[sub]
            out.append((r, (np.swapaxes(ao, 1, 2), np.swapaxes(bo_t, 1, 2),
                            np.swapaxes(co_t, 1, 2), np.asarray(d, float)[r])))
    return out
