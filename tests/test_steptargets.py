"""Tracking bounds from step targets (CONTRACT §6), and the step-target check rows.

Independent references: scipy.signal's continuous step response (its own
matrix-exponential solver, not qftsynth.lti.poly) for the models' overshoot,
settling and rise time; python-control's step_response of F·PG/(1+PG) for
the family's rows; the flywheel-pendulum paper's printed α and β (§III).
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
import scipy.signal

import qftsynth as qs
from qftsynth.lti.steps import step_batch
from qftsynth.lti.tf import ZPK
from qftsynth.model.steptargets import (
    MODEL_ROOM,
    StepTargets,
    derive_tracking_models,
    step_metrics,
    target_excess,
)


def _scipy_metrics(model: ZPK, band: float, t_end: float, n: int = 40_001):
    """Overshoot, settling time into ``band``, 10–90 % rise of a ZPK, from scipy alone."""
    sys = scipy.signal.ZerosPolesGain(model.zeros, model.poles, model.gain)
    t = np.linspace(0.0, t_end, n)
    _, y = scipy.signal.step(sys, T=t)
    final = float(np.real(model.freqresp(np.array([0.0]))[0]))
    overshoot = max(0.0, (y.max() - final) / final)
    out = np.flatnonzero(np.abs(y - final) > band * final)
    settling = t[out[-1] + 1] if out.size else 0.0
    rise = t[np.argmax(y >= 0.9 * final)] - t[np.argmax(y >= 0.1 * final)]
    return overshoot, settling, rise, final


@pytest.mark.parametrize("targets", [
    StepTargets(0.20, 0.040),                                    # the paper's
    StepTargets(0.05, 2.0, rise_time=0.5),                       # rise time binds the lower
    StepTargets(0.10, 1.5, settling_band=0.05),
])
def test_derived_models_meet_their_own_targets(targets: StepTargets):
    models = derive_tracking_models(targets)
    band = targets.settling_band
    t_end = 4.0 * targets.settling_time
    os_u, ts_u, _, dc_u = _scipy_metrics(models.upper, band, t_end)
    os_l, ts_l, tr_l, dc_l = _scipy_metrics(models.lower, band, t_end)
    # the upper model is the fastest acceptable response: its overshoot IS the target,
    # its settling the target's MODEL_ROOM share, room for the family (to scipy's
    # sampling, t_end/4e4); a rise-time target that makes the lower model faster
    # speeds it up (ζ kept), so it settles sooner
    settle = MODEL_ROOM * targets.settling_time
    assert os_u == pytest.approx(targets.overshoot, abs=2e-4)
    if targets.rise_time is None:
        assert ts_u == pytest.approx(settle, rel=2e-3)
    else:
        assert ts_u < settle
    # the lower model the slowest: no overshoot, settling at the share, rise within it
    assert os_l < 1e-6
    assert ts_l == pytest.approx(settle, rel=2e-3) or (
        targets.rise_time is not None and ts_l < settle)
    if targets.rise_time is not None:
        assert tr_l <= MODEL_ROOM * targets.rise_time * (1 + 2e-3)
    # DC gains 1 ± band/2: a steady state inside the band, a band of finite width at DC
    assert dc_u == pytest.approx(1 + band / 2) and dc_l == pytest.approx(1 - band / 2)
    w = np.logspace(-2, 2, 200) / targets.settling_time
    assert np.all(np.abs(models.upper.freqresp(w)) > np.abs(models.lower.freqresp(w)))


def test_paper_targets_give_bounds_close_to_its_alpha_and_beta():
    """The paper's §III: 20 % overshoot and 40 ms settling give
    α = 32.39 (s + 1500)/(s² + 200 s + 48100) and β = 1.429e7/((s + 300)(s + 219.3)²)."""
    models = derive_tracking_models(StepTargets(0.20, 0.040))
    alpha = ZPK(32.39, [-1500.0], np.roots([1.0, 200.0, 48100.0]))
    beta = ZPK(1.429e7, [], [-300.0, -219.3, -219.3])
    w = np.logspace(-1, np.log10(1000.0), 300)  # the paper's tracking band
    d_up = 20 * np.log10(np.abs(models.upper.freqresp(w)) / np.abs(alpha.freqresp(w)))
    d_lo = 20 * np.log10(np.abs(models.lower.freqresp(w)) / np.abs(beta.freqresp(w)))
    # the paper's α settles in 37.3 ms (93 % of its target), ours in MODEL_ROOM·40 = 34 ms
    assert np.max(np.abs(d_up)) < 2.0
    # the paper's β settles in 31.5 ms, faster than its target: ours is slower (it
    # settles at 34 ms), so lower at high frequency: a wider band, never a narrower one
    assert np.all(d_lo <= 0.01)
    assert _scipy_metrics(beta, 0.02, 0.2)[1] == pytest.approx(0.0315, abs=5e-4)
    # the same zero ratio and pole ratio as the paper's: 1500 = 15·100 and 300 = 3·100
    zeta_wn = -models.upper.poles.real[0]
    assert -models.upper.zeros[0].real == pytest.approx(15 * zeta_wn)
    assert np.min(-models.lower.poles.real[models.lower.poles.real < -250]) == pytest.approx(
        3 * zeta_wn)


def test_step_metrics_and_step_batch_rise_against_scipy():
    model = derive_tracking_models(StepTargets(0.2, 0.04)).upper
    ours = step_metrics(model, 0.02)
    ref = _scipy_metrics(model, 0.02, 0.2)
    assert ours.overshoot == pytest.approx(ref[0], abs=1e-4)
    assert ours.settling_time == pytest.approx(ref[1], rel=1e-3)
    assert ours.rise_time == pytest.approx(ref[2], rel=1e-3)
    num, den = model.num_den()
    for block in (1, 32):  # the block runner and the plain recursion agree on it
        r = step_batch(num[None, :], den[None, :], 0.2, 4001, tol=0.02, block=block)
        assert r.rise_time[0] == pytest.approx(ref[2], rel=2e-3)


def test_errors_name_the_key():
    with pytest.raises(qs.SpecError, match="0.2") as info:
        StepTargets(20.0, 1.0)
    assert info.value.key == "overshoot"
    with pytest.raises(qs.SpecError) as info:
        StepTargets(0.2, 1.0, rise_time=2.0)
    assert info.value.key == "rise_time"
    with pytest.raises(qs.SpecError):
        qs.Spec("stability", 1.2, step=StepTargets(0.2, 1.0))


def _servo(step: StepTargets, design_omega=(0.1, 0.5, 1, 2, 5, 10, 20)) -> qs.Problem:
    """A position servo k/(s(s + a)) with a step-target tracking spec."""
    text = f"""
name = "servo-step"
[plant]
num = ["k"]
den = ["1", "a", "0"]
[plant.parameters]
k = {{ min = 1.0, max = 3.0 }}
a = {{ min = 1.0, max = 3.0 }}
[templates]
points = 3
[frequencies]
design = {list(design_omega)}
check = {{ min = 0.01, max = 200.0, points = 400 }}
[verification]
random = 20
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "tracking"
step = {{ overshoot = {step.overshoot}, settling_time = {step.settling_time} }}
band = [0.0, 20.0]
[controller]
real_zeros = 1
real_poles = 1
[prefilter]
real_poles = 2
"""
    return qs.loads_spec(text, file="servo.toml")


def test_step_rows_against_python_control():
    problem = _servo(StepTargets(0.2, 4.0))
    g = ZPK(30.0, [-1.5], [-20.0])
    f = ZPK(1.0, [], [])  # no prefilter: the loops' own overshoot
    values = np.array([[1.0, 1.0], [3.0, 1.0], [1.0, 3.0], [3.0, 3.0]])
    design = qs.Design(g, f, problem=problem.name, name="hand")
    rep = qs.verify(problem, design, values=values)
    rows = {c.kind: c for c in rep.step_checks}
    assert set(rows) == {"step_overshoot", "step_settling_time", "step_final_value"}
    # python-control, plant by plant
    gs = control.tf(*g.num_den())
    fs = control.tf(*f.num_den())
    overs, settles = [], []
    for k, a in rep.parameters:
        cl = fs * control.feedback(control.tf([k], [1, a, 0]) * gs, 1)
        t = np.linspace(0, 60, 60001)
        _, y = control.step_response(cl, T=t)
        final = float(control.dcgain(cl))
        overs.append(max(0.0, (y.max() - final) / final))
        out = np.flatnonzero(np.abs(y - final) > 0.02 * final)
        settles.append(t[out[-1] + 1] if out.size else 0.0)
    assert max(overs) > 0.05  # a case with overshoot to measure
    assert rows["step_overshoot"].value == pytest.approx(max(overs), abs=2e-3)
    assert rows["step_settling_time"].value == pytest.approx(max(settles), rel=0.02)
    target = problem.tracking_spec.step
    assert rows["step_overshoot"].worst_excess_db == pytest.approx(
        20 * math.log10(max(overs) / target.overshoot), abs=0.05)
    # a type-1 loop: every final value is the reference (python-control's DC gain)
    finals = [float(control.dcgain(fs * control.feedback(control.tf([k], [1, a, 0]) * gs, 1)))
              for k, a in rep.parameters]
    assert rows["step_final_value"].value == pytest.approx(max(abs(v - 1) for v in finals),
                                                           abs=1e-9)
    assert rep.certified == (all(c.passed for c in rep.checks + rep.step_checks
                                 if not c.informational)
                             and rep.n_unstable == 0 and rep.box.held)
    # design.json carries the rows with their values and targets
    d = design.to_dict(rep)
    kinds = [c["type"] for c in d["checks"]]
    assert "step_overshoot" in kinds and "step_settling_time" in kinds
    row = next(c for c in d["checks"] if c["type"] == "step_settling_time")
    assert row["target"] == 4.0 and row["value"] == pytest.approx(max(settles), rel=0.02)


def test_without_time_domain_the_targets_are_not_claimed():
    problem = _servo(StepTargets(0.2, 4.0))
    design = qs.Design(ZPK(30.0, [-1.5], [-20.0]), ZPK(1.2, [], [-1.1, -1.1]),
                       problem=problem.name, name="hand")
    rep = qs.verify(problem, design, time_domain=False, box_search=False)
    assert rep.step_checks == ()
    assert any("step targets not checked" in n for n in rep.notes)


def test_narrowed_band_stays_inside_the_derived_band():
    """The refinement's band (synth._StepNarrowed) is nested in the spec's, keeps the
    share asked for at low frequency and fades back to the full band above ω_n."""
    from qftsynth.synthesis.bands import StepNarrowed

    spec = qs.Spec.tracking_step(0.2, 0.04, band=(0.0, 1000.0))
    models = derive_tracking_models(spec.step)
    w = np.logspace(-2, 4, 400)
    up, lo = np.abs(spec.bound.freqresp(w)), np.abs(spec.lower.freqresp(w))
    for shares in ({"q_settle": 0.25}, {"q_upper": 0.5}, {"q_lower": 0.5},
                   {"q_settle": 0.5, "q_upper": 0.5, "q_lower": 0.25}):
        nar = StepNarrowed(spec.kind, spec.bound, spec.lower, spec.band, spec.name,
                            spec.step, omega_n=models.omega_n, **shares)
        nu, nl = nar.upper_mag(w), nar.lower_mag(w)
        assert np.all(nu <= up * (1 + 1e-12)) and np.all(nl >= lo * (1 - 1e-12))
        assert np.all(nu > nl)
        # at low frequency each side keeps its share of the half-width about the centre
        c = np.sqrt(up[0] * lo[0])
        q_up = shares.get("q_settle", 1.0) * shares.get("q_upper", 1.0)
        q_lo = shares.get("q_settle", 1.0) * shares.get("q_lower", 1.0)
        assert np.log(nu[0] / c) == pytest.approx(q_up * np.log(up[0] / c), rel=1e-3)
        assert np.log(c / nl[0]) == pytest.approx(q_lo * np.log(c / lo[0]), rel=1e-3)
        # two decades above ω_n the band is (within 0.1 %) the spec's own again
        far = w > 100 * models.omega_n
        assert np.allclose(nu[far], up[far], rtol=1e-3) and np.allclose(nl[far], lo[far],
                                                                        rtol=1e-3)


def test_target_excess_against_the_metrics_of_step_metrics():
    """The settling excess is <= 0 exactly when the response has settled by the target
    (step_metrics' settling time, an independent crossing search), and overshoot and
    rise are the metrics' own, in dB of the targets."""
    targets = StepTargets(0.10, 0.8, rise_time=0.5)
    t = np.linspace(0.0, 4.0, 4001)
    models = [ZPK(w * w, [], [complex(-z * w, w * np.sqrt(1 - z * z)),
                              complex(-z * w, -w * np.sqrt(1 - z * z))])
              for z, w in ((0.5, 6.0), (0.7, 5.0), (0.9, 8.0), (0.6, 12.0))]
    ys, finals, metrics = [], [], []
    for m in models:
        num, den = m.num_den()
        _, y = scipy.signal.step((num, den), T=t)
        ys.append(y)
        finals.append(1.0)
        metrics.append(step_metrics(m, targets.settling_band, t_end=4.0, n_t=4001))
    ex = target_excess(t, np.array(ys), np.array(finals), targets)
    for k, m in enumerate(metrics):
        assert (ex["step_settling_time"][k] <= 0) == (m.settling_time <= targets.settling_time)
        assert ex["step_overshoot"][k] == pytest.approx(
            20 * np.log10(m.overshoot / targets.overshoot), abs=0.05)
        assert ex["step_rise_time"][k] == pytest.approx(
            20 * np.log10(m.rise_time / targets.rise_time), abs=0.05)
    # with room 0.9 every target is scaled: the same responses need to do better
    tight = target_excess(t, np.array(ys), np.array(finals), targets, room=0.9)
    assert np.all(tight["step_overshoot"] > ex["step_overshoot"])
