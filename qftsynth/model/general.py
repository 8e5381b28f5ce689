"""General closed-loop specs |(A + B·G)/(C + D·G)| <= |W| and their transfer functions.

A, B, C and D are transfer functions of s whose coefficients may be
expressions over the plant's parameters and ``[plant.let]`` names (the QFT
Toolbox's ``genbnds`` form). Every other closed-loop spec is a special case:
A = 0, B = P, C = 1, D = P is |T|; A = 1, B = 0, C = 1, D = P is |S|. Here
they are evaluated for every plant sample at once (numpy broadcasting over
the parameter rows), on a frequency grid or at points (row i at its own ω_i).

Takes: coefficient values (numbers or expression strings), parameter rows and
frequencies.  Returns: complex arrays of A..D, and the constrained magnitude.

References
----------
Borghesani, C., Chait, Y., Yaniv, O. (2003). The QFT Frequency Domain Control
Design Toolbox for use with MATLAB, user's guide: ``genbnds``, bounds of
|(A + B·G)/(C + D·G)| <= W.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..errors import SpecError
from ..lti.tf import ZPK
from .expr import parse_expression

__all__ = ["FamilyTF", "GeneralTerms", "TERM_KEYS", "plant_env", "known_names",
           "general_magnitude", "sampled_value"]

#: the four transfer functions of a general spec, in the order of its formula
TERM_KEYS = ("A", "B", "C", "D")


@dataclass(frozen=True)
class FamilyTF:
    """A transfer function of s whose coefficients may use the plant's parameters.

    value(s) = gain · base(s) · num(s)/den(s), with ``gain`` and the ``num``/``den``
    coefficients (descending powers) numbers or expression strings over the plant's
    parameter and let names, and ``base`` a constant :class:`ZPK` (the roots of a
    ``{gain, zeros, poles}`` form). ``plant=True`` stands for the loop plant P
    itself (its sampled response is used; the other fields are ignored).
    ``sampled="<name>"`` stands for a term the loop plant family evaluates itself,
    per parameter row and frequency, by its method ``sampled_term(name, values,
    omega, grid)`` (the other fields are ignored): how a multi-loop problem's
    entries become bounds on one loop of its equivalent plant
    (:mod:`qftsynth.synthesis.mlequivalent`).

    Expressions are parsed by :meth:`bind` against the names a plant knows;
    an unbound FamilyTF with expression coefficients cannot be evaluated.
    """

    gain: Any = 1.0
    num: tuple = (1.0,)
    den: tuple = (1.0,)
    base: ZPK = field(default_factory=lambda: ZPK.constant(1.0))
    plant: bool = False
    _exprs: tuple | None = field(default=None, repr=False, compare=False)
    sampled: str | None = None

    # -- construction -------------------------------------------------------
    @classmethod
    def of(cls, value: object, what: str = "transfer function") -> FamilyTF:
        """A number, expression string, ``(num, den)`` pair of coefficient lists,
        :class:`ZPK`, ``control.TransferFunction`` or FamilyTF."""
        if isinstance(value, FamilyTF):
            return value
        if isinstance(value, bool):
            raise SpecError(f"{what}: expected a number, an expression or a transfer "
                            "function, got a boolean")
        if isinstance(value, int | float):
            if not math.isfinite(value):
                raise SpecError(f"{what}: must be finite, got {value}")
            return cls(gain=float(value))
        if isinstance(value, str):
            return cls(gain=value)
        if isinstance(value, tuple) and len(value) == 2 and \
                all(isinstance(v, list | tuple | np.ndarray) for v in value):
            num, den = (tuple(v.tolist() if isinstance(v, np.ndarray) else v) for v in value)
            if not num or not den:
                raise SpecError(f"{what}: num and den need at least one coefficient")
            return cls(num=num, den=den)
        try:
            return cls(base=value if isinstance(value, ZPK) else ZPK.from_control(value))
        except Exception as exc:  # noqa: BLE001 - anything unconvertible is a bad input
            raise SpecError(f"{what}: cannot interpret {value!r} as a transfer function "
                            f"({exc})") from None

    @classmethod
    def the_plant(cls) -> FamilyTF:
        """The loop plant P itself."""
        return cls(plant=True)

    def bind(self, names: tuple[str, ...], what: str = "transfer function") -> FamilyTF:
        """This transfer function with its expressions parsed against ``names``.

        Raises
        ------
        SpecError
            An expression names something that is neither a parameter nor a let,
            or is not a plain arithmetic expression (the message says which).
        """
        if self.plant or self.sampled is not None:
            return self
        gain = parse_expression(self.gain, names, what=f"{what} gain")
        num = tuple(parse_expression(c, names, what=f"{what} num[{i}]")
                    for i, c in enumerate(self.num))
        den = tuple(parse_expression(c, names, what=f"{what} den[{i}]")
                    for i, c in enumerate(self.den))
        if all(e.is_constant for e in (gain, *num, *den)):
            g = float(gain.evaluate({}))
            nv = np.array([float(e.evaluate({})) for e in num])
            dv = np.array([float(e.evaluate({})) for e in den])
            if not (math.isfinite(g) and np.all(np.isfinite(nv)) and np.all(np.isfinite(dv))):
                raise SpecError(f"{what}: coefficients must be finite")
            if np.all(dv == 0):
                raise SpecError(f"{what}: denominator is identically zero")
        return replace(self, _exprs=(gain, num, den))

    # -- properties ---------------------------------------------------------
    @property
    def bound_names(self) -> frozenset[str]:
        """Parameter and let names the expressions use (after :meth:`bind`)."""
        if self._exprs is None:
            return frozenset()
        gain, num, den = self._exprs
        return frozenset().union(*(e.names for e in (gain, *num, *den)))

    @property
    def is_zero(self) -> bool:
        """Identically zero by its constant coefficients (a zero gain or numerator)."""
        if self.plant or self.sampled is not None:
            return False
        if self.base.gain == 0.0:
            return True
        for v in (self.gain,):
            if isinstance(v, int | float) and v == 0:
                return True
        return all(isinstance(c, int | float) and c == 0 for c in self.num)

    def describe(self) -> str:
        if self.plant:
            return "P"
        if self.sampled is not None:
            return self.sampled
        parts = []
        if not (isinstance(self.gain, int | float) and self.gain == 1):
            parts.append(str(self.gain))
        if not (len(self.num) == 1 and len(self.den) == 1 and self.num[0] == 1
                and self.den[0] == 1):
            parts.append(f"[{', '.join(map(str, self.num))}]/[{', '.join(map(str, self.den))}]")
        if self.base.zeros.size or self.base.poles.size or self.base.gain != 1.0:
            parts.append(self.base.describe())
        return "·".join(parts) or "1"

    # -- evaluation ---------------------------------------------------------
    def evaluate(self, env: dict[str, np.ndarray], s: np.ndarray,
                 plant_value: np.ndarray | None = None) -> np.ndarray:
        """The value at s for the parameter rows in ``env`` (numpy broadcasting:
        ``env`` arrays (n, 1) against s (1, n_freq) for a grid, both (m,) for points).

        ``plant_value`` (broadcast shape): P at the same points, for ``plant=True``.
        """
        if self.plant:
            if plant_value is None:
                raise ValueError("the plant term needs the plant's response")
            return np.asarray(plant_value, dtype=complex)
        if self.sampled is not None:
            raise ValueError(f"the sampled term {self.sampled!r} is evaluated by its plant "
                             "family (GeneralTerms.at, general_magnitude)")
        if self._exprs is None:
            raise ValueError("FamilyTF.evaluate needs bind() first")
        gain, num, den = self._exprs
        with np.errstate(all="ignore"):
            nv = _horner([e.evaluate(env) for e in num], s)
            dv = _horner([e.evaluate(env) for e in den], s)
            out = gain.evaluate(env) * self.base(s) * nv / dv
        return np.asarray(out, dtype=complex)


def _horner(coeffs: list[np.ndarray], s: np.ndarray) -> np.ndarray:
    out = np.zeros(np.broadcast_shapes(np.shape(s), *(np.shape(c) for c in coeffs)),
                   dtype=complex)
    for c in coeffs:
        out = out * s + c
    return out


@dataclass(frozen=True)
class GeneralTerms:
    """A, B, C, D of |(A + B·G)/(C + D·G)| <= |W| (each a :class:`FamilyTF`)."""

    A: FamilyTF
    B: FamilyTF
    C: FamilyTF
    D: FamilyTF

    def __post_init__(self) -> None:
        for key in TERM_KEYS:
            object.__setattr__(self, key, FamilyTF.of(getattr(self, key), f"general {key}"))
        if self.C.is_zero and self.D.is_zero:
            raise SpecError("C + D·G is identically zero (C = 0 and D = 0): the ratio is "
                            "undefined; give C or D")
        if self.A.is_zero and self.B.is_zero:
            raise SpecError("A + B·G is identically zero (A = 0 and B = 0): the spec "
                            "constrains nothing; give A or B")

    def terms(self) -> tuple[FamilyTF, FamilyTF, FamilyTF, FamilyTF]:
        return self.A, self.B, self.C, self.D

    def bind(self, names: tuple[str, ...]) -> GeneralTerms:
        """Every term's expressions parsed against ``names`` (SpecError naming the key)."""
        out = {}
        for key, tf in zip(TERM_KEYS, self.terms(), strict=True):
            try:
                out[key] = tf.bind(tuple(names), what=key)
            except SpecError as exc:
                raise exc.located(key=key) from None
        return GeneralTerms(**out)

    @property
    def bound(self) -> bool:
        return all(t.plant or t.sampled is not None or t._exprs is not None
                   for t in self.terms())

    def values(self, env: dict[str, np.ndarray], s: np.ndarray,
               plant_value: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """(A, B, C, D) at s, broadcast to one shape (see :meth:`FamilyTF.evaluate`)."""
        vals = [t.evaluate(env, s, plant_value) for t in self.terms()]
        shape = np.broadcast_shapes(*(v.shape for v in vals))
        return tuple(np.broadcast_to(v, shape) for v in vals)

    def at(self, plant, values: np.ndarray, omega: np.ndarray, response: np.ndarray
           ) -> tuple[np.ndarray, ...]:
        """(A, B, C, D), each (n, n_freq), for parameter rows ``values`` (n, n_par) at
        ``omega`` (n_freq,), with ``response`` (n, n_freq) the loop plant P there."""
        env = plant_env(plant, values, grid=True)
        s = 1j * np.asarray(omega, float)[None, :]
        vals = [sampled_value(t, plant, values, omega, True) if t.sampled is not None
                else t.evaluate(env, s, response) for t in self.terms()]
        return tuple(np.broadcast_to(v, np.shape(response)) for v in vals)


def sampled_value(term: FamilyTF, plant, values: np.ndarray, omega: np.ndarray,
                  grid: bool) -> np.ndarray:
    """A sampled term's value from its plant family: shape (n, n_freq) on the grid
    ``omega`` (``grid``), or (n,) with row i at ω_i."""
    method = getattr(plant, "sampled_term", None)
    if method is None:
        raise SpecError(f"the general term {term.sampled!r} is evaluated by its plant "
                        f"family, and {type(plant).__name__} has no sampled terms")
    return np.asarray(method(term.sampled, values, np.asarray(omega, float), grid), complex)


def known_names(plant) -> tuple[str, ...]:
    """The names a general spec's expressions may use: parameters, then lets."""
    return tuple(getattr(plant, "_known", plant.names))


def plant_env(plant, values: np.ndarray, *, grid: bool) -> dict[str, np.ndarray]:
    """Parameter and let values of the rows ``values`` (n, n_parameters): shape (n, 1)
    with ``grid`` (to broadcast against frequencies (1, n_freq)), else (n,)."""
    values = np.atleast_2d(np.asarray(values, dtype=float))
    env_of = getattr(plant, "_env", None)
    if env_of is not None:
        env = dict(env_of(values))
    else:
        env = {name: values[:, i] for i, name in enumerate(plant.names)}
    n = values.shape[0]
    out = {}
    for k, v in env.items():
        v = np.broadcast_to(np.asarray(v, dtype=float), (n,))
        out[k] = v[:, None] if grid else v
    return out


def general_magnitude(terms: GeneralTerms, plant, values: np.ndarray, omega: np.ndarray,
                      gn: np.ndarray, gd: np.ndarray, pn: np.ndarray, pd: np.ndarray, *,
                      grid: bool = True, memo: dict | None = None) -> np.ndarray:
    """|(A + B·G)/(C + D·G)| from values kept apart: |A·gd + B·gn| / |C·gd + D·gn|,
    numerator and denominator both times the plant's denominator (so that a plant
    pole on the jω axis gives a limit, not inf/inf).

    Parameters
    ----------
    terms : GeneralTerms (bound)
    plant : PlantFamily
        The family whose parameter (and let) names the terms use.
    values : ndarray, shape (n, n_parameters)
    omega : ndarray [rad/s]
        ``grid``: shape (n_freq,); else shape (n,), row i at its own ω_i.
    gn, gd : ndarray, complex
        G(jω) numerator and denominator values: broadcastable to (n, n_freq)
        (grid), or n values (points).
    pn, pd : ndarray, complex
        The loop plant's numerator and denominator values: (n, n_freq) (grid), or
        n values (points).

    memo : dict, optional
        Shared by the calls of one set of rows, frequencies and G (several specs): a
        |C·gd + D·gn| already formed from the same C and D is not formed again.

    Returns
    -------
    ndarray, shape (n, n_freq) (grid) or (1, n) (points, like
    :func:`qftsynth.analysis.closedloop.closed_loop_magnitudes` of points); inf where the
    denominator vanishes.
    """
    omega = np.asarray(omega, dtype=float)
    env = plant_env(plant, values, grid=grid)
    if grid:
        s = 1j * omega[None, :]
    else:
        s = 1j * omega.reshape(-1)
        gn, gd, pn, pd = (np.asarray(x, complex).reshape(-1) for x in (gn, gd, pn, pd))
    pn = np.asarray(pn, complex)
    pd = np.asarray(pd, complex)
    memo = {} if memo is None else memo
    if "unit" not in memo:  # (an equivalent plant's values come with a denominator of 1)
        memo["unit"] = bool(np.all(pd == 1.0))

    def scaled(t: FamilyTF) -> np.ndarray:
        if t.plant:
            return pn
        v = sampled_value(t, plant, values, omega, grid) if t.sampled is not None \
            else t.evaluate(env, s)
        return v if memo["unit"] else v * pd

    with np.errstate(all="ignore"):
        key = ("den", _term_key(terms.C), _term_key(terms.D))
        den = memo.get(key)
        if den is None:
            den = memo[key] = np.abs(scaled(terms.C) * gd + scaled(terms.D) * gn)
        out = np.abs(scaled(terms.A) * gd + scaled(terms.B) * gn) / den
    out = np.where(np.isnan(out), np.inf, out)
    return out if grid else out.reshape(1, -1)


def _term_key(t: FamilyTF):
    """What makes two terms' values equal on the same rows and frequencies: the plant,
    a sampled term's name, a plain constant's gain; else the object itself."""
    if t.plant:
        return ("plant",)
    if t.sampled is not None:
        return ("sampled", t.sampled)
    if t._exprs is None and t.num == (1.0,) and t.den == (1.0,) and \
            isinstance(t.gain, int | float) and t.base.gain == 1.0 and \
            t.base.zeros.size == 0 and t.base.poles.size == 0:
        return ("constant", float(t.gain))
    return ("object", id(t))
