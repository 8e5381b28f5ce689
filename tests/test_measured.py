"""Measured plants (CONTRACT §7): CSV data, interpolation, the Nyquist verdict, the pipeline.

Independent references: python-control's closed-loop poles
(``control.feedback(...).poles()``) for the Nyquist count; closed forms for the
interpolation (a power law is a straight line on a Bode plot); the model behind
examples/toolbox_2_rig.csv (examples/make_rig_frd.py) for the data path, with
a tolerance derived from the noise bound of that script.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import control
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.analysis.check import verification_samples
from qftsynth.analysis.closedloop import closed_loop_poles, nyquist_stability
from qftsynth.analysis.worstcase import search_box
from qftsynth.cli import main
from qftsynth.errors import QFTError, SpecError
from qftsynth.lti.nyquist import gain_pieces, measured_verdict, nyquist_verdict
from qftsynth.lti.tf import ZPK
from qftsynth.model.measured import FrequencyData, MeasuredPlant, read_frd_csv
from qftsynth.qft.templates import plant_samples

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
MODEL_SPEC = EXAMPLES / "toolbox_2.toml"
DATA_SPEC = EXAMPLES / "toolbox_2_rig.toml"


def _make_rig():
    spec = importlib.util.spec_from_file_location("make_rig_frd", EXAMPLES / "make_rig_frd.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rhp(poles: np.ndarray) -> int:
    return int(np.sum(np.real(poles) > 1e-9 * np.maximum(1.0, np.abs(poles))))


# -- the Nyquist count against python-control's closed-loop poles -----------------------

def _random_loops(n: int, seed: int = 3):
    """Strictly proper rational loops k·N/D: random real/complex poles (some in the RHP),
    0-2 poles at s = 0, a zero or two, both gain signs."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        poles = list(-10.0 ** rng.uniform(-1, 2, rng.integers(1, 4)))
        if rng.random() < 0.5:
            wn, zeta = 10.0 ** rng.uniform(-0.5, 1.5), rng.uniform(0.05, 0.9)
            poles += [complex(-zeta * wn, wn * math.sqrt(1 - zeta ** 2)),
                      complex(-zeta * wn, -wn * math.sqrt(1 - zeta ** 2))]
        if rng.random() < 0.35:  # an open-loop unstable pole
            poles[0] = -poles[0].real if isinstance(poles[0], float) else poles[0]
        m = int(rng.integers(0, 3))
        zeros = list(-10.0 ** rng.uniform(-1, 2, rng.integers(0, min(2, len(poles) + m - 1) + 1)))
        k = float(10.0 ** rng.uniform(-1, 2.5) * rng.choice([-1.0, 1.0]))
        out.append(ZPK(k, np.array(zeros, complex), np.array(poles + [0.0] * m, complex)))
    return out


def test_nyquist_count_matches_python_control_poles():
    """Z = N + P_ol from L(jω) sampled densely equals the closed-loop RHP poles that
    python-control computes, for stable and unstable loops, with and without
    integrators and open-loop RHP poles."""
    w = np.logspace(-4, 5, 6000)
    loops = _random_loops(60)
    compared = unstable = open_unstable = 0
    for g in loops:
        sys = g.to_control()
        p = g.poles
        p_ol = _rhp(p)
        m = int(np.sum(p == 0))
        v = nyquist_verdict(g.freqresp(w), w, open_loop_rhp=p_ol, integrators=m)
        z_ref = _rhp(control.feedback(sys, 1).poles())
        if not v.known[0]:
            continue
        compared += 1
        unstable += z_ref > 0
        open_unstable += p_ol > 0
        assert int(v.rhp_poles[0]) == z_ref, (g.describe(), v.rhp_poles[0], z_ref)
    # the sample covers every kind of case (a test that cannot be vacuous)
    assert compared >= 50 and unstable >= 10 and open_unstable >= 5 and \
        compared - unstable >= 10


def test_open_loop_unstable_plant_with_unstable_poles_1():
    """P = 10/((s − 1)(s/100 + 1)) under G = k: stable exactly for 0.1 < k < 10.1 by
    python-control; the verdict from P's data with unstable_poles = 1 agrees."""
    w = np.logspace(-3, 4, 400)
    p = (10.0 / ((1j * w - 1.0) * (1j * w / 100.0 + 1.0)))[None, :]
    plant = control.tf([10.0], np.polymul([1.0, -1.0], [0.01, 1.0]))
    for k in (0.05, 0.5, 3.0, 9.0, 20.0):
        v = measured_verdict(p, w, ZPK.constant(k), unstable_poles=1, integrators=0)
        z_ref = _rhp(control.feedback(k * plant, 1).poles())
        assert v.known[0]
        assert int(v.rhp_poles[0]) == z_ref, (k, v.rhp_poles[0], z_ref)
    # k = 0.05: one RHP pole left (the plant's); k = 20: two (a pair)
    assert measured_verdict(p, w, ZPK.constant(0.05), unstable_poles=1,
                            integrators=0).rhp_poles[0] == 1


def test_verdict_unknown_when_data_end_before_crossover():
    w = np.logspace(-2, 1, 100)
    p = (1.0 / (1j * w * (1j * w + 1.0)))[None, :]
    v = measured_verdict(p, w, ZPK.constant(1000.0), unstable_poles=0, integrators=1)
    assert not v.known[0] and "before crossover" in v.reasons[0]
    assert v.sigma()[0] == np.inf  # unknown counts as not stable


def test_controller_lag_below_the_data_is_counted():
    """Controller roots below the lowest measured frequency (a pole pair like one the
    global stage found on toolbox_2's data, both signs; a stable lag): the
    continuation with G exact gives python-control's count for each of the 25
    model plants."""
    rig = _make_rig()
    pair = np.roots([1, 0.00356626, 4.9867e-06]).astype(complex).tolist()
    controllers = [ZPK(sign * 0.677561, np.array([-0.00577574, -10000.0], complex),
                       np.array(pair + [-17.7806], complex)) for sign in (-1, 1)]
    controllers.append(ZPK(10.0, np.array([-0.003], complex), np.array([-0.0003], complex)))
    w = rig.OMEGA
    rows = [(k, a) for _, k, a in rig.cases()]
    p = np.array([rig.model_response(k, a, w) for k, a in rows])
    counts = set()
    for g in controllers:
        v = measured_verdict(p, w, g, unstable_poles=0, integrators=1)
        z_ref = [_rhp(control.feedback(g.to_control() * control.tf([k * a], [1, a, 0]), 1)
                      .poles()) for k, a in rows]
        assert v.known.all()
        assert v.rhp_poles.tolist() == z_ref
        counts |= set(z_ref)
    assert counts == {0, 1, 2}


def test_gain_pieces_against_a_gain_scan():
    """The pieces of stable gains equal the verdict scanned over gains, and a few gains
    inside them agree with python-control."""
    w = np.logspace(-3, 4, 2000)
    sys = control.tf([1.0, 2.0], np.polymul([1.0, -0.5, 0.0], [1.0, 4.0, 20.0]))
    l1 = sys(1j * w)[None, :]
    edges, stable = gain_pieces(l1, w, open_loop_rhp=1, integrators=1)
    ks = np.logspace(-2, 4, 400)
    scan = nyquist_verdict(ks[:, None] * l1, w, open_loop_rhp=1, integrators=1).stable
    piece = np.searchsorted(edges[0], ks) - 1
    on_edge = np.isclose(ks[:, None], edges[0][None, 1:-1], rtol=1e-3).any(axis=1) \
        if edges.shape[1] > 2 else np.zeros(ks.size, bool)
    assert np.array_equal(stable[0, piece][~on_edge], scan[~on_edge])
    assert scan.any() and not scan.all()
    for k in ks[::40]:
        assert bool(scan[ks == k][0]) == (_rhp(control.feedback(k * sys, 1).poles()) == 0)


# -- CSV and interpolation ------------------------------------------------------------

def test_example_csv_is_the_script_output():
    """examples/toolbox_2_rig.csv holds what examples/make_rig_frd.py computes (10 digits)."""
    rig = _make_rig()
    labels, resp = rig.noisy_responses()
    data = read_frd_csv(EXAMPLES / "toolbox_2_rig.csv")
    assert list(data.labels) == labels
    np.testing.assert_allclose(data.omega, rig.OMEGA, rtol=1e-9)
    np.testing.assert_allclose(data.response, resp, rtol=1e-8)


def test_csv_any_column_order_comments(tmp_path: Path):
    f = tmp_path / "d.csv"
    f.write_text("# a comment\n\nim,RE,omega,case\n-1,0,1,x\n-0.5,0,2,x\n-2,0,0.5,x\n")
    d = read_frd_csv(f)
    np.testing.assert_array_equal(d.omega, [0.5, 1.0, 2.0])
    np.testing.assert_array_equal(d.response[0], [-2j, -1j, -0.5j])


def test_interpolation_exact_for_a_power_law():
    """K/(jω)^2 is a straight line in log |P| and a constant phase: the
    interpolation between measured frequencies returns it exactly; at a measured
    frequency the data come back as they are."""
    w = np.logspace(-1, 2, 13)
    p = 5.0 / (1j * w) ** 2
    plant = MeasuredPlant(FrequencyData(w, np.vstack([p, 2 * p]), ("a", "b")))
    q = np.logspace(-1, 2, 97)
    got = plant.interpolate(q)
    np.testing.assert_allclose(got[0], 5.0 / (1j * q) ** 2, rtol=1e-12)
    np.testing.assert_allclose(got[1], 10.0 / (1j * q) ** 2, rtol=1e-12)
    assert np.array_equal(plant.interpolate(w[3:5]), np.vstack([p, 2 * p])[:, 3:5])
    with pytest.raises(QFTError, match="outside the measured frequencies"):
        plant.interpolate([200.0])
    with pytest.raises(QFTError, match="not one of the 2 measured cases"):
        plant.response(np.array([[0.5]]), w)


def test_measured_plant_in_code():
    """A Problem built in code: check grid = measured frequencies, the cases are the
    samples everywhere, no polynomials or poles, no box."""
    w = np.logspace(-2, 2, 50)
    plant = MeasuredPlant(FrequencyData(w, np.vstack([1 / (1j * w + 1), 2 / (1j * w + 1)]),
                                        ("one", "two")), unstable_poles=0,
                          nominal_case="two")
    problem = qs.Problem("code", plant, (qs.Spec.stability(1.3),), design_omega=[0.1, 1.0])
    np.testing.assert_array_equal(problem.check_omega, w)
    values, idx, _ = plant_samples(problem)
    np.testing.assert_array_equal(values, [[0.0], [1.0]])
    assert idx == 1 and verification_samples(problem)[1] == 1
    assert plant.polynomials(values) is None
    with pytest.raises(NotImplementedError):
        plant.lti(values[:1])
    g = ZPK.constant(3.0)
    with pytest.raises(NotImplementedError):
        closed_loop_poles(problem, values, g)
    v = nyquist_stability(problem, values, g)
    assert v.stable.all()
    design = qs.Design(g, None, problem="code", name="k")
    rep = qs.verify(problem, design)
    assert rep.box is None and rep.nyquist is not None and rep.n_unstable == 0
    assert any("nothing is known between them" in n for n in rep.notes)
    assert search_box(problem, design, rep).searched == ()
    with pytest.raises(SpecError, match="outside the measured data's range"):
        qs.Problem("code", plant, (qs.Spec.stability(1.3),), design_omega=[1000.0])


# -- the example: data verdicts against the model's -------------------------------------

def _noise_bound_db(t_max: float) -> float:
    """Largest change of |T| = |L/(1+L)| (and of |F·T|) in dB when P is multiplied by
    (1 + e_m)·e^{j e_p} with |e_m| <= 0.5 %, |e_p| <= 0.5° (make_rig_frd.py) and
    |T| <= t_max: T' = T(1 + δ)/(1 + Tδ), |δ| <= |1.005·e^{j0.5°} − 1|, so
    |T'|/|T| <= (1 + |δ|)/(1 − t_max|δ|); 10-digit rounding of the file added."""
    rig = _make_rig()
    d = abs((1 + rig.MAG_NOISE) * np.exp(1j * np.deg2rad(rig.PHASE_NOISE_DEG)) - 1) + 1e-9
    return 20 * math.log10((1 + d) / (1 - t_max * d))


def _relaxed(text: str) -> str:
    """Specs with room for the noise: stability 1.3 instead of 1.2, the tracking band
    widened by 1 dB at each end (the same change on the model and the data spec)."""
    text = text.replace("bound = 1.2", "bound = 1.3")
    text = text.replace("upper = { num = [0.6584, 19.752]",
                        "upper = { num = [0.7387, 22.162]")  # 0.6584·10^(1/20)
    return text.replace("lower = { num = [120]", "lower = { num = [106.95]")  # 120/10^(1/20)


def _specs(tmp_path: Path):
    model = qs.loads_spec(_relaxed(MODEL_SPEC.read_text()), file=str(MODEL_SPEC))
    (tmp_path / "toolbox_2_rig.csv").write_bytes((EXAMPLES / "toolbox_2_rig.csv").read_bytes())
    data_file = tmp_path / "rig.toml"
    data_file.write_text(_relaxed(DATA_SPEC.read_text()))
    return model, qs.load_spec(data_file)


def test_data_verdict_matches_model(tmp_path: Path):
    """The same hand design on the model spec and on the data spec: the same certified
    and stability verdicts; on the same 25 plants and frequencies every spec's excess
    within the noise bound; a destabilized design (G sign-flipped, or ×30) has
    exactly as many closed-loop RHP poles per case as python-control finds for the
    model plant, and is judged not certified on both."""
    model, data = _specs(tmp_path)
    rig = _make_rig()
    rows = np.array([[k, a] for _, k, a in rig.cases()])
    hand = data.hand_design("manual")
    design = qs.Design(hand.controller, hand.prefilter, problem="x", name="manual")
    on_data = qs.verify(data, design)
    on_model = qs.verify(model, design, box_search=False, time_domain=False)
    assert on_data.certified == on_model.certified_on_samples is True
    same = qs.verify(model, design, values=rows, omega=rig.OMEGA, time_domain=False)
    bound = _noise_bound_db(1.3 * 10 ** (0.2 / 20))
    for a, b in zip(on_data.checks, same.checks, strict=True):
        assert abs(a.worst_excess_db - b.worst_excess_db) <= bound, (a, b, bound)
        # per frequency too (the worst plant may differ, the worst value may not)
        inside = np.isfinite(a.excess_by_frequency) & np.isfinite(b.excess_by_frequency)
        assert inside.sum() > 100
        diff = a.excess_by_frequency[inside] - b.excess_by_frequency[inside]
        assert np.max(np.abs(diff)) <= bound
    g = hand.controller
    for bad in (ZPK(-g.gain, g.zeros, g.poles), ZPK(30 * g.gain, g.zeros, g.poles)):
        d = qs.Design(bad, hand.prefilter, problem="x", name="bad")
        rep = qs.verify(data, d, time_domain=False)
        z_ref = [_rhp(control.feedback(bad.to_control() * control.tf([k * a], [1, a, 0]), 1)
                      .poles()) for k, a in rows]
        assert rep.nyquist.known.all()
        assert rep.nyquist.rhp_poles.tolist() == z_ref
        assert rep.n_unstable == sum(z > 0 for z in z_ref) > 0 and not rep.certified
        rep_m = qs.verify(model, d, values=rows, time_domain=False)
        assert rep_m.n_unstable >= rep.n_unstable and not rep_m.certified


def test_example_synth_design_certified_on_data_only_within_noise_on_model():
    """The committed synthesized design of toolbox_2_rig.toml is certified on the data;
    on the model at the same 25 plants and frequencies its excesses are within the
    noise bound of the data's (between the cases the data say nothing)."""
    data = qs.load_spec(DATA_SPEC)
    model = qs.load_spec(MODEL_SPEC)
    rig = _make_rig()
    rows = np.array([[k, a] for _, k, a in rig.cases()])
    hand = data.hand_design("synth")
    design = qs.Design(hand.controller, hand.prefilter, problem="x", name="synth")
    rep = qs.verify(data, design)
    assert rep.certified and rep.nyquist.stable.all()
    same = qs.verify(model, design, values=rows, omega=rig.OMEGA, time_domain=False)
    assert same.n_unstable == 0
    bound = _noise_bound_db(1.2 * 10 ** (0.01 / 20))
    for a, b in zip(rep.checks, same.checks, strict=True):
        assert abs(a.worst_excess_db - b.worst_excess_db) <= bound


def test_cli_on_data_spec(tmp_path: Path, capsys):
    """bounds and check on the data spec end to end: exit 0, the report says what is
    not known, figures on the data's frequencies, no step responses."""
    out = tmp_path / "chk"
    assert main(["check", str(DATA_SPEC), "--hand", "synth", "--out", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert "Nyquist criterion" in text and "nothing is known between them" in text
    assert "step responses skipped" in text and "no parameter box" in text
    assert (out / "nichols.png").exists() and (out / "closed_loop_stability.png").exists()
    assert not (out / "step_responses.png").exists()
    assert main(["check", str(DATA_SPEC), "--hand", "manual", "--out", str(out)]) == 1
    assert main(["bounds", str(DATA_SPEC), "--out", str(tmp_path / "b")]) == 0
    capsys.readouterr()
