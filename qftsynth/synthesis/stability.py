"""Closed-loop stability of the stability plants under a controller G.

A stability plant is the (num, den, cancel) of a plant whose closed loop must be
stable (``cancel``: the s factors cancelled in L = P·G), or a measured
:class:`~qftsynth.lti.nyquist.NyquistPlant`. For the NLPs: the Routh conditions
of each characteristic polynomial as casadi expressions in G's parameters,
frequency-shifted and scaled (:func:`routh_sx`). Afterwards: the exact checks,
on the roots or by the Nyquist criterion (:func:`entry_stable`,
:func:`stable_gains`).

Takes: a Parametrization (or a ZPK) and the stability plants.  Returns: casadi
expressions, verdicts.

References
----------
Routh, E. J. (1877). A Treatise on the Stability of a Given State of Motion.
"""

from __future__ import annotations

import math

import numpy as np

from ..lti.nyquist import NyquistPlant
from ..lti.tf import ZPK
from .parametrization import Parametrization, polymul_sx

__all__ = ["routh_sx", "routh_first_column", "shifted_poly", "entry_stable", "entry_hint",
           "stable_gains"]


def shifted_poly(coeffs: list, sigma: float) -> list:
    """Coefficients of q(s) = p(s − σ): q Hurwitz ⇔ every root of p has Re < −σ."""
    if sigma == 0.0:
        return coeffs
    n = len(coeffs) - 1
    out = [0.0] * (n + 1)
    for i, c in enumerate(coeffs):
        m = n - i  # c·(s − σ)^m
        for k in range(m + 1):
            out[n - k] = out[n - k] + c * math.comb(m, k) * (-sigma) ** (m - k)
    return out


def routh_first_column(coeffs: list) -> list:
    """Routh array first column (entries after the first) of a polynomial given
    by symbolic coefficients (descending). Stable iff all are > 0 (with c0 > 0)."""
    n = len(coeffs) - 1
    if n <= 0:
        return []
    row0 = list(coeffs[0::2])
    row1 = list(coeffs[1::2])
    width = len(row0)
    row1 += [0.0] * (width - len(row1))
    out = [row1[0]]
    prev, cur = row0, row1
    for _ in range(n - 1):
        if isinstance(cur[0], int | float) and cur[0] == 0:
            # a numeric zero pivot: the polynomial is not Hurwitz (a Hurwitz
            # polynomial's first column is > 0 throughout); the rest says so
            # instead of dividing by zero
            return out + [-1.0] * (n - len(out))
        nxt = []
        for j in range(width - 1):
            nxt.append((cur[0] * prev[j + 1] - prev[0] * cur[j + 1]) / cur[0])
        nxt.append(0.0)
        out.append(nxt[0])
        prev, cur = cur, nxt
    return out


def routh_sx(param: Parametrization, xs, sign, stability_polys: list, shift: float,
             scale_hint: list[float]) -> list:
    """Routh first-column entries (all must be > 0) of each plant's closed-loop
    characteristic polynomial, frequency-shifted by ``shift`` and scaled by the
    plant's ``scale_hint`` (geometric mean root magnitude at the start)."""
    routh = []
    gnum, gden = param.controller_polys_sx(xs, sign=sign)
    n_int = param.structure.integrators
    for k, entry in enumerate(stability_polys):
        if isinstance(entry, NyquistPlant):  # measured: no polynomial, checked afterwards
            continue
        pn, pd, cancel = entry
        # char = pd·s^n_int·gden + pn·gnum, with s^cancel divided out
        den_l = polymul_sx([float(c) for c in pd], gden + [0.0] * n_int)
        num_l = polymul_sx([float(c) for c in pn], gnum)
        width = max(len(den_l), len(num_l))
        den_l = [0.0] * (width - len(den_l)) + den_l
        num_l = [0.0] * (width - len(num_l)) + num_l
        char = [a + b for a, b in zip(den_l, num_l, strict=True)]
        if cancel:
            char = char[:-cancel]
        while len(char) > 1 and isinstance(char[0], float) and char[0] == 0.0:
            char = char[1:]
        char = shifted_poly(char, shift)
        ws = scale_hint[k] if k < len(scale_hint) else 1.0
        scaled = [c / ws ** i for i, c in enumerate(char)]
        lead = scaled[0]
        scaled = [c / lead for c in scaled]
        routh += routh_first_column(scaled)
    return routh


def _loop_polys(g: ZPK, pn: np.ndarray, pd: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(numerator, denominator, characteristic polynomial) of L = P·G, equal lengths."""
    from ..lti.tf import polymul_rows

    gn, gd = g.num_den()
    nl = polymul_rows(pn[None, :], gn)[0]
    dl = polymul_rows(pd[None, :], gd)[0]
    width = max(nl.size, dl.size)
    nl = np.pad(nl, (width - nl.size, 0))
    dl = np.pad(dl, (width - dl.size, 0))
    return nl, dl, nl + dl


def entry_stable(g: ZPK, entry) -> bool:
    """One stability plant's closed loop under G: roots of the characteristic
    polynomial for (num, den, cancel), the Nyquist verdict for a measured plant."""
    if isinstance(entry, NyquistPlant):
        return entry.stable(g)
    return _nominal_stable(g, entry[0], entry[1])


def entry_hint(g: ZPK, entry) -> float:
    """The Routh scaling of one stability plant's closed loop under G (the geometric
    mean of its root magnitudes; 1 for a measured plant, which has no Routh rows)."""
    return 1.0 if isinstance(entry, NyquistPlant) else _scale_hint(g, entry[0], entry[1])


def _nominal_stable(g: ZPK, pn: np.ndarray, pd: np.ndarray) -> bool:
    from ..lti.poly import batched_roots

    nl, dl, char = _loop_polys(g, pn, pd)
    # cancel exact s factors common to the loop
    k = 0
    while k < char.size - 1 and nl[-1 - k] == 0.0 and dl[-1 - k] == 0.0:
        k += 1
    char = char[:char.size - k] if k else char
    roots = batched_roots(char[None, :])[0]
    return bool(roots.size == 0 or np.all(roots.real < -1e-9 * np.maximum(1.0, np.abs(roots))))


def _scale_hint(g: ZPK, pn: np.ndarray, pd: np.ndarray) -> float:
    """Geometric mean of the closed-loop root magnitudes at a start (for Routh scaling)."""
    char = _loop_polys(g, pn, pd)[2]
    nz = np.flatnonzero(char)
    if nz.size < 2:
        return 1.0
    first, last = nz[0], nz[-1]
    deg = last - first
    if deg <= 0:
        return 1.0
    return float(abs(char[last] / char[first]) ** (1.0 / deg))


def stable_gains(g: ZPK, plant: tuple[np.ndarray, np.ndarray, int], log_gains: np.ndarray
                 ) -> np.ndarray:
    """Nominal closed-loop stability of sign·10^lk·G/|gain| for each lk (batched roots;
    the Nyquist verdict for a measured plant)."""
    from ..lti.poly import batched_roots

    if isinstance(plant, NyquistPlant):
        return plant.stable_gains(g, log_gains)
    pn, pd, cancel = plant
    nl, dl, _ = _loop_polys(ZPK(np.sign(g.gain), g.zeros, g.poles), pn, pd)
    chars = dl[None, :] + (10.0 ** log_gains)[:, None] * nl[None, :]
    if cancel:
        chars = chars[:, :-cancel]
    out = np.zeros(log_gains.size, dtype=bool)
    for i, r in enumerate(batched_roots(chars)):
        out[i] = r.size == 0 or bool(np.all(r.real < -1e-9 * np.maximum(1.0, np.abs(r))))
    return out
