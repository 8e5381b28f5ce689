"""Plant matrices: uncertain multivariable plant families (CONTRACT §8).

A :class:`MatrixPlant` is an n_out × n_in plant whose every entry (i, j), from
input j to output i, is a SISO family of the same parameters: an
:class:`~qftsynth.model.plant.ExpressionPlant` (:class:`TransferMatrixPlant`:
coefficients as expressions, a common denominator or one per entry, a delay
per entry) or the channel of one state-space model
(:class:`StateSpaceMatrixPlant`: A, B, C, D of expressions, one delay for all
inputs). Parameters, lets, sampling and every check of an entry are the SISO
families' own; this module adds the matrix around them:

* :meth:`MatrixPlant.response`: P(jω) for many parameter rows at once, shape
  (n_plants, n_freq, n_out, n_in);
* :meth:`MatrixPlant.realization`: a minimal state-space realization of each
  row (delays as Padé approximants), for the closed-loop eigenvalues and step
  responses of a multi-loop check: the transfer matrix is never turned into
  determinants of polynomial matrices.

Takes: matrices of expressions, parameter rows.  Returns: complex arrays and
:class:`~qftsynth.model.statespace.BatchSS` stacks.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from ..errors import SpecError
from ..lti.minreal import minimal_batch
from ..lti.poly import companion, pade_coefficients
from ..lti.steps import balance
from .plant import ExpressionPlant, Parameter, ParameterFamily, PlantFamily
from .statespace import BatchSS, StateSpacePlant, series

__all__ = ["MatrixPlant", "TransferMatrixPlant", "StateSpaceMatrixPlant", "MAX_LOOPS"]

#: the largest plant matrix (n × n) a multi-loop problem may have
MAX_LOOPS = 4


class MatrixPlant(ParameterFamily):
    """Base class: an n_out × n_in plant family of SISO entries over one parameter set.

    Attributes
    ----------
    parameters : tuple of Parameter
    entries : tuple of tuples of PlantFamily
        ``entries[i][j]`` is the SISO family from input j to output i.
    """

    parameters: tuple[Parameter, ...]
    entries: tuple[tuple[PlantFamily, ...], ...]

    def cases(self) -> None:
        """A plant matrix is a family over a parameter box (no measured cases)."""
        return None

    def measured_omega(self) -> None:
        return None

    # -- the matrix ----------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(n_out, n_in)"""
        return len(self.entries), len(self.entries[0])

    def entry(self, i: int, j: int) -> PlantFamily:
        """The SISO family of entry (i, j) (zero-based), from input j to output i."""
        return self.entries[i][j]

    def response(self, values: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """P(jω) for parameter rows ``values`` (n, n_parameters) at ``omega`` (n_freq,)
        [rad/s]: complex, shape (n, n_freq, n_out, n_in) (inf at an exact pole on jω)."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        omega = np.asarray(omega, dtype=float).reshape(-1)
        n_out, n_in = self.shape
        out = np.empty((values.shape[0], omega.size, n_out, n_in), complex)
        for i in range(n_out):
            for j in range(n_in):
                resp = self.entries[i][j].response(values, omega)
                with np.errstate(divide="ignore", invalid="ignore"):
                    out[:, :, i, j] = resp.num / resp.den
        return out

    def delays(self, values: np.ndarray) -> np.ndarray:
        """Delay [s] of each entry, shape (n, n_out, n_in)."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        n_out, n_in = self.shape
        out = np.zeros((values.shape[0], n_out, n_in))
        for i in range(n_out):
            for j in range(n_in):
                out[:, i, j] = self.entries[i][j].delays(values)
        return out

    def validate(self, values: np.ndarray) -> None:
        """Every entry's own checks (finite, proper, delay >= 0) at every row; the
        message names the entry, counted from 1."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        for i, row in enumerate(self.entries):
            for j, entry in enumerate(row):
                if self.is_zero(i, j):
                    continue
                try:
                    entry.validate(values)
                except SpecError as exc:
                    raise SpecError(f"entry ({i + 1}, {j + 1}): {exc.message}",
                                    table=exc.table or "plant", key=exc.key) from None

    def is_zero(self, i: int, j: int) -> bool:
        """Entry (i, j) is identically zero (no path from input j to output i)."""
        return False

    def realization(self, values: np.ndarray, pade_order: int
                    ) -> list[tuple[np.ndarray, BatchSS]]:
        """A state-space realization of each row (delays as Padé approximants of
        ``pade_order``), inputs and outputs as P's: (rows, stack) per state count.
        A transfer matrix is realized minimally; a state-space plant as given."""
        raise NotImplementedError


class TransferMatrixPlant(MatrixPlant):
    """Plant matrix whose entries are transfer functions with expression coefficients.

    Parameters
    ----------
    num : n_out × n_in nested sequence of coefficient lists
        ``num[i][j]``: the numerator of entry (i, j) in descending powers of s.
    den : a coefficient list (one common denominator), or an n_out × n_in nested
        sequence of coefficient lists (one per entry)
    parameters : sequence of Parameter
    let : mapping of name -> expression, optional
    delay : number or expression, or an n_out × n_in matrix of them, optional
        e^{-s·delay} on every entry, or on each entry its own.

    A shape error (ragged rows, den or delay not matching num) raises
    :class:`~qftsynth.errors.SpecError` naming the key; an entry's own errors
    name the entry (1-based) and its key.
    """

    def __init__(self, num: Sequence, den: Sequence, parameters: Sequence[Parameter], *,
                 let: Mapping[str, object] | None = None, delay: object = 0.0) -> None:
        n_out, n_in = _matrix_shape(num, "num", "a matrix of coefficient lists, e.g. "
                                    '[[["a"], ["1"]], [["1"], ["8"]]]')
        common = _is_coefficient_list(den)
        if not common and _matrix_shape(den, "den", "one coefficient list or a matrix of "
                                        "them") != (n_out, n_in):
            raise SpecError(f"den is {_shape_text(den)}, num is {n_out}×{n_in}: give one "
                            "coefficient list (a common denominator) or a matrix of the "
                            "num's shape", table="plant", key="den")
        delays = _delay_matrix(delay, n_out, n_in)
        self.parameters = tuple(parameters)
        self.common_denominator = common
        rows = []
        for i in range(n_out):
            row = []
            for j in range(n_in):
                d = den if common else den[i][j]
                try:
                    row.append(ExpressionPlant(num[i][j], d, parameters, let=let,
                                               delay=delays[i][j]))
                except SpecError as exc:
                    raise SpecError(f"entry ({i + 1}, {j + 1}): {exc.message}",
                                    table="plant", key=exc.key) from None
            rows.append(tuple(row))
        self.entries = tuple(rows)
        # the entries that share one companion block of a column: same denominator
        # and delay text (the staircase of realization() removes any other copy)
        self._blocks = [_column_blocks(self.entries, j) for j in range(n_in)]

    def is_zero(self, i: int, j: int) -> bool:
        return all(e.is_constant and float(e.evaluate({})) == 0.0
                   for e in self.entries[i][j].num)

    def realization(self, values: np.ndarray, pade_order: int
                    ) -> list[tuple[np.ndarray, BatchSS]]:
        values = np.atleast_2d(np.asarray(values, dtype=float))
        n_out, n_in = self.shape
        polys = [[self.entries[i][j].polynomials(values) for j in range(n_in)]
                 for i in range(n_out)]
        delays = self.delays(values)
        # rows with the same degrees, zero entries and delays share one batched build
        keys = [_degrees(polys[i][j][1]) * 4 + 2 * _nonzero(polys[i][j][0])
                + (delays[:, i, j] > 0) for i in range(n_out) for j in range(n_in)]
        _, group = np.unique(np.stack(keys, axis=1), axis=0, return_inverse=True)
        found = []
        for g in np.unique(group):
            rows = np.flatnonzero(group.reshape(-1) == g)
            parts = []
            for j in range(n_in):
                for outputs in self._blocks[j]:
                    block = _entry_block(polys, delays, outputs, j, rows, pade_order, n_out)
                    if block is not None:
                        parts.append((j, block))
            a, b, c, d = _assemble(parts, rows.size, n_out, n_in)
            for sub, mats in minimal_batch(a, b, c, d):
                found.append((rows[sub], BatchSS(*mats)))
        return _merge(found)


class StateSpaceMatrixPlant(MatrixPlant):
    """Plant matrix ẋ = A x + B u, y = C x + D u (u: n_in inputs, y: n_out outputs),
    entries expressions over the parameters; ``delay`` (one number or expression)
    delays every input.

    Each entry (i, j) is the :class:`~qftsynth.model.statespace.StateSpacePlant`
    (A, B[:, j], C[i, :], D[i, j]), so that its response, validation and errors are
    the SISO family's; the closed loop uses the matrices as given (the model is
    the plant's own realization, never reduced).
    """

    def __init__(self, A: Sequence, B: Sequence, C: Sequence, D: Sequence | None,
                 parameters: Sequence[Parameter], *, let: Mapping[str, object] | None = None,
                 delay: object = 0.0) -> None:
        for key, value in (("A", A), ("B", B), ("C", C), ("D", D)):
            if value is not None:
                _matrix_shape(value, key, "a matrix as a list of rows")
        nx = len(A)
        if not B or len(B) != nx:
            raise SpecError(f"B must have one row per state of A ({nx}), got "
                            f"{_shape_text(B)}", table="plant", key="B")
        n_in, n_out = len(B[0]), len(C)
        if len(C[0]) != nx:
            raise SpecError(f"C must be n_out×{nx} (one entry per state of A in each row), "
                            f"got {_shape_text(C)}", table="plant", key="C")
        if D is None:
            D = [[0.0] * n_in for _ in range(n_out)]
        elif (len(D), len(D[0])) != (n_out, n_in):
            raise SpecError(f"D must be {n_out}×{n_in} (outputs of C × inputs of B), got "
                            f"{_shape_text(D)}", table="plant", key="D")
        if isinstance(delay, list):
            raise SpecError("a state-space plant matrix takes one delay for every input (a "
                            "number or an expression); give delays per entry with num and "
                            "den", table="plant", key="delay")
        self.parameters = tuple(parameters)
        self.n_states = nx
        rows = []
        for i in range(n_out):
            row = []
            for j in range(n_in):
                try:
                    row.append(StateSpacePlant(A, [[r[j]] for r in B], [C[i]], [[D[i][j]]],
                                               parameters, let=let, delay=delay))
                except SpecError as exc:
                    raise SpecError(f"entry ({i + 1}, {j + 1}): {exc.message}",
                                    table="plant", key=exc.key) from None
            rows.append(tuple(row))
        self.entries = tuple(rows)

    def matrices(self, values: np.ndarray) -> BatchSS:
        """(A, B, C, D) of every row, delay not included."""
        n_out, n_in = self.shape
        first = self.entries[0][0].state_space(values)
        a = first[0]
        b = np.concatenate([self.entries[0][j].state_space(values)[1]
                            for j in range(n_in)], axis=2)
        c = np.concatenate([self.entries[i][0].state_space(values)[2]
                            for i in range(n_out)], axis=1)
        d = np.zeros((a.shape[0], n_out, n_in))
        for i in range(n_out):
            for j in range(n_in):
                d[:, i, j] = self.entries[i][j].state_space(values)[3][:, 0, 0]
        return BatchSS(a, b, c, d)

    def realization(self, values: np.ndarray, pade_order: int
                    ) -> list[tuple[np.ndarray, BatchSS]]:
        values = np.atleast_2d(np.asarray(values, dtype=float))
        plant = self.matrices(values)
        delay = self.entries[0][0].delays(values)
        out = []
        for rows in (np.flatnonzero(delay <= 0), np.flatnonzero(delay > 0)):
            if rows.size:
                sys = plant.take(rows)
                if delay[rows[0]] > 0:
                    sys = series(_input_delays(delay[rows], pade_order, self.shape[1]), sys)
                out.append((rows, sys))
        return out


def _merge(found: list[tuple[np.ndarray, BatchSS]]) -> list[tuple[np.ndarray, BatchSS]]:
    """Stacks of one state count merged: (rows, stack) per count, rows ascending."""
    out = []
    for size in sorted({sys.n_states for _, sys in found}):
        parts = [(r, sys) for r, sys in found if sys.n_states == size]
        rows = np.concatenate([r for r, _ in parts])
        order = np.argsort(rows, kind="stable")
        out.append((rows[order], BatchSS(*(np.concatenate([getattr(sys, f) for _, sys in parts])
                                           [order] for f in ("a", "b", "c", "d")))))
    return out


def _degrees(coeffs: np.ndarray) -> np.ndarray:
    """Effective degree of each row (-1 for a zero row)."""
    nonzero = coeffs != 0.0
    deg = coeffs.shape[1] - 1 - np.argmax(nonzero, axis=1)
    return np.where(nonzero.any(axis=1), deg, -1)


def _nonzero(coeffs: np.ndarray) -> np.ndarray:
    return np.any(coeffs != 0.0, axis=1).astype(int)


# -- shapes --------------------------------------------------------------------------

def _is_coefficient_list(value: object) -> bool:
    return isinstance(value, list | tuple) and bool(value) and \
        all(not isinstance(v, list | tuple) for v in value)


def _shape_text(value: object) -> str:
    if not isinstance(value, list | tuple) or not value:
        return "empty" if isinstance(value, list | tuple) else type(value).__name__
    widths = {len(r) if isinstance(r, list | tuple) else -1 for r in value}
    if len(widths) == 1 and -1 not in widths:
        return f"{len(value)}×{widths.pop()}"
    return f"a list of {len(value)} rows of different lengths"


def _matrix_shape(value: object, key: str, expected: str) -> tuple[int, int]:
    """(rows, columns) of a matrix given as a list of equally long rows."""
    if not isinstance(value, list | tuple) or not value or \
            not all(isinstance(r, list | tuple) and r for r in value):
        raise SpecError(f"expected {expected}", table="plant", key=key)
    widths = [len(r) for r in value]
    for i, w in enumerate(widths):
        if w != widths[0]:
            raise SpecError(f"row {i + 1} has {w} entries, row 1 has {widths[0]}: every row "
                            "of a matrix needs the same length", table="plant", key=key)
    return len(value), widths[0]


def _delay_matrix(delay: object, n_out: int, n_in: int) -> list[list[object]]:
    if not isinstance(delay, list | tuple):
        return [[delay] * n_in for _ in range(n_out)]
    shape = _matrix_shape(delay, "delay", f"a number, an expression or a {n_out}×{n_in} "
                          "matrix of them")
    if shape != (n_out, n_in):
        raise SpecError(f"delay is {shape[0]}×{shape[1]}, the plant {n_out}×{n_in}",
                        table="plant", key="delay")
    return [list(r) for r in delay]


# -- the realization of a transfer matrix ----------------------------------------------

def _column_blocks(entries, j: int) -> list[list[int]]:
    """The outputs of column j grouped by (denominator, delay) text."""
    groups: dict[tuple, list[int]] = {}
    for i, row in enumerate(entries):
        e = row[j]
        key = (tuple(x.text for x in e.den), e.delay.text)
        groups.setdefault(key, []).append(i)
    return list(groups.values())


def _entry_block(polys, delays, outputs: list[int], j: int, rows: np.ndarray, order: int,
                 n_out: int) -> BatchSS | None:
    """One block of column j for the plant rows ``rows`` (of one degree signature): the
    entries ``outputs``, which share one denominator and delay, as a controllable
    companion form with one output per entry (the rows of P, zero elsewhere), behind
    the delay's Padé approximant (a balanced block in series); None when they are
    all zero."""
    den = polys[outputs[0]][j][1][rows]
    m = int(_degrees(den[:1])[0])
    den = den[:, den.shape[1] - 1 - m:]
    lead = den[:, :1]
    nums = {i: polys[i][j][0][rows] for i in outputs}
    nums = {i: v for i, v in nums.items() if np.any(v[0] != 0.0)}
    if not nums:
        return None
    k = rows.size
    c = np.zeros((k, n_out, m))
    d = np.zeros((k, n_out, 1))
    for i, num in nums.items():
        if num.shape[1] > m + 1:  # (a proper entry: its extra leading coefficients are 0)
            num = num[:, num.shape[1] - m - 1:]
        num = np.pad(num, ((0, 0), (m + 1 - num.shape[1], 0))) / lead
        d[:, i, 0] = num[:, 0]
        c[:, i] = num[:, 1:] - num[:, :1] * den[:, 1:] / lead
    a = companion(den) if m else np.zeros((k, 0, 0))
    b = np.zeros((k, m, 1))
    if m:
        b[:, 0, 0] = 1.0
    block = BatchSS(a, b, c, d)
    tau = delays[rows, outputs[0], j]
    return series(_input_delays(tau, order, 1), block) if tau[0] > 0 else block


def _assemble(parts: list[tuple[int, BatchSS]], k: int, n_out: int, n_in: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Block-diagonal A, B (each block fed by its input j), C and the summed D of k rows."""
    n = sum(blk.n_states for _, blk in parts)
    a = np.zeros((k, n, n))
    b = np.zeros((k, n, n_in))
    c = np.zeros((k, n_out, n))
    d = np.zeros((k, n_out, n_in))
    at = 0
    for j, blk in parts:
        m = blk.n_states
        a[:, at:at + m, at:at + m] = blk.a
        b[:, at:at + m, j] = blk.b[:, :, 0]
        c[:, :, at:at + m] = blk.c
        d[:, :, j] += blk.d[:, :, 0]
        at += m
    return a, b, c, d


def _input_delays(tau: np.ndarray, order: int, n_in: int) -> BatchSS:
    """e^{-s·tau} on each of n_in channels, as Padé approximants (block diagonal,
    balanced), one row per tau (every tau > 0)."""
    pn, pd = pade_coefficients(np.asarray(tau, float), order)
    num, den = pn / pd[:, :1], pd / pd[:, :1]
    a1 = companion(den)
    b1 = np.zeros((tau.size, order, 1))
    b1[:, 0, 0] = 1.0
    c1 = (num[:, 1:] - num[:, :1] * den[:, 1:])[:, None, :]
    a1, b1, c1 = balance(a1, b1, c1)
    eye = np.eye(n_in)
    a = np.einsum("ij,nkl->nikjl", eye, a1).reshape(tau.size, n_in * order, n_in * order)
    b = np.einsum("ij,nkl->nikjl", eye, b1).reshape(tau.size, n_in * order, n_in)
    c = np.einsum("ij,nkl->nikjl", eye, c1).reshape(tau.size, n_in, n_in * order)
    d = eye[None] * num[:, :1, None]
    return BatchSS(a, b, c, d)
