"""Interval enclosures of a plant family's frequency response over parameter sub-boxes.

The rigorous mode of the box search (:mod:`qftsynth.analysis.worstcase`) needs, for
many sub-boxes at once, bounds that hold for EVERY parameter vector in a
sub-box and every frequency in an interval: real intervals for the plant's
coefficients (its ``[plant.let]`` names, ``num``, ``den`` and ``delay``
expressions evaluated in interval arithmetic), complex rectangles for P(jω),
G(jω), F(jω) (Horner's rule and products of rectangles), and the exact range
of a weight's magnitude |W(jω)| over a frequency interval.

Floating point is not rounded outward; instead each Horner evaluation and
each sum of complex rectangles is widened by an a-priori bound of its
rounding error (a few units of round-off times the magnitudes involved).
The enclosures are therefore valid up to that analysis, which is what
"rigorous" means here.

Takes: ExpressionPlant, ZPK, arrays of interval ends.  Returns: Interval,
ComplexBox.

References
----------
Moore, R. E., Kearfott, R. B. and Cloud, M. J., *Introduction to Interval
Analysis*, SIAM, 2009.
Higham, N. J., *Accuracy and Stability of Numerical Algorithms*, 2nd ed.,
SIAM, 2002, §5.1 (the rounding error of Horner's rule).
"""

from __future__ import annotations

import ast
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..lti.poly import pade_coefficients
from ..lti.tf import ZPK
from ..model.expr import Expression
from ..model.plant import ExpressionPlant

__all__ = ["Interval", "ComplexBox", "evaluate_interval", "plant_coefficient_intervals",
           "zpk_box", "zpk_magnitude_range", "polyval_box", "ROUNDING"]

#: relative widening that covers the rounding of one elementary operation chain
ROUNDING = 8 * np.finfo(float).eps


@dataclass(frozen=True)
class Interval:
    """Real intervals [lo, hi], elementwise over arrays of one shape."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def point(cls, value: np.ndarray | float) -> Interval:
        v = np.asarray(value, dtype=float)
        return cls(v, v)

    # Every operation that rounds widens its result by ROUNDING relative to its
    # magnitude: IEEE arithmetic errs by at most half an ulp relative to the exact
    # result (numpy's elementary functions by about an ulp), so the widened interval
    # holds the exact one.
    def __add__(self, other: Interval) -> Interval:
        return Interval(self.lo + other.lo, self.hi + other.hi).widen(ROUNDING)

    def __sub__(self, other: Interval) -> Interval:
        return Interval(self.lo - other.hi, self.hi - other.lo).widen(ROUNDING)

    def __neg__(self) -> Interval:
        return Interval(-self.hi, -self.lo)

    def __mul__(self, other: Interval) -> Interval:
        with np.errstate(invalid="ignore"):
            p = np.stack([self.lo * other.lo, self.lo * other.hi, self.hi * other.lo,
                          self.hi * other.hi])
        # 0·inf is nan: the product is then unbounded
        bad = np.any(np.isnan(p), axis=0)
        return _unbounded_where(bad, Interval(np.min(p, axis=0), np.max(p, axis=0))
                                .widen(ROUNDING))

    def reciprocal(self) -> Interval:
        contains_zero = (self.lo <= 0) & (self.hi >= 0)
        with np.errstate(divide="ignore"):
            out = Interval(1.0 / self.hi, 1.0 / self.lo).widen(ROUNDING)
        return _unbounded_where(contains_zero, out)

    def __truediv__(self, other: Interval) -> Interval:
        return self * other.reciprocal()

    def power(self, exponent: Interval) -> Interval:
        """self ** exponent; an integer point exponent allows any sign of the base."""
        e = exponent.lo
        integer = (exponent.lo == exponent.hi) & (np.round(e) == e) & np.isfinite(e)
        out = _power_general(self, exponent)
        if np.any(integer):
            n = np.where(integer, e, 0.0)
            out = _select(integer, _power_integer(self, n), out)
        return out.widen(ROUNDING)

    def monotone(self, fn, increasing: bool = True, domain_lo: float = -math.inf
                 ) -> Interval:
        """A monotone function on [domain_lo, inf); unbounded where the interval leaves it."""
        with np.errstate(all="ignore"):
            a, b = fn(self.lo), fn(self.hi)
        out = (Interval(a, b) if increasing else Interval(b, a)).widen(ROUNDING)
        return _unbounded_where((self.lo < domain_lo) | np.isnan(a) | np.isnan(b), out)

    def absolute(self) -> Interval:
        lo = np.where((self.lo <= 0) & (self.hi >= 0), 0.0,
                      np.minimum(np.abs(self.lo), np.abs(self.hi)))
        return Interval(lo, np.maximum(np.abs(self.lo), np.abs(self.hi)))

    def cos(self) -> Interval:
        return Interval(*_cos_range(self.lo, self.hi))

    def sin(self) -> Interval:
        return Interval(*_cos_range(self.lo - math.pi / 2, self.hi - math.pi / 2))

    def tan(self) -> Interval:
        # tan is increasing between its poles at π/2 + kπ
        k_lo = np.floor((self.lo + math.pi / 2) / math.pi)
        k_hi = np.floor((self.hi + math.pi / 2) / math.pi)
        return _unbounded_where(k_lo != k_hi, Interval(np.tan(self.lo), np.tan(self.hi))
                                .widen(ROUNDING))

    def widen(self, relative: float) -> Interval:
        with np.errstate(invalid="ignore"):
            pad = relative * np.maximum(np.abs(self.lo), np.abs(self.hi))
            return Interval(self.lo - pad, self.hi + pad)

    def contains(self, value: np.ndarray) -> np.ndarray:
        return (self.lo <= value) & (value <= self.hi)


def _unbounded_where(mask: np.ndarray, x: Interval) -> Interval:
    if not np.any(mask):
        return x
    return Interval(np.where(mask, -np.inf, x.lo), np.where(mask, np.inf, x.hi))


def _select(mask: np.ndarray, a: Interval, b: Interval) -> Interval:
    return Interval(np.where(mask, a.lo, b.lo), np.where(mask, a.hi, b.hi))


def _power_integer(x: Interval, n: np.ndarray) -> Interval:
    """x ** n for integers n (arrays): even powers fold at 0, negative ones invert."""
    m = np.abs(n)
    with np.errstate(all="ignore"):
        a, b = x.lo ** m, x.hi ** m
    even = (m % 2) == 0
    straddles = (x.lo < 0) & (x.hi > 0)
    lo = np.where(even, np.where(straddles, 0.0, np.minimum(a, b)), a)
    hi = np.where(even, np.maximum(a, b), b)
    pos = Interval(lo, hi)
    out = _select(n < 0, pos.reciprocal(), pos)
    return _select(n == 0, Interval.point(np.ones_like(lo)), out)


def _power_general(x: Interval, e: Interval) -> Interval:
    """x ** e = exp(e·log x) for x > 0 (x = 0 allowed for e > 0); unbounded otherwise."""
    with np.errstate(all="ignore"):
        cand = np.stack([x.lo ** e.lo, x.lo ** e.hi, x.hi ** e.lo, x.hi ** e.hi])
    bad = (x.lo < 0) | np.any(np.isnan(cand), axis=0) | ((x.lo == 0) & (e.lo <= 0))
    return _unbounded_where(bad, Interval(np.min(cand, axis=0), np.max(cand, axis=0)))


def _cos_range(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range of cos over [a, b]: the ends, 1 if some 2πk lies inside, -1 if some π + 2πk."""
    ca, cb = np.cos(a), np.cos(b)
    lo, hi = np.minimum(ca, cb), np.maximum(ca, cb)
    has_max = np.floor(b / (2 * math.pi)) >= np.ceil(a / (2 * math.pi))
    has_min = np.floor((b - math.pi) / (2 * math.pi)) >= np.ceil((a - math.pi) / (2 * math.pi))
    wide = (b - a) >= 2 * math.pi
    return (np.where(has_min | wide, -1.0, lo - ROUNDING),
            np.where(has_max | wide, 1.0, hi + ROUNDING))


_FUNCTIONS = {
    "sqrt": lambda x: x.monotone(np.sqrt, domain_lo=0.0),
    "exp": lambda x: x.monotone(np.exp),
    "log": lambda x: x.monotone(np.log, domain_lo=0.0),
    "sin": Interval.sin,
    "cos": Interval.cos,
    "tan": Interval.tan,
    "abs": Interval.absolute,
}


def evaluate_interval(expression: Expression, env: Mapping[str, Interval],
                      shape: tuple[int, ...]) -> Interval:
    """An interval enclosure of ``expression`` over the intervals of ``env``.

    The expression's text was validated when it was parsed (numbers, names,
    ``+ - * / **``, unary signs and the functions of :mod:`qftsynth.model.expr`), so
    only those nodes occur; each is evaluated with its interval extension.

    Parameters
    ----------
    expression : Expression
    env : mapping of name to Interval
        Each of shape ``shape``.
    shape : tuple of int

    Returns
    -------
    Interval of shape ``shape``, widened by :data:`ROUNDING`.
    """
    node = ast.parse(expression.text, mode="eval").body
    out = _eval(node, env)
    return Interval(np.broadcast_to(out.lo, shape), np.broadcast_to(out.hi, shape)).widen(
        ROUNDING)


def _eval(node: ast.AST, env: Mapping[str, Interval]) -> Interval:
    if isinstance(node, ast.Constant):
        return Interval.point(float(node.value))
    if isinstance(node, ast.Name):
        return env[node.id]
    if isinstance(node, ast.UnaryOp):
        x = _eval(node.operand, env)
        return -x if isinstance(node.op, ast.USub) else x
    if isinstance(node, ast.BinOp):
        a, b = _eval(node.left, env), _eval(node.right, env)
        if isinstance(node.op, ast.Add):
            return a + b
        if isinstance(node.op, ast.Sub):
            return a - b
        if isinstance(node.op, ast.Mult):
            return a * b
        if isinstance(node.op, ast.Div):
            return a / b
        if isinstance(node.op, ast.Pow):
            return a.power(b)
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and \
            node.func.id in _FUNCTIONS:
        return _FUNCTIONS[node.func.id](_eval(node.args[0], env))
    raise ValueError(f"no interval extension for {ast.dump(node)}")  # parse_expression forbids it


def plant_coefficient_intervals(plant: ExpressionPlant, lo: np.ndarray, hi: np.ndarray
                                ) -> tuple[list[Interval], list[Interval], Interval]:
    """Enclosures of the plant's coefficients over parameter sub-boxes.

    Parameters
    ----------
    plant : ExpressionPlant
    lo, hi : ndarray, shape (n_boxes, n_parameters)
        Each sub-box's parameter ranges (a fixed parameter has lo = hi).

    Returns
    -------
    num, den : list of Interval, each shape (n_boxes,)
        Coefficients in descending powers of s.
    delay : Interval, shape (n_boxes,) [s]
    """
    shape = (lo.shape[0],)
    env: dict[str, Interval] = {p.name: Interval(lo[:, i], hi[:, i])
                                for i, p in enumerate(plant.parameters)}
    for name, expr in plant.let:
        env[name] = evaluate_interval(expr, env, shape)
    num = [evaluate_interval(e, env, shape) for e in plant.num]
    den = [evaluate_interval(e, env, shape) for e in plant.den]
    return num, den, evaluate_interval(plant.delay, env, shape)


@dataclass(frozen=True)
class ComplexBox:
    """Complex rectangles re + j·im, elementwise."""

    re: Interval
    im: Interval

    @classmethod
    def point(cls, value: np.ndarray | complex) -> ComplexBox:
        v = np.asarray(value, dtype=complex)
        return cls(Interval.point(v.real), Interval.point(v.imag))

    def __add__(self, other: ComplexBox) -> ComplexBox:
        return ComplexBox(self.re + other.re, self.im + other.im)

    def __mul__(self, other: ComplexBox) -> ComplexBox:
        return ComplexBox(self.re * other.re - self.im * other.im,
                          self.re * other.im + self.im * other.re)

    def scale(self, factor: float) -> ComplexBox:
        f = Interval.point(factor)
        return ComplexBox(self.re * f, self.im * f)

    def widen(self, pad: np.ndarray) -> ComplexBox:
        return ComplexBox(Interval(self.re.lo - pad, self.re.hi + pad),
                          Interval(self.im.lo - pad, self.im.hi + pad))

    @property
    def abs_max(self) -> np.ndarray:
        """Upper bound of |z| over the rectangle."""
        return np.hypot(np.maximum(np.abs(self.re.lo), np.abs(self.re.hi)),
                        np.maximum(np.abs(self.im.lo), np.abs(self.im.hi)))

    @property
    def abs_min(self) -> np.ndarray:
        """Lower bound of |z| over the rectangle: its distance from 0."""
        dx = np.maximum(0.0, np.maximum(self.re.lo, -self.re.hi))
        dy = np.maximum(0.0, np.maximum(self.im.lo, -self.im.hi))
        return np.hypot(dx, dy)


def polyval_box(coeffs: list[Interval], w_lo: np.ndarray, w_hi: np.ndarray) -> ComplexBox:
    """Enclosure of Σ c_i (jω)^(n−i) for c_i in their intervals and ω in [w_lo, w_hi].

    Horner's rule in rectangle arithmetic; the result is widened by γ_2n times
    Σ |c_i| |ω|^(n−i) (Higham §5.1) to cover the rounding of the float arithmetic.
    """
    w = Interval(w_lo, w_hi)
    zero = Interval.point(np.zeros_like(w_lo))
    acc = ComplexBox(coeffs[0], zero)
    scale = np.maximum(np.abs(coeffs[0].lo), np.abs(coeffs[0].hi))
    for c in coeffs[1:]:
        # (x + j y)·(j ω) = −y ω + j x ω
        acc = ComplexBox(-(acc.im * w) + c, acc.re * w)
        scale = scale * w_hi + np.maximum(np.abs(c.lo), np.abs(c.hi))
    n = len(coeffs)
    return acc.widen(2 * n * ROUNDING * scale)


def zpk_box(zpk: ZPK, w_lo: np.ndarray, w_hi: np.ndarray) -> tuple[ComplexBox, ComplexBox]:
    """Enclosures of the numerator gain·Π(jω − z) and denominator Π(jω − p) of a ZPK
    for ω in [w_lo, w_hi] (each factor jω − r is an exact rectangle)."""
    def product(roots: np.ndarray, gain: float) -> ComplexBox:
        acc = ComplexBox.point(np.full(w_lo.shape, gain, dtype=complex))
        mag = np.full(w_lo.shape, abs(gain))
        for r in roots:
            factor = ComplexBox(Interval.point(np.full(w_lo.shape, -r.real)),
                                Interval(w_lo - r.imag, w_hi - r.imag))
            acc = acc * factor
            mag = mag * factor.abs_max
        return acc.widen(2 * (roots.size + 1) * ROUNDING * mag)

    return product(zpk.zeros, zpk.gain), product(zpk.poles, 1.0)


def zpk_magnitude_range(zpk: ZPK, w_lo: np.ndarray, w_hi: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Bounds (min, max) of |gain·Π(jω − z)/Π(jω − p)| over ω in [w_lo, w_hi].

    Each |jω − r| is the distance from r to a point of the segment j[w_lo, w_hi]:
    its minimum is the distance to the segment, its maximum the larger distance
    to the two ends, so the bounds come factor by factor.
    """
    def distances(r: complex) -> tuple[np.ndarray, np.ndarray]:
        nearest = np.clip(r.imag, w_lo, w_hi)
        d_min = np.hypot(r.real, nearest - r.imag)
        d_max = np.maximum(np.hypot(r.real, w_lo - r.imag), np.hypot(r.real, w_hi - r.imag))
        return d_min, d_max

    lo = np.full(w_lo.shape, abs(zpk.gain))
    hi = lo.copy()
    for z in zpk.zeros:
        a, b = distances(complex(z))
        lo, hi = lo * a, hi * b
    with np.errstate(divide="ignore"):
        for p in zpk.poles:
            a, b = distances(complex(p))
            lo, hi = lo / b, hi / a
    return lo * (1 - ROUNDING * (zpk.zeros.size + zpk.poles.size + 1)), \
        hi * (1 + ROUNDING * (zpk.zeros.size + zpk.poles.size + 1))


def pade_intervals(delay: Interval, order: int) -> tuple[list[Interval], list[Interval]]:
    """Coefficient intervals (descending powers) of the Padé approximant of e^{-sT},
    T in ``delay`` (T ≥ 0): each coefficient is ±c_k T^k, monotone in T."""
    lo_n, lo_d = pade_coefficients(np.maximum(delay.lo, 0.0), order)
    hi_n, hi_d = pade_coefficients(np.maximum(delay.hi, 0.0), order)
    num = [Interval(np.minimum(a, b), np.maximum(a, b)).widen(ROUNDING)
           for a, b in zip(lo_n.T, hi_n.T, strict=True)]
    den = [Interval(np.minimum(a, b), np.maximum(a, b)).widen(ROUNDING)
           for a, b in zip(lo_d.T, hi_d.T, strict=True)]
    return num, den
