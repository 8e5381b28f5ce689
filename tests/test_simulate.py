"""The sampled-data loop in time (qftsynth.analysis.simulate) and the sampled family's step
responses in verify.

References: python-control's discrete-time simulation (sample_system with
'zoh', the controller and prefilter as discrete state space, forced_response)
for the samples; scipy's solve_ivp on the plant's ODE with the held (and
delayed) input for the output between the samples; the sub-step loop
``_run_substeps`` (the obvious form) for the period-lifted and power forms;
python-control's dcgain of the discrete closed loop for the final values.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import qftsynth as qs
from qftsynth.analysis.digital import closed_loop_dc
from qftsynth.analysis.simulate import (
    NonlinearPlant,
    _run_lifted,
    _run_substeps,
    hybrid_steps,
    lift,
    linear_rows,
    simulate,
)
from qftsynth.lti.ss import discrete_ss
from qftsynth.lti.tf import ZPK
from qftsynth.model.design import Design

SPEC = """
name = "sim-motor"
[plant]
num = ["k"]
den = ["1", "a", "0"]
delay = "tau"
[plant.parameters]
k = { nominal = 2.0, min = 1.0, max = 4.0 }
a = { nominal = 2.0, min = 1.0, max = 3.0 }
tau = { nominal = 0.0, min = 0.0, max = 0.0137 }
[sampling]
period = 0.01
computation_delay = @D@
@AA@
[frequencies]
design = [0.5, 1, 2, 5]
[verification]
points = 3
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "tracking"
upper = { num = [1.2, 4], den = [1, 2.6, 4] }
lower = { num = [6], den = [1, 5, 6] }
[controller]
real_zeros = 1
real_poles = 1
[[hand_designs]]
name = "lead"
controller = { gain = 80.0, zeros = [0.96], poles = [0.5] }
prefilter = { gain = 0.05, zeros = [], poles = [0.95] }
[[hand_designs]]
name = "too_much"
controller = { gain = 3000.0, zeros = [0.96], poles = [0.5] }
"""


def _problem(tmp_path, d=1, aa=""):
    path = tmp_path / f"sim_{d}_{bool(aa)}.toml"
    path.write_text(SPEC.replace("@D@", str(d)).replace("@AA@", aa))
    return qs.load_spec(path)


def _design(problem, name="lead"):
    h = problem.hand_design(name)
    return Design(h.controller, h.prefilter, problem=problem.name, name=name,
                  sampling_period=problem.digital.period)


def _control_reference(problem, design, params, n):
    """y at the samples by python-control: F·feedback(G·z^-d·P_d, 1), state space."""
    t = problem.digital.period
    p = control.ss(control.tf([params["k"]], [1, params["a"], 0]))
    pd = control.sample_system(p, t, "zoh")
    g = control.ss(*discrete_ss(design.controller_zpk), t)
    f = control.ss(*discrete_ss(design.prefilter_zpk), t)
    loop = g * pd
    for _ in range(problem.digital.computation_delay):
        loop = loop * control.ss(control.tf([1], [1, 0], t))
    cl = f * control.feedback(loop, 1)
    return control.forced_response(cl, T=np.arange(n) * t, U=np.ones(n)).outputs


@pytest.mark.parametrize("d", [0, 1, 2])
def test_samples_equal_python_control(tmp_path, d):
    problem = _problem(tmp_path, d)
    design = _design(problem)
    params = {"k": 3.0, "a": 2.5}
    sim = simulate(problem, design, t_final=4.0, parameters=params)
    ref = _control_reference(problem, design, params, sim.t_samples.size)
    assert np.max(np.abs(sim.y_samples - ref)) < 1e-9 * max(1.0, np.max(np.abs(ref)))
    assert sim.computation_delay == d
    assert sim.bounded


def test_between_samples_equals_an_ode_solver(tmp_path):
    """The continuous output against solve_ivp on y'' + a y' = k u(t − τ), the input
    the loop applied held over each period and delayed by a fraction of one."""
    problem = _problem(tmp_path, 1)
    design = _design(problem)
    k, a, tau = 3.0, 2.5, 0.0137  # 1.37 periods
    sim = simulate(problem, design, t_final=2.0, parameters={"k": k, "a": a, "tau": tau},
                   substeps=7)
    t_per = problem.digital.period
    u = sim.u_samples

    def held(t):
        i = int(math.floor((t - tau) / t_per + 1e-12))
        return 0.0 if i < 0 else u[min(i, u.size - 1)]

    # integrate piece by piece between the input's breakpoints (exact for the solver)
    breaks = np.unique(np.concatenate([sim.t_samples, sim.t_samples + tau, [sim.t[-1]]]))
    breaks = breaks[breaks <= sim.t[-1]]
    x = np.zeros(2)
    ys = np.empty(sim.t.size)
    for lo, hi in zip(breaks[:-1], breaks[1:], strict=True):
        uu = held(0.5 * (lo + hi))
        sel = np.flatnonzero((sim.t >= lo - 1e-15) & (sim.t <= hi + 1e-15))
        sol = solve_ivp(lambda _t, s, uu=uu: [s[1], -a * s[1] + k * uu], (lo, hi), x,
                        dense_output=True, rtol=1e-11, atol=1e-13)
        ys[sel] = sol.sol(np.clip(sim.t[sel], lo, hi))[0]
        x = sol.y[:, -1]
    assert np.max(np.abs(sim.y - ys)) < 1e-7 * max(1.0, np.max(np.abs(ys)))


def test_lifted_equals_substeps_with_delay_and_filter(tmp_path):
    aa = 'anti_aliasing = { num = [1], den = [0.0004, 0.04, 1] }'
    problem = _problem(tmp_path, 0, aa)
    design = _design(problem)
    t = problem.digital.period
    values = np.array([[1.0, 1.0, 0.0], [4.0, 3.0, 0.0137], [2.0, 2.0, 0.004]])
    num, den = problem.plant.polynomials(values)
    for sub in (1, 5):
        h = t / sub
        rows = linear_rows(num, den, problem.plant.delays(values), h,
                            problem.digital.anti_aliasing)
        g_ss = discrete_ss(design.controller_zpk)
        rf = np.linspace(0.2, 1.0, 150)
        for sat, q in ((None, None), ((-0.6, 0.8), 0.003)):
            ref = _run_substeps(rows, g_ss, rf, sub, h, 0, sat, q, 0.1)
            got = _run_lifted(lift(rows, sub), g_ss, rf, 0, sat, q, 0.1, keep=3)
            for name, r in zip(("y", "u", "y_k", "m_k", "u_k", "v_k"), ref, strict=True):
                assert np.allclose(got[name], r, rtol=1e-10, atol=1e-12), (name, sub, sat)


def test_nonlinear_path_with_the_linear_equations(tmp_path):
    """RK4 on the linear model's ODE agrees with the exact linear path (sub-steps
    small against the plant's time constants: the RK4 error is ~h⁴)."""
    problem = _problem(tmp_path, 1)
    design = _design(problem)
    k, a = 3.0, 2.5
    lin = simulate(problem, design, t_final=3.0, parameters={"k": k, "a": a})
    nl = NonlinearPlant(rhs=lambda _t, x, u: np.array([x[1], -a * x[1] + k * u]),
                        output=lambda x: x[0], x0=[0.0, 0.0])
    got = simulate(problem, design, t_final=3.0, plant=nl)
    assert np.max(np.abs(got.y - lin.y)) < 1e-8
    assert got.states.shape == (got.t.size, 2)


def test_saturation_quantization_and_delay_effects(tmp_path):
    problem = _problem(tmp_path, 1)
    design = _design(problem)
    free = simulate(problem, design, t_final=3.0)
    sat = simulate(problem, design, t_final=3.0, saturation=0.3 * free.peak_u)
    assert sat.peak_u <= 0.3 * free.peak_u + 1e-12
    assert sat.saturated_share > 0
    wide = simulate(problem, design, t_final=3.0, saturation=10 * free.peak_u)
    assert np.array_equal(wide.y, free.y) and wide.saturated_share == 0.0
    q = 0.01
    quant = simulate(problem, design, t_final=3.0, quantization=q)
    assert np.allclose(quant.measured / q, np.round(quant.measured / q))
    assert quant.ripple_u() > free.ripple_u()
    # one more period of delay: u is the free run's command one period later
    d2 = simulate(problem, design, t_final=3.0, computation_delay=0)
    assert np.allclose(d2.u_samples, d2.command)
    assert np.allclose(free.u_samples[1:], free.command[:-1])


def test_unstable_loop_is_not_bounded(tmp_path):
    problem = _problem(tmp_path, 1)
    sim = simulate(problem, _design(problem, "too_much"), t_final=3.0)
    assert not sim.bounded


def test_hybrid_steps_equal_simulate_row_by_row(tmp_path):
    problem = _problem(tmp_path, 1)
    design = _design(problem)
    values = np.array([[1.0, 1.0, 0.0], [4.0, 3.0, 0.0137], [2.0, 2.0, 0.004],
                       [3.0, 1.5, 0.011]])
    g, f = design.controller_zpk, design.prefilter_zpk
    final = closed_loop_dc(problem, values, g, f)
    hs = hybrid_steps(problem, values, g, f, 3.0, final, substeps=6, keep=2)
    for i, row in enumerate(values):
        sim = simulate(problem, design, t_final=3.0, parameters=row, substeps=6)
        y = sim.y
        assert hs.overshoot_pct[i] == pytest.approx(
            max(0.0, 100 * (np.max(y / final[i]) - 1)), abs=1e-8)
        assert hs.overshoot_samples_pct[i] == pytest.approx(
            max(0.0, 100 * (np.max(sim.y_samples / final[i]) - 1)), abs=1e-8)
        out = np.flatnonzero(np.abs(y / final[i] - 1) > 0.05)
        assert hs.settling_time[i] == pytest.approx(sim.t[out[-1] + 1])
        assert hs.peak_u[i] == pytest.approx(sim.peak_u, rel=1e-10)
        if i < 2:
            assert np.allclose(hs.curves_y[i], y, atol=1e-10)
            assert np.allclose(hs.curves_u[i], sim.u, atol=1e-10)


def test_final_values_equal_python_control_dcgain(tmp_path):
    problem = _problem(tmp_path, 1)
    design = _design(problem)
    values = np.array([[1.0, 1.0, 0.0], [4.0, 3.0, 0.0]])
    got = closed_loop_dc(problem, values, design.controller_zpk, design.prefilter_zpk)
    t = problem.digital.period
    for i, (k, a, _) in enumerate(values):
        pd = control.sample_system(control.tf([k], [1, a, 0]), t, "zoh")
        g = control.tf(*design.controller_zpk.num_den(), t)
        f = control.tf(*design.prefilter_zpk.num_den(), t)
        cl = f * control.feedback(g * pd * control.tf([1], [1, 0], t), 1)
        assert got[i] == pytest.approx(float(np.real(control.dcgain(cl))), rel=1e-8)


def test_verify_reports_the_sampled_family_steps(tmp_path):
    problem = _problem(tmp_path, 1)
    rep = qs.verify(problem, _design(problem), box_search=False)
    st = rep.step
    assert st is not None and st.overshoot_samples_pct is not None
    assert st.overshoot_pct.size == rep.n_plants - rep.n_unstable
    assert np.all(st.overshoot_pct >= st.overshoot_samples_pct - 1e-9)
    assert "between the samples" in st.note
    assert qs.verify(problem, _design(problem), box_search=False, time_domain=False).step is None


def test_bad_calls(tmp_path):
    problem = _problem(tmp_path, 0)
    design = _design(problem)
    with pytest.raises(ValueError, match="digital design"):
        simulate(problem, Design(ZPK(1.0, [], [-1.0]), None, problem="x", name="c"))
    with pytest.raises(ValueError, match="unknown parameter"):
        simulate(problem, design, parameters={"nope": 1.0})
    with pytest.raises(ValueError, match="lo < hi"):
        simulate(problem, design, saturation=(1.0, -1.0))
    with pytest.raises(ValueError, match="not causal"):
        discrete_ss(ZPK(1.0, [0.5, 0.2], [0.1]))
    biproper = Design(ZPK(2.0, [0.5], [0.1]), None, problem="x", name="b",
                      sampling_period=problem.digital.period)
    nl = NonlinearPlant(rhs=lambda _t, x, u: -x + u, output=lambda x: x[0] + 0.0, x0=[0.0])
    simulate(problem, biproper, plant=nl, t_final=0.1)  # the nonlinear path has no feedthrough


def test_discrete_ss_realizes_g(tmp_path):
    g = ZPK(3.0e4, [0.999, 0.98, 0.5 + 0.3j, 0.5 - 0.3j], [1.0, 1.0, 0.2, -0.4 + 0.5j, -0.4 - 0.5j])
    a, b, c, d = discrete_ss(g)
    z = np.exp(1j * np.array([0.01, 0.3, 1.0, 3.0]))
    got = np.array([(c @ np.linalg.solve(zz * np.eye(a.shape[0]) - a, b))[0, 0] + d for zz in z])
    want = g.gain * np.prod(z[:, None] - g.zeros, axis=1) / np.prod(z[:, None] - g.poles, axis=1)
    assert np.allclose(got, want, rtol=1e-10)


def test_fip_nonlinear_model_linearizes_to_the_example():
    """benchmarks/fip_digital.py's nonlinear pendulum (the paper's equations (5)-(6)
    with sin θ₁, output −θ₁): its Jacobian at rest gives the example's nominal
    P(jω) (examples/fip_paper.toml, written from the paper's transfer-function
    formula) to rounding; and the state stays at rest when it starts there."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("fip_digital", root / "benchmarks" /
                                                  "fip_digital.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    base = qs.load_spec(root / "examples" / "fip_paper.toml")
    c = mod.fip_constants(base)
    assert mod._check_sign(base, c) < 1e-6
    plant = mod.fip_plant(c, 0.0)
    assert np.all(plant.rhs(0.0, np.zeros(3), 0.0) == 0.0)
    # gravity pulls a tilted rod further (the upright position is unstable)
    assert plant.rhs(0.0, np.array([0.1, 0.0, 0.0]), 0.0)[1] > 0
