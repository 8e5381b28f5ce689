"""The spec-file expression language (CONTRACT §1, qftsynth.model.expr).

Expressions allow numbers, names, ``+ - * / **``, parentheses and
``sqrt exp log sin cos tan abs`` — nothing else. References are plain Python
arithmetic and :mod:`math` on the same numbers (an implementation that
shares nothing with the numpy closures under test), or hand arithmetic.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import pytest

from qftsynth import SpecError
from qftsynth.model.expr import FUNCTIONS, parse_expression

NAMES = ("k", "a", "Kb", "Kt", "Ra", "b2")
ENV = {"k": 2.5, "a": -1.25, "Kb": 52.5e-3, "Kt": 52.5e-3, "Ra": 2.07, "b2": 6.2e-6}


def value(text: str, env: dict | None = None, names=NAMES) -> float:
    return float(parse_expression(text, names).evaluate(ENV if env is None else env))


k, a = ENV["k"], ENV["a"]

# (expression, reference computed with Python floats and math)
MATH_CASES = [
    ("k*a", k * a),
    ("k + a", k + a),
    ("k - a", k - a),
    ("k / a", k / a),
    ("k ** a", k ** a),
    ("Kb*Kt/Ra + b2", ENV["Kb"] * ENV["Kt"] / ENV["Ra"] + ENV["b2"]),
    ("sqrt(k)", math.sqrt(k)),
    ("exp(a)", math.exp(a)),
    ("log(k)", math.log(k)),
    ("sin(a)", math.sin(a)),
    ("cos(a)", math.cos(a)),
    ("tan(a)", math.tan(a)),
    ("abs(a)", math.fabs(a)),
    ("sqrt(k)*exp(-a)/log(k + 1)", math.sqrt(k) * math.exp(-a) / math.log(k + 1)),
    ("sin(k)**2 + cos(k)**2", math.sin(k) ** 2 + math.cos(k) ** 2),
    ("-(k - a)*(k + a)", -(k - a) * (k + a)),
    ("1/(1 + k**2)", 1 / (1 + k ** 2)),
]

# (expression, value worked out by hand): precedence and associativity as in
# ordinary arithmetic (and Python): ** binds tighter than unary minus and is
# right-associative; / is true division.
HAND_CASES = [
    ("2 + 3*4", 14.0),
    ("(2 + 3)*4", 20.0),
    ("10 - 4 - 3", 3.0),
    ("1/4*2", 0.5),
    ("8/4/2", 1.0),
    ("7/2", 3.5),
    ("-2**2", -4.0),
    ("(-2)**2", 4.0),
    ("2**3**2", 512.0),
    ("2**-1", 0.5),
    ("+3 - -2", 5.0),
    ("1e3 + 2.5e-1", 1000.25),
    ("1_000*2", 2000.0),
    ("((((3))))", 3.0),
    ("abs(-7)", 7.0),
    ("sqrt(16)", 4.0),
    ("32.39*1500", 48585.0),
]


@pytest.mark.parametrize(("text", "expected"), MATH_CASES, ids=[c[0] for c in MATH_CASES])
def test_values_match_python_math(text, expected):
    assert value(text) == pytest.approx(expected, rel=1e-14, abs=0.0)


@pytest.mark.parametrize(("text", "expected"), HAND_CASES, ids=[c[0] for c in HAND_CASES])
def test_values_by_hand(text, expected):
    assert value(text, {}, ()) == expected


def test_function_set_is_exactly_the_contract():
    assert set(FUNCTIONS) == {"sqrt", "exp", "log", "sin", "cos", "tan", "abs"}


def test_vectorized_over_arrays():
    kk = np.linspace(0.5, 3.0, 6)
    aa = np.array([-2.0, -0.5, 0.0, 0.25, 1.0, 4.0])
    expr = parse_expression("k*exp(a) - sqrt(k)/(1 + a**2) + abs(sin(a*k))", ["k", "a"])
    out = expr.evaluate({"k": kk, "a": aa})
    assert out.shape == (6,)
    ref = [x * math.exp(y) - math.sqrt(x) / (1 + y ** 2) + abs(math.sin(y * x))
           for x, y in zip(kk.tolist(), aa.tolist(), strict=True)]
    np.testing.assert_allclose(out, ref, rtol=1e-14, atol=0.0)
    assert expr.names == frozenset({"k", "a"})
    assert not expr.is_constant


def test_vectorized_broadcasts():
    expr = parse_expression("k + a", ["k", "a"])
    out = expr.evaluate({"k": np.array([[1.0], [2.0]]), "a": np.array([10.0, 20.0, 30.0])})
    np.testing.assert_array_equal(out, [[11.0, 21.0, 31.0], [12.0, 22.0, 32.0]])


def test_constant_expressions():
    expr = parse_expression("3*2", ["k"])
    assert expr.is_constant and expr.names == frozenset()
    assert float(expr.evaluate({"k": np.arange(4.0)})) == 6.0
    assert expr.text == "3*2"
    # only the names actually used are reported
    assert parse_expression("k*2", ["k", "a"]).names == frozenset({"k"})


@pytest.mark.parametrize(("number", "expected"),
                         [(3, 3.0), (-2.5, -2.5), (0, 0.0), (10 ** 400, math.inf),
                          (-(10 ** 400), -math.inf)])
def test_plain_numbers(number, expected):
    assert float(parse_expression(number, ()).evaluate({})) == expected


def test_long_flat_sums_and_products():
    # a sum of 1000 terms is not "deep": + - and * / chains are folded flat
    text = "1" + "+1" * 999
    assert len(text) == 1999
    assert value(text, {}, ()) == 1000.0
    prod = "k" + "*k" * 300
    assert value(prod, {"k": 1.01}, ["k"]) == pytest.approx(1.01 ** 301, rel=1e-12)
    # mixed chains keep left-to-right order: ((((8 - 4) - 2) + 1) ...)
    assert value("8 - 4 - 2 + 1 - 0.5", {}, ()) == 2.5
    assert value("64 / 4 / 2 * 3 / 8", {}, ()) == 3.0


@pytest.mark.parametrize("text", ["10**10**10", "9**9**9**9", "(10**10)**(10**10)",
                                  "exp(exp(exp(10)))", "1" + "0" * 500])
def test_huge_values_are_inf_and_fast(text):
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = value(text, {}, ())
    assert time.perf_counter() - t0 < 0.5
    assert result == math.inf


@pytest.mark.parametrize(("text", "expected"), [("1/0", math.inf), ("-1/0", -math.inf),
                                                ("log(0)", -math.inf)])
def test_floating_errors_give_inf_not_exceptions(text, expected):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert value(text, {}, ()) == expected


@pytest.mark.parametrize("text", ["0/0", "sqrt(-1)", "log(-1)", "(-8)**(1/3)"])
def test_floating_errors_give_nan_not_exceptions(text):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert math.isnan(value(text, {}, ()))


# (text, a fragment the message must contain)
REJECTED = [
    ("__import__('os')", "'__import__' is not allowed"),
    ("__import__('os').system('true')", "attribute access"),
    ("k.__class__", "attribute access"),
    ("k.real", "attribute access"),
    ("lambda: 1", "lambda"),
    ("(lambda: k)()", "lambda"),
    ("k[0]", "subscripts"),
    ("k < 1", "comparisons"),
    ("k == a", "comparisons"),
    ("k and a", "boolean operators"),
    ("not k", "operator 'not'"),
    ("k if a else 1", "conditional expressions"),
    ("eval(1)", "'eval' is not allowed"),
    ("exec('1')", "'exec' is not allowed"),
    ("open('/etc/passwd')", "'open' is not allowed"),
    ("sqr(k)", "did you mean 'sqrt'"),
    ("max(k, a)", "'max' is not allowed"),
    ("sqrt(k, a)", "exactly one argument"),
    ("sqrt()", "exactly one argument"),
    ("sqrt(x=k)", "exactly one argument"),
    ("sqrt(*k)", "exactly one argument"),
    ("k // 2", "operator '//'"),
    ("k % 2", "operator '%'"),
    ("k @ a", "operator '@'"),
    ("k << 1", "operator '<<'"),
    ("k ^ 1", "operator '^'"),
    ("~k", "operator '~'"),
    ("'abc'", "only numbers"),
    ("b'abc'", "only numbers"),
    ("1j", "only numbers"),
    ("True", "only numbers"),
    ("None", "only numbers"),
    ("...", "only numbers"),
    ("(k, a)", "Tuple"),
    ("[k]", "List"),
    ("{k: 1}", "Dict"),
    ("{k}", "Set"),
    ("f'{k}'", "JoinedStr"),
    ("(x := 1)", "NamedExpr"),
    ("[x for x in k]", "ListComp"),
    ("(x for x in k)", "GeneratorExp"),
    ("zz", "unknown name 'zz'"),
    ("kk + 1", "did you mean 'k'"),
    ("inf", "unknown name 'inf'"),
    ("pi", "unknown name 'pi'"),
    ("1 +", "cannot parse"),
    ("k = 1", "cannot parse"),
    ("import os", "cannot parse"),
    ("k; a", "cannot parse"),
    ("", "empty expression"),
    ("   ", "empty expression"),
    ("1" + "+1" * 1000, "longer than"),
    ("k\x00", "cannot parse"),
]


@pytest.mark.parametrize(("text", "fragment"), REJECTED, ids=[r[0][:30] for r in REJECTED])
def test_rejected(text, fragment):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(SpecError) as info:
            parse_expression(text, ["k", "a"], what="den[1]")
    message = info.value.message
    assert fragment in message
    assert message.startswith("den[1]: ")


def test_unknown_name_lists_known_names():
    with pytest.raises(SpecError, match=r"known names: a, k$"):
        parse_expression("b", ["k", "a"])
    with pytest.raises(SpecError, match=r"known names: none"):
        parse_expression("k", [])


@pytest.mark.parametrize("value_", [True, False, None, [1], {"a": 1}, 1 + 2j])
def test_non_numbers_rejected(value_):
    with pytest.raises(SpecError, match="expected a number or an expression string"):
        parse_expression(value_, ["k"])


@pytest.mark.parametrize("text", [
    "(" * 500 + "1" + ")" * 500,         # beyond the parser's nesting limit
    "-" * 1999 + "1",                    # 1999 nested unary minus
    "sqrt(" * 150 + "1" + ")" * 150,     # deep calls
    "2**" * 500 + "2",                   # a power tower 500 high
    "k+(" * 150 + "1" + ")" * 150,       # k+(k+(k+(...))): nested to the right, not flat
])
def test_deep_nesting_is_a_spec_error_not_a_crash(text):
    assert len(text) <= 2000
    t0 = time.perf_counter()
    with pytest.raises(SpecError):
        parse_expression(text, ["k"])
    assert time.perf_counter() - t0 < 1.0


def test_moderate_nesting_is_fine():
    # parentheses that only regroup a left-to-right sum add no depth at all
    text = "(" * 150 + "k" + "+1)" * 150
    assert value(text, {"k": 0.5}, ["k"]) == 150.5
    # 40 levels of real nesting, k+(k+(...(k+1))), are well within the limit
    text = "k+(" * 40 + "1" + ")" * 40
    assert value(text, {"k": 0.5}, ["k"]) == 21.0
