"""Uncertain plant families and parameter sampling.

A family maps a parameter vector to a SISO plant P(s). Two kinds:

* :class:`ExpressionPlant` — numerator and denominator coefficients (and an
  optional time delay) written as safe expressions over the parameters and
  derived ``let`` names; evaluated for thousands of samples at once (numpy).
* :class:`CallablePlant` — any Python callable of the parameters returning a
  python-control ``TransferFunction`` or ``StateSpace``; evaluated sample by
  sample, in parallel with joblib.

Sampling (:func:`sample_parameters`) returns a ``(n_samples, n_parameters)``
array for the grid, vertices, edges or random methods.

Takes: parameters and plant descriptions.  Returns: responses
``(n_plants, n_freq)`` and, where the family has them, coefficient arrays.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import SpecError
from .expr import Expression, parse_expression

__all__ = [
    "Parameter",
    "ParameterFamily",
    "PlantFamily",
    "ExpressionPlant",
    "CallablePlant",
    "PlantResponse",
    "sample_parameters",
    "SAMPLING_METHODS",
]

SAMPLING_METHODS = ("grid", "vertices", "edges", "random")


@dataclass(frozen=True)
class Parameter:
    """One plant parameter; fixed when ``min == max``.

    The nominal defaults to the midpoint of [min, max].
    """

    name: str
    min: float
    max: float
    nominal: float | None = None

    def __post_init__(self) -> None:
        for attr in ("min", "max"):
            v = float(getattr(self, attr))
            if not math.isfinite(v):
                raise SpecError(f"parameter '{self.name}': {attr} must be finite, got {v}")
            object.__setattr__(self, attr, v)
        if self.min > self.max:
            raise SpecError(f"parameter '{self.name}': min {self.min:g} > max {self.max:g}")
        nominal = 0.5 * (self.min + self.max) if self.nominal is None else float(self.nominal)
        if not math.isfinite(nominal):
            raise SpecError(f"parameter '{self.name}': nominal must be finite")
        if not self.min <= nominal <= self.max:
            raise SpecError(f"parameter '{self.name}': nominal {nominal:g} outside "
                            f"[min, max] = [{self.min:g}, {self.max:g}]")
        object.__setattr__(self, "nominal", nominal)

    @classmethod
    def fixed(cls, name: str, value: float) -> Parameter:
        return cls(name, value, value, value)

    @property
    def uncertain(self) -> bool:
        return self.max > self.min


@dataclass(frozen=True)
class PlantResponse:
    """P(jω) kept as numerator and denominator values, shape (n_plants, n_freq).

    Keeping them apart lets closed-loop quantities be formed without dividing
    by a denominator that vanishes on an undamped plant pole.
    """

    num: np.ndarray
    den: np.ndarray

    @property
    def value(self) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.num / self.den


class ParameterFamily:
    """A family over a box of parameters: their names, the uncertain ones, the
    nominal row (a SISO :class:`PlantFamily`, a plant matrix)."""

    parameters: tuple[Parameter, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def uncertain(self) -> tuple[Parameter, ...]:
        return tuple(p for p in self.parameters if p.uncertain)

    def nominal_values(self) -> np.ndarray:
        """shape (n_parameters,)"""
        return np.array([p.nominal for p in self.parameters], dtype=float)


class PlantFamily(ParameterFamily):
    """Base class: a parametrized SISO plant family."""

    parameters: tuple[Parameter, ...]

    # -- evaluation (overridden) -------------------------------------------
    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int = 1
                 ) -> PlantResponse:
        """P(jω) for parameter rows ``values`` (n, n_parameters) at ``omega`` (n_freq,)."""
        raise NotImplementedError

    def polynomials(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(num (n, dn), den (n, dd)) coefficients, descending powers; None if unavailable."""
        return None

    def delays(self, values: np.ndarray) -> np.ndarray:
        """Time delay [s] per row, shape (n,)."""
        return np.zeros(np.atleast_2d(values).shape[0])

    def lti(self, values: np.ndarray):
        """python-control system for one parameter row (delay not included)."""
        raise NotImplementedError

    def state_space(self, values: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """(A (n, nx, nx), B (n, nx, 1), C (n, 1, nx), D (n, 1, 1)) per row, delay not
        included; None for a family that is not given in state space. A family with
        these matrices has its closed-loop poles and step responses computed from
        them (:mod:`qftsynth.model.statespace`), never from polynomials."""
        return None

    def validate(self, values: np.ndarray) -> None:
        """Raise SpecError if the family is ill-defined at any row of ``values``."""

    # -- families of finitely many plants (measured data) --------------------
    def cases(self) -> np.ndarray | None:
        """Every plant of a family of finitely many, as parameter rows (n, n_parameters);
        None (the default) for a family over a parameter box. Design templates and
        verification then use exactly these rows, and nothing lies between them."""
        return None

    def measured_omega(self) -> np.ndarray | None:
        """The frequencies [rad/s] where the family is known, shape (n_freq,); None (the
        default): known at every frequency."""
        return None


class ExpressionFamily(PlantFamily):
    """A family whose entries are expressions over its parameters and lets (the
    num/den and the state-space forms): parsing with the table and key named,
    and the batched environment of parameter and let values."""

    def _names(self, parameters: Sequence[Parameter], let: Mapping[str, object] | None
               ) -> None:
        self.parameters = tuple(parameters)
        self.let = parse_lets(self.parameters, let)
        self._known = tuple(p.name for p in self.parameters) + tuple(k for k, _ in self.let)

    def _parse(self, value: object, what: str, key: str) -> Expression:
        try:
            return parse_expression(value, self._known, what=what)
        except SpecError as exc:
            raise exc.located(table="plant", key=key) from None

    def _env(self, values: np.ndarray) -> dict[str, np.ndarray]:
        return evaluate_env(self.parameters, self.let, values)

    def _check_lets(self, values: np.ndarray, env: dict[str, np.ndarray]) -> None:
        for key, _ in self.let:
            check_finite(env[key], values, self.names, f"let '{key}'", "plant.let", key)

    def _check_delay(self, values: np.ndarray) -> None:
        delay = self.delays(values)
        check_finite(delay, values, self.names, "delay", "plant", "delay")
        bad = np.flatnonzero(delay < 0)
        if bad.size:
            raise SpecError(f"delay is negative ({delay[bad[0]]:g}) at "
                            f"{_format_row(values[bad[0]], self.names)}",
                            table="plant", key="delay")


class ExpressionPlant(ExpressionFamily):
    """Plant with coefficients given as expressions of the parameters.

    Parameters
    ----------
    num, den : sequence of (float or str)
        Coefficients in descending powers of s.
    parameters : sequence of Parameter
    let : mapping of name -> expression, optional
        Derived quantities, evaluated in order; later ones may use earlier ones.
    delay : float or str, optional
        Time delay e^{-s·delay} [s].
    """

    def __init__(self, num: Sequence[object], den: Sequence[object],
                 parameters: Sequence[Parameter], *, let: Mapping[str, object] | None = None,
                 delay: object = 0.0) -> None:
        self._names(parameters, let)
        if len(num) == 0 or len(den) == 0:
            raise SpecError("num and den need at least one coefficient", table="plant")
        self.num = tuple(self._parse(c, f"num[{i}]", "num") for i, c in enumerate(num))
        self.den = tuple(self._parse(c, f"den[{i}]", "den") for i, c in enumerate(den))
        self.delay = self._parse(delay, "delay", "delay")

    def _coeffs(self, exprs: tuple[Expression, ...], env: dict, n: int) -> np.ndarray:
        return np.stack([np.broadcast_to(e.evaluate(env), (n,)) for e in exprs], axis=1)

    def polynomials(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        values = np.atleast_2d(values)
        env = self._env(values)
        n = values.shape[0]
        return self._coeffs(self.num, env, n), self._coeffs(self.den, env, n)

    def delays(self, values: np.ndarray) -> np.ndarray:
        values = np.atleast_2d(values)
        env = self._env(values)
        return np.broadcast_to(self.delay.evaluate(env), (values.shape[0],)).astype(float)

    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int = 1
                 ) -> PlantResponse:
        num, den = self.polynomials(values)
        s = 1j * np.asarray(omega, dtype=float)[None, :]
        num_v = horner(num, s)
        den_v = horner(den, s)
        delay = self.delays(values)
        if np.any(delay != 0.0):
            num_v = num_v * np.exp(-s * delay[:, None])
        return PlantResponse(num_v, den_v)

    def lti(self, values: np.ndarray):
        import control

        num, den = self.polynomials(np.atleast_2d(values))
        from ..lti.tf import strip_leading_zeros

        return control.tf(strip_leading_zeros(num[0]), strip_leading_zeros(den[0]))

    def validate(self, values: np.ndarray) -> None:
        values = np.atleast_2d(values)
        self._check_lets(values, self._env(values))
        num, den = self.polynomials(values)
        for arr, key in ((num, "num"), (den, "den")):
            for j in range(arr.shape[1]):
                check_finite(arr[:, j], values, self.names, f"{key}[{j}]", "plant", key)
        self._check_delay(values)
        deg_num = _degrees(num)
        deg_den = _degrees(den)
        zero_den = np.flatnonzero(deg_den < 0)
        if zero_den.size:
            raise SpecError("denominator is identically zero at "
                            f"{_format_row(values[zero_den[0]], self.names)}",
                            table="plant", key="den")
        improper = np.flatnonzero(deg_num > deg_den)
        if improper.size:
            i = improper[0]
            raise SpecError(f"plant is improper (numerator degree {deg_num[i]} > denominator "
                            f"degree {deg_den[i]}) at {_format_row(values[i], self.names)}; "
                            "QFT needs a proper plant", table="plant", key="num")
        if np.all(deg_num < 0):
            raise SpecError("numerator is identically zero: the plant has no input",
                            table="plant", key="num")


def parse_lets(parameters: Sequence[Parameter], let: Mapping[str, object] | None
               ) -> tuple[tuple[str, Expression], ...]:
    """The ``[plant.let]`` names parsed in order (each may use the parameters and
    the earlier lets); SpecError for duplicate parameter names, a shadowing let
    name or a bad expression."""
    names = [p.name for p in parameters]
    if len(set(names)) != len(names):
        raise SpecError("parameter names must be unique")
    known = list(names)
    lets = []
    for key, text in (let or {}).items():
        if key in known:
            raise SpecError(f"let name '{key}' shadows a parameter or earlier let name",
                            table="plant.let", key=key)
        try:
            lets.append((key, parse_expression(text, known, what=f"let {key}")))
        except SpecError as exc:
            raise exc.located(table="plant.let", key=key) from None
        known.append(key)
    return tuple(lets)


def evaluate_env(parameters: Sequence[Parameter], lets: tuple[tuple[str, Expression], ...],
                 values: np.ndarray) -> dict[str, np.ndarray]:
    """Every parameter and let name -> its values over the rows of ``values``
    (n, n_parameters), each shape (n,)."""
    values = np.atleast_2d(np.asarray(values, dtype=float))
    env = {p.name: values[:, i] for i, p in enumerate(parameters)}
    for key, expr in lets:
        env[key] = np.broadcast_to(expr.evaluate(env), (values.shape[0],))
    return env


class CallablePlant(PlantFamily):
    """Plant family given by a Python callable of the parameters.

    Parameters
    ----------
    factory : callable
        ``factory(**params)`` returns a SISO ``control.TransferFunction`` or
        ``control.StateSpace`` (continuous time). It must be picklable for
        process-based joblib backends (a module-level function).
    parameters : sequence of Parameter
    delay : float, optional
        Time delay [s] common to the family.
    evaluation : {"auto", "control"}, optional
        How P(jω) is computed from the factory's system. ``"auto"`` (default):
        a transfer function by Horner's rule on its numerator and denominator
        (kept apart, so a pole on the jω axis shows as a zero denominator), a
        state space by one batched LU solve of (jωI − A) x = B over all
        frequencies (the same arithmetic as python-control's own fallback,
        without its per-frequency Python overhead). ``"control"``: the
        system's own evaluation ``sys(1j*omega)`` (python-control switches
        to slycot's Hessenberg method when slycot is installed).

    Notes
    -----
    :meth:`response` spreads the samples over joblib workers in a few large
    chunks (three per worker). The backend is never chosen here: whatever
    ``joblib.parallel_config`` selects (loky processes by default, threads, a
    dask cluster, ...) is used. Results do not depend on ``n_jobs`` or on the
    backend: each sample is evaluated by the same code in any chunk.
    """

    def __init__(self, factory: Callable[..., object], parameters: Sequence[Parameter], *,
                 delay: float = 0.0, evaluation: str = "auto") -> None:
        if not callable(factory):
            raise SpecError("CallablePlant needs a callable factory")
        if evaluation not in _EVALUATIONS:
            raise SpecError(f"unknown evaluation '{evaluation}'; use one of "
                            f"{', '.join(_EVALUATIONS)}")
        self.factory = factory
        self.parameters = tuple(parameters)
        names = [p.name for p in self.parameters]
        if len(set(names)) != len(names):
            raise SpecError("parameter names must be unique")
        self.delay = float(delay)
        if not math.isfinite(self.delay) or self.delay < 0:
            raise SpecError(f"delay must be finite and >= 0, got {self.delay:g}")
        self.evaluation = evaluation

    def _call(self, row: np.ndarray):
        return self.factory(**{p.name: float(v) for p, v in zip(self.parameters, row,
                                                                 strict=True)})

    def lti(self, values: np.ndarray):
        return self._call(np.atleast_2d(values)[0])

    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int | None = 1,
                 chunk_size: int | None = None) -> PlantResponse:
        """P(jω) for parameter rows ``values`` (n, n_parameters) at ``omega`` (n_freq,).

        ``n_jobs`` follows joblib: 1 evaluates in this process, -1 uses every
        worker of the active backend, None takes ``n_jobs`` from
        ``joblib.parallel_config``.
        """
        from joblib import Parallel, delayed, effective_n_jobs

        values = np.atleast_2d(np.asarray(values, dtype=float))
        omega = np.asarray(omega, dtype=float).reshape(-1)
        n = values.shape[0]
        workers = 1 if n_jobs == 1 else max(1, int(effective_n_jobs(n_jobs)))
        if chunk_size is None:
            chunk_size = max(1, math.ceil(n / (_CHUNKS_PER_WORKER * workers)))
        chunks = [values[i:i + chunk_size] for i in range(0, n, chunk_size)]
        args = (self.factory, self.names, omega, self.evaluation)
        if workers == 1 or len(chunks) <= 1:
            parts = [_callable_chunk(c, *args) for c in chunks]
        else:
            # no backend argument: joblib.parallel_config decides (loky, threads, dask, ...)
            parts = Parallel(n_jobs=n_jobs, batch_size=1)(
                delayed(_callable_chunk)(c, *args) for c in chunks)
        if parts:
            num = np.concatenate([p[0] for p in parts], axis=0)
            den = np.concatenate([p[1] for p in parts], axis=0)
        else:
            num = np.zeros((0, omega.size), complex)
            den = np.ones((0, omega.size), complex)
        if self.delay:
            num = num * np.exp(-1j * omega[None, :] * self.delay)
        return PlantResponse(num, den)

    def polynomials(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        import control

        values = np.atleast_2d(values)
        nums, dens = [], []
        for row in values:
            sys = self._call(row)
            if not isinstance(sys, control.TransferFunction):
                return None
            nums.append(np.asarray(sys.num[0][0], dtype=float))
            dens.append(np.asarray(sys.den[0][0], dtype=float))
        dn = max(len(x) for x in nums)
        dd = max(len(x) for x in dens)
        num = np.stack([np.pad(x, (dn - len(x), 0)) for x in nums])
        den = np.stack([np.pad(x, (dd - len(x), 0)) for x in dens])
        return num, den

    def delays(self, values: np.ndarray) -> np.ndarray:
        return np.full(np.atleast_2d(values).shape[0], self.delay)


_EVALUATIONS = ("auto", "control")
_CHUNKS_PER_WORKER = 3
# complex entries of the (n_freq, n_states, n_states) stack solved at once
_SOLVE_BLOCK = 1 << 20


def _callable_chunk(rows: np.ndarray, factory: Callable[..., object], names: tuple[str, ...],
                    omega: np.ndarray, evaluation: str) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate ``factory`` at each row: (num, den), each (n_rows, n_freq)."""
    import control

    s = 1j * omega
    num = np.empty((rows.shape[0], omega.size), dtype=complex)
    den = np.ones((rows.shape[0], omega.size), dtype=complex)
    for i, row in enumerate(rows):
        params = {k: float(v) for k, v in zip(names, row, strict=True)}
        sys = factory(**params)
        _check_system(sys, params, control)
        if evaluation == "control":
            with np.errstate(divide="ignore", invalid="ignore"):
                num[i] = np.asarray(sys(s, warn_infinite=False), dtype=complex).reshape(-1)
        elif isinstance(sys, control.TransferFunction):
            num[i] = horner(np.asarray(sys.num[0][0], dtype=float)[None, :], s[None, :])[0]
            den[i] = horner(np.asarray(sys.den[0][0], dtype=float)[None, :], s[None, :])[0]
        else:
            num[i], den[i] = _ss_response(np.asarray(sys.A, dtype=float),
                                          np.asarray(sys.B, dtype=float),
                                          np.asarray(sys.C, dtype=float),
                                          np.asarray(sys.D, dtype=float), s)
    return num, den


def _check_system(sys: object, params: dict[str, float], control) -> None:
    where = _format_row(np.array(list(params.values())), list(params))
    if not isinstance(sys, control.TransferFunction | control.StateSpace):
        raise SpecError(f"plant factory returned {type(sys).__name__} at {where}; it must "
                        "return a control.TransferFunction or control.StateSpace")
    if sys.ninputs != 1 or sys.noutputs != 1:
        raise SpecError(f"plant factory returned a {sys.noutputs}x{sys.ninputs} system at "
                        f"{where}; QFT here needs a SISO plant")
    if not sys.isctime():
        raise SpecError(f"plant factory returned a discrete-time system (dt = {sys.dt}) at "
                        f"{where}; give the continuous-time plant")


def _ss_response(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, s: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """C (sI − A)^{-1} B + D of a SISO state space at s (m,) as (num, den) values.

    An exactly singular sI − A (a pole at that s) gives den = 0 there.
    """
    n = a.shape[0]
    num = np.full(s.size, d[0, 0] if d.size else 0.0, dtype=complex)
    den = np.ones(s.size, dtype=complex)
    if n == 0:
        return num, den
    diag = np.arange(n)
    block = max(1, _SOLVE_BLOCK // (n * n))
    for start in range(0, s.size, block):
        sl = slice(start, start + block)
        m = np.empty((s[sl].size, n, n), dtype=complex)
        m[:] = -a
        m[:, diag, diag] += s[sl, None]
        try:
            x = np.linalg.solve(m, b)
        except np.linalg.LinAlgError:
            x = np.empty((m.shape[0], n, 1), dtype=complex)
            for k in range(m.shape[0]):
                try:
                    x[k] = np.linalg.solve(m[k], b)
                except np.linalg.LinAlgError:
                    x[k] = 0.0
                    den[start + k] = 0.0
        num[sl] += (c @ x)[:, 0, 0]
    num[den == 0] = 1.0
    return num, den


def horner(coeffs: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Evaluate rows of coefficients (n, d) at s (1, n_freq) -> (n, n_freq).

    In place, one array and no temporaries: the same operations in the same order
    as ``out = out * s + c`` (the same bits), 1.6 times faster on the dense check's
    chunks (``python benchmarks/bench_horner.py``)."""
    out = np.zeros(np.broadcast_shapes((coeffs.shape[0], 1), np.shape(s)), dtype=complex)
    for j in range(coeffs.shape[1]):
        out *= s
        out += coeffs[:, j:j + 1]
    return out


def _degrees(coeffs: np.ndarray) -> np.ndarray:
    """Effective degree per row (-1 for an all-zero row)."""
    nonzero = coeffs != 0.0
    first = np.argmax(nonzero, axis=1)
    deg = coeffs.shape[1] - 1 - first
    deg[~nonzero.any(axis=1)] = -1
    return deg


def _format_row(row: np.ndarray, names: Sequence[str]) -> str:
    return "(" + ", ".join(f"{k}={v:.6g}" for k, v in zip(names, row, strict=True)) + ")"


def check_finite(arr: np.ndarray, values: np.ndarray, names: Sequence[str], what: str,
                  table: str, key: str) -> None:
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = bad[0]
        raise SpecError(f"{what} is not finite ({arr[i]}) at {_format_row(values[i], names)}"
                        " (division by zero or overflow?)", table=table, key=key)


def sample_parameters(parameters: Sequence[Parameter], method: str = "grid",
                      points: int | None = None, seed: int = 0) -> np.ndarray:
    """Sample the parameter box.

    Parameters
    ----------
    parameters : sequence of Parameter
    method : {"grid", "vertices", "edges", "random"}
        grid: ``points`` values per uncertain parameter, both ends included
        (full tensor grid, points^n rows); vertices: the 2^n corners; edges:
        ``points`` values along each of the n·2^(n−1) edges of the box, corners
        shared (2^n + n·2^(n−1)·(points − 2) distinct rows); random: ``points``
        uniform samples in total, in [min, max). Fixed parameters keep their
        value in every row.
    points : int
        See ``method``; default :func:`default_grid_points` (grid, edges) or 1000 (random).
    seed : int
        Random generator seed (random method).

    Returns
    -------
    ndarray, shape (n_samples, n_parameters)
        The nominal is NOT included; callers append it.

    Raises
    ------
    SpecError
        Unknown method, or ``points`` not a positive integer (at least 2 for
        grid and edges).
    """
    params = tuple(parameters)
    if method not in SAMPLING_METHODS:
        raise SpecError(f"unknown sampling method '{method}'; use one of "
                        f"{', '.join(SAMPLING_METHODS)}", table="templates", key="method")
    if points is not None and (isinstance(points, bool) or
                               not isinstance(points, int | np.integer) or points < 1):
        raise SpecError(f"sampling points must be a positive integer, got {points!r}")
    unc = [i for i, p in enumerate(params) if p.uncertain]
    if unc and method in ("grid", "edges") and points == 1:
        raise SpecError(f"{method} sampling needs at least 2 points per uncertain parameter "
                        "(the two ends of its range), got 1")
    base = np.array([p.nominal for p in params], dtype=float)
    if not unc:
        return base[None, :].copy()
    lo = np.array([params[i].min for i in unc])
    hi = np.array([params[i].max for i in unc])
    m = len(unc)
    if method == "grid":
        k = int(points) if points is not None else default_grid_points(m)
        axes = [np.linspace(a, b, k) for a, b in zip(lo, hi, strict=True)]
        unit = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, m)
    elif method == "vertices":
        unit = np.array(list(itertools.product(*zip(lo, hi, strict=True))), dtype=float)
    elif method == "edges":
        k = int(points) if points is not None else default_grid_points(m)
        rows = []
        for free in range(m):
            others = [j for j in range(m) if j != free]
            # linspace returns both ends exactly, so corners shared by several
            # edges are bit-identical and np.unique merges them (lo + 1.0*(hi - lo)
            # can miss hi by an ulp, e.g. for [-1, 0.3])
            along = np.linspace(lo[free], hi[free], k)
            for corner in itertools.product((0, 1), repeat=m - 1):
                block = np.empty((k, m))
                for j, c in zip(others, corner, strict=True):
                    block[:, j] = hi[j] if c else lo[j]
                block[:, free] = along
                rows.append(block)
        unit = np.unique(np.concatenate(rows), axis=0)
    else:
        k = int(points) if points is not None else 1000
        rng = np.random.default_rng(seed)
        unit = lo + rng.random((k, m)) * (hi - lo)
    out = np.repeat(base[None, :], unit.shape[0], axis=0)
    out[:, unc] = unit
    return out


def default_grid_points(n_uncertain: int) -> int:
    """Default points per uncertain parameter for the design grid.

    10 per parameter up to three parameters; beyond that, about 3,000 plants
    in all (5 per parameter for five parameters), never fewer than 2 (vertices).
    """
    if n_uncertain <= 3:
        return 10
    return max(2, int(round(3000 ** (1.0 / n_uncertain))))
