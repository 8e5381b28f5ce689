"""Plant templates (qftsynth.qft.templates): sampling, nominal, parallel evaluation, errors.

Reference values are closed forms or python-control's evaluation of the same
plant; the parallel results are compared with the serial ones bit for bit.
"""

from __future__ import annotations

import threading
from pathlib import Path

import control
import joblib
import numpy as np
import pytest
from joblib._parallel_backends import ThreadingBackend

import qftsynth as qs
import qftsynth.model.plant as plant_module
from qftsynth.model.plant import CallablePlant, ExpressionPlant, Parameter

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

PARAMS = [Parameter("k", 1.0, 10.0), Parameter("a", 1.0, 5.0), Parameter("b", 20.0, 30.0)]
OMEGA = np.array([0.1, 5.0, 10.0, 100.0])


def problem_with(plant, omega=OMEGA, sampling=None) -> qs.Problem:
    return qs.Problem("t", plant, (qs.Spec.stability(1.2),), omega,
                      sampling=sampling or qs.Sampling("grid", 3))


# module-level factories: process backends (loky) pickle them by reference

def tf_factory(k: float, a: float, b: float) -> control.TransferFunction:
    return control.tf([k], [1.0, a + b, a * b])


def ss_factory(k: float, a: float, b: float) -> control.StateSpace:
    # x1' = -a x1 + x2, x2' = -b x2 + k u, y = x1  =>  y/u = k/((s+a)(s+b))
    return control.ss([[-a, 1.0], [0.0, -b]], [[0.0], [k]], [[1.0, 0.0]], [[0.0]])


THREADS: list[str] = []


def recording_factory(k: float, a: float, b: float) -> control.StateSpace:
    THREADS.append(threading.current_thread().name)
    return ss_factory(k, a, b)


def expression_plant() -> ExpressionPlant:
    return ExpressionPlant(["k"], ["1", "a + b", "a*b"], PARAMS)


# -- the nominal plant --------------------------------------------------------

def test_nominal_on_the_grid_is_not_duplicated():
    # toolbox_2: nominal (k, a) = (1, 1) is a corner, hence a grid point
    tpl = qs.templates(qs.load_spec(EXAMPLES / "toolbox_2.toml"))
    assert tpl.n_plants == 10 ** 2
    np.testing.assert_array_equal(tpl.parameters[tpl.nominal_index], [1.0, 1.0])
    assert len({tuple(r) for r in tpl.parameters}) == tpl.n_plants
    # closed form of the nominal P0 = 1/(s(s+1))
    w = tpl.omega
    np.testing.assert_allclose(tpl.nominal, 1.0 / (1j * w * (1j * w + 1.0)), rtol=1e-14)


def test_nominal_off_the_grid_is_appended():
    # midpoint nominal (5.5, 3, 25) is not on a 4-point grid: appended as the last row
    tpl = qs.templates(problem_with(expression_plant(), sampling=qs.Sampling("grid", 4)))
    assert tpl.n_plants == 4 ** 3 + 1
    assert tpl.nominal_index == tpl.n_plants - 1
    np.testing.assert_array_equal(tpl.parameters[-1], [5.5, 3.0, 25.0])
    np.testing.assert_array_equal(tpl.nominal, tpl.response[-1])
    # 3 points per axis contain the midpoint: found, not appended
    tpl3 = qs.templates(problem_with(expression_plant(), sampling=qs.Sampling("grid", 3)))
    assert tpl3.n_plants == 27
    np.testing.assert_array_equal(tpl3.parameters[tpl3.nominal_index], [5.5, 3.0, 25.0])


@pytest.mark.parametrize(("sampling", "n"), [(qs.Sampling("vertices"), 8 + 1),
                                             (qs.Sampling("edges", 3), 8 + 12 + 1),
                                             (qs.Sampling("random", 50, seed=3), 50 + 1)])
def test_nominal_appended_for_other_methods(sampling, n):
    tpl = qs.templates(problem_with(expression_plant(), sampling=sampling))
    assert tpl.n_plants == n
    np.testing.assert_array_equal(tpl.parameters[tpl.nominal_index], [5.5, 3.0, 25.0])
    assert sampling.method in tpl.sampling or "vertices" in tpl.sampling


def test_explicit_values_nominal_found_or_appended():
    problem = problem_with(expression_plant())
    given = np.array([[1.0, 1.0, 20.0], [5.5, 3.0, 25.0], [10.0, 5.0, 30.0]])
    tpl = qs.templates(problem, values=given)
    assert tpl.n_plants == 3 and tpl.nominal_index == 1
    tpl = qs.templates(problem, values=given[[0, 2]])
    assert tpl.n_plants == 3 and tpl.nominal_index == 2
    np.testing.assert_array_equal(tpl.parameters[2], [5.5, 3.0, 25.0])
    with pytest.raises(qs.QFTError, match=r"shape \(n, 3\)"):
        qs.templates(problem, values=np.ones((2, 2)))


def test_fixed_plant_is_one_template_point():
    plant = ExpressionPlant(["2"], ["1", "3"], [Parameter.fixed("g", 9.81)])
    tpl = qs.templates(problem_with(plant))
    assert tpl.response.shape == (1, OMEGA.size) and tpl.nominal_index == 0
    np.testing.assert_allclose(tpl.response[0], 2.0 / (1j * OMEGA + 3.0), rtol=1e-15)
    assert "no uncertainty" in tpl.sampling


def test_omega_argument_and_relative_template():
    tpl = qs.templates(problem_with(expression_plant()), omega=[2.0])
    assert tpl.omega.shape == (1,) and tpl.response.shape == (27, 1)
    np.testing.assert_allclose(tpl.relative()[tpl.nominal_index], [1.0], rtol=1e-15)
    with pytest.raises(qs.QFTError, match="frequencies"):
        qs.templates(problem_with(expression_plant()), omega=[1.0, np.nan])


# -- CallablePlant through the public API -------------------------------------

@pytest.mark.parametrize("factory", [tf_factory, ss_factory])
def test_callable_templates_equal_expression_templates(factory):
    expected = qs.templates(problem_with(expression_plant()))
    got = qs.templates(problem_with(CallablePlant(factory, PARAMS)))
    np.testing.assert_array_equal(got.parameters, expected.parameters)
    assert got.nominal_index == expected.nominal_index and got.names == expected.names
    np.testing.assert_allclose(got.response, expected.response, rtol=1e-13, atol=0)


def test_loky_n_jobs_2_identical_to_serial(monkeypatch):
    from joblib._parallel_backends import LokyBackend

    submitted = []
    original = LokyBackend.submit

    def counting_submit(self, func, callback=None):
        submitted.append(1)
        return original(self, func, callback=callback)

    monkeypatch.setattr(LokyBackend, "submit", counting_submit)
    problem = problem_with(CallablePlant(ss_factory, PARAMS), omega=np.logspace(-1, 2, 25),
                           sampling=qs.Sampling("grid", 5))
    serial = qs.templates(problem, n_jobs=1)
    assert not submitted
    parallel = qs.templates(problem, n_jobs=2)  # joblib's default backend: loky processes
    assert len(submitted) >= 2
    np.testing.assert_array_equal(parallel.response, serial.response)
    np.testing.assert_array_equal(parallel.parameters, serial.parameters)
    assert parallel.nominal_index == serial.nominal_index


def test_threading_backend_from_parallel_config_is_used():
    problem = problem_with(CallablePlant(recording_factory, PARAMS),
                           sampling=qs.Sampling("grid", 4))
    THREADS.clear()
    serial = qs.templates(problem, n_jobs=1)
    assert set(THREADS) == {threading.main_thread().name}
    THREADS.clear()
    with joblib.parallel_config(backend="threading"):
        threaded = qs.templates(problem, n_jobs=2)
    assert len(THREADS) == serial.n_plants
    assert threading.main_thread().name not in THREADS  # all evaluated in worker threads
    np.testing.assert_array_equal(threaded.response, serial.response)


class RecordingBackend(ThreadingBackend):
    """A stand-in for a cluster backend: counts the tasks it is given."""

    tasks = 0

    def submit(self, func, callback=None):
        RecordingBackend.tasks += 1
        return super().submit(func, callback=callback)


def test_registered_custom_backend_is_used_with_few_large_chunks(monkeypatch):
    joblib.register_parallel_backend("qft-recording", RecordingBackend)
    sizes: list[int] = []
    original = plant_module._callable_chunk

    def spy(rows, *args):
        sizes.append(rows.shape[0])
        return original(rows, *args)

    monkeypatch.setattr(plant_module, "_callable_chunk", spy)
    problem = problem_with(CallablePlant(ss_factory, PARAMS), sampling=qs.Sampling("grid", 5))
    RecordingBackend.tasks = 0
    with joblib.parallel_config(backend="qft-recording"):
        tpl = qs.templates(problem, n_jobs=2)
    assert RecordingBackend.tasks >= 1  # the package did not override the backend
    assert sum(sizes) == tpl.n_plants == 125
    # a few large chunks per worker, not one task per sample
    assert 2 <= len(sizes) <= 8 and min(sizes) >= tpl.n_plants // 8


def test_n_jobs_none_takes_parallel_config():
    problem = problem_with(CallablePlant(recording_factory, PARAMS))
    THREADS.clear()
    with joblib.parallel_config(backend="threading", n_jobs=2):
        tpl = qs.templates(problem, n_jobs=None)
    assert len(THREADS) == tpl.n_plants
    assert threading.main_thread().name not in THREADS
    THREADS.clear()
    qs.templates(problem, n_jobs=None)  # no config: joblib's default of one job
    assert set(THREADS) == {threading.main_thread().name}


# -- poles and zeros on the jω axis -------------------------------------------

ON_AXIS = """
name = "on-axis"
[plant]
num = {num}
den = {den}
[plant.parameters]
k = {{ min = 1.0, max = 2.0 }}
[frequencies]
design = [1.0, 2.0, 3.0]
[[specs]]
type = "stability"
bound = 1.2
"""


def test_pole_at_design_frequency_raises():
    # P = k/(s^2 + 4): poles at ±2j, a design frequency is 2 rad/s
    problem = qs.loads_spec(ON_AXIS.format(num='["k"]', den="[1, 0, 4]"))
    with pytest.raises(qs.QFTError, match=r"infinite at ω = 2 rad/s .*pole"):
        qs.templates(problem)
    # away from the pole it is fine
    tpl = qs.templates(problem, omega=[1.0, 3.0])
    k = tpl.parameters[:, :1]
    np.testing.assert_allclose(tpl.response, k / (4.0 - np.array([[1.0, 9.0]])), rtol=1e-15)


def test_zero_at_design_frequency_raises():
    problem = qs.loads_spec(ON_AXIS.format(num='["k", 0, "4*k"]', den="[1, 2, 1]"))
    with pytest.raises(qs.QFTError, match=r"zero at ω = 2 rad/s"):
        qs.templates(problem)


def undamped_tf(k: float) -> control.TransferFunction:
    return control.tf([k], [1.0, 0.0, 4.0])


def undamped_ss(k: float) -> control.StateSpace:
    return control.ss([[0.0, 1.0], [-4.0, 0.0]], [[0.0], [1.0]], [[k, 0.0]], [[0.0]])


@pytest.mark.parametrize("factory", [undamped_tf, undamped_ss])
@pytest.mark.parametrize("evaluation", ["auto", "control"])
def test_callable_pole_at_design_frequency_raises(factory, evaluation):
    plant = CallablePlant(factory, [Parameter("k", 1.0, 2.0)], evaluation=evaluation)
    problem = qs.Problem("on-axis", plant, (qs.Spec.stability(1.2),), [1.0, 2.0, 3.0])
    with pytest.raises(qs.QFTError, match=r"ω = 2 rad/s"):
        qs.templates(problem)


# -- Templates validation -----------------------------------------------------

def valid_fields() -> dict:
    return dict(omega=np.array([1.0, 2.0]), response=np.ones((3, 2), complex),
                parameters=np.zeros((3, 1)), names=("k",), nominal_index=0)


def test_templates_keeps_shapes_unsqueezed():
    tpl = qs.Templates(np.array([1.0]), np.array([[1 + 1j]]), np.array([[2.0]]), ("k",), 0)
    assert tpl.omega.shape == (1,) and tpl.response.shape == (1, 1)
    assert tpl.parameters.shape == (1, 1) and tpl.nominal.shape == (1,)
    assert tpl.response.dtype == complex


@pytest.mark.parametrize(("field", "value", "match"), [
    ("omega", np.ones((2, 1)), "omega"),
    ("omega", np.array([]), "omega"),
    ("response", np.ones((3, 3), complex), "response"),
    ("response", np.ones(2, complex), "response"),
    ("response", np.array([[1, 1], [1, np.inf], [1, 1]], complex), r"plant 1 .*ω = 2"),
    ("parameters", np.zeros((2, 1)), "parameters"),
    ("parameters", np.zeros((3, 2)), "parameters"),
    ("parameters", np.full((3, 1), np.nan), "parameters"),
    ("names", ("k", "a"), "parameters"),
    ("nominal_index", 3, "nominal_index"),
    ("nominal_index", -1, "nominal_index"),
    ("nominal_index", 1.0, "nominal_index"),
])
def test_templates_validates(field, value, match):
    fields = valid_fields()
    qs.Templates(**fields)  # the valid baseline is accepted
    fields[field] = value
    with pytest.raises(ValueError, match=match):
        qs.Templates(**fields)
