"""A ZPK as a discrete-time state space (a cascade of sections)."""

from __future__ import annotations

import numpy as np

from .tf import ZPK


def discrete_ss(g: ZPK) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A state-space realization (A, B, C, D) of a proper G(z) (x[k+1] = Ax + Be,
    v = Cx + De), built as a cascade of first- and second-order sections (each
    conjugate pair kept together, zeros matched to poles), which keeps a high-gain
    controller with roots near z = 1 well conditioned."""
    if not g.is_proper:
        raise ValueError(f"G(z) has more zeros ({g.zeros.size}) than poles ({g.poles.size}): "
                         "it would need future samples (not causal)")
    a = np.zeros((0, 0))
    b = np.zeros((0, 1))
    c = np.zeros((1, 0))
    d = float(g.gain)
    for zs, ps in _sections(g.zeros, g.poles):
        den = np.real(np.poly(ps))
        num = np.real(np.poly(zs)) if zs.size else np.ones(1)
        num = np.pad(num, (den.size - num.size, 0))
        na, nb, nc, nd = _section(num, den)
        n1, n2 = a.shape[0], na.shape[0]
        a_new = np.zeros((n1 + n2, n1 + n2))
        a_new[:n1, :n1] = a
        a_new[n1:, :n1] = nb @ c
        a_new[n1:, n1:] = na
        b = np.vstack([b, nb * d])
        c = np.hstack([float(nd[0, 0]) * c, nc])
        d = float(nd[0, 0]) * d
        a = a_new
    return a, b, c, d


def _section(num: np.ndarray, den: np.ndarray):
    """Controllable canonical form of num/den (same length, den monic)."""
    m = den.size - 1
    a = np.zeros((m, m))
    a[0] = -den[1:]
    a[np.arange(1, m), np.arange(m - 1)] = 1.0
    b = np.zeros((m, 1))
    b[0, 0] = 1.0
    c = (num[1:] - num[0] * den[1:])[None, :]
    return a, b, c, np.array([[num[0]]])


def _groups(roots: np.ndarray) -> tuple[list, list]:
    """Real roots and conjugate pairs (each pair as one array of two)."""
    real = [np.array([r.real]) for r in roots if abs(r.imag) <= 1e-12 * max(1.0, abs(r))]
    pairs = [np.array([r, np.conj(r)]) for r in roots if r.imag > 1e-12 * max(1.0, abs(r))]
    return real, pairs


def _sections(zeros: np.ndarray, poles: np.ndarray):
    """(zeros, poles) of each section: pairs with pairs, real with real, then what
    is left (a complex zero pair with two real poles; poles alone)."""
    zr, zc = _groups(np.asarray(zeros, complex))
    pr, pc = _groups(np.asarray(poles, complex))
    out = []
    while pc and zc:
        out.append((zc.pop(), pc.pop()))
    while zc:  # a zero pair needs two real poles (the design is proper)
        out.append((zc.pop(), np.concatenate([pr.pop(), pr.pop()])))
    while pc:
        z = np.concatenate([zr.pop() for _ in range(min(2, len(zr)))]) if zr else np.zeros(0)
        out.append((z, pc.pop()))
    while pr:
        out.append((zr.pop() if zr else np.zeros(0), pr.pop()))
    return out
