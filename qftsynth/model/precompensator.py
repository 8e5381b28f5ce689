"""A decoupling pre-compensator for a multi-loop problem: the non-diagonal controller
G = Gα·diag(g_1 … g_n) of Garcia-Sanz's method 2, reduced to a diagonal design on the
extended plant P·Gα.

With G = Gα·Gβ, Gβ = diag(g), the loop P·G = (P·Gα)·Gβ: the output sensitivity
S = (I + P·G)⁻¹, T = I − S, T·F and the closed loop's poles are those of the extended
plant P·Gα closed by Gβ, exactly. So a problem whose specs are on S, T and T·F
(``stability``, ``output_disturbance``, ``tracking``, ``coupling``) is the same
problem on :class:`CompensatedPlant` with a diagonal controller, which the
sequential design solves and the multi-loop check certifies (S·P and G·S are not
the extended plant's: a pre-compensator with those specs is refused).

Gα is given (numbers, data) or :func:`dc_inverse`: the nominal plant's inverse at
DC with its diagonal scaled to 1, Π(0)·diag(π_ii(0))⁻¹, which makes the nominal
extended plant diagonal at DC and keeps g_i the diagonal of G.

Takes: a MatrixPlant and Gα (a matrix of ZPK).  Returns: MatrixPlant, MultiLoopProblem.

References
----------
Garcia-Sanz, M. (2017). Robust Control Engineering: Practical QFT Solutions. CRC
Press, ch. 8 (non-diagonal MIMO QFT, method 2: a pre-compensator Gα, then a
diagonal sequential design on P·Gα).
Garcia-Sanz, M., Egaña, I., Barreras, M. (2005). Design of quantitative feedback
theory non-diagonal controllers for use in uncertain multiple-input
multiple-output systems. IEE Proc. Control Theory Appl. 152(2), 177-187.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..errors import SpecError
from ..lti.minreal import minimal_batch
from ..lti.tf import ZPK, zpk_product
from .mimo import MatrixPlant
from .statespace import BatchSS, realize_zpk, series

__all__ = ["CompensatedPlant", "dc_inverse", "compensated_problem", "realize_matrix",
           "matrix_response", "controller_matrix", "precompensated", "precompensator_note"]


def matrix_response(galpha: tuple[tuple[ZPK, ...], ...], omega: np.ndarray) -> np.ndarray:
    """Gα(jω), shape (n_freq, n, n)."""
    omega = np.asarray(omega, dtype=float).reshape(-1)
    n = len(galpha)
    out = np.empty((omega.size, n, n), complex)
    for i in range(n):
        for j in range(n):
            out[:, i, j] = galpha[i][j].freqresp(omega)
    return out


def realize_matrix(galpha: tuple[tuple[ZPK, ...], ...]) -> BatchSS:
    """A minimal state-space realization (a stack of one) of the n × n matrix of
    proper ZPK ``galpha``: every entry's cascade realization side by side, reduced."""
    n = len(galpha)
    parts = [[realize_zpk(galpha[i][j]) for j in range(n)] for i in range(n)]
    size = sum(p.n_states for row in parts for p in row)
    a = np.zeros((1, size, size))
    b = np.zeros((1, size, n))
    c = np.zeros((1, n, size))
    d = np.zeros((1, n, n))
    x = 0
    for i in range(n):
        for j in range(n):
            p = parts[i][j]
            m = p.n_states
            a[0, x:x + m, x:x + m] = p.a[0]
            b[0, x:x + m, j] = p.b[0, :, 0]
            c[0, i, x:x + m] = p.c[0, 0]
            d[0, i, j] = p.d[0, 0, 0]
            x += m
    if size == 0:
        return BatchSS(a, b, c, d)
    (_, mats), = minimal_batch(a, b, c, d)
    return BatchSS(*mats)


class CompensatedPlant(MatrixPlant):
    """The extended plant P·Gα of a plant matrix P and a fixed pre-compensator Gα.

    Its response is P(jω)·Gα(jω) per parameter row, its realization Gα's in series
    before P's (then made minimal); parameters and lets are P's (``entries`` are P's
    own, for the names their expressions read: an entry of P·Gα is a sum of them).
    """

    def __init__(self, plant: MatrixPlant, galpha: tuple[tuple[ZPK, ...], ...]) -> None:
        n_out, n_in = plant.shape
        if len(galpha) != n_in or any(len(row) != n_in for row in galpha):
            raise SpecError(f"the pre-compensator must be {n_in}×{n_in} (the plant's "
                            "inputs)", table="loops", key="precompensator")
        for i, row in enumerate(galpha):
            for j, g in enumerate(row):
                if not g.is_proper:
                    raise SpecError(f"entry ({i + 1}, {j + 1}) of the pre-compensator is "
                                    "improper (more zeros than poles)", table="loops",
                                    key="precompensator")
        self.base = plant
        self.galpha = tuple(tuple(row) for row in galpha)
        self.parameters = plant.parameters
        self.entries = plant.entries
        self._alpha_ss = realize_matrix(self.galpha)

    def entry(self, i: int, j: int):
        raise NotImplementedError("an entry of P·Gα is a sum of the plant's entries; use "
                                  "response()")

    def response(self, values: np.ndarray, omega: np.ndarray) -> np.ndarray:
        p = self.base.response(values, omega)
        alpha = matrix_response(self.galpha, omega)
        with np.errstate(invalid="ignore"):
            return p @ alpha[None]

    def delays(self, values: np.ndarray) -> np.ndarray:
        """The largest delay of the plant's entries each entry of P·Gα sums over."""
        d = self.base.delays(values)
        used = np.array([[g.gain != 0.0 for g in row] for row in self.galpha])
        return np.max(np.where(used[None, None, :, :], d[:, :, :, None], 0.0), axis=2)

    def validate(self, values: np.ndarray) -> None:
        self.base.validate(values)

    def is_zero(self, i: int, j: int) -> bool:
        return all(self.base.is_zero(i, k) or self.galpha[k][j].gain == 0.0
                   for k in range(self.shape[1]))

    def realization(self, values: np.ndarray, pade_order: int
                    ) -> list[tuple[np.ndarray, BatchSS]]:
        out = []
        for rows, plant in self.base.realization(values, pade_order):
            joined = series(self._alpha_ss, plant)
            for sub, mats in minimal_batch(joined.a, joined.b, joined.c, joined.d):
                out.append((rows[sub], BatchSS(*mats)))
        return out


def dc_inverse(plant: MatrixPlant) -> tuple[tuple[ZPK, ...], ...]:
    """Gα = Π·diag(π_ii)⁻¹, Π the inverse of the nominal plant's DC gain: static, unit
    diagonal, and the nominal extended plant P(0)·Gα diagonal.

    Raises SpecError (naming ``[loops] precompensator``) when the nominal DC gain is
    not finite (an integrating plant) or singular.
    """
    p0 = plant.response(plant.nominal_values()[None, :], np.zeros(1))[0, 0]
    if not np.all(np.isfinite(p0)):
        raise SpecError("\"dc_inverse\" needs a finite DC gain of the nominal plant (an "
                        "entry has a pole at s = 0): give the pre-compensator as a matrix",
                        table="loops", key="precompensator")
    p0 = np.real(p0)
    if np.linalg.cond(p0) > 1e12:
        raise SpecError("the nominal plant's DC gain is singular: no \"dc_inverse\" "
                        "pre-compensator; give it as a matrix", table="loops",
                        key="precompensator")
    pi = np.linalg.inv(p0)
    if np.any(np.abs(np.diag(pi)) < 1e-12 * np.abs(pi).max()):
        raise SpecError("a diagonal entry of the inverse DC gain is zero: \"dc_inverse\" "
                        "cannot scale it to 1; give the pre-compensator as a matrix",
                        table="loops", key="precompensator")
    alpha = pi / np.diag(pi)[None, :]
    n = alpha.shape[0]
    return tuple(tuple(ZPK.constant(float(alpha[i, j])) for j in range(n)) for i in range(n))


def compensated_problem(problem, galpha: tuple[tuple[ZPK, ...], ...] | None = None):
    """The multi-loop problem of the diagonal part Gβ: the plant P·Gα (``galpha``, or
    the problem's own pre-compensator), no pre-compensator, every spec as given (a
    problem with a pre-compensator has specs on S, T and T·F only, which P·Gα with
    Gβ shares with P with Gα·Gβ)."""
    galpha = problem.precompensator if galpha is None else galpha
    problem = replace(problem, precompensator=galpha)  # (its checks: specs, shape)
    return replace(problem, plant=CompensatedPlant(problem.plant, galpha),
                   precompensator=None)


def controller_matrix(galpha: tuple[tuple[ZPK, ...], ...], controllers: tuple[ZPK, ...]
                      ) -> tuple[tuple[ZPK, ...], ...]:
    """G = Gα·diag(g): entry (i, j) is gα_ij·g_j."""
    n = len(controllers)
    return tuple(tuple(ZPK.constant(0.0) if galpha[i][j].gain == 0.0 else
                       zpk_product(galpha[i][j], controllers[j]) for j in range(n))
                 for i in range(n))


def precompensated(problem, design=None):
    """(problem, design) with a pre-compensator reduced: the problem on P·Gα when the
    design (first) or the problem has a Gα, else as given; a problem already on P·Gα
    is returned as it is. The design keeps its ``precompensator`` (design.json writes
    it); everything that checks it reads only its diagonal part on the new plant."""
    if isinstance(problem.plant, CompensatedPlant):
        return problem, design
    galpha = getattr(design, "precompensator", None) if design is not None else None
    galpha = galpha if galpha is not None else problem.precompensator
    if galpha is None:
        return problem, design
    if design is not None and design.precompensator is None:
        design = replace(design, precompensator=galpha)
    return compensated_problem(problem, galpha), design


def precompensator_note(problem) -> str:
    """The report's line on a problem reduced by :func:`precompensated` ("" if not)."""
    if not isinstance(problem.plant, CompensatedPlant):
        return ""
    return ("non-diagonal controller G = Gα·diag(g) (Garcia-Sanz's method 2): checked as "
            "diag(g) on the extended plant P·Gα, whose S, T, T·F and closed-loop poles are "
            "those of P with G; the inputs u of the figures are Gα's inputs")
