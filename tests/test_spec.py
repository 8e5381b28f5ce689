"""Spec files → Problem (CONTRACT §1, qftsynth.io.spec).

Positive tests on the examples (reference values computed here by hand from
the sources the examples cite), the three transfer-function forms, the
documented defaults, problems built in code, and hypothesis fuzzing of the
loader and of the expression parser: a spec loads or raises SpecError,
nothing else, ever.
"""

from __future__ import annotations

import ast
import copy
import math
import operator
import re
import tomllib
import warnings
from datetime import timedelta
from pathlib import Path

import control
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

import qftsynth as qs
from qftsynth.io.spec import parse_tf
from qftsynth.model.expr import parse_expression
from qftsynth.model.multiloop import MultiLoopProblem

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EXAMPLE_FILES = sorted(EXAMPLES.glob("*.toml"))


def example_text(stem: str) -> str:
    return (EXAMPLES / f"{stem}.toml").read_text(encoding="utf-8")


# ---------------------------------------------------------------------------
# A tiny TOML writer for the fuzz: every top-level key as `key = <inline value>`,
# tables as inline tables, arrays of tables as arrays of inline tables.
# ---------------------------------------------------------------------------
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _toml_string(s: str) -> str:
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def toml_dumps(doc: dict) -> str:
    return "".join(f"{_toml_key(k)} = {toml_value(v)}\n" for k, v in doc.items())


@pytest.mark.parametrize("path", EXAMPLE_FILES, ids=[p.stem for p in EXAMPLE_FILES])
def test_toml_writer_round_trips_examples(path):
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    assert tomllib.loads(toml_dumps(doc)) == doc


# ---------------------------------------------------------------------------
# The examples
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("path", EXAMPLE_FILES, ids=[p.stem for p in EXAMPLE_FILES])
def test_every_example_loads(path):
    problem = qs.load_spec(path)
    if isinstance(problem, MultiLoopProblem):  # CONTRACT §8 (tests/test_multiloop_spec.py)
        # (hand designs optional: the LV column and the heat exchanger's diagonal
        # problem have no published design of their form to ship)
        assert problem.source == str(path) and problem.specs and problem.n_loops >= 2
        return
    assert isinstance(problem, qs.Problem)
    assert problem.source == str(path)
    assert problem.specs and problem.design_omega.size
    assert np.all(np.diff(problem.design_omega) > 0)
    assert np.all(np.isfinite(problem.check_omega)) and np.all(problem.check_omega > 0)
    assert problem.check_omega[0] < problem.design_omega[0]
    assert problem.check_omega[-1] > problem.design_omega[-1]
    assert problem.prefilter is not None if problem.has_tracking else problem.prefilter is None
    for hand in problem.hand_designs:
        assert np.all(np.isfinite(hand.controller.freqresp(problem.design_omega)))


def test_example_file_loads_same_as_text():
    path = EXAMPLES / "toolbox_1.toml"
    a = qs.load_spec(path)
    b = qs.loads_spec(path.read_text(encoding="utf-8"), file=str(path))
    np.testing.assert_array_equal(a.check_omega, b.check_omega)
    for x, y in zip(a.specs, b.specs, strict=True):
        assert (x.kind, x.band, x.name) == (y.kind, y.band, y.name)
        np.testing.assert_array_equal(x.upper_mag(OMEGA), y.upper_mag(OMEGA))
    assert b.source == str(path)


def test_fip_paper_nominal_plant_by_hand():
    # The paper (shared/paper, eqs. (5)-(6)) writes the flywheel inverted pendulum as
    #   P = nu*phi*s / (s^3 + (b1*phi + rho*zeta) s^2 + phi*(b1*rho/JC2 - gamma) s
    #                    - gamma*phi*rho/JC2)
    # with rho = Kb*Kt/Ra + b2, nu = Kt/Ra, phi = 1/(J1 + m2*l1^2),
    # gamma = (m1*lC1 + m2*l1)*g, zeta = 1/JC2 + phi, and prints these values (SI):
    l1, lC1, m1, m2 = 0.040, 0.0192, 0.0224, 0.340
    b1, b2, J1, JC2 = 62e-6, 6.2e-6, 16.1e-6, 6.96e-6
    Kb = Kt = 52.5e-3
    Ra, g = 2.07, 9.81
    rho = Kb * Kt / Ra + b2
    nu = Kt / Ra
    phi = 1.0 / (J1 + m2 * l1 * l1)
    gamma = (m1 * lC1 + m2 * l1) * g
    zeta = 1.0 / JC2 + phi
    num = [nu * phi, 0.0]
    den = [1.0, b1 * phi + rho * zeta, phi * (b1 * rho / JC2 - gamma), -gamma * phi * rho / JC2]

    problem = qs.load_spec(EXAMPLES / "fip_paper.toml")
    pn, pd = problem.plant.polynomials(problem.plant.nominal_values())
    np.testing.assert_allclose(pn[0], num, rtol=1e-13, atol=0)
    np.testing.assert_allclose(pd[0], den, rtol=1e-13, atol=0)
    # and, rounded as quoted: 45.28 s / (s^3 + 194.7 s^2 - 224.5 s - 4.723e4)
    assert round(pn[0, 0], 2) == 45.28 and pn[0, 1] == 0.0
    assert [round(pd[0, 1], 1), round(pd[0, 2], 1), round(pd[0, 3] / 1e4, 3)] == \
        [194.7, -224.5, -4.723]

    # "100 % uncertainty" in Kb, Kt, Ra, JC2, m2: each in [nominal, 2 x nominal]
    unc = {p.name: p for p in problem.plant.uncertain}
    assert set(unc) == {"Kb", "Kt", "Ra", "JC2", "m2"}
    for name, nominal in (("Kb", Kb), ("Kt", Kt), ("Ra", Ra), ("JC2", JC2), ("m2", m2)):
        assert (unc[name].min, unc[name].nominal, unc[name].max) == (nominal, nominal,
                                                                      2 * nominal)
    fixed = {p.name: p.nominal for p in problem.plant.parameters if not p.uncertain}
    assert fixed == {"l1": l1, "lC1": lC1, "m1": m1, "b1": b1, "b2": b2, "J1": J1, "g": g}


def test_fip_printed_plant():
    # The paper's printed transfer function: 1570 s / (s^3 + 278 s^2 - 135 s - 1.66e5)
    problem = qs.load_spec(EXAMPLES / "fip_printed.toml")
    assert problem.plant.uncertain == ()
    pn, pd = problem.plant.polynomials(problem.plant.nominal_values())
    np.testing.assert_array_equal(pn[0], [1570.0, 0.0])
    np.testing.assert_array_equal(pd[0], [1.0, 278.0, -135.0, -1.66e5])


def test_toolbox_1_plant_and_hand_design():
    # QFT Toolbox manual, example 1: P = k/((s+a)(s+b)), k in [1,10], a in [1,5], b in [20,30];
    # the manual's controller G = 379 (s/42 + 1) / (s^2/247^2 + s/247 + 1).
    problem = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    assert [(p.name, p.min, p.max) for p in problem.plant.parameters] == \
        [("k", 1.0, 10.0), ("a", 1.0, 5.0), ("b", 20.0, 30.0)]
    pn, pd = problem.plant.polynomials(np.array([[10.0, 5.0, 30.0]]))
    np.testing.assert_array_equal(pn[0], [10.0])
    np.testing.assert_array_equal(pd[0], [1.0, 35.0, 150.0])  # (s+5)(s+30)
    g = problem.hand_design("manual").controller
    for w in (0.1, 1.0, 42.0, 247.0, 1000.0):
        s = 1j * w
        ref = 379 * (s / 42 + 1) / (s * s / 247 ** 2 + s / 247 + 1)
        assert abs(g.freqresp(np.array([w]))[0] - ref) <= 1e-10 * abs(ref)


def test_toolbox_2_tracking_and_prefilter():
    # QFT Toolbox manual, example 2: tracking models
    #   upper = (0.6584 s + 19.752)/(s^2 + 4 s + 19.752), lower = 120/(s^3 + 17 s^2 + 82 s + 120)
    # and the manual's prefilter F = 1/(s^2/16 + 0.35 s + 1).
    problem = qs.load_spec(EXAMPLES / "toolbox_2.toml")
    spec = problem.tracking_spec
    assert spec.band == (0.0, 10.0)
    f = problem.hand_design("manual").prefilter
    for w in (0.1, 1.0, 4.0, 10.0):
        s = 1j * w
        up = (0.6584 * s + 19.752) / (s * s + 4 * s + 19.752)
        lo = 120 / (s ** 3 + 17 * s * s + 82 * s + 120)
        assert spec.upper_mag(np.array([w]))[0] == pytest.approx(abs(up), rel=1e-12)
        assert spec.lower_mag(np.array([w]))[0] == pytest.approx(abs(lo), rel=1e-12)
        ref = 1 / (s * s / 16 + 0.35 * s + 1)
        assert abs(f.freqresp(np.array([w]))[0] - ref) <= 1e-12 * abs(ref)


# ---------------------------------------------------------------------------
# Transfer-function forms: number, {num, den}, {gain, zeros, poles}
# ---------------------------------------------------------------------------
OMEGA = np.array([0.01, 0.3, 1.0, 4.0, 17.0, 300.0])
_WD = math.sqrt(16 - 2.8 ** 2)  # 16/(s^2 + 5.6 s + 16): poles -2.8 ± j sqrt(16 - 2.8^2)

# (forms of one system, the system as a Python function of s)
SAME_SYSTEMS = [
    ([0.5, "1/2", {"num": [0.5], "den": [1]}, {"num": [1], "den": [2]},
      {"gain": 0.5, "zeros": [], "poles": []}, {"gain": 0.5}],
     lambda s: 0.5 + 0 * s),
    ([{"num": [2, 6], "den": [1, 5, 4]}, {"num": [0, 0, 2, 6], "den": [0, 1, 5, 4]},
      {"gain": 2, "zeros": [-3], "poles": [-1, -4]}, {"gain": 2, "zeros": ["-3"],
                                                       "poles": ["-4", -1.0]}],
     lambda s: 2 * (s + 3) / ((s + 1) * (s + 4))),
    ([{"num": [16], "den": [1, 5.6, 16]}, {"num": [1], "den": ["1/16", 0.35, 1]},
      {"gain": 16, "zeros": [], "poles": [f"-2.8+{_WD!r}j", f"-2.8-{_WD!r}j"]},
      {"gain": 16, "zeros": [], "poles": [[-2.8, -_WD], [-2.8, _WD]]}],
     lambda s: 16 / (s * s + 5.6 * s + 16)),
    ([{"num": [1, 0], "den": [1, 2, 101]}, {"gain": 1, "zeros": [0], "poles": ["-1+10j",
                                                                             "-1-10j"]}],
     lambda s: s / (s * s + 2 * s + 101)),
]


@pytest.mark.parametrize(("forms", "system"), SAME_SYSTEMS, ids=["constant", "real", "complex",
                                                                "zero_at_origin"])
def test_tf_forms_give_the_same_response(forms, system):
    ref = np.array([system(1j * w) for w in OMEGA])
    for form in forms:
        got = parse_tf(form).freqresp(OMEGA)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=0, err_msg=repr(form))


def test_tf_forms_in_a_spec_file():
    # the same output-disturbance weight written three ways in a spec file
    base = example_text("toolbox_1")
    weight = "bound = { num = [0.02, 1.28, 14.96, 48], den = [1, 14.4, 169] }"
    assert base.count(weight) == 1
    roots_num = np.roots([0.02, 1.28, 14.96, 48])
    roots_den = np.roots([1, 14.4, 169])

    def fmt(r):
        return f'"{float(r.real)!r}{float(r.imag):+.17g}j"'

    zpk = ("bound = { gain = 0.02, zeros = [" + ", ".join(fmt(r) for r in roots_num)
           + "], poles = [" + ", ".join(fmt(r) for r in roots_den) + "] }")
    mags = []
    for text in (weight, zpk):
        problem = qs.loads_spec(base.replace(weight, text))
        mags.append(problem.specs[1].upper_mag(OMEGA))
    s = 1j * OMEGA
    ref = np.abs((0.02 * s ** 3 + 1.28 * s ** 2 + 14.96 * s + 48) / (s * s + 14.4 * s + 169))
    for m in mags:
        np.testing.assert_allclose(m, ref, rtol=1e-10)


# (value, fragment of the error message)
BAD_TF = [
    (True, "boolean"),
    ([1, 2], "got a list"),
    ({"num": [1], "den": [1], "gain": 1}, "mixes"),
    ({"num": [1]}, "missing 'den'"),
    ({"den": [1]}, "missing 'num'"),
    ({}, "missing 'num'"),
    ({"num": [1], "den": [0, 0]}, "identically zero"),
    ({"num": [0], "den": [1]}, "identically zero"),
    ({"num": [], "den": [1]}, "non-empty list"),
    ({"num": 1, "den": [1]}, "non-empty list"),
    ({"num": [1] * 65, "den": [1]}, "more than 64"),
    ({"num": ["k"], "den": [1]}, "unknown name 'k'"),
    ({"num": [1], "den": [1, "1/0"]}, "finite"),
    ({"num": [1], "den": [1, float("nan")]}, "finite"),
    ({"zeros": [], "poles": [-1]}, "missing 'gain'"),
    ({"gain": 1, "poles": ["-1+2j"]}, "conjugate"),
    ({"gain": 1, "poles": ["x"]}, "complex number"),
    ({"gain": 1, "poles": [True]}, "complex"),
    ({"gain": 1, "poles": [[1, 2, 3]]}, "[re, im]"),
    ({"gain": 1, "poles": "-1"}, "list of roots"),
    ({"gain": 1, "poles": ["infj"]}, "finite"),
    ({"gain": 1, "poles": [10 ** 400]}, "finite"),
    ({"gain": float("inf")}, "finite"),
    ({"gain": 1, "poels": [-1]}, "did you mean 'poles'"),
    ({"num": [1], "dne": [1]}, "did you mean 'den'"),
    ("eval(1)", "'eval' is not allowed"),
    ({"num": [1e-300, 1, 1e300], "den": [1, 1]}, "invalid transfer function"),
]


@pytest.mark.parametrize(("value", "fragment"), BAD_TF, ids=[repr(v)[:40] for v, _ in BAD_TF])
def test_bad_transfer_functions(value, fragment):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(qs.SpecError) as info:
            with np.errstate(all="raise"):  # parse_tf must not lean on numpy's defaults
                parse_tf(value)
    assert fragment in info.value.message


# ---------------------------------------------------------------------------
# Defaults (CONTRACT §1 rules, documented in qftsynth.model.problem)
# ---------------------------------------------------------------------------
def _without(text: str, *snippets: str) -> str:
    for snippet in snippets:
        assert text.count(snippet) == 1, snippet
        text = text.replace(snippet, "")
    return text


def test_omitted_prefilter_on_tracking_problem_gets_default_structure():
    text = _without(example_text("toolbox_2"), "[prefilter]\ncomplex_poles = 1\n")
    problem = qs.loads_spec(text)
    # PrefilterStructure docstring: "Default for a tracking problem without a
    # [prefilter] table: two real poles."
    assert problem.prefilter == qs.PrefilterStructure(real_zeros=0, real_poles=2,
                                                      complex_zeros=0, complex_poles=0)


def test_prefilter_counts_omitted_are_zero():
    problem = qs.load_spec(EXAMPLES / "toolbox_2.toml")  # [prefilter] complex_poles = 1 only
    assert problem.prefilter == qs.PrefilterStructure(real_zeros=0, real_poles=0,
                                                      complex_zeros=0, complex_poles=1)
    text = example_text("toolbox_2").replace("[prefilter]\ncomplex_poles = 1\n", "[prefilter]\n")
    assert qs.loads_spec(text).prefilter == qs.PrefilterStructure(0, 0, 0, 0)


def test_no_tracking_spec_means_no_prefilter():
    text = example_text("toolbox_1") + "\n[prefilter]\nreal_poles = 1\n"
    assert qs.loads_spec(text).prefilter is None


def test_omitted_controller_templates_check_and_band():
    text = _without(example_text("toolbox_2"),
                    "[controller]                       # the manual's structure: 2 real zeros, "
                    "1 real pole, 1 complex pole pair\nreal_zeros = 2\nreal_poles = 1\n"
                    "complex_poles = 1\n",
                    '[templates]\nmethod = "grid"\npoints = 10\n',
                    "band = [0.0, 10.0]\n")
    problem = qs.loads_spec(text)
    assert problem.controller == qs.ControllerStructure(0, 0, 0, 0, 0, "auto")
    # Sampling docstring: grid, 10 points per uncertain parameter up to three parameters
    assert problem.sampling == qs.Sampling("grid", None, 0)
    assert problem.sampling.resolved_points(2) == 10
    # Problem docstring: 2,000 log-spaced points, a decade below the lowest and a decade
    # above the highest design frequency (design = 0.1 ... 100 rad/s)
    np.testing.assert_allclose(problem.check_omega, np.logspace(-2, 3, 2000), rtol=1e-12)
    assert problem.tracking_spec.band == (0.0, math.inf)


def test_explicit_check_grid_includes_design_frequencies():
    text = example_text("toolbox_2").replace(
        "design = [0.1, 0.5, 1, 2, 10, 15, 100]",
        "design = [0.1, 0.5, 1, 2, 10, 15, 100]\ncheck = { min = 0.01, max = 1000.0, points = 50 }")
    problem = qs.loads_spec(text)
    check = problem.check_omega
    assert check[0] == 0.01 and check[-1] == 1000.0
    assert np.all(np.isin([0.1, 0.5, 1, 2, 10, 15, 100], check))
    assert np.all(np.diff(check) > 0) and 50 <= check.size <= 57
    np.testing.assert_allclose(np.setdiff1d(check, [0.1, 0.5, 1, 2, 10, 15, 100]),
                               np.setdiff1d(np.logspace(-2, 3, 50), [0.1, 0.5, 1, 2, 10, 15,
                                                                     100]), rtol=1e-12)


def test_parameters_fixed_nominal_and_sampling():
    text = example_text("toolbox_2").replace(
        "a = { nominal = 1.0, min = 1.0, max = 10.0 }",
        'a = { min = 2.0, max = 2.0 }\nc = 3\n[plant.let]\nka = "k*a*c/3"').replace(
        'num = ["k*a"]', 'num = ["ka"]').replace(
        "k = { nominal = 1.0, min = 1.0, max = 10.0 }", "k = { min = 1.0, max = 10.0 }")
    problem = qs.loads_spec(text)
    params = {p.name: p for p in problem.plant.parameters}
    assert (params["k"].nominal, params["k"].uncertain) == (5.5, True)  # midpoint by default
    assert (params["a"].nominal, params["a"].uncertain) == (2.0, False)  # min == max: fixed
    assert (params["c"].nominal, params["c"].uncertain) == (3.0, False)  # plain number: fixed
    pn, pd = problem.plant.polynomials(problem.plant.nominal_values())
    np.testing.assert_allclose(pn[0], [5.5 * 2.0 * 3.0 / 3.0])
    np.testing.assert_array_equal(pd[0], [1.0, 2.0, 0.0])


@pytest.mark.parametrize("method", ["grid", "vertices", "edges", "random"])
def test_sampling_methods_load(method):
    text = example_text("toolbox_1").replace('method = "grid"', f'method = "{method}"')
    if method == "vertices":
        text = text.replace("points = 10\n", "")
    problem = qs.loads_spec(text)
    assert problem.sampling.method == method
    tpl = qs.templates(problem)
    expected = {"grid": 10 ** 3, "vertices": 2 ** 3, "edges": 3 * 4 * 10 - 8 * 2,
                "random": 10}[method]
    # the nominal (k, a, b) = (1, 1, 20) is a vertex and a grid point, never random
    assert tpl.n_plants == expected + (method == "random")


# ---------------------------------------------------------------------------
# A problem built in code gives the same templates as the spec file
# ---------------------------------------------------------------------------
def toolbox2_plant(k: float, a: float) -> control.TransferFunction:
    """QFT Toolbox example 2 plant k a/(s (s + a)) as a python-control object."""
    return control.tf([k * a], [1.0, a, 0.0])


def _toolbox2_in_code(plant: qs.PlantFamily) -> qs.Problem:
    return qs.Problem(
        name="toolbox-2-code", plant=plant,
        specs=(qs.Spec.stability(1.2),
               qs.Spec.tracking(control.tf([0.6584, 19.752], [1, 4, 19.752]),
                                control.tf([120], [1, 17, 82, 120]), band=(0.0, 10.0))),
        design_omega=np.array([0.1, 0.5, 1, 2, 10, 15, 100]),
        sampling=qs.Sampling("grid", 10))


@pytest.mark.parametrize("kind", ["callable", "expression"])
def test_problem_in_code_matches_spec_file(kind):
    params = [qs.Parameter("k", 1.0, 10.0, 1.0), qs.Parameter("a", 1.0, 10.0, 1.0)]
    if kind == "callable":
        plant = qs.CallablePlant(toolbox2_plant, params)
    else:
        plant = qs.ExpressionPlant(["k*a"], ["1", "a", "0"], params)
    in_code = _toolbox2_in_code(plant)
    from_file = qs.load_spec(EXAMPLES / "toolbox_2.toml")
    a, b = qs.templates(in_code), qs.templates(from_file)
    assert a.n_plants == b.n_plants == 100
    np.testing.assert_array_equal(a.parameters, b.parameters)
    assert a.names == b.names and a.nominal_index == b.nominal_index
    np.testing.assert_allclose(a.response, b.response, rtol=1e-12, atol=0)
    # and both are the plant as written: k a / (jw (jw + a)) at the sampled (k, a)
    s = 1j * a.omega[None, :]
    k_, a_ = a.parameters[:, :1], a.parameters[:, 1:]
    np.testing.assert_allclose(a.response, k_ * a_ / (s * (s + a_)), rtol=1e-12)
    assert [s.kind for s in in_code.specs] == [s.kind for s in from_file.specs]
    assert in_code.prefilter == qs.PrefilterStructure()  # tracking, no structure given


# ---------------------------------------------------------------------------
# Errors: location fields, files
# ---------------------------------------------------------------------------
def test_spec_error_fields():
    text = example_text("toolbox_1").replace("k = { nominal = 1.0,", "k = { nominl = 1.0,")
    with pytest.raises(qs.SpecError) as info:
        qs.loads_spec(text, file="my.toml")
    err = info.value
    assert isinstance(err, ValueError) and isinstance(err, qs.QFTError)
    assert (err.file, err.table, err.key) == ("my.toml", "plant.parameters.k", "nominl")
    assert "did you mean 'nominal'" in err.message
    assert str(err).startswith("my.toml [plant.parameters.k] key 'nominl': unknown key")


def test_load_spec_errors_name_the_file(tmp_path):
    missing = tmp_path / "missing.toml"
    with pytest.raises(qs.SpecError, match="cannot read") as info:
        qs.load_spec(missing)
    assert info.value.file == str(missing)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00name")
    with pytest.raises(qs.SpecError, match="not UTF-8"):
        qs.load_spec(binary)
    with pytest.raises(qs.SpecError, match="malformed TOML") as info:
        qs.loads_spec("name = ")
    assert info.value.file == "<string>"


# (replace this, by this, in toolbox_1.toml -> fragment of the message, table, key)
LOADER_ERRORS = [
    ("[plant.parameters]", '[plant.let]\nk = "2"\n[plant.parameters]',
     "shadows", "plant.let", "k"),
    ("[plant.parameters]", '[plant.let]\nx = "y"\ny = "1"\n[plant.parameters]',
     "unknown name 'y'", "plant.let", "x"),
    ("[plant.parameters]", "[plant.let]\nx = true\n[plant.parameters]",
     "boolean", "plant.let", "x"),
    ("[plant.parameters]", '[plant]\n', "malformed TOML", None, None),
    ("k = { nominal", '"k-1" = 2\nk = { nominal', "identifiers", "plant.parameters", "k-1"),
    ('num = ["k"]', "num = []", "non-empty list", "plant", "num"),
    ('num = ["k"]', 'num = ["k - k"]', "identically zero", "plant", "num"),
    ('den = ["1", "a + b", "a*b"]', 'den = ["a - 1", "0"]', "identically zero", "plant", "den"),
    ('num = ["k"]', 'num = ["k"]\ndelay = "k - 2"', "delay is negative", "plant", "delay"),
    ('num = ["k"]', 'num = ["k"]\ndelay = [1]', "expected a number", "plant", "delay"),
    ("design = [0.1, 5, 10, 100]", "design = [0.1, 5, true]", "entry 2", "frequencies",
     "design"),
    ("design = [0.1, 5, 10, 100]", "design = 5", "non-empty list", "frequencies", "design"),
    ("design = [0.1, 5, 10, 100]", "design = [1e-13]", "outside", "frequencies", "design"),
    ("design = [0.1, 5, 10, 100]",
     "design = [0.1, 5, 10, 100]\ncheck = { min = 1, max = 10, points = 1 }",
     ">= 2", "frequencies.check", "points"),
    ("design = [0.1, 5, 10, 100]",
     "design = [0.1, 5, 10, 100]\ncheck = { min = 1, max = 10, points = 300000 }",
     "not sensible", "frequencies.check", "points"),
    ("design = [0.1, 5, 10, 100]", "design = [0.1, 5, 10, 100]\ncheck = [1, 10]",
     "must be a table", "frequencies.check", None),
    ("points = 10\n", "points = 1\n", "at least 2", "templates", "points"),
    ("points = 10\n", "points = 1001\n", "not sensible", "templates", "points"),
    ('method = "grid"', "method = 1", "expected a string", "templates", "method"),
    ("[templates]", "[verification]\nrandom = 300000\n[templates]", "more than 250,000",
     "verification", "random"),
    ("[templates]", "[verification]\npoints = 100\n[templates]", "more than 250,000",
     "verification", "points"),
    ("[templates]", "[verification]\ntolerance_db = 1.0\n[templates]", "too loose",
     "verification", "tolerance_db"),
    ('type = "stability"', "type = 3", "unknown spec type", "[[specs]] #1", "type"),
    ("bound = 1.2", 'bound = 1.2\nname = 3', "expected a string", "[[specs]] #1 (stability)",
     "name"),
    ("bound = 1.2", "bound = { num = [1, 0], den = [1] }", "improper",
     "[[specs]] #1 (stability)", "bound"),
    ("band = [0.0, 10.0]", "band = [0.0]", "[lo, hi]", "[[specs]] #2 (output_disturbance)",
     "band"),
    ("band = [0.0, 10.0]", 'band = [0.0, "10"]', "must be numbers",
     "[[specs]] #2 (output_disturbance)", "band"),
    ("band = [0.0, 10.0]", "band = [0.0, nan]", "must be numbers",
     "[[specs]] #2 (output_disturbance)", "band"),
    ("real_zeros = 1\n", "real_zeros = 1\nmax_order = 1\n", "max_order", "controller",
     "max_order"),
    ("real_zeros = 1\n", "real_zeros = true\n", "boolean", "controller", "real_zeros"),
    ("real_zeros = 1\n", "real_zeros = 1\nsign = true\n", "auto", "controller", "sign"),
    ('name = "manual"', "name = 1", "expected a string", "[[hand_designs]] #1", "name"),
    ('controller = { num = ["379/42"', 'prefilter = { num = [1, 0, 0], den = [1, 1] }\n'
     'controller = { num = ["379/42"', "improper", "[[hand_designs]] #1", "prefilter"),
    ('name = "toolbox-1"', 'name = "../x"', "path separators", None, "name"),
    ('name = "toolbox-1"', "name = 1", "expected a string", None, "name"),
    ("[[hand_designs]]", "[hand_designs]", "expected [[hand_designs]] tables", None,
     "hand_designs"),
]


@pytest.mark.parametrize(("old", "new", "fragment", "table", "key"), LOADER_ERRORS,
                         ids=[f"{i}-{e[2][:20]}" for i, e in enumerate(LOADER_ERRORS)])
def test_loader_errors(old, new, fragment, table, key):
    text = example_text("toolbox_1")
    assert text.count(old) == 1
    with pytest.raises(qs.SpecError) as info:
        qs.loads_spec(text.replace(old, new), file="t.toml")
    err = info.value
    assert fragment in err.message
    assert (err.file, err.table, err.key) == ("t.toml", table, key)


def test_array_of_tables_entries_are_counted_as_the_user_counts():
    """The third [[specs]] table is '[[specs]] #3', the first hand design
    '[[hand_designs]] #1' (issue 26 item 7: never a zero-based 'specs[2]')."""
    text = example_text("toolbox_1")
    third = 'type = "input_disturbance"         # |P/(1+L)| <= 0.01\nbound = 0.01'
    assert text.count(third) == 1
    with pytest.raises(qs.SpecError) as info:
        qs.loads_spec(text.replace(third, 'type = "input_disturbance"\nbound = "x"'),
                      file="t.toml")
    assert info.value.table == "[[specs]] #3 (input_disturbance)"
    assert str(info.value).startswith("t.toml [[specs]] #3 (input_disturbance) key 'bound': ")
    with pytest.raises(qs.SpecError) as info:
        qs.loads_spec(text.replace('name = "manual"', 'name = "manual"\nseed = 2e0\nx = '
                                   "99999999999999999999"), file="t.toml")
    assert (info.value.table, info.value.key) == ("[[hand_designs]] #1", "x")
    assert "specs[" not in str(info.value) and "#0" not in str(info.value)


def test_description_must_be_text():
    text = re.sub(r'(?m)^description = ".*"$', "description = 2", example_text("toolbox_1"))
    with pytest.raises(qs.SpecError, match="expected a string") as info:
        qs.loads_spec(text)
    assert (info.value.table, info.value.key) == (None, "description")


def test_too_many_uncertain_parameters():
    names = [f"p{i}" for i in range(18)]
    params = "\n".join(f"{n} = {{ min = 1.0, max = 2.0 }}" for n in names)
    text = example_text("toolbox_1").replace(
        'num = ["k"]', 'num = ["k*' + "*".join(names) + '"]').replace(
        "[plant.parameters]", "[plant.parameters]\n" + params)
    with pytest.raises(qs.SpecError, match="vertices") as info:
        qs.loads_spec(text)
    assert info.value.table == "plant.parameters"


@pytest.mark.parametrize(("snippet", "table", "key"), [
    ("seed = 99999999999999999999", "templates", "seed"),
    ("bound = { gain = 1, poles = [-1, -18446744073709551616] }", "[[specs]] #1.bound", "poles"),
    ("bound = -9223372036854775809", "[[specs]] #1", "bound"),
])
def test_integers_beyond_64_bits(snippet, table, key):
    text = example_text("toolbox_1")
    if snippet.startswith("seed"):
        text = text.replace("points = 10\n", "points = 10\n" + snippet + "\n")
    else:
        text = text.replace("bound = 1.2", snippet)
    with pytest.raises(qs.SpecError, match="64-bit") as info:
        qs.loads_spec(text)
    assert (info.value.table, info.value.key) == (table, key)
    # the extreme 64-bit values themselves are fine
    ok = example_text("toolbox_1").replace("points = 10\n",
                                           "points = 10\nseed = 9223372036854775807\n")
    assert qs.loads_spec(ok).sampling.seed == 2 ** 63 - 1


def test_overflowing_coefficient_is_rejected():
    text = example_text("toolbox_1").replace('num = ["k"]', 'num = ["k*10**10**10"]')
    with pytest.raises(qs.SpecError, match=r"num\[0\] is not finite \(inf\)") as info:
        qs.loads_spec(text)
    assert (info.value.table, info.value.key) == ("plant", "num")


# ---------------------------------------------------------------------------
# Fuzzing the loader
# ---------------------------------------------------------------------------
SMALL_SPEC = """
name = "fuzz-seed"
[plant]
num = ["k*w**2"]
den = ["1", "2*z*w", "w**2", "0"]
delay = "T/2"
[plant.let]
w = "sqrt(k0/m)"
[plant.parameters]
k = { nominal = 2.0, min = 1.0, max = 4.0 }
m = { min = 0.5, max = 1.0 }
k0 = 9
z = 0.3
T = { min = 0.0, max = 0.01 }
[templates]
method = "edges"
points = 3
seed = 1
[frequencies]
design = [0.5, 3, 30]
check = { min = 0.05, max = 300.0, points = 100 }
[verification]
points = 3
random = 20
seed = 7
tolerance_db = 0.01
[[specs]]
type = "stability"
bound = { num = [1.3, 1], den = [1, 1] }
band = [0.0, 1000.0]
[[specs]]
type = "output_disturbance"
bound = { gain = 1, zeros = [0, 0], poles = ["-1+1j", "-1-1j"] }
[[specs]]
type = "control_effort"
bound = "10**2"
name = "effort"
[[specs]]
type = "tracking"
upper = { num = [1.2], den = [0.5, 1] }
lower = { gain = 4, poles = [-2, -2] }
[controller]
integrators = 1
real_zeros = 1
real_poles = 1
complex_poles = 1
sign = -1
max_order = 4
[prefilter]
real_poles = 1
[[hand_designs]]
name = "pi"
controller = { gain = 2, zeros = [-0.5], poles = [0] }
prefilter = 1
"""

def _example_doc(path: Path) -> dict:
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    plant = doc.get("plant", {})
    if "data" in plant:  # a measured plant's CSV is relative to its spec file
        plant["data"] = str(path.parent / plant["data"])
    return doc


SEEDS = [tomllib.loads(SMALL_SPEC)] + [_example_doc(p) for p in EXAMPLE_FILES]

VALID_KEYS = sorted({"name", "description", "plant", "templates", "frequencies", "specs",
                     "controller", "prefilter", "hand_designs", "verification", "num", "den",
                     "delay", "let", "parameters", "nominal", "min", "max", "method", "points",
                     "seed", "design", "check", "random", "tolerance_db", "type", "bound",
                     "band", "upper", "lower", "integrators", "real_zeros", "real_poles",
                     "complex_zeros", "complex_poles", "sign", "max_order", "gain", "zeros",
                     "poles", "k", "a"})
EXPRESSIONS = ["k*a", "1/(k-1)", "1/0", "0/0", "sqrt(-1)", "log(0)", "10**10**10", "9**9**9**9",
               "__import__('os')", "k.__class__", "(lambda: 1)()", "k[0]", "k < 1", "eval(1)",
               "-" * 100 + "1", "(" * 300 + "1" + ")" * 300, "1" + "+1" * 900, "zz", "",
               "-2.8+2.8566j", "-2.8-2.8566j", "1e400", "nan", "inf", "grid", "random",
               "vertices", "edges", "auto", "stability", "tracking", "output_disturbance",
               "input_disturbance", "control_effort", "manual", "a/b", "sqrt(k)", "k**-1"]

keys = st.one_of(st.sampled_from(VALID_KEYS), st.text(max_size=8))
scalars = st.one_of(
    st.integers(-3, 12),
    st.integers(),
    st.sampled_from([2 ** 63 - 1, -(2 ** 63), 2 ** 63, 10 ** 30, 10 ** 400, 250_000, 1001]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, 1e-13, 1e13, 0.5, -1.0]),
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(EXPRESSIONS),
)
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(keys, inner, max_size=3)), max_leaves=6)


def _slots(doc: object, path: tuple = ()) -> list[tuple]:
    """Every (path to a container, key or index) in the document."""
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append((path, k))
            out.extend(_slots(v, (*path, k)))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append((path, i))
            out.extend(_slots(v, (*path, i)))
    return out


def _containers(doc: object, path: tuple = ()) -> list[tuple]:
    out = [path] if isinstance(doc, dict) else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.extend(_containers(v, (*path, k)))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.extend(_containers(v, (*path, i)))
    return out


def _at(doc: object, path: tuple) -> object:
    for p in path:
        doc = doc[p]
    return doc


def _nudge(value: object, how: int) -> object:
    """Near-valid replacements of a number or a string."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int | float):
        try:
            return [0, -value, value * 1e6, value + 0.5, math.inf, math.nan, -1, how][how % 8]
        except OverflowError:  # value * 1e6 of an integer beyond the float range
            return math.inf
    if isinstance(value, str):
        return [value[:-1], value + "*", value + "x", value.upper(), f"({value})",
                f"1/({value})", "", value * 2][how % 8]
    return value


@st.composite
def mutated_specs(draw) -> dict:
    doc = copy.deepcopy(draw(st.sampled_from(SEEDS)))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["delete", "replace", "insert", "nudge"]))
        if op == "insert":
            path = draw(st.sampled_from(_containers(doc)))
            _at(doc, path)[draw(keys)] = draw(values)
            continue
        slots = _slots(doc)
        if not slots:
            break
        path, key = draw(st.sampled_from(slots))
        parent = _at(doc, path)
        if op == "delete":
            del parent[key]
        elif op == "replace":
            parent[key] = draw(values)
        else:
            parent[key] = _nudge(parent[key], draw(st.integers(0, 7)))
    return doc


def _load_or_spec_error(text: str) -> qs.Problem | None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            problem = qs.loads_spec(text, file="fuzz.toml")
        except qs.SpecError as exc:
            assert exc.file == "fuzz.toml" and exc.message
            assert str(exc).startswith("fuzz.toml")
            problem = None
            root = re.split(r"[.\[ ]", exc.table or "top-level")[0]
            event(f"SpecError in {root}")
    assert [str(w.message) for w in caught] == []
    if problem is not None:
        event("loaded")
        assert isinstance(problem, qs.Problem | MultiLoopProblem)
        assert np.all(np.isfinite(problem.design_omega)) and np.all(problem.design_omega > 0)
        assert np.all(np.isfinite(problem.check_omega)) and np.all(problem.check_omega > 0)
        assert all(0 <= s.band[0] < s.band[1] for s in problem.specs)
    return problem


FUZZ = settings(max_examples=800, deadline=timedelta(seconds=5), database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@FUZZ
@given(mutated_specs())
def test_fuzz_loader_dict_mutations(doc):
    _load_or_spec_error(toml_dumps(doc))


@settings(FUZZ, max_examples=300)
@given(st.sampled_from(EXAMPLE_FILES), st.data())
def test_fuzz_loader_text_mutations(path, data):
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(lines) - 1))
        op = data.draw(st.sampled_from(["drop", "duplicate", "splice", "truncate"]))
        if op == "drop":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "splice":
            line = lines[i]
            j = data.draw(st.integers(0, len(line)))
            lines[i] = line[:j] + data.draw(st.sampled_from(
                ["", "=", "[", "]", "{", "}", '"', ",", "0", "-", "x", "\n", "inf", "#"])) + \
                line[j + data.draw(st.integers(0, 3)):]
        else:
            lines[i] = lines[i][:data.draw(st.integers(0, len(lines[i])))]
        if not lines:
            break
    _load_or_spec_error("".join(lines))


def test_seeds_are_valid():
    """The fuzz starts from specs that load (else it would only test one error)."""
    for doc in SEEDS:
        assert isinstance(qs.loads_spec(toml_dumps(doc)), qs.Problem | MultiLoopProblem)


# ---------------------------------------------------------------------------
# Fuzzing the expression parser
# ---------------------------------------------------------------------------
NAMES = ("k", "a")
ALLOWED_CALLS = {"sqrt", "exp", "log", "sin", "cos", "tan", "abs"}
_ALLOWED_BINOPS = (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow)


def in_grammar(text: str) -> bool:
    """The contract's grammar, checked on Python's own parse tree by a whitelist."""
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except (SyntaxError, ValueError, RecursionError, MemoryError):
        return False

    def ok(node: ast.AST) -> bool:
        if isinstance(node, ast.Constant):
            return type(node.value) in (int, float)
        if isinstance(node, ast.Name):
            return node.id in NAMES
        if isinstance(node, ast.BinOp):
            return isinstance(node.op, _ALLOWED_BINOPS) and ok(node.left) and ok(node.right)
        if isinstance(node, ast.UnaryOp):
            return isinstance(node.op, ast.UAdd | ast.USub) and ok(node.operand)
        if isinstance(node, ast.Call):
            return (isinstance(node.func, ast.Name) and node.func.id in ALLOWED_CALLS
                    and len(node.args) == 1 and not node.keywords
                    and not isinstance(node.args[0], ast.Starred) and ok(node.args[0]))
        return False

    return ok(tree.body)


EXPR_ALPHABET = "0123456789.e+-*/() kaszqrtxplogincb_,[]<>=!'\"j:@%~&|^"


@settings(max_examples=500, deadline=timedelta(seconds=2), database=None)
@given(st.one_of(st.text(alphabet=EXPR_ALPHABET, max_size=30), st.text(max_size=30)))
def test_fuzz_expression_text(text):
    try:
        expr = parse_expression(text, NAMES)
    except qs.SpecError as exc:
        assert exc.message
        return
    assert in_grammar(text), text
    assert expr.names <= set(NAMES)
    out = expr.evaluate({"k": np.array([0.5, 2.0]), "a": np.array([-1.0, 3.0])})
    assert out.dtype == np.float64


# Random expression trees from allowed and disallowed pieces. Each tree carries its
# text, whether the grammar allows it, whether its value is exactly reproducible by
# plain Python floats (IEEE + - * / and sqrt, abs are correctly rounded in both), and
# that reference evaluator.
_PY_BINOPS = {"+": operator.add, "-": operator.sub, "*": operator.mul, "/": operator.truediv,
              "**": operator.pow}
_PY_CALLS = {"sqrt": math.sqrt, "exp": math.exp, "log": math.log, "sin": math.sin,
             "cos": math.cos, "tan": math.tan, "abs": abs}
_EXACT_CALLS = {"sqrt", "abs"}


def _leaf_number(x):
    return (repr(x), True, True, lambda env, x=x: float(x))


def _leaf_name(n):
    return (n, True, True, lambda env, n=n: env[n])


leaves = st.one_of(
    st.integers(0, 10 ** 6).map(_leaf_number),
    st.floats(0, 1e6, allow_nan=False, allow_infinity=False).map(_leaf_number),
    st.sampled_from(NAMES).map(_leaf_name),
    st.sampled_from(["zz", "'s'", "1j", "True", "None", "...", "__import__", "[1]", "{}",
                     "pi", "e", "inf"]).map(lambda t: (t, False, False, None)),
)


def _binary(args):
    (lt, lok, lex, lf), op, (rt, rok, rex, rf) = args
    if op in _PY_BINOPS:
        fn = _PY_BINOPS[op]
        return (f"({lt} {op} {rt})", lok and rok, lex and rex and op != "**",
                lambda env: fn(lf(env), rf(env)) if lok and rok else None)
    return (f"({lt} {op} {rt})", False, False, None)


def _unary(args):
    op, (t, ok, ex, f) = args
    if op == "-":
        return (f"(-{t})", ok, ex, lambda env: -f(env))
    if op == "+":
        return (f"(+{t})", ok, ex, f)
    return (f"({op} {t})", False, False, None)


def _call(args):
    name, (t, ok, ex, f) = args
    if name in _PY_CALLS:
        fn = _PY_CALLS[name]
        return (f"{name}({t})", ok, ex and name in _EXACT_CALLS, lambda env: fn(f(env)))
    return (f"{name}({t})", False, False, None)


def _wrapped(args):
    form, (t, _, _, _) = args
    return (form.format(t), False, False, None)


def _extend(inner):
    return st.one_of(
        st.tuples(inner, st.sampled_from(["+", "-", "*", "/", "**", "//", "%", "<", "==",
                                          "and", "or", "@", "|"]), inner).map(_binary),
        st.tuples(st.sampled_from(["-", "+", "-", "~", "not"]), inner).map(_unary),
        st.tuples(st.sampled_from(["sqrt", "exp", "log", "sin", "cos", "tan", "abs", "eval",
                                   "max", "__import__", "getattr"]), inner).map(_call),
        st.tuples(st.sampled_from(["({}).real", "({})[0]", "(lambda: {})", "(lambda x: {})(1)",
                                   "({}, 1)", "sqrt({}, 2)", "sqrt(x={})", "(1 if {} else 2)",
                                   "[{}]", "f'{{{}}}'", "abs(*[{}])"]), inner).map(_wrapped),
    )


trees = st.recursive(leaves, _extend, max_leaves=10)
env_values = st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3)


def _reference(f, env: dict) -> float | None:
    try:
        return float(f(env))
    except (ArithmeticError, ValueError, TypeError):  # 1/0, sqrt(-1), complex powers
        return None


@settings(max_examples=500, deadline=timedelta(seconds=2), database=None)
@given(trees, env_values, env_values)
def test_fuzz_expression_trees(tree, ks, as_):
    text, allowed, exact, ref = tree
    assume(len(text) <= 2000)
    try:
        expr = parse_expression(text, NAMES)
    except qs.SpecError as exc:
        if "nested too deeply" not in exc.message:  # the one documented limit
            assert not allowed, f"{text!r} is in the grammar but was rejected: {exc.message}"
        assert exc.message
        return
    assert allowed, f"{text!r} is outside the grammar but was accepted"
    assert in_grammar(text)
    k_arr, a_arr = np.array(ks), np.array(as_)
    out = np.broadcast_to(expr.evaluate({"k": k_arr, "a": a_arr}), (3,))
    if not exact:
        return
    for i in range(3):
        expected = _reference(ref, {"k": ks[i], "a": as_[i]})
        if expected is None:
            continue
        if math.isnan(expected):
            assert math.isnan(out[i]), (text, ks[i], as_[i])
        else:
            assert out[i] == expected, (text, ks[i], as_[i], out[i], expected)


# ---------------------------------------------------------------------------
# [controller] fixed: controller elements kept as given
# ---------------------------------------------------------------------------
_NOTCH = "{ num = [1, 2, 400], den = [1, 28, 400] }"


def _with_fixed(value: str, stem: str = "toolbox_1") -> str:
    """An example with ``fixed = value`` as the first key of its [controller]."""
    text, n = re.subn(r"(?m)^\[controller\][^\n]*\n", lambda m: f"{m.group(0)}fixed = {value}\n",
                      example_text(stem), count=1)
    assert n == 1
    return text


def test_fixed_forms_and_their_product():
    notch = qs.loads_spec(_with_fixed(_NOTCH)).controller.fixed
    assert np.allclose(np.sort_complex(notch.zeros), np.sort_complex(np.roots([1, 2, 400])))
    assert np.allclose(np.sort_complex(notch.poles), np.sort_complex(np.roots([1, 28, 400])))
    assert notch.gain == 1.0
    zpk = qs.loads_spec(_with_fixed('{ gain = 2.0, zeros = [], poles = [-50] }')).controller
    assert zpk.fixed.gain == 2.0 and np.array_equal(zpk.fixed.poles, [-50.0])
    both = qs.loads_spec(_with_fixed(f'[{_NOTCH}, {{ gain = 2.0, zeros = [], poles = [-50] }}]'
                                     )).controller.fixed
    w = np.array([0.3, 19.0, 20.0, 400.0])
    assert np.allclose(both.freqresp(w), notch.freqresp(w) * zpk.fixed.freqresp(w),
                       rtol=1e-12)
    # the structure searched stays the [controller] counts
    problem = qs.loads_spec(_with_fixed(_NOTCH))
    assert (problem.controller.n_zeros, problem.controller.n_poles) == (1, 2)
    assert "times the fixed part" in problem.controller.describe()
    assert qs.load_spec(EXAMPLES / "toolbox_1.toml").controller.fixed is None


@pytest.mark.parametrize(("value", "fragment"), [
    ("[]", "an empty list"),
    ("0", "identically zero"),
    ("{ gain = 0, zeros = [], poles = [-1] }", "identically zero"),
    ("{ num = [1, 0, 400], den = [1, 40] }", "improper (2 zeros > 1 pole)"),
    (f"[{_NOTCH}, {{ num = [1, 1], den = [1] }}]", "improper (3 zeros > 2 poles)"),
    (f"[{_NOTCH}, [1, 2]]", "a list inside the list (entry #2)"),
    (f"[{_NOTCH}, {{ num = [1], dne = [1, 1] }}]", "fixed #2 of 2: unknown transfer "
                                                    "function key 'dne'"),
    ("{ num = [1], den = [1, 1], gain = 2 }", "mixes {num, den} and {gain, zeros, poles}"),
    ('{ gain = 1, zeros = [], poles = ["-1+2j"] }', "conjugate"),
    ("true", "boolean"),
    ("{ gain = 1, zeros = [], poles = [" + ", ".join(["-1"] * 25) + "] }",
     "more than the 24 roots"),
])
def test_fixed_errors_name_the_key(value, fragment):
    with pytest.raises(qs.SpecError) as info:
        qs.loads_spec(_with_fixed(value), file="t.toml")
    err = info.value
    assert (err.file, err.table, err.key) == ("t.toml", "controller", "fixed")
    assert fragment in err.message, err.message


def test_fixed_is_refused_for_a_sampled_problem():
    text = _with_fixed(_NOTCH, "toolbox_2_digital")
    with pytest.raises(qs.SpecError, match="not supported for sampled-data problems") as info:
        qs.loads_spec(text, file="t.toml")
    assert (info.value.table, info.value.key) == ("controller", "fixed")


def test_fixed_with_a_data_plant(tmp_path):
    """The measured responses times G_f(jω); a fixed pole on the jω axis off s = 0
    is refused, an unstable fixed pole counted."""
    text = _with_fixed("{ gain = 1, zeros = [-2], poles = [1, -30] }", "toolbox_2_rig")
    spec = tmp_path / "rig.toml"
    spec.write_text(text)
    (tmp_path / "toolbox_2_rig.csv").symlink_to(EXAMPLES / "toolbox_2_rig.csv")
    problem = qs.load_spec(spec)
    from qftsynth.synthesis.fixed import absorb_fixed

    shaped = absorb_fixed(problem)
    assert shaped.plant.unstable_poles == problem.plant.unstable_poles + 1
    assert shaped.plant.integrators == problem.plant.integrators
    w = problem.plant.omega
    rows = problem.plant.cases()
    assert np.allclose(shaped.plant.response(rows, w).value,
                       problem.plant.response(rows, w).value
                       * problem.controller.fixed.freqresp(w)[None, :], rtol=1e-12)
    spec.write_text(_with_fixed('{ gain = 1, zeros = [], poles = ["5j", "-5j"] }',
                                "toolbox_2_rig"))
    with pytest.raises(qs.SpecError, match="imaginary axis") as info:
        qs.load_spec(spec)
    assert (info.value.table, info.value.key) == ("controller", "fixed")
