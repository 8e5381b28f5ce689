"""State-space plant families (qftsynth.model.statespace, CONTRACT §7).

References, each independent of the code under test: python-control's own
evaluation of ``control.ss(A, B, C, D)`` at s = jω and its ``feedback`` /
``pade`` for closed loops; the closed-form modal sum Σ b_i² / (s² + 2ζω_i s +
ω_i²) of a beam's modes (the same plant written without matrices); the
transfer-function form of the same low-order plant through the num/den path;
scipy's ``lsim`` for step responses.
"""

from __future__ import annotations

from pathlib import Path

import control
import numpy as np
import pytest
import scipy.signal

import qftsynth as qs
from qftsynth.analysis.closedloop import closed_loop_poles
from qftsynth.lti.steps import step_batch_ss
from qftsynth.lti.tf import ZPK
from qftsynth.model.design import hand_design
from qftsynth.model.plant import Parameter, sample_parameters
from qftsynth.model.statespace import StateSpacePlant, ss_response, transfer_polynomials

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
BEAM = EXAMPLES / "beam_modal.toml"
TOOLBOX_2 = EXAMPLES / "toolbox_2.toml"

# toolbox_2's plant k·a/(s(s+a)) in state space (x1 = y, x2 = y')
_TB2_SS = 'A = [[0, 1], [0, "-a"]]\nB = [[0], ["k*a"]]\nC = [[1, 0]]'
_TB2_TF = 'num = ["k*a"]\nden = ["1", "a", "0"]'


def _toolbox_2(form: str) -> qs.Problem:
    text = TOOLBOX_2.read_text(encoding="utf-8")
    assert text.count(_TB2_TF) == 1
    return qs.loads_spec(text if form == "tf" else text.replace(_TB2_TF, _TB2_SS),
                         file=f"toolbox_2_{form}.toml")


def _beam_modal_sum(row: dict, s: np.ndarray, modes: int = 10) -> np.ndarray:
    """P(s) of the beam example as the sum of its modes (no matrices)."""
    c = np.sqrt(row["EI"] / row["rhoA"])
    out = np.zeros(s.shape, complex)
    for i in range(1, modes + 1):
        w = (i * np.pi / row["L"]) ** 2 * c
        b = np.sqrt(2 / (row["rhoA"] * row["L"])) * np.sin(i * np.pi * row["xa"] / row["L"])
        out += b * b / (s * s + 2 * row["zeta"] * w * s + w * w)
    return out


# -- P(jω) ---------------------------------------------------------------------------

def test_beam_response_matches_python_control_and_the_modal_sum():
    problem = qs.load_spec(BEAM)
    plant = problem.plant
    assert isinstance(plant, StateSpacePlant) and plant.n_states == 20
    assert plant.polynomials(plant.nominal_values()[None, :]) is None
    rows = np.vstack([plant.nominal_values(),
                      sample_parameters(plant.parameters, "random", 5, seed=3)])
    omega = np.logspace(0, 4.5, 600)
    got = plant.response(rows, omega).value
    for i, row in enumerate(rows):
        ref = np.asarray(plant.lti(row[None, :])(1j * omega)).reshape(-1)  # python-control
        np.testing.assert_allclose(got[i], ref, rtol=1e-12, atol=0)
        modal = _beam_modal_sum(dict(zip(plant.names, row, strict=True)), 1j * omega)
        np.testing.assert_allclose(got[i], modal, rtol=1e-9, atol=0)


def _mass_chain(n: int) -> StateSpacePlant:
    """n unit masses in a row, springs k and dampers c·k between neighbours, the
    first tied to the wall; force on mass 1, position of mass n measured (not
    collocated: relative degree 2n). Physical coordinates x = [q, q']."""
    kmat = [[0] * n for _ in range(n)]
    for i in range(n):
        kmat[i][i] = "2*k" if i < n - 1 else "k"
        if i:
            kmat[i][i - 1] = kmat[i - 1][i] = "-k"

    def neg(e: object, scale: str = "") -> object:
        return 0 if e == 0 else f"-({e}){scale}"

    a = [[0] * n + [1 if j == i else 0 for j in range(n)] for i in range(n)]
    a += [[neg(kmat[i][j]) for j in range(n)] + [neg(kmat[i][j], "*c") for j in range(n)]
          for i in range(n)]
    b = [[0]] * n + [[1]] + [[0]] * (n - 1)
    c = [[0] * (n - 1) + [1] + [0] * n]
    return StateSpacePlant(a, b, c, None, [Parameter("k", 0.5, 2.0), Parameter.fixed("c", 0.01)])


def _chain_by_second_order_form(n: int, k: float, c: float, s: np.ndarray) -> np.ndarray:
    """The same chain from (s² I + s C + K) q = f e_1, n×n per s (no state matrix)."""
    stiff = k * (2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1))
    stiff[-1, -1] = k
    return np.array([np.linalg.solve(si * si * np.eye(n) + si * c * stiff + stiff,
                                     np.eye(n)[:, 0])[-1] for si in s])


def test_high_order_family_exact_where_polynomials_lose_it():
    """A 10-mass chain (20 states), force at one end, position at the other: the
    transfer-function coefficients of python-control's ss2tf lose the response (by
    orders of magnitude), the state-space evaluation keeps every digit we can check."""
    plant = _mass_chain(10)
    assert plant.n_states == 20
    rows = sample_parameters(plant.parameters, "grid", 3)
    omega = np.logspace(-2, 1, 1500)
    s = 1j * omega
    got = plant.response(rows, omega).value
    worst_tf = 0.0
    for i, (k, c) in enumerate(rows):
        ref = _chain_by_second_order_form(10, k, c, s)
        np.testing.assert_allclose(got[i], ref, rtol=1e-9, atol=0)
        sys = plant.lti(rows[i:i + 1])
        np.testing.assert_allclose(got[i], np.asarray(sys(s)).reshape(-1), rtol=1e-12,
                                   atol=0)                        # python-control's ss
        via_tf = np.asarray(control.ss2tf(sys)(s)).reshape(-1)    # the conversion avoided
        worst_tf = max(worst_tf, float(np.max(np.abs(via_tf - ref) / np.abs(ref))))
    assert worst_tf > 1.0


def test_response_does_not_depend_on_n_jobs():
    plant = _mass_chain(10)
    rows = sample_parameters(plant.parameters, "random", 40, seed=1)
    omega = np.logspace(-2, 1, 50)
    one = plant.response(rows, omega, n_jobs=1)
    two = plant.response(rows, omega, n_jobs=2)
    np.testing.assert_array_equal(one.num, two.num)
    np.testing.assert_array_equal(one.den, two.den)


def test_exact_pole_on_the_axis_gives_zero_denominator():
    # an undamped mode at 2 rad/s: (jωI − A) is exactly singular at ω = 2
    a = np.array([[[0.0, 1.0], [-4.0, 0.0]]])
    b = np.array([[[0.0], [1.0]]])
    c = np.array([[[1.0, 0.0]]])
    num, den = ss_response(a, b, c, np.zeros((1, 1, 1)), 1j * np.array([1.0, 2.0, 3.0]))
    assert den[0, 1] == 0 and num[0, 1] == 1
    # 1/(s² + 4) at s = j, 3j: by hand
    np.testing.assert_allclose(num[0, [0, 2]] / den[0, [0, 2]], [1 / 3, -1 / 5], rtol=1e-14)


def test_delay_and_feedthrough():
    params = [Parameter("k", 1.0, 2.0), Parameter.fixed("tau", 0.05)]
    plant = StateSpacePlant([["-k"]], [["k"]], [[1]], [["0.5"]], params, delay="tau")
    omega = np.array([0.3, 3.0, 30.0])
    row = plant.nominal_values()
    got = plant.response(row[None, :], omega).value[0]
    k = row[0]
    ref = (k / (1j * omega + k) + 0.5) * np.exp(-1j * omega * 0.05)  # by hand
    np.testing.assert_allclose(got, ref, rtol=1e-13)


def test_default_d_is_zero():
    params = [Parameter.fixed("p", 3.0)]
    with_d = StateSpacePlant([["-p"]], [[1]], [[1]], [[0]], params)
    without = StateSpacePlant([["-p"]], [[1]], [[1]], None, params)
    omega = np.array([0.1, 1.0, 10.0])
    np.testing.assert_array_equal(with_d.response([[3.0]], omega).value,
                                  without.response([[3.0]], omega).value)


# -- the same plant as num/den and as A, B, C: same templates, bounds and verdict -------

def test_toolbox_2_as_state_space_same_templates_bounds_and_verdict():
    tf, ss = _toolbox_2("tf"), _toolbox_2("ss")
    t_tf, t_ss = qs.templates(tf), qs.templates(ss)
    np.testing.assert_array_equal(t_tf.parameters, t_ss.parameters)
    np.testing.assert_allclose(t_ss.response, t_tf.response, rtol=1e-12)
    b_tf, b_ss = qs.bounds(tf, t_tf), qs.bounds(ss, t_ss)
    np.testing.assert_allclose(b_ss.forbidden, b_tf.forbidden, rtol=1e-9, atol=1e-9)
    values = sample_parameters(tf.plant.parameters, "grid", 12)
    r_tf = qs.verify(tf, hand_design(tf, "manual"), values=values, box_search=False)
    r_ss = qs.verify(ss, hand_design(ss, "manual"), values=values, box_search=False)
    assert r_tf.certified and r_ss.certified
    for c_tf, c_ss in zip(r_tf.checks, r_ss.checks, strict=True):
        assert c_tf.spec == c_ss.spec
        assert c_ss.worst_excess_db == pytest.approx(c_tf.worst_excess_db, abs=1e-9)
    # closed-loop poles: polynomial roots against eigenvalues of the closed-loop matrix
    np.testing.assert_allclose(r_ss.max_pole_real, r_tf.max_pole_real, rtol=1e-6)
    # the step responses of the family: same within the step recursion's rounding
    np.testing.assert_allclose(r_ss.step.overshoot_pct, r_tf.step.overshoot_pct, atol=1e-6)
    np.testing.assert_allclose(r_ss.step.peak_u, r_tf.step.peak_u, rtol=1e-6)


# -- closed-loop stability ------------------------------------------------------------

def _lead() -> ZPK:
    return ZPK(2.0e3, [-20.0], [-2000.0, -3000.0])


@pytest.mark.parametrize("delay", [0.0, 2e-4])
def test_closed_loop_poles_match_control_feedback(delay):
    problem = qs.load_spec(BEAM)
    plant = problem.plant
    if delay:
        plant = StateSpacePlant(*(tuple(tuple(e.text for e in r) for r in plant.matrices[k])
                                  for k in "ABCD"), plant.parameters,
                                let={k: e.text for k, e in plant.let}, delay=delay)
        problem = qs.Problem(name="beam-delay", plant=plant, specs=problem.specs,
                             design_omega=problem.design_omega)
    rows = np.vstack([plant.nominal_values(),
                      sample_parameters(plant.parameters, "vertices")])
    g = ZPK(3.0e6, [-5.0], [-800.0, -3000.0])
    poles, exact = closed_loop_poles(problem, rows, g)
    assert exact
    for row, got in zip(rows, poles, strict=True):
        loop = control.series(g.to_control(), plant.lti(row[None, :]))
        if delay:
            loop = control.series(control.tf(*control.pade(delay, 6)), loop)
        ref = control.feedback(loop, 1).poles()  # python-control
        assert got.size == ref.size
        np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(ref), rtol=1e-6)


def test_unstable_closed_loops_are_found():
    """Too much gain with a lag destabilizes the beam (mode 2 and up); the verdict
    from the closed-loop matrix agrees with python-control's feedback poles."""
    problem = qs.load_spec(BEAM)
    plant = problem.plant
    rows = sample_parameters(plant.parameters, "vertices")
    verdicts = []
    for gain in (1e6, 1e7, 1e8):  # the lag of the double pole at 300 rad/s: spillover
        g = ZPK(gain, [-5.0], [-300.0, -300.0])
        poles, _ = closed_loop_poles(problem, rows, g)
        got = [bool(np.max(p.real) < 0) for p in poles]
        ref = [bool(np.max(control.feedback(control.series(g.to_control(),
                                                           plant.lti(r[None, :])), 1)
                           .poles().real) < 0) for r in rows]
        assert got == ref
        verdicts.append(got)
    # stable at 1e6, mixed at 1e7 (by parameter corner), unstable at 1e8
    assert all(verdicts[0]) and any(verdicts[1]) and not all(verdicts[1]) \
        and not any(verdicts[2])


# -- step responses ----------------------------------------------------------------------

def test_step_batch_ss_matches_lsim():
    rng = np.random.default_rng(4)
    n = 6
    a = rng.normal(size=(3, n, n)) - 4.0 * np.eye(n)[None]
    b = rng.normal(size=(3, n, 1))
    c = rng.normal(size=(3, 1, n))
    d = rng.normal(size=(3, 1, 1))
    r = step_batch_ss(a, b, c, d, 3.0, 301, keep=3)
    for i in range(3):
        t, y, _ = scipy.signal.lsim((a[i], b[i], c[i], d[i]), np.ones(301), r.t)
        np.testing.assert_allclose(r.curves[i], y, atol=1e-9 * np.max(np.abs(y)))
        dc = d[i, 0, 0] - (c[i] @ np.linalg.solve(a[i], b[i]))[0, 0]
        assert r.final[i] == pytest.approx(dc, rel=1e-12)


# -- the polynomial the synthesizer's Routh conditions use --------------------------------

def test_transfer_polynomials_of_toolbox_2():
    ss = _toolbox_2("ss")
    rows = np.array([[1.0, 1.0], [10.0, 3.0]])
    num, den = transfer_polynomials(*ss.plant.state_space(rows))
    for (k, a), n_row, d_row in zip(rows, num, den, strict=True):
        # k·a / (s² + a s): closed form
        np.testing.assert_allclose(np.trim_zeros(n_row, "f"), [k * a], rtol=1e-12)
        np.testing.assert_allclose(d_row, [1.0, a, 0.0], rtol=1e-12, atol=0)
        assert d_row[-1] == 0.0  # the integrator is an exact trailing zero


# -- bad input -----------------------------------------------------------------------------

_BAD = [
    ('A = [["0", "1"], ["0", "-a"]]\nB = [[0], ["k*a"]]\nC = [[1, 0]]\nnum = ["k*a"]',
     "key 'A'", "both in transfer-function form (num) and in state-space form"),
    ('A = [[0, 1], [0, "-a"]]\nB = [[0], ["k*a"]]', "key 'C'", "missing required key"),
    ('A = [[0, 1, 0], [0, "-a", 0]]\nB = [[0], ["k*a"]]\nC = [[1, 0]]', "key 'A'",
     "square"),
    ('A = []\nB = [[0], ["k*a"]]\nC = [[1, 0]]', "key 'A'", "empty"),
    ('A = [[0, 1], [0]]\nB = [[0], ["k*a"]]\nC = [[1, 0]]', "key 'A'", "same length"),
    ('A = [[0, 1], [0, "-a"]]\nB = [[0, "k*a"]]\nC = [[1, 0]]', "key 'B'", "2×1"),
    ('A = [[0, 1], [0, "-a"]]\nB = [[0], ["k*a"]]\nC = [[1], [0]]', "key 'C'", "1×2"),
    ('A = [[0, 1], [0, "-a"]]\nB = [[0], ["k*a"]]\nC = [[1, 0]]\nD = [[0, 0]]', "key 'D'",
     "1×1"),
    ('A = [[0, 1], [0, "-a"]]\nB = [[0], ["k*b"]]\nC = [[1, 0]]', "key 'B'",
     "unknown name 'b'"),
    ('A = [[0, 1], [0, "-a/(k-1)"]]\nB = [[0], ["k*a"]]\nC = [[1, 0]]', "key 'A'",
     "not finite"),
    ('A = [[0, 1], [0, "-a"]]\nB = [[0], [0]]\nC = [[1, 0]]', "key 'B'", "no input"),
    ('A = [0, 1]\nB = [[0], ["k*a"]]\nC = [[1, 0]]', "key 'A'", "row 0"),
    ('A = [[0, 1], [0, true]]\nB = [[0], ["k*a"]]\nC = [[1, 0]]', "key 'A'", "A[1][1]"),
]


@pytest.mark.parametrize(("plant", "key", "fragment"), _BAD,
                         ids=[f"{k}-{f}" for _, k, f in _BAD])
def test_bad_state_space_plants(plant, key, fragment):
    text = TOOLBOX_2.read_text(encoding="utf-8").replace(_TB2_TF, plant)
    with pytest.raises(qs.SpecError) as info:
        qs.loads_spec(text, file="bad.toml")
    msg = str(info.value)
    assert msg.startswith("bad.toml [plant]")
    assert key in msg and fragment in msg, msg


def test_state_space_plant_with_sampling_is_bad_input():
    text = TOOLBOX_2.read_text(encoding="utf-8").replace(_TB2_TF, _TB2_SS)
    text += "\n[sampling]\nperiod = 0.001\n"
    with pytest.raises(qs.SpecError, match=r"\[plant\] key 'A'.*cannot be sampled"):
        qs.loads_spec(text.replace("design = [0.1, 0.5, 1, 2, 10, 15, 100]",
                                   "design = [0.1, 0.5, 1, 2, 10, 15, 100]"), file="s.toml")


def test_improper_hand_design_with_state_space_plant_is_bad_input():
    text = TOOLBOX_2.read_text(encoding="utf-8").replace(_TB2_TF, _TB2_SS)
    text += '\n[[hand_designs]]\nname = "pid"\ncontroller = { num = [1, 2, 1], den = [1, 0] }\n'
    with pytest.raises(qs.SpecError, match=r"\[\[hand_designs\]\] #2 key 'controller'.*improper"):
        qs.loads_spec(text, file="pid.toml")
