"""Safe arithmetic expressions for spec files.

A spec file is data, never code. Coefficients may be written as expressions
such as ``"k*a"`` or ``"Kb*Kt/Ra + b2"``; this module parses them with
:mod:`ast` and accepts only numbers, known names, ``+ - * / **``, unary
signs, parentheses and the functions ``sqrt exp log sin cos tan abs``. The
result is a small tree of closures evaluated with numpy, so one expression is
evaluated for thousands of parameter samples at once.

Takes: expression text and the names it may use.
Returns: :class:`Expression`, whose ``evaluate(env)`` gives an ndarray.
"""

from __future__ import annotations

import ast
import difflib
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import SpecError

__all__ = ["Expression", "parse_expression", "FUNCTIONS"]

FUNCTIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "sqrt": np.sqrt,
    "exp": np.exp,
    "log": np.log,
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "abs": np.abs,
}

_MAX_LENGTH = 2000
# Nesting depth of the compiled tree (parentheses, powers, signs, calls). Chains
# of + - or * / are compiled as one flat fold and count once, so a long sum of
# terms is never "too deep"; the limit keeps evaluation far from Python's
# recursion limit.
_MAX_DEPTH = 60

_BINARY = {
    ast.Add: np.add,
    ast.Sub: np.subtract,
    ast.Mult: np.multiply,
    ast.Div: np.divide,
    ast.Pow: np.power,
}

_CHAINS = ((ast.Add, ast.Sub), (ast.Mult, ast.Div))

_OPERATOR_TEXT = {
    ast.FloorDiv: "//", ast.Mod: "%", ast.MatMult: "@", ast.LShift: "<<", ast.RShift: ">>",
    ast.BitOr: "|", ast.BitXor: "^", ast.BitAnd: "&", ast.Invert: "~", ast.Not: "not",
}

_Evaluator = Callable[[Mapping[str, np.ndarray]], np.ndarray]


@dataclass(frozen=True)
class Expression:
    """A parsed, safe arithmetic expression.

    Attributes
    ----------
    text : str
        The source text as written in the spec.
    names : frozenset of str
        Parameter and let names the expression uses.
    """

    text: str
    names: frozenset[str]
    _run: _Evaluator

    def evaluate(self, env: Mapping[str, np.ndarray | float]) -> np.ndarray:
        """Evaluate with numpy broadcasting; floating errors give inf/nan, never raise."""
        arrays = {k: np.asarray(v, dtype=float) for k, v in env.items()}
        with np.errstate(all="ignore"):
            return np.asarray(self._run(arrays), dtype=float)

    @property
    def is_constant(self) -> bool:
        return not self.names


def parse_expression(value: object, allowed: Sequence[str], *, what: str = "expression"
                     ) -> Expression:
    """Parse a number or an expression string into an :class:`Expression`.

    Parameters
    ----------
    value : float, int or str
        A plain number, or an arithmetic expression over ``allowed`` names.
    allowed : sequence of str
        Names the expression may reference.
    what : str
        Used in error messages.

    Raises
    ------
    SpecError
        On anything that is not a plain arithmetic expression over the
        allowed names (the message says what was found and where).
    """
    if isinstance(value, bool):
        raise SpecError(f"{what}: expected a number or an expression string, got a boolean")
    if isinstance(value, int | float):
        number = _as_float(value)
        return Expression(repr(value), frozenset(), lambda env, c=number: np.float64(c))
    if not isinstance(value, str):
        raise SpecError(f"{what}: expected a number or an expression string, "
                        f"got {type(value).__name__}")
    text = value.strip()
    if not text:
        raise SpecError(f"{what}: empty expression")
    if len(text) > _MAX_LENGTH:
        raise SpecError(f"{what}: expression longer than {_MAX_LENGTH} characters")
    try:
        with warnings.catch_warnings():
            # e.g. invalid escape sequences in a string literal: the string is
            # rejected below anyway, and nothing may be printed around the error.
            warnings.simplefilter("ignore")
            tree = ast.parse(text, mode="eval")
    except (SyntaxError, ValueError, RecursionError, MemoryError) as exc:
        detail = getattr(exc, "msg", None) or type(exc).__name__
        raise SpecError(f"{what}: cannot parse {text!r} ({detail})") from None
    allowed_set = frozenset(allowed)
    used: set[str] = set()
    run = _compile(tree.body, allowed_set, used, what, text, 0)
    return Expression(text, frozenset(used), run)


def _compile(node: ast.AST, allowed: frozenset[str], used: set[str], what: str, text: str,
             depth: int) -> _Evaluator:
    if depth > _MAX_DEPTH:
        raise SpecError(f"{what}: expression {text!r} is nested too deeply")
    nxt = depth + 1
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, int | float):
            raise SpecError(f"{what}: only numbers are allowed as constants in {text!r}, "
                            f"found {node.value!r}")
        number = _as_float(node.value)
        return lambda env, c=number: np.float64(c)
    if isinstance(node, ast.Name):
        name = node.id
        if name not in allowed:
            hint = _nearest(name, sorted(allowed) + sorted(FUNCTIONS))
            extra = f" (did you mean '{hint}'?)" if hint else ""
            raise SpecError(f"{what}: unknown name '{name}' in {text!r}{extra}; "
                            f"known names: {', '.join(sorted(allowed)) or 'none'}")
        used.add(name)
        return lambda env, n=name: env[n]
    if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
        group = next((g for g in _CHAINS if isinstance(node.op, g)), None)
        if group is not None:
            return _compile_chain(node, group, allowed, used, what, text, nxt)
        fn = _BINARY[type(node.op)]
        left = _compile(node.left, allowed, used, what, text, nxt)
        right = _compile(node.right, allowed, used, what, text, nxt)
        return lambda env: fn(left(env), right(env))
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        operand = _compile(node.operand, allowed, used, what, text, nxt)
        if isinstance(node.op, ast.USub):
            return lambda env: np.negative(operand(env))
        return operand
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name):
            raise SpecError(f"{what}: {_node_kind(node.func)} not allowed as a callee in "
                            f"{text!r}; only {', '.join(FUNCTIONS)} may be called")
        if node.func.id not in FUNCTIONS:
            hint = _nearest(node.func.id, sorted(FUNCTIONS))
            extra = f" (did you mean '{hint}'?)" if hint else ""
            raise SpecError(f"{what}: function '{node.func.id}' is not allowed in {text!r}"
                            f"{extra}; allowed: {', '.join(FUNCTIONS)}")
        if node.keywords or len(node.args) != 1 or isinstance(node.args[0], ast.Starred):
            raise SpecError(f"{what}: {node.func.id}() takes exactly one argument in {text!r}")
        fn = FUNCTIONS[node.func.id]
        arg = _compile(node.args[0], allowed, used, what, text, nxt)
        return lambda env: fn(arg(env))
    raise SpecError(f"{what}: {_node_kind(node)} not allowed in {text!r}; only numbers, "
                    f"names, + - * / **, parentheses and {', '.join(FUNCTIONS)}() are allowed")


def _compile_chain(node: ast.BinOp, group: tuple[type, ...], allowed: frozenset[str],
                   used: set[str], what: str, text: str, depth: int) -> _Evaluator:
    # a + b - c + d parses as (((a + b) - c) + d); walking the left spine
    # iteratively keeps long sums and products flat. The fold applies the same
    # operations in the same order, so the result is bit-identical.
    steps: list[tuple[Callable, ast.AST]] = []
    while isinstance(node, ast.BinOp) and isinstance(node.op, group):
        steps.append((_BINARY[type(node.op)], node.right))
        node = node.left
    steps.reverse()
    first = _compile(node, allowed, used, what, text, depth)
    rest = [(fn, _compile(right, allowed, used, what, text, depth)) for fn, right in steps]

    def run(env: Mapping[str, np.ndarray]) -> np.ndarray:
        acc = first(env)
        for fn, operand in rest:
            acc = fn(acc, operand(env))
        return acc

    return run


def _node_kind(node: ast.AST) -> str:
    if isinstance(node, ast.BinOp | ast.UnaryOp):
        op = _OPERATOR_TEXT.get(type(node.op), type(node.op).__name__)
        return f"operator '{op}'"
    return {ast.Attribute: "attribute access", ast.Subscript: "subscripts",
            ast.Lambda: "lambda", ast.Compare: "comparisons", ast.BoolOp: "boolean operators",
            ast.IfExp: "conditional expressions", ast.Call: "function call",
            ast.Constant: "constant"}.get(type(node), type(node).__name__)


def _as_float(value: int | float) -> float:
    try:
        return float(value)
    except OverflowError:  # an integer beyond the float range
        return math.inf if value > 0 else -math.inf


def _nearest(word: str, options: Sequence[str]) -> str | None:
    match = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return match[0] if match else None
