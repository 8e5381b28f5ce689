"""Plant families and parameter sampling (qftsynth.model.plant).

Reference values are closed forms (box corners, tensor grids, P(jω) written
out by hand) or python-control's own evaluation of ``control.tf``/``control.ss``.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import control
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.model.plant import CallablePlant, ExpressionPlant, Parameter, sample_parameters

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def box3() -> list[Parameter]:
    # [-1, 0.3] is chosen on purpose: lo + 1.0*(hi - lo) != hi in floating point
    return [Parameter("a", -1.0, 0.3), Parameter("b", 2.0, 5.0), Parameter("c", 0.1, 0.7)]


def rows_as_set(x: np.ndarray) -> set[tuple[float, ...]]:
    return {tuple(float(v) for v in r) for r in x}


# -- sampling -----------------------------------------------------------------

def test_grid_is_full_tensor_grid_with_endpoints():
    params = box3()
    x = sample_parameters(params, "grid", 4)
    assert x.shape == (4 ** 3, 3)
    # closed form: every combination of 4 equally spaced values, ends included
    axes = [[-1.0, -1.0 + 1.3 / 3, -1.0 + 2.6 / 3, 0.3], [2.0, 3.0, 4.0, 5.0],
            [0.1, 0.3, 0.5, 0.7]]
    expected = np.array(list(itertools.product(*axes)))
    order = np.lexsort(x.T[::-1])
    np.testing.assert_allclose(x[order], expected, rtol=0, atol=1e-15)
    for j, p in enumerate(params):  # the ends are hit exactly, not to rounding
        assert x[:, j].min() == p.min and x[:, j].max() == p.max


def test_vertices_are_the_2n_corners():
    params = box3()
    x = sample_parameters(params, "vertices")
    assert x.shape == (8, 3)
    assert rows_as_set(x) == set(itertools.product((-1.0, 0.3), (2.0, 5.0), (0.1, 0.7)))


@pytest.mark.parametrize(("n", "k"), [(1, 5), (2, 5), (3, 4), (4, 3)])
def test_edges_count_and_shared_corners(n, k):
    params = box3()[:n] if n <= 3 else box3() + [Parameter("d", -7.5, 1e3)]
    x = sample_parameters(params, "edges", k)
    # closed form: 2^n corners + (k - 2) interior points on each of n 2^(n-1) edges
    assert x.shape == (2 ** n + n * 2 ** (n - 1) * (k - 2), n)
    assert len(rows_as_set(x)) == x.shape[0]
    lo = np.array([p.min for p in params])
    hi = np.array([p.max for p in params])
    at_bound = (x == lo) | (x == hi)
    # on an edge: at least n - 1 coordinates sit exactly on a face of the box
    assert np.all(at_bound.sum(axis=1) >= n - 1)
    # the corners are exactly the vertices
    corners = x[at_bound.all(axis=1)]
    assert rows_as_set(corners) == rows_as_set(sample_parameters(params, "vertices"))
    # every edge carries k equally spaced points
    for free in range(n):
        for corner in itertools.product((0, 1), repeat=n - 1):
            others = [j for j in range(n) if j != free]
            on = np.ones(x.shape[0], dtype=bool)
            for j, c in zip(others, corner, strict=True):
                on &= x[:, j] == (hi[j] if c else lo[j])
            along = np.sort(x[on, free])
            np.testing.assert_allclose(along, np.linspace(lo[free], hi[free], k),
                                       rtol=1e-15, atol=1e-15)


def test_random_count_box_and_seed():
    params = box3() + [Parameter.fixed("g", 9.81)]
    x = sample_parameters(params, "random", 250, seed=7)
    assert x.shape == (250, 4)
    lo = np.array([p.min for p in params])
    hi = np.array([p.max for p in params])
    assert np.all(x >= lo) and np.all(x <= hi)
    assert np.all(x[:, 3] == 9.81)
    np.testing.assert_array_equal(x, sample_parameters(params, "random", 250, seed=7))
    assert not np.array_equal(x, sample_parameters(params, "random", 250, seed=8))
    # uniform in the box: the sample mean of 250 draws is near the centre
    # (5 standard errors of U(lo, hi): (hi - lo) / sqrt(12 * 250))
    tol = 5 * (hi[:3] - lo[:3]) / np.sqrt(12 * 250)
    assert np.all(np.abs(x[:, :3].mean(axis=0) - 0.5 * (lo[:3] + hi[:3])) < tol)


@pytest.mark.parametrize("method", ["grid", "vertices", "edges", "random"])
def test_fixed_parameters_stay_fixed(method):
    params = [Parameter("k", 1.0, 10.0), Parameter("m", 2.5, 2.5), Parameter.fixed("g", 9.81),
              Parameter("a", 1.0, 5.0, nominal=1.0)]
    assert [p.uncertain for p in params] == [True, False, False, True]
    x = sample_parameters(params, method, 3 if method != "vertices" else None)
    assert np.all(x[:, 1] == 2.5) and np.all(x[:, 2] == 9.81)
    assert x[:, 0].min() >= 1.0 and x[:, 3].max() <= 5.0
    if method != "random":
        assert x[:, 0].min() == 1.0 and x[:, 0].max() == 10.0


def test_no_uncertainty_gives_the_single_nominal_row():
    params = [Parameter.fixed("k", 2.0), Parameter("a", 3.0, 3.0)]
    for method in ("grid", "vertices", "edges", "random"):
        np.testing.assert_array_equal(sample_parameters(params, method), [[2.0, 3.0]])
    # a 1-point grid of a fixed plant is that plant (verification asks for it)
    np.testing.assert_array_equal(sample_parameters(params, "grid", 1), [[2.0, 3.0]])


def test_spec_plain_numbers_and_min_eq_max_are_fixed():
    problem = qs.loads_spec("""
name = "fixed"
[plant]
num = ["k"]
den = ["1", "a"]
[plant.parameters]
k = 2.0
a = { min = 3.0, max = 3.0 }
b = { min = 1.0, max = 2.0 }
[frequencies]
design = [1.0]
[[specs]]
type = "stability"
bound = 1.2
""")
    p = {q.name: q for q in problem.plant.parameters}
    assert not p["k"].uncertain and p["k"].nominal == 2.0
    assert not p["a"].uncertain and p["a"].nominal == 3.0
    assert p["b"].uncertain and p["b"].nominal == 1.5  # default nominal: the midpoint


@pytest.mark.parametrize(("method", "points"), [("grid", 1), ("edges", 1), ("random", 0),
                                                ("grid", 2.5), ("random", True)])
def test_bad_points_rejected(method, points):
    with pytest.raises(qs.SpecError, match="points"):
        sample_parameters(box3(), method, points)


def test_unknown_method_rejected_even_without_uncertainty():
    with pytest.raises(qs.SpecError, match="unknown sampling method 'latin'"):
        sample_parameters([Parameter.fixed("k", 1.0)], "latin")


def test_parameter_validation():
    assert Parameter("k", 1.0, 3.0).nominal == 2.0
    with pytest.raises(qs.SpecError, match="min 3 > max 1"):
        Parameter("k", 3.0, 1.0)
    with pytest.raises(qs.SpecError, match="outside"):
        Parameter("k", 1.0, 3.0, nominal=4.0)
    with pytest.raises(qs.SpecError, match="finite"):
        Parameter("k", 1.0, float("inf"))


# -- ExpressionPlant against python-control -----------------------------------

def fip_coefficients(v: dict[str, float]) -> tuple[list[float], list[float]]:
    """The FIP plant of examples/fip_paper.toml written out by hand (the paper's eq. (5)-(6))."""
    rho = v["Kb"] * v["Kt"] / v["Ra"] + v["b2"]
    nu = v["Kt"] / v["Ra"]
    phi = 1.0 / (v["J1"] + v["m2"] * v["l1"] ** 2)
    gamma = (v["m1"] * v["lC1"] + v["m2"] * v["l1"]) * v["g"]
    zeta = 1.0 / v["JC2"] + phi
    num = [nu * phi, 0.0]
    den = [1.0, v["b1"] * phi + rho * zeta, phi * (v["b1"] * rho / v["JC2"] - gamma),
           -gamma * phi * rho / v["JC2"]]
    return num, den


HAND_WRITTEN = {
    # toolbox_1.toml: k/((s+a)(s+b)); toolbox_2.toml: ka/(s(s+a))
    "toolbox_1": lambda v: ([v["k"]], [1.0, v["a"] + v["b"], v["a"] * v["b"]]),
    "toolbox_2": lambda v: ([v["k"] * v["a"]], [1.0, v["a"], 0.0]),
    "fip_paper": fip_coefficients,
}


@pytest.mark.parametrize("example", sorted(HAND_WRITTEN))
def test_expression_plant_matches_control_tf(example):
    problem = qs.load_spec(EXAMPLES / f"{example}.toml")
    tpl = qs.templates(problem)
    assert tpl.omega.tolist() == sorted(problem.design_omega.tolist())
    rows = sorted(set(range(0, tpl.n_plants, 7)) | {tpl.nominal_index, tpl.n_plants - 1})
    for i in rows:
        v = dict(zip(tpl.names, tpl.parameters[i], strict=True))
        num, den = HAND_WRITTEN[example](v)
        expected = control.tf(num, den)(1j * tpl.omega)  # python-control's own evaluation
        np.testing.assert_allclose(tpl.response[i], expected, rtol=1e-12, atol=0)


def test_fip_nominal_against_published_polynomial():
    # DESIGN.md: the paper's formula at its printed values gives
    # 45.28 s / (s^3 + 194.7 s^2 - 224.5 s - 4.723e4) (4 significant digits)
    problem = qs.load_spec(EXAMPLES / "fip_paper.toml")
    num, den = problem.plant.polynomials(problem.plant.nominal_values()[None, :])
    np.testing.assert_allclose(num[0], [45.28, 0.0], rtol=5e-4)
    np.testing.assert_allclose(den[0], [1.0, 194.7, -224.5, -4.723e4], rtol=5e-4)


# -- time delay ---------------------------------------------------------------

DELAY_SPEC = """
name = "delay"
[plant]
num = ["k"]
den = ["1", "a"]
delay = {delay}
[plant.parameters]
k = {{ min = 1.0, max = 4.0 }}
a = {{ min = 0.5, max = 2.0 }}
[templates]
points = 3
[frequencies]
design = [0.1, 1.0, 3.0, 10.0, 100.0]
[[specs]]
type = "stability"
bound = 1.2
"""


@pytest.mark.parametrize("delay", ["0.25", '"0.1*a + 0.05"'])
def test_delay_is_exp_minus_jwt(delay):
    problem = qs.loads_spec(DELAY_SPEC.format(delay=delay))
    tpl = qs.templates(problem)
    k, a = tpl.parameters[:, 0:1], tpl.parameters[:, 1:2]
    tau = 0.25 if delay == "0.25" else 0.1 * a + 0.05
    w = tpl.omega[None, :]
    # closed form: P(jω) = k e^{-jωτ} / (jω + a)
    expected = k * (np.cos(w * tau) - 1j * np.sin(w * tau)) / (1j * w + a)
    np.testing.assert_allclose(tpl.response, expected, rtol=1e-13, atol=0)
    # the same plant without delay, times e^{-jωτ}
    free = qs.templates(qs.loads_spec(DELAY_SPEC.format(delay="0.0")))
    np.testing.assert_array_equal(free.parameters, tpl.parameters)
    np.testing.assert_allclose(tpl.response, free.response * np.exp(-1j * w * tau),
                               rtol=1e-13, atol=0)


def test_expression_delay_depends_on_parameter_rowwise():
    params = [Parameter("tau", 0.0, 0.2)]
    plant = ExpressionPlant(["1"], ["1", "1"], params, delay="tau")
    values = np.array([[0.0], [0.1], [0.2]])
    np.testing.assert_array_equal(plant.delays(values), [0.0, 0.1, 0.2])
    w = np.array([1.0, 5.0])
    p = plant.response(values, w).value
    expected = np.exp(-1j * w[None, :] * values) / (1j * w[None, :] + 1.0)
    np.testing.assert_allclose(p, expected, rtol=1e-14)


def test_negative_expression_delay_rejected():
    plant = ExpressionPlant(["1"], ["1", "1"], [Parameter("tau", -0.1, 0.2)], delay="tau")
    with pytest.raises(qs.SpecError, match="delay is negative"):
        plant.validate(np.array([[-0.1]]))


# -- CallablePlant ------------------------------------------------------------
# factories at module level so that process backends (loky) can pickle them

def tf_factory(k: float, a: float, b: float) -> control.TransferFunction:
    return control.tf([k], [1.0, a + b, a * b])


def ss_factory(k: float, a: float, b: float) -> control.StateSpace:
    # x1' = -a x1 + x2, x2' = -b x2 + k u, y = x1  =>  y/u = k/((s+a)(s+b))
    return control.ss([[-a, 1.0], [0.0, -b]], [[0.0], [k]], [[1.0, 0.0]], [[0.0]])


TB1_PARAMS = [Parameter("k", 1.0, 10.0, 1.0), Parameter("a", 1.0, 5.0, 1.0),
              Parameter("b", 20.0, 30.0, 20.0)]
W = np.array([0.1, 5.0, 10.0, 100.0])


@pytest.mark.parametrize("factory", [tf_factory, ss_factory])
@pytest.mark.parametrize("evaluation", ["auto", "control"])
def test_callable_plant_matches_expression_plant(factory, evaluation):
    expr = ExpressionPlant(["k"], ["1", "a + b", "a*b"], TB1_PARAMS)
    call = CallablePlant(factory, TB1_PARAMS, evaluation=evaluation)
    values = sample_parameters(TB1_PARAMS, "grid", 4)
    np.testing.assert_allclose(call.response(values, W).value, expr.response(values, W).value,
                               rtol=1e-13, atol=0)


def test_callable_tf_keeps_denominator_apart():
    call = CallablePlant(tf_factory, TB1_PARAMS)
    r = call.response(np.array([[2.0, 1.0, 20.0]]), np.array([3.0]))
    # closed form: num = k, den = (jω)^2 + (a+b) jω + ab
    np.testing.assert_allclose(r.num, [[2.0]])
    np.testing.assert_allclose(r.den, [[-9.0 + 63j + 20.0]])


def test_callable_polynomials_and_delay():
    call = CallablePlant(tf_factory, TB1_PARAMS, delay=0.3)
    num, den = call.polynomials(np.array([[2.0, 1.0, 20.0], [3.0, 2.0, 30.0]]))
    np.testing.assert_array_equal(num, [[2.0], [3.0]])
    np.testing.assert_array_equal(den, [[1.0, 21.0, 20.0], [1.0, 32.0, 60.0]])
    np.testing.assert_array_equal(call.delays(np.zeros((2, 3))), [0.3, 0.3])
    r = call.response(np.array([[2.0, 1.0, 20.0]]), np.array([3.0])).value
    np.testing.assert_allclose(r, 2.0 * np.exp(-0.9j) / (-9.0 + 63j + 20.0), rtol=1e-14)
    assert CallablePlant(ss_factory, TB1_PARAMS).polynomials(np.array([[2.0, 1.0, 20.0]])) \
        is None


def random_ss(n_states: int, seed: int) -> control.StateSpace:
    rng = np.random.default_rng(seed)
    # stable by construction: the symmetric part of A is negative definite (a skew
    # part, minus a shift, minus a positive semidefinite part), so Re λ(A) <= -0.05
    m = rng.standard_normal((n_states, n_states))
    a = (m - m.T) - (0.05 + 0.1 * rng.random()) * np.eye(n_states) - 0.1 * (m @ m.T) / n_states
    return control.ss(a, rng.standard_normal((n_states, 1)), rng.standard_normal((1, n_states)),
                      rng.standard_normal((1, 1)))


def ss_random_factory(seed: float) -> control.StateSpace:
    return random_ss(12, int(seed))


def test_fast_state_space_path_equals_control_evaluation():
    params = [Parameter("seed", 0.0, 5.0)]
    values = np.arange(6.0)[:, None]
    w = np.logspace(-2, 2, 300)
    fast = CallablePlant(ss_random_factory, params).response(values, w).value
    for i in range(6):
        ref = random_ss(12, i)(1j * w)  # python-control's evaluation of the same system
        np.testing.assert_allclose(fast[i], ref, rtol=1e-12, atol=0)


def test_fast_state_space_path_blocks_frequencies(monkeypatch):
    import qftsynth.model.plant as plant_module

    params = [Parameter("seed", 0.0, 5.0)]
    w = np.logspace(-1, 1, 37)
    whole = CallablePlant(ss_random_factory, params).response(np.array([[3.0]]), w).value
    monkeypatch.setattr(plant_module, "_SOLVE_BLOCK", 5 * 12 * 12)  # 5 frequencies a block
    blocked = CallablePlant(ss_random_factory, params).response(np.array([[3.0]]), w).value
    np.testing.assert_array_equal(blocked, whole)


def static_factory(k: float) -> control.StateSpace:
    return control.ss([], [], [], [[k]])


def test_static_state_space():
    r = CallablePlant(static_factory, [Parameter("k", 1.0, 2.0)]).response(
        np.array([[1.5]]), np.array([1.0, 2.0]))
    np.testing.assert_allclose(r.value, [[1.5, 1.5]])


def mimo_factory(k: float):
    return control.ss([[-1.0]], [[1.0, 1.0]], [[k]], [[0.0, 0.0]])


def discrete_factory(k: float):
    return control.tf([k], [1.0, -0.5], 0.1)


def not_a_system(k: float):
    return (k, 1.0)


@pytest.mark.parametrize(("factory", "match"), [(mimo_factory, "1x2 system"),
                                                (discrete_factory, "discrete-time"),
                                                (not_a_system, "returned tuple")])
def test_bad_factory_output(factory, match):
    plant = CallablePlant(factory, [Parameter("k", 1.0, 2.0)])
    with pytest.raises(qs.SpecError, match=match) as info:
        plant.response(np.array([[1.0]]), np.array([1.0]))
    assert "k=1" in str(info.value)  # names the parameter row


def test_callable_plant_argument_checks():
    with pytest.raises(qs.SpecError, match="callable"):
        CallablePlant(42, TB1_PARAMS)
    with pytest.raises(qs.SpecError, match="evaluation"):
        CallablePlant(tf_factory, TB1_PARAMS, evaluation="slycot")
    with pytest.raises(qs.SpecError, match="delay"):
        CallablePlant(tf_factory, TB1_PARAMS, delay=-1.0)
