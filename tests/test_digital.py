"""Sampled-data problems (CONTRACT §5): spec, check and design.json.

References: the sampled loop evaluated directly in z (ZOH equivalents from
qftsynth.model.sampled, themselves tested against python-control; G(z) by numpy
products over its roots) at z = e^{jωT} on the report's own grid; closed-loop
poles by numpy.roots of the z-domain characteristic polynomial; python-control's
sample_system for the ``discretize`` methods.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import control
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.cli import main
from qftsynth.model.design import Design, load_design

SPEC = """
name = "digital-dc-motor"
[plant]
num = ["k"]
den = ["1", "a", "0"]
[plant.parameters]
k = { min = 1.0, max = 4.0 }
a = { min = 1.0, max = 3.0 }
[sampling]
period = 0.01
computation_delay = 1
[frequencies]
design = [0.5, 1, 2, 5, 10, 50]
check = { min = 0.05, max = 314.159, points = 400 }
[verification]
points = 6
random = 10
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "output_disturbance"
bound = { num = [1, 0.2], den = [1, 2] }
band = [0.0, 5.0]
[controller]
real_zeros = 1
real_poles = 1
[[hand_designs]]
name = "lead_z"
controller = { gain = 2.0, zeros = [0.95], poles = [0.6] }
[[hand_designs]]
name = "lead_s"
controller = { num = [1.25, 6.41], den = [1, 51.1] }
discretize = "tustin"
[[hand_designs]]
name = "too_much"
controller = { gain = 3000.0, zeros = [0.95], poles = [0.6] }
"""


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    path = tmp_path_factory.mktemp("digital") / "digital.toml"
    path.write_text(SPEC)
    return qs.load_spec(path)


def _design(problem, name):
    h = problem.hand_design(name)
    return Design(h.controller, h.prefilter, problem=problem.name, name=name,
                  sampling_period=problem.digital.period)


@pytest.mark.parametrize("name", ["lead_z", "too_much"])
def test_check_equals_the_loop_evaluated_in_z(problem, name):
    d = _design(problem, name)
    rep = qs.verify(problem, d, box_search=False)
    t = problem.digital.period
    assert rep.omega.max() <= np.pi / t * (1 + 1e-9)
    plant = problem.loop_plant
    p = plant.response(rep.parameters, rep.omega).value
    z = np.exp(1j * rep.omega * t)
    g = d.controller_zpk(z)
    loop = g[None, :] * p
    worst_t = 20 * np.log10(np.max(np.abs(loop / (1 + loop))) / 1.3)
    assert rep.check("stability").worst_excess_db == pytest.approx(worst_t, abs=1e-9)
    wd = np.abs(problem.specs[1].bound.freqresp(rep.omega))
    band = rep.omega <= 5.0
    worst_s = 20 * np.log10(np.max(np.abs(1 / (1 + loop))[:, band] / wd[band]))
    assert rep.check("output_disturbance").worst_excess_db == pytest.approx(worst_s, abs=1e-9)
    # closed-loop poles in z, plant by plant (numpy.roots)
    nz, dz = plant.polynomials(rep.parameters)
    gn, gd = d.controller_zpk.num_den()
    unstable = 0
    for i in range(rep.n_plants):
        char = np.polyadd(np.polymul(dz[i], gd), np.polymul(nz[i], gn))
        unstable += bool(np.max(np.abs(np.roots(np.trim_zeros(char, "f")))) >= 1.0)
    assert rep.n_unstable == unstable
    if name == "too_much":  # a gain this high destabilizes the sampled loop
        assert unstable > 0 and not rep.certified
    else:
        assert unstable == 0


def test_discretize_tustin_equals_python_control(problem):
    h = problem.hand_design("lead_s")
    ref = control.sample_system(control.tf([1.25, 6.41], [1, 51.1]), 0.01, method="tustin")
    z = np.exp(1j * np.array([0.3, 30.0, 300.0]) * 0.01)
    np.testing.assert_allclose(h.controller(z), ref(z), rtol=1e-12)
    assert h.discretize == "tustin"
    # Tustin maps s = inf to z = -1: |G(-1)| is the continuous high-frequency gain
    d = _design(problem, "lead_s")
    assert d.high_frequency_gain == pytest.approx(1.25, rel=1e-9)


def test_check_command_and_design_json(problem, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    spec = Path(problem.source)
    verdict = 0 if qs.verify(problem, _design(problem, "lead_z")).certified else 1
    assert main(["check", str(spec), "--hand", "lead_z"]) == verdict
    out = capsys.readouterr().out
    assert "khf = 2.4375" in out  # |G(-1)| = 2·|−1 − 0.95|/|−1 − 0.6|
    d = _design(problem, "lead_z")
    path = tmp_path / "design.json"
    d.save(path)
    data = json.loads(path.read_text())
    assert data["sampling_period"] == 0.01
    assert data["high_frequency_gain"] == pytest.approx(2.4375)
    again = load_design(path)
    assert again.sampling_period == 0.01
    assert main(["check", str(spec), "--design", str(path)]) == verdict
    # a design made at another period is bad input (exit 2), as is a continuous one
    for period in (0.02, None):
        other = Design(d.controller_zpk, None, name="other", sampling_period=period)
        other.save(tmp_path / "other.json")
        capsys.readouterr()
        assert main(["check", str(spec), "--design", str(tmp_path / "other.json")]) == 2
        assert "sampling_period" in capsys.readouterr().err


def test_check_grid_defaults_to_the_nyquist_frequency():
    text = SPEC.replace("check = { min = 0.05, max = 314.159, points = 400 }\n", "")
    problem = qs.loads_spec(text)
    assert problem.check_omega.max() == pytest.approx(np.pi / 0.01, rel=1e-12)


SYNTH_SPEC = """
name = "digital-lead"
[plant]
num = ["k"]
den = ["1", "a", "0"]
[plant.parameters]
k = { min = 1.0, max = 4.0 }
a = { min = 1.0, max = 3.0 }
[templates]
points = 4
[sampling]
period = 0.02
computation_delay = 1
[frequencies]
design = [0.2, 0.5, 1, 2, 5, 10]
[verification]
points = 8
random = 50
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "output_disturbance"
bound = { num = [1.2, 0.0], den = [1, 0.5] }
band = [0.0, 1.0]
[controller]
real_zeros = 1
real_poles = 1
"""


def test_synth_writes_a_certified_z_design_that_check_agrees_with(tmp_path, monkeypatch,
                                                                  capsys):
    """synth on a sampled spec: a design in z (sampling_period, z-plane roots inside
    the unit circle, high_frequency_gain = |G(-1)| evaluated directly), certified,
    and `qftsynth check` of its design.json agrees."""
    monkeypatch.chdir(tmp_path)
    spec = tmp_path / "digital_lead.toml"
    spec.write_text(SYNTH_SPEC)
    out = tmp_path / "out"
    status = main(["synth", str(spec), "--out", str(out), "--time-limit", "120"])
    capsys.readouterr()
    data = json.loads((out / "design.json").read_text())
    assert data["sampling_period"] == 0.02
    assert status == 0 and data["certified"] is True
    g = load_design(out / "design.json").controller_zpk
    assert np.all(np.abs(g.poles) < 1.0) and np.all(np.abs(g.zeros) < 1.0)
    assert data["high_frequency_gain"] == pytest.approx(abs(g(np.array([-1.0 + 0j]))[0]),
                                                        rel=1e-9)
    assert main(["check", str(spec), "--design", str(out / "design.json")]) == 0


@pytest.mark.parametrize("method", ["tustin", "zoh", "matched"])
def test_discretize_methods_equal_python_control(method):
    """spec.discretize against python-control's sample_system, on the toolbox_2
    manual controller (coefficients over eight decades)."""
    from qftsynth.io.spec import discretize
    from qftsynth.lti.tf import ZPK

    g = ZPK.from_coeffs([3.0787e6, 3.5365e8, 3.8529e8], [1, 1528.8, 1.0636e6, 4.281e7])
    ref = control.sample_system(g.to_control(), 1e-3, method=method)
    z = np.exp(1j * np.array([0.3, 30.0, 300.0, 3000.0]) * 1e-3)
    np.testing.assert_allclose(discretize(g, 1e-3, method)(z), ref(z), rtol=1e-9)


def test_w_and_z_stability_agree_on_a_family_of_mixed_degrees(tmp_path):
    """An uncertain delay that can be zero gives ZOH equivalents of two degrees in one
    family. Mapping a row padded with a leading zero to w would add the common
    factor (1 − wT/2), a closed-loop root at w = 2/T, and judge stable loops
    unstable (found by the simulator's tests); the reference is numpy's roots in z."""
    spec = SPEC.replace('den = ["1", "a", "0"]', 'den = ["1", "a", "0"]\ndelay = "tau"')
    spec = spec.replace("a = { min = 1.0, max = 3.0 }",
                        "a = { min = 1.0, max = 3.0 }\ntau = { min = 0.0, max = 0.0137 }")
    path = tmp_path / "mixed.toml"
    path.write_text(spec)
    problem = qs.load_spec(path)
    d = _design(problem, "lead_z")
    rep = qs.verify(problem, d, box_search=False, time_domain=False)
    assert not any("judge differently" in n for n in rep.notes)
    z = problem.loop_plant
    nz, dz = z.polynomials(rep.parameters)
    gn, gd = d.controller_zpk.num_den()
    stable = [np.max(np.abs(np.roots(np.polyadd(np.polymul(a, gd), np.polymul(b, gn))))) < 1
              for a, b in zip(dz, nz, strict=True)]
    assert rep.n_unstable == len(stable) - sum(stable)
    assert np.unique([np.flatnonzero(r)[0] for r in dz]).size >= 2  # degrees differ indeed


CORPUS = Path(__file__).resolve().parents[1] / "benchmarks" / "corpus"


@pytest.mark.parametrize("name, certified", [("toolbox_ex12_digital_T1ms", True),
                                             ("toolbox_ex12_digital_T10ms", False)])
def test_published_discrete_designs(name, certified):
    """The QFT Toolbox user's guide (Borghesani, Chait & Yaniv, Terasoft 2003),
    Example 12 (demo qftex12.m): G(z) for T = 1 ms holds every spec; the T = 10 ms
    G(z) misses the output-disturbance bound at the low end of the check grid for
    k = 1, a = 5, b = 30 (a plant of the demo's own set). Reference for the miss:
    |1/(1 + G(1)·P_d(1))| against the bound's DC value |0.02·2400/169|, by hand
    (at z = 1 the ZOH equivalent equals P(0) = k/(ab))."""
    problem = qs.load_spec(CORPUS / f"{name}.toml")
    d = _design(problem, "manual")
    rep = qs.verify(problem, d, time_domain=False)
    assert rep.certified is certified
    assert rep.n_unstable == 0
    if not certified:
        c = rep.check("output_disturbance")
        g = d.controller_zpk
        g1 = g.gain * np.prod(1 - g.zeros).real / np.prod(1 - g.poles).real
        s_dc = 1.0 / (1.0 + g1 * 1.0 / (5 * 30))
        want = 20 * np.log10(s_dc / (0.02 * 2400 / 169))
        assert c.worst_excess_db == pytest.approx(want, abs=2e-3)  # 0.01 rad/s is nearly DC
        assert c.at_frequency <= 0.011


def test_state_space_poles_against_high_precision_roots():
    """A period short against the loop's time constants crowds every closed-loop
    pole near z = 1, where roots of the expanded polynomial lose their digits.
    Reference: the exact ZOH equivalent of k/(s(s+a)) (Franklin, Powell &
    Workman, Table of z-transforms: P_d = k[(aT − 1 + e^{−aT})z + (1 − e^{−aT} −
    aT·e^{−aT})]/(a²(z − 1)(z − e^{−aT}))), the characteristic polynomial with
    G(z), and its roots by mpmath at 60 digits."""
    import mpmath as mp

    from qftsynth.analysis.digital import z_poles_max_ss
    from qftsynth.model.problem import DigitalLoop

    mp.mp.dps = 60
    t = 2e-5
    problem = qs.loads_spec(SPEC.replace("period = 0.01", f"period = {t}").replace(
        'check = { min = 0.05, max = 314.159, points = 400 }', ""))
    problem = replace(problem, digital=DigitalLoop(t, 0))
    g = qs.ZPK(40.0, [1 - 0.5 * t, 1 - 3.0 * t], [1 - 40.0 * t, 1 - 90.0 * t])  # slow lead
    values = np.array([[1.0, 1.0], [4.0, 3.0], [2.0, 1.7]])
    want = []
    for k, a in values:
        k, a, tt = mp.mpf(k), mp.mpf(a), mp.mpf(t)
        e = mp.e ** (-a * tt)
        pn = [k * (a * tt - 1 + e) / a ** 2, k * (1 - e - a * tt * e) / a ** 2]
        pd = [mp.mpf(1), -(1 + e), e]
        zn = [mp.mpf(1)]
        for r in g.zeros.real:
            zn = _mp_mul(zn, [mp.mpf(1), -mp.mpf(r)])
        zd = [mp.mpf(1)]
        for r in g.poles.real:
            zd = _mp_mul(zd, [mp.mpf(1), -mp.mpf(r)])
        zn = [mp.mpf(g.gain) * c for c in zn]
        char = _mp_add(_mp_mul(pd, zd), _mp_mul(pn, zn))
        want.append(max(abs(r) for r in mp.polyroots(char, maxsteps=500, extraprec=200)))
    got = z_poles_max_ss(problem, values, g)
    for w, x in zip(want, got, strict=True):
        assert abs(float(1 - w) - (1 - x)) < 1e-6 * float(1 - w)  # 1 − |z| to 6 digits
    # the expanded polynomial's roots (numpy, double precision) do not: why the check
    # uses the eigenvalues
    nz, dz = problem.loop_plant.polynomials(values)
    gn, gd = g.num_den()
    poly = np.array([np.max(np.abs(np.roots(np.polyadd(np.polymul(a, gd), np.polymul(b, gn)))))
                     for a, b in zip(dz, nz, strict=True)])
    err = np.abs((1 - poly) - (1 - got)) / (1 - got)
    assert np.max(err) > 1.0


def _mp_mul(a, b):
    out = [0] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] += x * y
    return out


def _mp_add(a, b):
    n = max(len(a), len(b))
    a = [0] * (n - len(a)) + list(a)
    b = [0] * (n - len(b)) + list(b)
    return [x + y for x, y in zip(a, b, strict=True)]


def test_fip_board_example():
    """examples/fip_digital.toml: the pendulum at T = 1 ms with one period of delay.
    The paper's PID (derivative filtered, Tustin) leaves closed loops of the family
    unstable there; reference: the closed-loop poles of a few of those plants by
    numpy roots of the z-domain characteristic polynomial (python-control's
    sample_system for the ZOH equivalent)."""
    problem = qs.load_spec(Path(__file__).resolve().parents[1] / "examples" / "fip_digital.toml")
    assert problem.digital.period == 0.001 and problem.digital.computation_delay == 1
    d = _design(problem, "paper_pid_tustin")
    rep = qs.verify(problem, d, time_domain=False, box_search=False)
    assert not rep.certified and rep.n_unstable > 0
    t = problem.digital.period
    g = control.tf(*d.controller_zpk.num_den(), t)
    stable = np.setdiff1d(np.arange(rep.n_plants), rep.unstable_indices)
    for i in list(rep.unstable_indices[:3]) + list(stable[:3]):
        p = problem.plant.lti(rep.parameters[i])
        loop = g * control.sample_system(p, t, "zoh") * control.tf([1], [1, 0], t)
        den = np.polyadd(np.atleast_1d(np.squeeze(loop.den[0][0])),
                         np.atleast_1d(np.squeeze(loop.num[0][0])))
        roots = np.roots(den)
        # the plant's zero at s = 0 (z = 1) cancels the PID's integrator: that mode
        # is left out, as the check leaves it out
        roots = np.delete(roots, np.argmin(np.abs(roots - 1.0)))
        unstable = np.max(np.abs(roots)) >= 1
        assert unstable == (i in set(rep.unstable_indices.tolist()))
