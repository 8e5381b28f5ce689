"""The multi-loop certificate (CONTRACT §8, qftsynth.analysis.multiloop) against
independent references:

- the published checks of ../shared/multiloop-problems.md: the QFT Toolbox's
  example 15 (Borghesani, Chait, Yaniv, QFT Toolbox User's Guide §5, qftex15.m):
  stable, worst |s_ij|/weight 0.62 (s11), 0.93 (s12), 0.29 (s21), 0.87 (s22) on
  ω ∈ [0.01, 10], max |s11| 1.60, max |s22| 1.79; examples 7 and 8 (qftex7.m,
  qftex8.m, cascade): inner |T| 0.98 / 0.998 (the inner loop alone, as the
  toolbox states its margin), outer 1.194 / 1.199, output disturbance ratio
  0.990 / 0.985, input disturbance 0.052 / 0.006 on ω ∈ [0.01, 1000];
- python-control (control.feedback of StateSpace models built entry by entry) for
  S, T, S·P, G·S and the closed-loop poles, whose non-minimal realization holds
  each pole of d(s) twice more (the copies a minimal realization removes);
- closed forms: a plant whose unstable pole a naive realization would copy, a
  destabilizing design, det(I + P·G) of a triangular plant.
"""

from __future__ import annotations

from pathlib import Path

import control
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.analysis import mimoloop
from qftsynth.analysis.multiloop import verify_multiloop
from qftsynth.lti.tf import ZPK
from qftsynth.model.design import MultiDesign, multiloop_hand_design
from qftsynth.model.mimo import StateSpaceMatrixPlant, TransferMatrixPlant
from qftsynth.model.multiloop import LoopSpec, MultiLoopProblem
from qftsynth.model.plant import Parameter

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def ex15():
    problem = qs.load_spec(EXAMPLES / "qftex15.toml")
    return problem, multiloop_hand_design(problem, "toolbox")


@pytest.fixture(scope="module")
def cascade():
    return qs.load_spec(EXAMPLES / "toolbox_cascade.toml")


def _ratio(report, name: str) -> float:
    return 10.0 ** (report.check(name).worst_excess_db / 20.0)


def test_qftex15_published_check(ex15):
    problem, design = ex15
    values = np.linspace(6.0, 8.0, 21)[:, None]  # the demo grids 20 values of a
    low = verify_multiloop(problem, design, values=values, omega=np.logspace(-2, 1, 400),
                           time_domain=False)
    # worst |s_ij|/weight over a and ω ∈ [0.01, 10] (multiloop-problems.md §1)
    assert round(_ratio(low, "sensitivity s11"), 2) == 0.62
    assert round(_ratio(low, "interaction s12"), 2) == 0.93
    assert round(_ratio(low, "interaction s21"), 2) == 0.29
    assert round(_ratio(low, "sensitivity s22"), 2) == 0.87
    wide = verify_multiloop(problem, design, values=values, omega=np.logspace(-3, 3, 1500),
                            time_domain=False)
    assert round(wide.envelopes["margin s11"]["max"].max(), 2) == 1.60
    assert round(wide.envelopes["margin s22"]["max"].max(), 2) == 1.79
    assert wide.certified and wide.stability.stable
    assert wide.stability.n_states.tolist() == [14] * values.shape[0]  # 4 + 5 + 5


def test_qftex15_box_search_finds_no_worse_case(ex15):
    problem, design = ex15
    report = verify_multiloop(problem, design, values=np.linspace(6, 8, 5)[:, None],
                              box_search=True, time_domain=False,
                              box_options=qs.BoxSearchOptions(starts=2, max_iterations=20))
    assert report.box is not None and report.box.held and report.certified
    for row, box in zip(report.checks, report.box.specs, strict=True):
        assert box.excess_db >= row.worst_excess_db - 1e-9  # the samples are the floor
        assert box.excess_db < 0.0


@pytest.mark.parametrize("name, inner, outer, output, inputs", [
    ("example7", 0.98, 1.194, 0.990, 0.052), ("example8", 0.998, 1.199, 0.985, 0.006)])
def test_cascade_published_checks(cascade, name, inner, outer, output, inputs):
    design = multiloop_hand_design(cascade, name)
    k, a, b = np.meshgrid([1.0, 5.5, 10.0], [1.0, 3.0, 5.0], [20.0, 25.0, 30.0])
    values = np.stack([k.ravel(), a.ravel(), b.ravel()], axis=1)
    report = verify_multiloop(cascade, design, values=values, omega=np.logspace(-2, 3, 1500),
                              time_domain=False)
    digits = 2 if inner == 0.98 else 3
    assert round(_ratio(report, "stability#1 inner (outer open)") * 1.2, digits) == inner
    assert round(_ratio(report, "stability#2 outer") * 1.2, 3) == outer
    assert round(_ratio(report, "output_disturbance"), 3) == output
    assert round(_ratio(report, "input_disturbance"), 3) == inputs
    assert report.certified


def test_cascade_inner_loop_with_the_outer_closed(cascade):
    """The contract's default (the other loop closed): L2 = g2·k/(1 + g1·g2·P1·k)
    peaks near the outer crossover, above the toolbox's 1.2 (computed here by hand)."""
    spec = LoopSpec.make("stability", 1.2, loop="inner")
    problem = MultiLoopProblem("c", cascade.plant, (spec,), cascade.design_omega,
                               cascade=cascade.cascade)
    design = multiloop_hand_design(cascade, "example7")
    omega = np.logspace(0, 2, 801)
    report = verify_multiloop(problem, design, values=np.array([[10.0, 1.0, 20.0]]),
                              omega=omega, time_domain=False)
    s = 1j * omega
    g1 = 460 / (s / 300 + 1)
    g2 = 5 / ((s / 500 + 1) * (s / 22000 + 1))
    l2 = g2 * 10 / (1 + g1 * g2 * 10 / ((s + 1) * (s + 20)))
    by_hand = np.max(np.abs(l2 / (1 + l2)))
    assert report.envelopes["stability inner"]["max"].max() == pytest.approx(by_hand, rel=1e-9)
    assert by_hand > 1.5 and not report.certified


def _control_plant(a: float):
    """qftex15's P at a as a python-control StateSpace, entry by entry (non-minimal)."""
    den = [1.0, 0.03 * a, 10.0]
    num = [[a, 3 + 0.5 * a], [1.0, 8.0]]
    blocks = control.append(*[control.ss(control.tf([num[i][j]], den))
                              for j in range(2) for i in range(2)])
    into = control.ss([], [], [], np.array([[1.0, 0], [1, 0], [0, 1], [0, 1]]))
    out = control.ss([], [], [], np.array([[1.0, 0, 1, 0], [0, 1, 0, 1]]))
    return out * blocks * into


@pytest.mark.parametrize("a", [6.0, 7.3, 8.0])
def test_closed_loop_matrices_against_python_control(ex15, a):
    problem, design = ex15
    p = _control_plant(a)
    g = control.append(*[control.ss(c.to_control()) for c in design.controllers])
    eye = control.ss([], [], [], np.eye(2))
    cl_t = control.feedback(p * g, eye)
    cl_s = control.feedback(eye, p * g)
    omega = np.array([0.05, 1.0, 3.2, 40.0, 300.0])
    mats = mimoloop.closed_loop_matrices(
        problem, problem.plant.response(np.array([[a]]), omega),
        mimoloop.controller_responses(design, omega), np.ones((2, omega.size)))
    for k, w in enumerate(omega):
        s_ref = np.asarray(cl_s(1j * w))
        assert np.allclose(mats["S"][0, k], s_ref, rtol=1e-8, atol=1e-12)
        assert np.allclose(mats["T"][0, k], np.asarray(cl_t(1j * w)), rtol=1e-8, atol=1e-12)
        assert np.allclose(mats["SP"][0, k], s_ref @ np.asarray(p(1j * w)), rtol=1e-8,
                           atol=1e-14)
        assert np.allclose(mats["GS"][0, k], np.asarray(g(1j * w)) @ s_ref, rtol=1e-8)
    # the poles: python-control's 8-state plant has each root of d twice more
    ours = np.linalg.eigvals(mimoloop.closed_loops(problem, design, np.array([[a]]))[0][1].a[0])
    theirs = np.asarray(cl_t.poles())
    copies = np.roots([1.0, 0.03 * a, 10.0])
    for r in np.concatenate([copies, copies]):
        theirs = np.delete(theirs, np.argmin(np.abs(theirs - r)))
    assert ours.size == theirs.size == 14
    scale = np.maximum(1.0, np.abs(theirs))
    for r in ours:
        assert np.min(np.abs(theirs - r) / scale) < 1e-6
    assert np.max(ours.real) < 0  # stable, as published


def test_a_pole_a_naive_realization_copies_is_not_reported():
    """P = [[1/(s − 1), 1/(s − 1)], [0, 1/(s + 1)]]: one unstable pole (its residue
    [[1, 1], [0, 0]] has rank 1), McMillan degree 2. Column by column it takes three
    states, one an unobservable copy of s = 1. With G = 5·I, det(I + P·G) =
    (s + 4)(s + 6)/((s − 1)(s + 1)): closed-loop poles −4 and −6."""
    plant = TransferMatrixPlant([[["1"], ["1"]], [["0"], ["1"]]],
                                [[["1", "-1"], ["1", "-1"]], [["1", "1"], ["1", "1"]]], [])
    spec = LoopSpec.make("output_disturbance", 10.0, n=2)
    problem = MultiLoopProblem("copy", plant, (spec,), [0.1, 1, 10])
    design = MultiDesign((ZPK.constant(5.0), ZPK.constant(5.0)))
    groups = problem.plant.realization(np.zeros((1, 0)), 6)
    assert [sys.n_states for _, sys in groups] == [2]
    report = verify_multiloop(problem, design, time_domain=False, box_search=False)
    assert report.stability.stable
    poles = np.sort(np.linalg.eigvals(mimoloop.closed_loops(problem, design,
                                                            np.zeros((1, 0)))[0][1].a[0]).real)
    assert np.allclose(poles, [-6.0, -4.0])


def test_destabilizing_design_is_reported_unstable(ex15):
    problem, design = ex15
    g1, g2 = design.controllers
    loud = MultiDesign((ZPK(20 * g1.gain, g1.zeros, g1.poles), g2), name="loud")
    report = verify_multiloop(problem, loud, values=np.linspace(6, 8, 5)[:, None],
                              time_domain=False)
    assert not report.certified
    assert report.stability.n_unstable == 5  # every sample (a = 6, the nominal, among them)
    assert np.all(report.stability.max_pole_real > 0)
    assert "multi-loop stability" in report.table() and "5 of 5 unstable" in report.table()


def test_triangular_plant_poles_by_hand():
    """P = [[k/(s + 1), 1/(s + 2)], [0, 2/(s + 3)]], G = diag(2/s, 3): det(I + P·G) =
    (1 + 2k/(s(s + 1)))·(1 + 6/(s + 3)), and the open-loop poles 0, −1, −2, −3: the
    closed loop's characteristic polynomial is (s² + s + 2k)(s + 9)(s + 2). The pole
    s = −2 of p12 stays (no loop passes through p12 alone), though the numerator of
    det(I + P·G) does not show it."""
    plant = TransferMatrixPlant([[["k"], ["1"]], [["0"], ["2"]]],
                                [[["1", "1"], ["1", "2"]], [["1", "3"], ["1", "3"]]],
                                [Parameter("k", 1.0, 3.0)])
    problem = MultiLoopProblem("tri", plant, (LoopSpec.make("output_disturbance", 5.0, n=2),),
                               [0.1, 1, 10])
    design = MultiDesign((ZPK(2.0, [], [0.0]), ZPK.constant(3.0)))
    for k in (1.0, 3.0):
        _, closed, _ = mimoloop.closed_loops(problem, design, np.array([[k]]))[0]
        ours = np.sort_complex(np.linalg.eigvals(closed.a[0]))
        ref = np.sort_complex(np.concatenate([np.roots([1, 1, 2 * k]), [-9.0, -2.0]]))
        assert np.allclose(ours, ref, atol=1e-9)


def test_state_space_matrix_plant_matches_the_transfer_matrix(ex15):
    problem, design = ex15
    # ẋ = A x + B u with x = [ξ, ξ'] per input: P = C (sI − A)⁻¹ B = N/d
    a_blk = [[0, 1], [-10, "-0.03*a"]]
    A = [[*a_blk[0], 0, 0], [*a_blk[1], 0, 0], [0, 0, *a_blk[0]], [0, 0, *a_blk[1]]]
    B = [[0, 0], [1, 0], [0, 0], [0, 1]]
    C = [["a", 0, "3 + 0.5*a", 0], [1, 0, 8, 0]]
    ss = StateSpaceMatrixPlant(A, B, C, None, problem.plant.parameters)
    values = np.array([[6.0], [7.5]])
    omega = np.logspace(-1, 2, 7)
    assert np.allclose(ss.response(values, omega), problem.plant.response(values, omega),
                       rtol=1e-10)
    other = MultiLoopProblem("ss", ss, problem.specs, problem.design_omega)
    a = verify_multiloop(problem, design, values=values, omega=omega, time_domain=False)
    b = verify_multiloop(other, design, values=values, omega=omega, time_domain=False)
    assert np.allclose(a.stability.max_pole_real, b.stability.max_pole_real, rtol=1e-6)
    for x, y in zip(a.checks, b.checks, strict=True):
        assert x.worst_excess_db == pytest.approx(y.worst_excess_db, abs=1e-8)


def test_entry_delays_realized_by_pade():
    """Per-entry delays: the realization's frequency response matches e^{-sτ}·n/d
    where the order-6 Padé approximant is exact to 1e-9 (ωτ ≤ 1)."""
    plant = TransferMatrixPlant([[["a"], ["1"]], [["2"], ["1"]]],
                                [[["1", "1"], ["1", "2"]], [["1", "3"], ["1", "1"]]],
                                [Parameter("a", 1.0, 2.0)], delay=[[0, "0.1*a"], [0.05, 0]])
    values = np.array([[1.0], [2.0]])
    omega = np.array([0.3, 2.0, 5.0])
    exact = plant.response(values, omega)
    for rows, sys in plant.realization(values, 6):
        for k, r in enumerate(rows):
            for m, w in enumerate(omega):
                h = sys.c[k] @ np.linalg.solve(1j * w * np.eye(sys.n_states) - sys.a[k],
                                               sys.b[k]) + sys.d[k]
                assert np.allclose(h, exact[r, m], atol=1e-9)
            assert sys.n_states == 4 + 6 + 6


def test_report_table_and_design_json(ex15, tmp_path):
    problem, design = ex15
    report = verify_multiloop(problem, design, values=np.array([[7.0]]), time_domain=False)
    text = report.table()
    assert "interaction" in text and "s12" in text and "closed loop" in text
    path = tmp_path / "design.json"
    design.save(path, report)
    back = qs.load_design(path)
    assert isinstance(back, MultiDesign) and back.loop_order == (0, 1)
    for g, h in zip(design.controllers, back.controllers, strict=True):
        assert g.gain == h.gain and np.allclose(np.sort_complex(g.poles),
                                                np.sort_complex(h.poles))
    import json

    data = json.loads(path.read_text())
    assert "controller" not in data and len(data["controllers"]) == 2
    assert data["loop_order"] == [1, 2] and data["prefilters"] is None
    assert data["high_frequency_gain"] == pytest.approx([2.0532e6, 6.086878e5])
    assert data["certified"] is True and data["family_stability"]["unstable"] == 0
    assert {c["entry"] for c in data["checks"]} == {"s11", "s22", "s12", "s21"}
