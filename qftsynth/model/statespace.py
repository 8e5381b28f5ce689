"""State-space plant families (CONTRACT §7) and the loops they close.

:class:`StateSpacePlant` is a SISO plant ẋ = A x + B u, y = C x + D u whose
matrix entries are safe expressions over the parameters and ``[plant.let]``
names, evaluated for every parameter sample at once (numpy). Its frequency
response is P(jω) = C (jωI − A)⁻¹ B + D per sample, by batched LU solves of
the stacked (jωI − A) x = B (:func:`ss_response`): the matrices are never turned
into polynomials, whose coefficients lose the digits of a lightly damped,
high-order plant (a 20-mode structure's characteristic polynomial has
coefficients spanning dozens of decades).

The loop L = P·G of such a plant is closed in state space too
(:func:`closed_loop`): its poles are the eigenvalues of the closed loop's state
matrix and its step responses come from the same matrices (zero-order-hold exact,
:func:`qftsynth.lti.steps.step_batch_ss`). A plant delay enters the closed loop as its
Padé approximant, realized in state space and put in series with the plant.

Takes: matrices of expressions, parameter rows.  Returns: batched matrices,
responses ``(n_plants, n_freq)``, closed-loop systems.

References
----------
Laub, A. J. (1981). Efficient multivariable frequency response computations.
IEEE Trans. Automat. Control 26(2), 407-408 (frequency responses of state-space
models by solving (jωI − A) x = B rather than through polynomials).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import SpecError
from ..lti.poly import companion, pade_coefficients
from ..lti.steps import balance
from ..lti.tf import ZPK
from .plant import ExpressionFamily, Parameter, PlantResponse, check_finite

__all__ = ["StateSpacePlant", "ss_response", "BatchSS", "with_delay", "closed_loop",
           "ClosedLoop", "realize_zpk", "series", "transfer_polynomials", "MATRIX_KEYS"]

#: the keys of a state-space [plant]; D is optional (default [[0]])
MATRIX_KEYS = ("A", "B", "C", "D")
# complex entries of one stacked (pairs, n_states, n_states) solve
_SOLVE_BLOCK = 1 << 20


class StateSpacePlant(ExpressionFamily):
    """SISO plant family ẋ = A x + B u, y = C x + D u (e^{-s·delay} on top).

    Parameters
    ----------
    A : sequence of n rows of n entries
    B : sequence of n rows of 1 entry (a column)
    C : sequence of 1 row of n entries
    D : sequence of 1 row of 1 entry, optional
        Default [[0]] (a strictly proper plant, the usual case of a physical
        model with a force or voltage input).
    parameters : sequence of Parameter
    let : mapping of name -> expression, optional
        Derived quantities, evaluated in order (as for
        :class:`~qftsynth.ExpressionPlant`).
    delay : float or str, optional
        Time delay [s].

    Each entry is a number or an expression string over the parameters and let
    names. A wrong shape (A not square or empty, B not n×1, C not 1×n, D not
    1×1, rows of different lengths) or a bad expression raises
    :class:`~qftsynth.errors.SpecError` naming the key (``table="plant"``).

    Notes
    -----
    :meth:`polynomials` is None: nothing downstream converts this family to
    transfer-function coefficients. :meth:`state_space` gives the matrices of
    many rows at once; :meth:`response` evaluates P(jω) from them exactly (one LU
    solve per sample and frequency).
    """

    def __init__(self, A: Sequence[Sequence[object]], B: Sequence[Sequence[object]],
                 C: Sequence[Sequence[object]], D: Sequence[Sequence[object]] | None = None,
                 parameters: Sequence[Parameter] = (), *,
                 let: Mapping[str, object] | None = None, delay: object = 0.0) -> None:
        self._names(parameters, let)
        a = _rows(A, "A")
        if not a:
            raise SpecError("A is empty: give the n×n state matrix as a list of n rows "
                            "(n >= 1)", table="plant", key="A")
        n = len(a)
        if len(a[0]) != n:
            raise SpecError(f"A must be square (n×n), got {n}×{len(a[0])}", table="plant",
                            key="A")
        b = _rows(B, "B")
        if _shape(b) != (n, 1):
            raise SpecError(f"B must be {n}×1 (a column, one row per state of A), got "
                            f"{_shape_text(b)}", table="plant", key="B")
        c = _rows(C, "C")
        if _shape(c) != (1, n):
            raise SpecError(f"C must be 1×{n} (one row, one entry per state of A), got "
                            f"{_shape_text(c)}", table="plant", key="C")
        d = [[0.0]] if D is None else _rows(D, "D")
        if _shape(d) != (1, 1):
            raise SpecError(f"D must be 1×1 (SISO: one input, one output), got "
                            f"{_shape_text(d)}", table="plant", key="D")
        self.n_states = n
        self.matrices = {key: tuple(tuple(self._parse(v, f"{key}[{i}][{j}]", key)
                                          for j, v in enumerate(row))
                                    for i, row in enumerate(rows))
                         for key, rows in zip(MATRIX_KEYS, (a, b, c, d), strict=True)}
        self.delay = self._parse(delay, "delay", "delay")

    def _matrix(self, key: str, env: dict, n: int) -> np.ndarray:
        """One matrix for n rows, shape (n, rows, cols): constant entries once,
        the others evaluated over the rows."""
        exprs = self.matrices[key]
        out = np.zeros((n, len(exprs), len(exprs[0])))
        for i, row in enumerate(exprs):
            for j, e in enumerate(row):
                out[:, i, j] = e.evaluate(env if e.names else {})
        return out

    # -- PlantFamily --------------------------------------------------------
    def state_space(self, values: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A (n, nx, nx), B (n, nx, 1), C (n, 1, nx), D (n, 1, 1)) of each row."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        env = self._env(values)
        n = values.shape[0]
        a, b, c, d = (self._matrix(k, env, n) for k in MATRIX_KEYS)
        return a, b, c, d

    def delays(self, values: np.ndarray) -> np.ndarray:
        values = np.atleast_2d(values)
        env = self._env(values)
        return np.broadcast_to(self.delay.evaluate(env), (values.shape[0],)).astype(float)

    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int | None = 1
                 ) -> PlantResponse:
        """P(jω) for parameter rows ``values`` (n, n_parameters) at ``omega`` (n_freq,)
        [rad/s], by :func:`ss_response` (den = 0 where jω is exactly a pole).

        ``n_jobs`` follows joblib (1: this process; -1: every worker of the active
        backend): the matrices are evaluated here and the solves spread over the
        workers in a few large chunks. Results do not depend on ``n_jobs``.
        """
        from joblib import Parallel, delayed, effective_n_jobs

        values = np.atleast_2d(np.asarray(values, dtype=float))
        omega = np.asarray(omega, dtype=float).reshape(-1)
        s = 1j * omega
        n = values.shape[0]
        # rows a few at a time: the matrices of 250,000 samples would not fit
        per = max(1, _SOLVE_BLOCK // max(1, self.n_states ** 2))
        workers = 1 if n_jobs == 1 else max(1, int(effective_n_jobs(n_jobs)))
        if workers > 1:
            per = min(per, max(1, math.ceil(n / (3 * workers))))
        chunks = [slice(i, min(n, i + per)) for i in range(0, n, per)]
        if workers > 1 and len(chunks) > 1:
            parts = Parallel(n_jobs=n_jobs, batch_size=1)(
                delayed(ss_response)(*self.state_space(values[sl]), s) for sl in chunks)
        else:
            parts = [ss_response(*self.state_space(values[sl]), s) for sl in chunks]
        num = np.empty((n, omega.size), complex)
        den = np.empty((n, omega.size), complex)
        for sl, (pn, pd) in zip(chunks, parts, strict=True):
            num[sl], den[sl] = pn, pd
        delay = self.delays(values)
        if np.any(delay != 0.0):
            num = num * np.exp(-s[None, :] * delay[:, None])
        return PlantResponse(num, den)

    def lti(self, values: np.ndarray):
        import control

        a, b, c, d = (m[0] for m in self.state_space(np.atleast_2d(values)[:1]))
        return control.ss(a, b, c, d)

    def validate(self, values: np.ndarray) -> None:
        """Every let, matrix entry and delay finite at every row; delay >= 0."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        env = self._env(values)
        n = values.shape[0]
        self._check_lets(values, env)
        for key in MATRIX_KEYS:
            for i, row in enumerate(self.matrices[key]):
                for j, e in enumerate(row):
                    if e.names:
                        check_finite(np.broadcast_to(e.evaluate(env), (n,)), values,
                                      self.names, f"{key}[{i}][{j}] = {e.text!r}", "plant", key)
        self._check_delay(values)
        nominal = self.state_space(self.nominal_values()[None, :])
        if not np.any(nominal[1]) or not np.any(nominal[2]):
            key = "B" if not np.any(nominal[1]) else "C"
            raise SpecError(f"{key} is zero at the nominal plant: the plant has no "
                            f"{'input' if key == 'B' else 'output'}", table="plant", key=key)


def _rows(value: object, key: str) -> list[list[object]]:
    """A matrix as a list of rows; SpecError for anything that is not a list of
    lists of numbers and strings, or rows of different lengths."""
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise SpecError(f"expected a matrix as a list of rows, e.g. [[\"0\", \"1\"], "
                        f"[\"-k\", \"-c\"]], got {type(value).__name__}", table="plant", key=key)
    rows = []
    for i, row in enumerate(value):
        if not isinstance(row, Sequence) or isinstance(row, str):
            raise SpecError(f"row {i} must be a list of entries, got {type(row).__name__} "
                            "(a matrix is a list of rows: a column is [[b0], [b1], ...])",
                            table="plant", key=key)
        for j, v in enumerate(row):
            if isinstance(v, bool) or not isinstance(v, int | float | str):
                raise SpecError(f"{key}[{i}][{j}] must be a number or an expression string, "
                                f"got {type(v).__name__}", table="plant", key=key)
            if isinstance(v, float) and not math.isfinite(v):
                raise SpecError(f"{key}[{i}][{j}] must be finite, got {v}", table="plant",
                                key=key)
        rows.append(list(row))
    for i, row in enumerate(rows[1:], start=1):
        if len(row) != len(rows[0]):
            raise SpecError(f"row {i} has {len(row)} entries, row 0 has {len(rows[0])}: "
                            "every row of a matrix needs the same length", table="plant",
                            key=key)
    if rows and not rows[0]:
        raise SpecError("rows must not be empty", table="plant", key=key)
    return rows


def _shape(rows: list[list[object]]) -> tuple[int, int]:
    return (len(rows), len(rows[0]) if rows else 0)


def _shape_text(rows: list[list[object]]) -> str:
    return "an empty matrix" if not rows else "{}×{}".format(*_shape(rows))


# -- frequency response -------------------------------------------------------------

def ss_response(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, s: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """C (sI − A)⁻¹ B + D of a stack of SISO systems at s, as (num, den) values.

    Parameters
    ----------
    a, b, c, d : ndarray, shapes (n, nx, nx), (n, nx, 1), (n, 1, nx), (n, 1, 1)
    s : ndarray, shape (m,), complex

    Returns
    -------
    num, den : ndarray, shape (n, m), complex
        num = P(s), den = 1; where sI − A is exactly singular (s is a pole) num = 1,
        den = 0, as the polynomial families give.

    Notes
    -----
    One LU solve per (system, s) pair, the pairs stacked so that numpy's batched
    ``solve`` runs them in one call (blocks of about 2^20 complex entries). No
    transfer-function coefficients are formed.
    """
    a = np.asarray(a, dtype=float)
    n, nx = a.shape[0], a.shape[1]
    s = np.asarray(s, dtype=complex).reshape(-1)
    m = s.size
    num = np.broadcast_to(np.asarray(d, float)[:, 0, 0][:, None], (n, m)).astype(complex)
    den = np.ones((n, m), complex)
    if nx == 0 or n == 0 or m == 0:
        return num, den
    pairs = max(1, _SOLVE_BLOCK // (nx * nx))
    rows_per = max(1, pairs // m)
    cols_per = m if rows_per > 1 else min(m, pairs)
    diag = np.arange(nx)
    for r0 in range(0, n, rows_per):
        rs = slice(r0, min(n, r0 + rows_per))
        for c0 in range(0, m, cols_per):
            cs = slice(c0, min(m, c0 + cols_per))
            mat = np.empty((rs.stop - rs.start, cs.stop - cs.start, nx, nx), complex)
            mat[:] = -a[rs, None]
            mat[..., diag, diag] += s[None, cs, None]
            rhs = np.broadcast_to(b[rs, None].astype(complex), mat.shape[:2] + (nx, 1))
            try:
                x = np.linalg.solve(mat, rhs)
            except np.linalg.LinAlgError:  # an exact pole at some s of the block
                x, singular = _solve_each(mat, rhs)
                den[rs, cs] = np.where(singular, 0.0, 1.0)
            num[rs, cs] += (c[rs, None] @ x)[..., 0, 0]
    num[den == 0] = 1.0
    return num, den


def _solve_each(mat: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve matrix by matrix; (x with zeros where singular, singular mask)."""
    x = np.zeros(rhs.shape, complex)
    singular = np.zeros(mat.shape[:2], bool)
    for idx in np.ndindex(*mat.shape[:2]):
        try:
            x[idx] = np.linalg.solve(mat[idx], rhs[idx])
        except np.linalg.LinAlgError:
            singular[idx] = True
    return x, singular


# -- closed loops -------------------------------------------------------------------

@dataclass(frozen=True)
class BatchSS:
    """A stack of systems of one size: ẋ = A x + B v, w = C x + D v.

    a : (n, nx, nx); b : (n, nx, n_in); c : (n, n_out, nx); d : (n, n_out, n_in).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray

    def __post_init__(self) -> None:
        n, nx = self.a.shape[0], self.a.shape[1]
        if self.a.shape != (n, nx, nx) or self.b.shape[:2] != (n, nx) or \
                self.c.shape[0] != n or self.c.shape[2] != nx or \
                self.d.shape != (n, self.c.shape[1], self.b.shape[2]):
            raise ValueError("BatchSS: inconsistent shapes "
                             f"{self.a.shape}, {self.b.shape}, {self.c.shape}, {self.d.shape}")

    @property
    def n(self) -> int:
        return self.a.shape[0]

    @property
    def n_states(self) -> int:
        return self.a.shape[1]

    def take(self, rows: np.ndarray) -> BatchSS:
        return BatchSS(self.a[rows], self.b[rows], self.c[rows], self.d[rows])

    def channel(self, output: int, input: int) -> BatchSS:
        """The SISO system from input ``input`` to output ``output``."""
        return BatchSS(self.a, self.b[:, :, input:input + 1], self.c[:, output:output + 1],
                       self.d[:, output:output + 1, input:input + 1])

    def poles(self) -> np.ndarray:
        """Eigenvalues of A, shape (n, nx) complex."""
        if self.n_states == 0:
            return np.zeros((self.n, 0), complex)
        return np.linalg.eigvals(self.a)


def realize_zpk(g: ZPK) -> BatchSS:
    """One state-space realization (a stack of one) of a proper ZPK, as a cascade of
    first- and second-order sections (well conditioned for high-gain controllers
    with roots spread over decades, unlike one companion form)."""
    if not g.is_proper:
        raise SpecError(f"the controller has more zeros ({g.zeros.size}) than poles "
                        f"({g.poles.size}); with a state-space plant the closed loop is "
                        "formed in state space and needs a proper controller")
    # the cascade realization is the same algebra in s as in z
    from ..lti.ss import discrete_ss

    a, b, c, d = discrete_ss(g)
    return BatchSS(a[None], b[None], c[None], np.full((1, 1, 1), float(d)))


def series(first: BatchSS, second: BatchSS) -> BatchSS:
    """second ∘ first (the output of ``first`` drives ``second``), SISO, rows
    broadcast (a stack of one against a stack of n)."""
    n = max(first.n, second.n)

    def rows(x: np.ndarray) -> np.ndarray:
        return np.broadcast_to(x, (n,) + x.shape[1:])

    a1, b1, c1, d1 = (rows(x) for x in (first.a, first.b, first.c, first.d))
    a2, b2, c2, d2 = (rows(x) for x in (second.a, second.b, second.c, second.d))
    n1, n2 = a1.shape[1], a2.shape[1]
    a = np.zeros((n, n1 + n2, n1 + n2))
    a[:, :n1, :n1] = a1
    a[:, n1:, :n1] = b2 @ c1
    a[:, n1:, n1:] = a2
    b = np.concatenate([b1, b2 @ d1], axis=1)
    c = np.concatenate([d2 @ c1, c2], axis=2)
    return BatchSS(a, b, c, d2 @ d1)


def with_delay(plant: BatchSS, delay: np.ndarray, order: int) -> BatchSS:
    """The plant rows with e^{-s·delay} as its Padé approximant of ``order`` in
    series at the input (every row's delay > 0)."""
    num, den = pade_coefficients(delay, order)
    lead = den[:, :1]
    num, den = num / lead, den / lead
    a = companion(den)
    b = np.zeros((a.shape[0], order, 1))
    b[:, 0, 0] = 1.0
    c = (num[:, 1:] - num[:, :1] * den[:, 1:])[:, None, :]
    a, b, c = balance(a, b, c)
    return series(BatchSS(a, b, c, num[:, :1, None]), plant)


#: inputs and outputs of :func:`closed_loop`
INPUTS = ("r", "d_out", "d_in")
OUTPUTS = ("y", "u")


@dataclass(frozen=True)
class ClosedLoop:
    """The loop of a plant stack with one controller, negative unity feedback.

    system : BatchSS with inputs (r, d_out, d_in) — reference, output
        disturbance (added to y), input disturbance (added to the plant input) —
        and outputs (y, u) — the measured output and the controller's output. So
        y/r = T, y/d_out = S, y/d_in = PS, u/r = GS.
    well_posed : (n,) bool — 1 + D_p·D_g ≠ 0 (otherwise the row's matrices are nan).
    """

    system: BatchSS
    well_posed: np.ndarray

    def poles(self) -> list[np.ndarray]:
        """Closed-loop poles per row (inf for an ill-posed row)."""
        ev = self.system.poles()
        return [ev[i] if self.well_posed[i] else np.full(1, np.inf + 0j)
                for i in range(ev.shape[0])]

    def step_system(self, output: str, input: str, prefilter: ZPK | None = None) -> BatchSS:
        """The SISO system from ``input`` to ``output``, with F in series in front."""
        sys = self.system.channel(OUTPUTS.index(output), INPUTS.index(input))
        if prefilter is not None:
            sys = series(realize_zpk(prefilter), sys)
        return sys


def closed_loop(plant: BatchSS, g: ZPK) -> ClosedLoop:
    """Close u = G(r − y) around the plant rows (delay already in ``plant``).

    With x = [x_p, x_g], q = 1/(1 + D_p D_g):
    y = q (C_p x_p + D_p C_g x_g + D_p D_g r + d_out + D_p d_in), e = r − y,
    u = C_g x_g + D_g e, ẋ_p = A_p x_p + B_p (u + d_in), ẋ_g = A_g x_g + B_g e.
    """
    gs = realize_zpk(g)
    n = plant.n
    ap, bp, cp, dp = plant.a, plant.b, plant.c, plant.d[:, 0, 0]
    ag, bg, cg, dg = gs.a[0], gs.b[0], gs.c[0], float(gs.d[0, 0, 0])
    npx, ngx = ap.shape[1], ag.shape[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        q = 1.0 / (1.0 + dp * dg)
    well = np.isfinite(q)
    q = np.where(well, q, np.nan)
    cy = np.concatenate([cp[:, 0, :], np.broadcast_to(dp[:, None] * cg[0][None, :],
                                                      (n, ngx))], axis=1) * q[:, None]
    dy = np.stack([dp * dg, np.ones(n), dp], axis=1) * q[:, None]
    ce, de = -cy, np.array([1.0, 0.0, 0.0])[None, :] - dy
    cu = np.concatenate([np.zeros((n, npx)), np.broadcast_to(cg[0], (n, ngx))], axis=1) \
        + dg * ce
    du = dg * de
    a = np.zeros((n, npx + ngx, npx + ngx))
    a[:, :npx, :npx] = ap
    a[:, npx:, npx:] = ag
    a[:, :npx, :] += bp @ cu[:, None, :]
    a[:, npx:, :] += bg[None] @ ce[:, None, :]
    b = np.concatenate([bp @ (du + np.array([0.0, 0.0, 1.0]))[:, None, :],
                        bg[None] @ de[:, None, :]], axis=1)
    c = np.stack([cy, cu], axis=1)
    d = np.stack([dy, du], axis=1)
    return ClosedLoop(BatchSS(a, b, c, d), well)


# -- a polynomial form for the synthesizer's Routh conditions --------------------------

def transfer_polynomials(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(num (n, k), den (n, nx + 1)) of each system, descending powers, from its
    poles (eigenvalues of A), its transmission zeros (the finite generalized
    eigenvalues of the Rosenbrock pencil [[A, B], [C, D]] − s·[[I, 0], [0, 0]]) and
    its gain (matched at one point of the jω axis), never through characteristic-
    polynomial algorithms.

    Only the synthesizer uses this: its NLP imposes nominal stability by Routh
    conditions, which need a polynomial. Templates, bounds, verification, the
    closed-loop poles of the certificate and the step responses use the matrices.
    Roots within 1e-10·max(1, |largest root|) of 0 count as exactly 0 (a plant
    integrator, or a zero at s = 0, is then a trailing zero coefficient).
    """
    import scipy.linalg

    a = np.asarray(a, float)
    n, nx = a.shape[0], a.shape[1]
    rows = []
    for i in range(n):
        poles = np.linalg.eigvals(a[i]) if nx else np.zeros(0, complex)
        pencil = np.block([[a[i], b[i]], [c[i], d[i]]])
        mass = np.zeros_like(pencil)
        mass[:nx, :nx] = np.eye(nx)
        with np.errstate(all="ignore"):
            gen = scipy.linalg.eigvals(pencil, mass)
        scale = max(1.0, float(np.max(np.abs(poles), initial=0.0)))
        zeros = gen[np.isfinite(gen) & (np.abs(gen) < 1e8 * scale)]
        poles = _snap(poles, scale)
        zeros = _snap(zeros, scale)
        # the gain at a point away from every root: s0 on jω beyond the roots' scale
        s0 = np.array([1j * 1.37 * scale])
        value = ss_response(a[i:i + 1], b[i:i + 1], c[i:i + 1], d[i:i + 1], s0)[0][0, 0]
        with np.errstate(all="ignore"):
            gain = value * np.prod(s0[0] - poles) / np.prod(s0[0] - zeros)
        num = np.real(gain) * np.real(np.poly(zeros)) if zeros.size else \
            np.array([np.real(gain)])
        rows.append((np.atleast_1d(num), np.real(np.poly(poles)) if poles.size else
                     np.ones(1)))
    width_n = max(r[0].size for r in rows)
    width_d = max(r[1].size for r in rows)
    num = np.stack([np.pad(r[0], (width_n - r[0].size, 0)) for r in rows])
    den = np.stack([np.pad(r[1], (width_d - r[1].size, 0)) for r in rows])
    return num, den


def _snap(roots: np.ndarray, scale: float) -> np.ndarray:
    """Roots with conjugates made exact and those near 0 set to 0."""
    roots = np.where(np.abs(roots) <= 1e-10 * scale, 0.0, roots)
    return np.where(np.abs(roots.imag) <= 1e-13 * scale, roots.real, roots)
