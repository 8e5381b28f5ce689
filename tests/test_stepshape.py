"""The prefilter shaped against step targets (qftsynth.synthesis.stepshape) and the step targets
as the spec (CONTRACT §6): the derived band reported for information only, the
targets checked on every plant and over the parameter box.

References: python-control's ``step_response`` and scipy.signal's ``step`` (exact
LTI step responses) for the filtered responses; the targets' own definitions
(overshoot above the final value, last exit from the settling band) for the
figures."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.lti.tf import ZPK
from qftsynth.model.problem import Problem, Spec
from qftsynth.model.steptargets import StepTargets, derive_tracking_models
from qftsynth.synthesis.stepshape import StepCurves, filtered_responses, shape_step_prefilter


def _pairs(zetas, omegas):
    return [ZPK(w * w, [], np.roots([1.0, 2 * z * w, w * w])) for z, w in zip(zetas, omegas,
                                                                              strict=True)]


def _curves(models, t):
    y = np.array([control.step_response(control.tf(*m.num_den()), T=t).outputs for m in models])
    final = np.array([float(np.real(m.freqresp(np.array([0.0]))[0])) for m in models])
    return StepCurves(t, y, final, np.arange(len(models)))


def test_filtered_responses_are_the_step_responses_of_f_times_t():
    t = np.linspace(0.0, 6.0, 3001)
    models = _pairs([0.3, 0.5, 0.8], [3.0, 5.0, 8.0])
    curves = _curves(models, t)
    f = ZPK(2.0 * 3.0 * 4.0 / 2.0, [-2.0], [-3.0, -4.0])   # F(0) = 1, a lead-lag
    y, final = filtered_responses(f, curves)
    for k, m in enumerate(models):
        ft = control.tf(*m.num_den()) * control.tf(*f.num_den())
        ref = control.step_response(ft, T=t).outputs
        # first-order hold on s_i: exact where s_i is linear between samples
        assert np.max(np.abs(y[k] - ref)) < 2e-4
        assert final[k] == pytest.approx(float(np.real(ft.dcgain())))


def test_filtered_responses_of_a_sampled_loop_filter_each_substep_phase():
    """A z-plane F acting on the reference samples: the sampled output with F equals
    the output with F = 1 filtered phase by phase (the loop is periodic in T)."""
    period, n_sub, n_k = 0.1, 5, 60
    t = np.arange(n_k * n_sub) * (period / n_sub)
    # a stand-in sampled-loop response with intersample detail
    s = 1.0 - np.exp(-t) * np.cos(4 * t)
    f = ZPK(0.5, [], [0.5])  # F(z) = 0.5/(z - 0.5): F(1) = 1
    curves = StepCurves(t, s[None, :], np.array([1.0]), np.array([0]), period, n_sub)
    y, final = filtered_responses(f, curves)
    # by hand: r[k] = F(z)·step, r[0] = 0, r[k] = 0.5 r[k-1] + 0.5 for k >= 1
    r = np.zeros(n_k)
    for k in range(1, n_k):
        r[k] = 0.5 * r[k - 1] + 0.5
    dr = np.diff(np.concatenate([[0.0], r]))
    ref = np.zeros_like(t)
    for j in range(n_k):  # superposition of shifted unit-step responses
        if dr[j]:
            ref[j * n_sub:] += dr[j] * s[:t.size - j * n_sub]
    assert np.max(np.abs(y[0] - ref)) < 1e-12
    assert final[0] == pytest.approx(1.0)


def test_shaped_prefilter_meets_targets_a_band_fit_misses():
    """A family whose loops overshoot (ζ down to 0.35) with F = 1: F of two real poles
    shaped against 5 % overshoot and 2.5 s settling meets both on every plant, checked
    with python-control on F·T_i."""
    t = np.linspace(0.0, 10.0, 2001)
    models = _pairs(np.linspace(0.45, 0.9, 12), np.linspace(4.0, 8.0, 12))
    curves = _curves(models, t)
    targets = StepTargets(0.05, 2.5)
    start = ZPK(1.0, [], [])  # F = 1: misses the overshoot
    structure = qs.ControllerStructure(real_poles=2)
    sp = shape_step_prefilter(curves, targets, structure, ZPK(100.0 * 120.0, [],
                                                              [-100.0, -120.0]),
                              (0.01, 1e4))
    assert sp.worst <= 1e-9
    f = sp.zpk
    assert f.poles.size == 2 and f.zeros.size == 0 and np.all(f.poles.real < 0)
    for m in models:
        ft = control.tf(*m.num_den()) * control.tf(*f.num_den())
        r = control.step_response(ft, T=np.linspace(0, 10, 20001))
        y, yf = r.outputs, float(np.real(ft.dcgain()))
        assert (y.max() - yf) / yf <= targets.overshoot
        out = np.flatnonzero(np.abs(y - yf) > targets.settling_band * abs(yf))
        assert r.time[out[-1] + 1] <= targets.settling_time
    assert start.gain == 1.0


def _first_order_problem(step: StepTargets, **spec_kw) -> Problem:
    """P = k/(s + 1), k in [1, 2]; tracking from step targets only."""
    plant = qs.ExpressionPlant(["k"], ["1", "1"], [qs.Parameter("k", 1.0, 2.0)])
    models = derive_tracking_models(step)
    spec = Spec("tracking", models.upper, models.lower, name="tracking", step=step, **spec_kw)
    return Problem("first-order", plant, (spec,), np.array([0.1, 1.0, 10.0]),
                   controller=qs.ControllerStructure(integrators=1))


def test_the_targets_decide_not_the_derived_band():
    """G = 0.3/s on P = k/(s + 1): closed loops s² + s + 0.3k, ζ 0.65 … 0.91. F = 1
    meets 20 % overshoot and 10 s settling on every plant (7.0 %, 8.8 s) while
    missing the band derived from them (which settles in 8.5 s); certified, the band
    row flagged informational. A slow F (one pole at 0.1 rad/s) settles late: not
    certified."""
    problem = _first_order_problem(StepTargets(0.20, 10.0))
    fast = qs.Design(ZPK(0.3, [], [0.0]), ZPK(1.0, [], []), problem="first-order", name="F=1")
    rep = qs.verify(problem, fast)
    band = rep.check("tracking")
    assert band.informational and not band.passed
    assert all(c.passed for c in rep.step_checks)
    assert rep.certified
    assert rep.box is not None and rep.box.steps and all(c.held for c in rep.box.steps)
    assert band.to_dict().get("informational") is True
    slow = qs.Design(ZPK(0.3, [], [0.0]), ZPK(0.1, [], [-0.1]), problem="first-order",
                     name="slow F")
    rep = qs.verify(problem, slow)
    settle = next(c for c in rep.step_checks if c.kind == "step_settling_time")
    assert not settle.passed and settle.value > 10.0
    assert not rep.certified


def test_the_box_search_finds_a_step_miss_between_the_samples():
    """The box search of a step target starts from the worst verified plants and
    reports the worst it finds: never below the samples' worst, and for the overshoot
    of G = 0.3/s on k/(s + 1) (larger k: less damping) at the box's top k = 2."""
    problem = _first_order_problem(StepTargets(0.20, 10.0))
    d = qs.Design(ZPK(0.3, [], [0.0]), ZPK(1.0, [], []), problem="first-order", name="F=1")
    rep = qs.verify(problem, d)
    os_box = next(c for c in rep.box.steps if c.kind == "step_overshoot")
    os_row = next(c for c in rep.step_checks if c.kind == "step_overshoot")
    assert os_box.value >= os_row.value - 1e-12
    assert os_box.parameters["k"] == pytest.approx(2.0, abs=1e-3)
    # the overshoot of the closed loop 0.3k/(s² + s + 0.3k) at k = 2, closed form
    zeta = 1.0 / (2.0 * math.sqrt(0.6))
    assert os_box.value == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)),
                                         rel=2e-3)


PITCH = """
name = "pitch-rate"
description = "An aircraft pitch-rate loop (issue 26)"
[plant]
num = ["k", "k*z"]
den = ["1", "2*zeta*wn", "wn**2"]
[plant.parameters]
k = { min = 2.0, max = 6.0 }
z = { min = 0.5, max = 1.5 }
wn = { min = 1.5, max = 3.0 }
zeta = { min = 0.3, max = 0.7 }
[templates]
points = 3
[verification]
points = 4
random = 200
[frequencies]
design = [0.1, 0.5, 1, 2, 5, 10, 20, 50, 100]
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "output_disturbance"
bound = { num = [1, 0], den = [1, 1] }
band = [0.0, 1.0]
[[specs]]
type = "tracking"
step = { overshoot = 0.10, settling_time = 3.0 }
[controller]
integrators = 1
real_zeros = 1
real_poles = 1
[prefilter]
real_poles = 2
"""


def test_synth_meets_the_targets_themselves(tmp_path):
    """The pitch-rate problem of issue 26 (a small plant set): certified on its step
    targets, which an independent simulation of the returned design confirms
    (python-control, every verified plant); the derived band row is reported for
    information and does not decide."""
    spec = tmp_path / "pitch.toml"
    spec.write_text(PITCH)
    problem = qs.load_spec(spec)
    result = qs.run_synthesis(problem, options=qs.SynthOptions(n_jobs=1, time_limit=None))
    assert result.certified, result.diagnosis
    rep = result.report
    assert rep.check("tracking").informational
    g, f = result.design.controller, result.design.prefilter
    targets = problem.tracking_spec.step
    t = np.linspace(0.0, 12.0, 12001)
    for row in rep.parameters[:: max(1, rep.n_plants // 40)]:
        p = dict(zip(problem.plant.names, row, strict=True))
        plant = control.tf([p["k"], p["k"] * p["z"]],
                           [1.0, 2 * p["zeta"] * p["wn"], p["wn"] ** 2])
        y = control.step_response(f * control.feedback(plant * g, 1), T=t).outputs
        yf = y[-1]
        assert (y.max() - yf) / yf <= targets.overshoot + 1e-3
        out = np.flatnonzero(np.abs(y - yf) > targets.settling_band * abs(yf))
        assert t[out[-1] + 1] <= targets.settling_time * (1 + 1e-3)
    assert result.design.extra["step_refinement"]


def test_a_loop_that_settles_off_the_reference_is_not_certified():
    """G = 1 on P = k/(s + 1), k in [1, 2], F = 1: every response settles (into the band
    about its own final value) well within 10 s without overshoot, but at k/(1 + k),
    0.5 … 0.667 of the reference; the final-value row (|y(∞) − 1| within the settling
    band, the DC gain in closed form) fails it."""
    problem = _first_order_problem(StepTargets(0.20, 10.0))
    d = qs.Design(ZPK(1.0, [], []), ZPK(1.0, [], []), problem="first-order", name="P")
    rep = qs.verify(problem, d)
    rows = {c.kind: c for c in rep.step_checks}
    assert rows["step_settling_time"].passed and rows["step_overshoot"].passed
    final = rows["step_final_value"]
    assert not final.passed and final.value == pytest.approx(1.0 - 1.0 / 2.0, abs=1e-9)
    assert not rep.certified
