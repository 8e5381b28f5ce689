"""Fixed controller elements (qftsynth.synthesis.fixed): G = G_fixed·G_shaped.

- The absorbed problem means the same: for a given G_shaped, every spec's
  constrained magnitude over its bound (closed-loop magnitudes evaluated
  directly, qftsynth.analysis.closedloop) and every closed-loop pole are those of the
  original problem under G_fixed·G_shaped (brute force at a few frequencies and
  plants, every spec kind), and the sampled check agrees spec by spec.
- The plant in series (FixedSeriesPlant) is the same transfer function by each
  of its forms: responses, polynomials, python-control system, state space.
- A synthesized design holds the fixed roots exactly and is certified on the
  original problem.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import qftsynth as qs
from qftsynth.analysis.closedloop import (
    closed_loop_magnitudes,
    closed_loop_poles,
    spec_keys,
    spec_ratio,
    with_general,
)
from qftsynth.lti.tf import ZPK
from qftsynth.synthesis.fixed import (
    FixedSeriesPlant,
    absorb_fixed,
    absorb_for_synthesis,
    compose_fixed,
    divide_fixed,
    zpk_product,
)

# a notch at 20 rad/s (zeros damped 0.05, poles 0.7) and an actuator lag at 100 rad/s
NOTCH = ZPK.from_coeffs([1, 2, 400], [1, 28, 400])
ACTUATOR = ZPK(100.0, [], [-100.0])
FIXED = zpk_product(NOTCH, ACTUATOR)

SPEC = """
name = "notched"
[plant]
num = ["k"]
den = ["1", "a"]
[plant.parameters]
k = { min = 1.0, max = 3.0 }
a = { min = 0.5, max = 1.5 }
[templates]
points = 5
[frequencies]
design = [0.1, 1.0, 10.0]
[verification]
points = 6
random = 100
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "output_disturbance"
bound = 0.1
band = [0.0, 1.0]
[[specs]]
type = "control_effort"
bound = 100.0
[controller]
real_zeros = 1
real_poles = 2
fixed = { num = [1, 2, 400], den = [1, 28, 400] }
[[hand_designs]]
name = "with-notch"
controller = { gain = 3000.0, zeros = [-8.0, "-1+19.974984355438178j", "-1-19.974984355438178j"], \
poles = [-40.0, -40.0, "-14+14.282856857085701j", "-14-14.282856857085701j"] }
[[hand_designs]]
name = "without"
controller = { gain = 3000.0, zeros = [-8.0], poles = [-40.0, -40.0] }
"""

# every spec kind, with weights that are functions of s and a general spec in each
# placement of the plant (A = P: |P/(1+L)|; B = P: |L/(1+L)|; a term of the parameters)
EVERY_KIND = """
name = "every-kind"
[plant]
num = ["k"]
den = ["1", "a", "0"]
[plant.parameters]
k = { min = 1.0, max = 4.0 }
a = { min = 0.5, max = 3.0 }
[templates]
points = 3
[frequencies]
design = [0.1, 1.0, 10.0, 100.0]
[[specs]]
type = "stability"
bound = 1.2
[[specs]]
type = "tracking"
upper = { num = [0.6584, 19.752], den = [1, 4, 19.752] }
lower = { gain = 120, zeros = [], poles = [-3, -4, -10] }
band = [0.0, 10.0]
[[specs]]
type = "output_disturbance"
bound = { gain = 1, zeros = [0], poles = [-2] }
[[specs]]
type = "input_disturbance"
bound = { gain = 0.05, zeros = [-1], poles = [-5] }
[[specs]]
type = "control_effort"
bound = { gain = 30, zeros = [], poles = [] }
[[specs]]
type = "margins"
gain_margin_db = 6.0
phase_margin_deg = 40.0
[[specs]]
type = "general"
A = { num = ["k"], den = [1, "a", 0] }
B = 0
C = 1
D = { num = ["k"], den = [1, "a", 0] }
bound = 0.2
[[specs]]
type = "general"
A = 0
B = { num = ["k"], den = [1, "a", 0] }
C = 1
D = { num = ["k"], den = [1, "a", 0] }
bound = 1.25
[[specs]]
type = "general"
A = { gain = "0.1*k", zeros = [], poles = [-3] }
B = { num = [1, "a"], den = [1, 7] }
C = 2
D = 0.5
bound = { num = [4, 1], den = [1, 10] }
[controller]
real_zeros = 1
real_poles = 1
[prefilter]
real_poles = 2
"""


def _every_kind(general_as_plant: bool = True) -> tuple[qs.Problem, qs.Problem]:
    problem = qs.loads_spec(EVERY_KIND)
    if general_as_plant:  # the plant itself as the term, not its expression
        specs = list(problem.specs)
        for i, (a_plant, b_plant) in ((6, (True, False)), (7, (False, True))):
            t = specs[i].terms
            specs[i] = replace(specs[i], terms=qs.GeneralTerms(
                qs.FamilyTF.the_plant() if a_plant else t.A,
                qs.FamilyTF.the_plant() if b_plant else t.B, t.C, qs.FamilyTF.the_plant()))
        problem = replace(problem, specs=tuple(specs))
    with_fixed = replace(problem, controller=replace(problem.controller, fixed=FIXED))
    return with_fixed, absorb_fixed(with_fixed)


def _ratios(problem: qs.Problem, values, omega, g: ZPK, f: ZPK | None):
    """Every spec's excess ratio (value/bound, tracking: the worse side), computed
    directly from P, G and F at the points."""
    resp = problem.plant.response(values, omega)
    gn, gd = g.num_den_at(1j * omega)
    mags = closed_loop_magnitudes(resp.num, resp.den, gn[None, :], gd[None, :],
                                  spec_keys(problem.specs))
    mags = with_general(mags, problem.specs, problem, values, omega, resp.num, resp.den,
                        gn[None, :], gd[None, :])
    fr = None if f is None else f.freqresp(omega)
    return {sp.name: spec_ratio(sp, mags, fr, omega)[1] for sp in problem.specs}


def test_absorbed_specs_mean_the_same_brute_force():
    original, shaped = _every_kind()
    assert shaped.controller.fixed is None and original.controller.fixed is not None
    rng = np.random.default_rng(7)
    values = np.column_stack([rng.uniform(1.0, 4.0, 6), rng.uniform(0.5, 3.0, 6)])
    omega = np.array([0.05, 0.7, 3.0, 19.0, 20.0, 21.0, 95.0, 400.0, 5000.0])
    f = ZPK(24.0, [], [-3.0, -8.0])
    for _ in range(3):
        g_shaped = ZPK(rng.uniform(5, 50), [-rng.uniform(0.2, 3)], [-rng.uniform(20, 80)])
        want = _ratios(original, values, omega, zpk_product(g_shaped, FIXED), f)
        got = _ratios(shaped, values, omega, g_shaped, f)
        assert set(want) == set(got) and len(want) == 9
        for name in want:
            w, g = want[name], got[name]
            assert np.all(np.isfinite(w)) and np.any(w > 0), name
            assert np.allclose(g, w, rtol=1e-9, atol=0.0), (name, g / w)


def test_absorbed_specs_rewritten_as_documented():
    original, shaped = _every_kind()
    by = {s.name: s for s in shaped.specs}
    old = {s.name: s for s in original.specs}
    for name in ("stability", "tracking", "output_disturbance", "margins"):
        assert by[name] is old[name]
    w = np.array([0.3, 20.0, 300.0])
    assert np.allclose(by["input_disturbance"].upper_mag(w),
                       old["input_disturbance"].upper_mag(w) * FIXED.mag(w))
    assert np.allclose(by["control_effort"].upper_mag(w),
                       old["control_effort"].upper_mag(w) / FIXED.mag(w))
    # 30/G_f grows with ω (the actuator lag): its band ends far above the check grid
    assert math.isfinite(by["control_effort"].band[1])
    assert by["control_effort"].band[1] >= 1e3 * shaped.check_omega.max()
    # A = P: numerator scaled by G_f (A' = the new plant), bound times G_f
    t = by["general#1"].terms
    assert t.A.plant and t.D.plant and not t.B.plant
    assert np.allclose(by["general#1"].upper_mag(w), 0.2 * FIXED.mag(w))
    # B = P: B' = P·G_f the new plant, bound unchanged
    t = by["general#2"].terms
    assert t.B.plant and t.D.plant and not t.A.plant
    assert np.allclose(by["general#2"].upper_mag(w), 1.25)


def test_general_with_the_plant_in_a_and_b_is_refused():
    problem = qs.loads_spec(EVERY_KIND)
    specs = list(problem.specs)
    t = specs[8].terms
    specs[8] = replace(specs[8], terms=qs.GeneralTerms(qs.FamilyTF.the_plant(),
                                                       qs.FamilyTF.the_plant(), t.C, t.D))
    problem = replace(problem, specs=tuple(specs),
                      controller=replace(problem.controller, fixed=NOTCH))
    with pytest.raises(qs.SpecError, match="A and B are both the plant P"):
        absorb_fixed(problem)


def test_closed_loop_poles_are_the_originals():
    """The same characteristic polynomials: stability is decided alike."""
    original, shaped = _every_kind()
    values = np.array([[1.0, 0.5], [4.0, 3.0], [2.5, 1.0]])
    g_shaped = ZPK(20.0, [-1.0], [-60.0])
    p0, _ = closed_loop_poles(original, values, zpk_product(g_shaped, FIXED))
    p1, _ = closed_loop_poles(shaped, values, g_shaped)
    for a, b in zip(p0, p1, strict=True):
        assert np.allclose(np.sort_complex(a), np.sort_complex(b), rtol=1e-7)


def test_sampled_check_agrees_spec_by_spec():
    original, shaped = _every_kind(general_as_plant=False)
    rng = np.random.default_rng(3)
    values = np.column_stack([rng.uniform(1.0, 4.0, 20), rng.uniform(0.5, 3.0, 20)])
    omega = np.logspace(-2, 3, 300)
    shaped_design = qs.Design(ZPK(20.0, [-1.0], [-60.0]), ZPK(24.0, [], [-3.0, -8.0]))
    composed = compose_fixed(shaped_design, FIXED)
    rep0 = qs.verify(original, composed, values=values, omega=omega, time_domain=False)
    rep1 = qs.verify(shaped, shaped_design, values=values, omega=omega, time_domain=False)
    assert rep0.n_unstable == rep1.n_unstable
    for c0, c1 in zip(rep0.checks, rep1.checks, strict=True):
        assert c0.spec == c1.spec
        assert c0.worst_excess_db == pytest.approx(c1.worst_excess_db, abs=1e-7), c0.spec


def _state_space_family():
    return qs.StateSpacePlant([[0, 1], ["-k", "-c"]], [[0], [1]], [["k", 0]], None,
                              [qs.Parameter("k", 1.0, 5.0), qs.Parameter("c", 0.2, 2.0)])


@pytest.mark.parametrize("form", ["expression", "state-space", "callable"])
def test_series_plant_forms_agree(form):
    import control

    if form == "expression":
        plant = qs.ExpressionPlant(["k"], ["1", "c", "k"], [qs.Parameter("k", 1.0, 5.0),
                                                            qs.Parameter("c", 0.2, 2.0)])
    elif form == "state-space":
        plant = _state_space_family()
    else:
        plant = qs.CallablePlant(_callable_plant, [qs.Parameter("k", 1.0, 5.0),
                                                   qs.Parameter("c", 0.2, 2.0)])
    series = FixedSeriesPlant(plant, FIXED)
    values = np.array([[1.0, 0.2], [5.0, 2.0], [2.0, 1.1]])
    omega = np.array([0.1, 1.0, 19.9, 20.0, 150.0])
    want = plant.response(values, omega).value * FIXED.freqresp(omega)[None, :]
    assert np.allclose(series.response(values, omega).value, want, rtol=1e-10)
    polys = series.polynomials(values)
    if polys is not None:
        s = 1j * omega
        got = np.array([np.polyval(n, s) / np.polyval(d, s) for n, d in zip(*polys,
                                                                           strict=True)])
        assert np.allclose(got, want, rtol=1e-9)
    mats = series.state_space(values)
    if form == "state-space":
        a, b, c, d = mats
        for i in range(values.shape[0]):
            sys = control.ss(a[i], b[i], c[i], d[i])
            assert np.allclose(np.asarray(sys(1j * omega)).reshape(-1), want[i], rtol=1e-9)
    else:
        assert mats is None
    for i in range(values.shape[0]):
        sys = series.lti(values[i:i + 1])
        assert np.allclose(np.asarray(sys(1j * omega)).reshape(-1), want[i], rtol=1e-9)
    assert series.parameters == plant.parameters
    assert np.array_equal(series.delays(values), plant.delays(values))


def _callable_plant(k: float, c: float):
    import control

    return control.tf([k], [1.0, c, k])


def test_compose_and_divide():
    g = ZPK(7.0, [-1.0], [-30.0, 0.0])
    composed = compose_fixed(qs.Design(g, None, problem="p", extra={"khf_db": 1.0}), FIXED)
    zpk = composed.controller_zpk
    assert zpk.gain == 7.0 * FIXED.gain
    for r in (*FIXED.zeros, -1.0):
        assert np.any(zpk.zeros == r)  # exactly, not within a tolerance
    for r in (*FIXED.poles, -30.0, 0.0):
        assert np.any(zpk.poles == r)
    assert composed.extra["khf_db"] == pytest.approx(20 * math.log10(7.0 * FIXED.gain))
    assert composed.extra["controller_shaped"] == g.to_dict()
    assert composed.extra["controller_fixed"] == FIXED.to_dict()
    back = divide_fixed(zpk, FIXED)
    assert back.gain == pytest.approx(7.0)
    assert np.allclose(np.sort_complex(back.poles), np.sort_complex(g.poles))
    assert divide_fixed(g, FIXED) is None
    assert divide_fixed(zpk_product(g, NOTCH), FIXED) is None  # the lag pole is missing


def test_hand_designs_with_the_fixed_roots_are_divided_others_dropped():
    problem = qs.loads_spec(SPEC)
    shaped = absorb_fixed(problem)
    assert [h.name for h in shaped.hand_designs] == ["with-notch"]
    g = shaped.hand_designs[0].controller
    assert g.zeros.size == 1 and g.poles.size == 2 and g.gain == pytest.approx(3000.0)
    assert [h.name for h in problem.hand_designs] == ["with-notch", "without"]


def test_sampled_problem_is_refused():
    problem = qs.load_spec(Path(__file__).resolve().parents[1] / "examples"
                           / "toolbox_2_digital.toml")
    problem = replace(problem, controller=replace(problem.controller, fixed=NOTCH))
    with pytest.raises(qs.SpecError, match="not supported for sampled-data"):
        absorb_fixed(problem)


def test_structure_fixed_is_checked():
    with pytest.raises(qs.SpecError, match="improper"):
        qs.ControllerStructure(real_poles=1, fixed=ZPK(1.0, [-1.0], []))
    with pytest.raises(qs.SpecError, match="identically zero"):
        qs.ControllerStructure(real_poles=1, fixed=ZPK(0.0))
    s = qs.ControllerStructure(real_poles=1, fixed=NOTCH)
    assert s == qs.ControllerStructure(real_poles=1)  # the counts compare, not the ZPK


@pytest.fixture(scope="module")
def synthesized():
    problem = qs.loads_spec(SPEC)
    lines: list[str] = []
    result = qs.run_synthesis(problem, options=qs.SynthOptions(n_jobs=1, seed=1, time_limit=200),
                              progress=lines.append)
    return problem, result, lines


def test_synthesized_design_holds_the_notch_exactly_and_is_certified(synthesized):
    problem, result, lines = synthesized
    g = result.design.controller_zpk
    for roots, fixed_roots in ((g.zeros, NOTCH.zeros), (g.poles, NOTCH.poles)):
        for r in fixed_roots:
            assert np.any(roots == r), (r, roots)
    assert result.certified and result.report.box is not None
    assert result.design.extra["certified"] is True
    assert result.structure.fixed is NOTCH or np.array_equal(result.structure.fixed.zeros,
                                                            NOTCH.zeros)
    # an independent verification of the written design on the original problem
    again = qs.verify(problem, result.design)
    assert again.certified
    shaped = divide_fixed(g, problem.controller.fixed)
    assert shaped.zeros.size == 1 and shaped.poles.size == 2
    assert any("fixed controller elements" in x for x in lines)
    assert result.design.extra["controller_shaped"]["gain"] == pytest.approx(shaped.gain)


def test_start_holding_the_fixed_roots_is_divided():
    """A start design (an earlier G with the notch) reaches the synthesis of the shaped
    part divided by the fixed elements."""
    problem = qs.loads_spec(SPEC)
    earlier = qs.Design(zpk_product(ZPK(3000.0, [-8.0], [-40.0, -40.0]), NOTCH), None,
                        problem="notched", name="earlier")
    said: list[str] = []
    shaped, opts = absorb_for_synthesis(problem, qs.SynthOptions(n_jobs=1, start=earlier),
                                        said.append)
    start = opts.start
    assert start.name == "earlier" and start.controller_zpk.zeros.size == 1
    assert start.controller_zpk.gain == pytest.approx(3000.0)
    assert shaped.controller.fixed is None
    assert any("fixed controller elements" in x for x in said)


def test_cli_synth_keeps_the_fixed_part(tmp_path, capsys):
    from qftsynth.cli import main

    spec = tmp_path / "notched.toml"
    spec.write_text(SPEC)
    out = tmp_path / "out"
    assert main(["synth", str(spec), "--out", str(out), "--seed", "1", "--jobs", "1"]) == 0
    capsys.readouterr()
    data = json.loads((out / "design.json").read_text())
    zeros = {complex(*z) for z in data["controller"]["zeros"]}
    for r in NOTCH.zeros:
        assert complex(r) in zeros
    assert data["controller_fixed"] == NOTCH.to_dict() and data["certified"] is True
    assert "fixed elements" in (out / "design.m").read_text()
    assert main(["check", str(spec), "--design", str(out / "design.json")]) == 0
