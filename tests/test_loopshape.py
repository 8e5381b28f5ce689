"""Loop-shaping building blocks and a small end-to-end synthesis.

References: numpy.roots (Routh test oracle), the exact interval margin of
Bounds.margin_db (field oracle), and the dense verification itself (the
certificate of the synthesized design).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import qftsynth as qs
from qftsynth.synthesis.loopshape import _periodic_bspline, bound_fields
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.parametrization import DCParametrization, Parametrization, parameters_of
from qftsynth.synthesis.polish import PolishOptions, polish_on_samples
from qftsynth.synthesis.prefilter import fit_prefilter
from qftsynth.synthesis.run import run_synthesis
from qftsynth.synthesis.stability import routh_first_column, shifted_poly
from qftsynth.synthesis.structure import stability_poly

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-20, 20), min_size=2, max_size=7))
def test_routh_matches_roots(raw_roots):
    """All Routh first-column entries > 0  <=>  every root in the open left half plane."""
    roots = np.array(raw_roots)
    roots = np.where(np.abs(roots) < 0.05, 0.5, roots)  # keep away from the jω axis
    coeffs = np.real(np.poly(roots))
    col = routh_first_column(list(coeffs))
    routh_stable = all(c > 0 for c in col)
    assert routh_stable == bool(np.all(roots < 0))


def test_shift_moves_roots():
    coeffs = np.real(np.poly([-1.0, -3.0, -0.5]))
    shifted = np.array(shifted_poly(list(coeffs), 0.2))
    assert np.allclose(np.sort(np.roots(shifted).real), np.sort([-0.8, -2.8, -0.3]))


def test_parametrization_round_trip():
    s = qs.ControllerStructure(integrators=1, real_zeros=2, real_poles=1, complex_poles=1)
    par = Parametrization(s, -1)
    x = np.array([2.0, 0.5, 1.5, 2.5, 1.8, 0.4])
    g = par.to_zpk(x)
    assert g.gain == pytest.approx(-100.0)
    assert np.sum(g.poles == 0) == 1
    assert np.allclose(sorted(-g.zeros.real), [10 ** 0.5, 10 ** 1.5])
    wn = 10 ** 1.8
    cp = g.poles[np.abs(g.poles.imag) > 0]
    assert np.allclose(np.abs(cp), wn) and np.allclose(-cp.real / wn, 0.4)
    # symbolic loop magnitude/phase equal the numeric G(jω)
    w = np.array([0.3, 3.0, 30.0, 300.0])
    xs = ca.SX.sym("x", par.n)
    mags, phs = par.loop_sx(xs, w, np.zeros(4), np.zeros(4))
    f = ca.Function("f", [xs], [ca.vertcat(*mags), ca.vertcat(*phs)])
    m, p = f(x)
    gj = g.freqresp(w)
    assert np.allclose(np.asarray(m).ravel(), 20 * np.log10(np.abs(gj)), atol=1e-9)
    dphi = np.asarray(p).ravel() - np.angle(gj, deg=True)
    assert np.allclose(np.mod(dphi + 180, 360) - 180, 0, atol=1e-7)


def test_field_is_conservative_against_exact_margin():
    """Where the smooth field says 'allowed', the exact interval bound agrees
    (up to 0.05 dB); the field never claims more room than the bound has."""
    p = qs.load_spec(qs.__path__[0] + "/../examples/toolbox_1.toml")
    w = np.array([5.0, 50.0, 100.0])
    b = qs.bounds(p, qs.templates(p, w), n_phase=720)
    rng = np.random.default_rng(0)
    for j, fld in enumerate(bound_fields(b, phase_step_deg=0.5, dilation_deg=0.0)):
        knots, coeffs = _periodic_bspline(fld)
        lut = ca.Function.bspline("f", knots, coeffs.tolist(), [3, 3], 1, {})
        ph = rng.uniform(-360, 0, 400)
        mag = rng.uniform(fld.mag_db[5], fld.mag_db[-5], 400)
        smooth = np.array([float(lut(ca.DM([a, m]))) for a, m in zip(ph, mag, strict=True)])
        exact = np.clip(b.margin_db(b.omega[j], mag, ph), -40.0, 40.0)
        near = exact > -5.0  # deep inside the forbidden set only the sign matters
        assert np.all(smooth[near] <= exact[near] + 0.05)
        assert np.all(smooth[~near] < 0)


def test_prefilter_fits_inside_band():
    p = qs.load_spec(qs.__path__[0] + "/../examples/toolbox_2.toml")
    h = p.hand_design("manual")
    r = qs.verify(p, qs.Design(h.controller, None), time_domain=False)
    # the manual's own prefilter structure (a complex pole pair) fits the band
    fit = fit_prefilter(p, r.omega, r.spread.t_max, r.spread.t_min,
                        qs.PrefilterStructure(real_poles=0, complex_poles=1))
    assert fit.clearance_db >= -1e-6
    r2 = qs.verify(p, qs.Design(h.controller, fit.zpk), time_domain=False)
    assert r2.check("tracking").passed


def _first_order_problem(controller: qs.ControllerStructure) -> qs.Problem:
    """k/(s + a), k in [1, 3], a in [0.5, 1.5]: stability 1.3 and output disturbance
    0.1 up to 1 rad/s, three design frequencies, a 5-point grid."""
    plant = qs.ExpressionPlant(["k"], ["1", "a"], [qs.Parameter("k", 1.0, 3.0),
                                                    qs.Parameter("a", 0.5, 1.5)])
    return qs.Problem(name="first-order", plant=plant,
                      specs=[qs.Spec.stability(1.3),
                             qs.Spec.output_disturbance(0.1, band=(0.0, 1.0))],
                      design_omega=[0.1, 1.0, 10.0], controller=controller,
                      sampling=qs.Sampling("grid", 5))


def test_small_problem_is_synthesized_and_certified():
    """A first-order plant with ±50 % gain and pole uncertainty, a stability and an
    output-disturbance spec: the synthesizer must return a certified design,
    and the independent dense check must agree."""
    prob = _first_order_problem(qs.ControllerStructure(real_zeros=1, real_poles=2))
    res = run_synthesis(prob, options=SynthOptions(n_starts=4, seed=1))
    assert res.certified, res.diagnosis
    again = qs.verify(prob, res.design, time_domain=False)
    assert again.certified
    # the synthesizer aims below every bound, not only within tolerance_db
    assert max(c.worst_excess_db for c in again.checks) <= 0.0
    assert res.design.high_frequency_gain > 0


@pytest.mark.parametrize("structure, x", [
    (qs.ControllerStructure(integrators=1, real_zeros=2, real_poles=1, complex_poles=1),
     [2.0, 0.5, 1.5, 2.5, 1.8, 0.4]),
    (qs.ControllerStructure(real_zeros=1, complex_zeros=1, complex_poles=2),
     [-1.0, 0.2, 1.0, 0.3, 2.0, 0.9, 2.5, 1.3]),  # an overdamped pole pair (ζ = 1.3)
])
def test_parameters_of_inverts_to_zpk(structure, x):
    par = Parametrization(structure, 1)
    g = par.to_zpk(np.array(x))
    back = par.to_zpk(parameters_of(par, g))
    assert back.gain == pytest.approx(g.gain)
    for a, b in ((g.zeros, back.zeros), (g.poles, back.poles)):
        assert np.allclose(np.sort_complex(a), np.sort_complex(b), rtol=1e-9, atol=1e-12)


def _toolbox1_polish_from_the_manual_design():
    """toolbox_1 with its manual design as the start of a polish on the templates of
    its design plants at its design frequencies plus 25 more: (problem, hand G,
    start x0, templates, stability plants, lbx, ubx)."""
    p = qs.load_spec(qs.__path__[0] + "/../examples/toolbox_1.toml")
    structure = p.controller
    hand = p.hand_design("manual").controller
    par = Parametrization(structure, 1)
    x0 = parameters_of(par, hand)
    w = np.union1d(p.design_omega, np.logspace(-1, 3, 25))
    tpl = qs.templates(p, w)
    stab = [stability_poly(p, p.plant.nominal_values(), structure)]
    lbx, ubx = par.bounds(p.design_omega.min() / 100, p.design_omega.max() * 100, (0.1, 1.5))
    return p, hand, x0, tpl, stab, np.minimum(lbx, x0), np.maximum(ubx, x0)


def test_polish_meets_the_sampled_specs_and_lowers_khf():
    """Start from a design the dense check certifies; the polished G must have a
    lower khf and meet every spec (with its margin) on the sampled plants and
    frequencies, as the independent closed-loop check (verify) computes them."""
    p, hand, x0, tpl, stab, lbx, ubx = _toolbox1_polish_from_the_manual_design()
    pol = polish_on_samples(p, p.controller, 1, x0, tpl, stab, lbx, ubx,
                            PolishOptions(margin_db=0.01))
    assert pol.feasible, pol
    assert pol.log10_khf < np.log10(hand.gain) - 0.05  # at least 1 dB below the manual's
    rep = qs.verify(p, qs.Design(pol.zpk, None), omega=tpl.omega, values=tpl.parameters,
                    time_domain=False)
    for c in rep.checks:
        assert c.worst_excess_db <= -0.01 + 1e-6, (c.spec, c.worst_excess_db)
    assert rep.n_unstable == 0 or rep.n_unstable < rep.n_plants  # nominal Routh held
    assert pol.nominal_stable


def test_max_order_grows_the_structure_until_certified():
    """A pure gain cannot meet a tight disturbance spec on an integrating plant with a
    lag; with max_order the synthesizer adds a zero-pole pair and certifies."""
    plant = qs.ExpressionPlant(["k"], ["1", "a", "0"], [qs.Parameter("k", 1.0, 2.0),
                                                         qs.Parameter("a", 1.0, 2.0)])
    prob = qs.Problem(name="grow", plant=plant,
                      specs=[qs.Spec.stability(1.3),
                             qs.Spec.output_disturbance(0.05, band=(0.0, 0.2))],
                      design_omega=[0.05, 0.2, 1.0, 5.0, 20.0],
                      controller=qs.ControllerStructure(max_order=3),
                      sampling=qs.Sampling("grid", 4))
    res = run_synthesis(prob, options=SynthOptions(n_starts=4, seed=2, max_rounds=3))
    assert res.certified, res.diagnosis
    assert res.structure.n_poles >= 1  # the given structure (a gain) was not enough
    assert [r["structure"] for r in res.rounds][0] == prob.controller.describe()
    assert qs.verify(prob, res.design, time_domain=False).certified


def test_report_notes_roots_at_the_search_range_limits():
    from qftsynth.io.report import root_range_notes
    from qftsynth.lti.tf import ZPK

    p = qs.load_spec(qs.__path__[0] + "/../examples/toolbox_2.toml")
    top = p.design_omega.max() * 100.0
    notes = root_range_notes(p, ZPK(1.0, np.array([-top, -3.0]), np.array([-50.0, -60.0])))
    assert len(notes) == 1 and "top of the search range" in notes[0] and "gain" in notes[0]
    assert root_range_notes(p, ZPK(1.0, np.array([-3.0]), np.array([-50.0]))) == []


@pytest.mark.parametrize("structure, x", [
    (qs.ControllerStructure(real_zeros=1, real_poles=2), [0.01, 3.0, 1.2, 2.1]),
    (qs.ControllerStructure(real_poles=1, complex_poles=1), [-0.2, 0.5, 1.5, 0.35]),
])
def test_dc_parametrization_matches_its_zpk(structure, x):
    """Reference: the ZPK's own frequency response (numpy) and its value at s = 0."""
    par = DCParametrization(structure)
    f = par.to_zpk(np.array(x))
    assert abs(f.freqresp(np.array([0.0]))[0]) == pytest.approx(10 ** x[0])
    assert np.allclose(par.of(f), x, atol=1e-9)
    w = np.array([0.01, 0.7, 7.0, 70.0, 700.0])
    xs = ca.SX.sym("x", par.n)
    mag = ca.Function("m", [xs], [ca.vertcat(*par.mag_db_sx(xs, w))])(x)
    assert np.allclose(np.asarray(mag).ravel(), 20 * np.log10(np.abs(f.freqresp(w))),
                       atol=1e-9)


def test_polish_with_the_prefilter_in_the_program_meets_tracking():
    """Shaping G and F together: the result must meet tracking with F (not only the
    spread) on the sampled plants and frequencies, as verify computes it, and F must
    keep the structure it was given."""
    p = qs.load_spec(qs.__path__[0] + "/../examples/toolbox_2.toml")
    structure = p.controller
    hand = p.hand_design("manual")
    par = Parametrization(structure, 1)
    x0 = parameters_of(par, hand.controller)
    w = np.union1d(p.design_omega, np.logspace(-1, 3, 13))
    tpl = qs.templates(p, w)
    stab = [stability_poly(p, p.plant.nominal_values(), structure)]
    lbx, ubx = par.bounds(p.design_omega.min() / 100, p.design_omega.max() * 100, (0.1, 1.5))
    pre = p.prefilter or qs.PrefilterStructure()
    fpar = DCParametrization(pre.as_controller())
    xf0 = fpar.of(hand.prefilter)
    lbf, ubf = fpar.bounds(1e-3, 1e5)
    pol = polish_on_samples(p, structure, 1, x0, tpl, stab, np.minimum(lbx, x0),
                            np.maximum(ubx, x0),
                            PolishOptions(margin_db=0.01, tracking_margin_db=0.001),
                            shape_prefilter=(fpar, xf0, np.minimum(lbf, xf0),
                                             np.maximum(ubf, xf0)))
    assert pol.feasible, pol
    assert pol.log10_khf < np.log10(hand.controller.gain) - 0.5  # 10 dB below the manual's
    assert pol.prefilter is not None and len(pol.prefilter.poles) == \
        pre.real_poles + 2 * pre.complex_poles
    rep = qs.verify(p, qs.Design(pol.zpk, pol.prefilter), omega=w, values=tpl.parameters,
                    time_domain=False)
    for c in rep.checks:
        assert c.worst_excess_db <= 1e-6, (c.spec, c.worst_excess_db)


def test_dc_gain_box_is_the_tracking_band_at_dc():
    """Every FIP loop has an integrator (two in G, one plant zero at s = 0), so
    T(0) = 1 and tracking at DC pins F(0) inside [lower(0), upper(0)].
    Reference by hand from the spec: lower(0) = 1.429e7/(300·219.3²),
    upper(0) = 32.39·1500/48100."""
    from qftsynth.synthesis.structure import dc_gain_box

    p = qs.load_spec(qs.__path__[0] + "/../examples/fip_paper.toml")
    values = p.plant.nominal_values()[None, :]
    lo, hi = dc_gain_box(p, p.controller, values, 0.0)
    assert lo == pytest.approx(np.log10(1.429e7 / (300 * 219.3**2)), abs=1e-9)
    assert hi == pytest.approx(np.log10(32.39 * 1500 / 48100), abs=1e-9)
    lo2, hi2 = dc_gain_box(p, p.controller, values, 0.01)
    assert lo2 == pytest.approx(lo + 0.01 / 20) and hi2 == pytest.approx(hi - 0.01 / 20)
    # without G's integrators the plant's zero at s = 0 leaves T(0) = 0: no box
    assert dc_gain_box(p, replace(p.controller, integrators=0, real_poles=3), values,
                        0.0) is None


def test_default_prefilter_grows_until_it_fits_and_a_given_one_does_not():
    """With T = 1 for every plant the admissible band of |F| is the tracking band
    itself: here 0.98…1.02 × (1 + s/2)/((1 + s/10)(1 + s/20)), which rises 14 dB
    where two poles can only fall. That F (1 zero, 2 poles) lies inside with
    20·log10(1.02) = 0.172 dB of clearance, so the best fit of that structure
    has at least as much."""
    from qftsynth.model.problem import PrefilterStructure
    from qftsynth.synthesis.prefilter import fit_prefilter_grown

    shape = qs.ZPK(100.0, [-2.0], [-10.0, -20.0])  # DC gain 100·2/200 = 1
    upper = qs.ZPK(1.02 * 100.0, [-2.0], [-10.0, -20.0])
    lower = qs.ZPK(0.98 * 100.0, [-2.0], [-10.0, -20.0])
    plant = qs.ExpressionPlant(["1"], ["1", "1"], [])
    prob = qs.Problem(name="rising", plant=plant, design_omega=[1.0, 10.0],
                      specs=[qs.Spec.tracking(upper, lower, band=(0.0, 50.0))])
    assert prob.prefilter.given is False
    w = np.logspace(-1, np.log10(50.0), 300)
    ones = np.ones_like(w)
    fit = fit_prefilter_grown(prob, w, ones, ones)
    assert [c < 0 for _, c in fit.tried] == [True, False]  # two poles fail, + a zero fits
    assert fit.structure == PrefilterStructure(real_zeros=1, real_poles=2)
    assert fit.clearance_db >= 20 * np.log10(1.02) - 1e-3
    assert np.all(np.abs(np.abs(fit.zpk.freqresp(w)) / np.abs(shape.freqresp(w)) - 1) < 0.021)
    # a given [prefilter] is kept: the two poles come back, not fitting
    given = qs.Problem(name="rising", plant=plant, design_omega=[1.0, 10.0],
                       specs=[qs.Spec.tracking(upper, lower, band=(0.0, 50.0))],
                       prefilter=PrefilterStructure(real_poles=2))
    fit2 = fit_prefilter_grown(given, w, ones, ones)
    assert len(fit2.tried) == 1 and fit2.clearance_db < 0


def test_report_names_the_prefilter_structure_searched_and_found():
    from qftsynth.io.report import prefilter_structure_lines

    plant = qs.ExpressionPlant(["1"], ["1", "1"], [])
    prob = qs.Problem(name="p", plant=plant, design_omega=[1.0],
                      specs=[qs.Spec.tracking(1.1, 0.9, band=(0.0, 1.0))])
    f = qs.ZPK(3.0, [-1.0], [-2.0, "-3+4j", "-3-4j"])
    lines = prefilter_structure_lines(prob, qs.Design(qs.ZPK(1.0), f))
    assert lines[0] == ("- prefilter structure searched: 2 real poles (the default; grown "
                        "when it cannot follow the admissible band)")
    assert lines[1] == ("- prefilter structure of the result: 1 real zero, 1 real pole, "
                        "1 complex pole pair")


def _random_g(structure, sign, rng):
    """A random G of the structure: left-half-plane roots over four decades."""
    zeros = list(-10 ** rng.uniform(-2, 2, structure.real_zeros))
    poles = [0.0] * structure.integrators + list(-10 ** rng.uniform(-2, 2, structure.real_poles))
    for _ in range(structure.complex_zeros):
        wn, z = 10 ** rng.uniform(-2, 2), rng.uniform(0.1, 1.5)
        zeros += list(np.roots([1, 2 * z * wn, wn * wn]))
    for _ in range(structure.complex_poles):
        wn, z = 10 ** rng.uniform(-2, 2), rng.uniform(0.1, 1.5)
        poles += list(np.roots([1, 2 * z * wn, wn * wn]))
    return qs.ZPK(sign * 10 ** rng.uniform(-3, 6), zeros, poles)


@pytest.mark.parametrize("num, den, integrators, s_dc, expected", [
    (["k*a"], ["1", "a", "0"], 0, None, [1]),        # toolbox 2: k a/(s(s+a))
    (["-k"], ["1", "a", "0"], 1, None, [-1]),        # negative gain, integrators in both
    (["k", "0"], ["1", "a", "-a"], 2, None, [1]),    # zero at s = 0 cancels one of G's two
    (["k"], ["1", "a", "a"], 0, None, [1, -1]),      # type 0: a small negative gain is stable
    (["k", "0"], ["1", "a", "-a"], 1, None, [1, -1]),  # the zero cancels G's integrator
    (["k"], ["1", "a", "a"], 0, 0.3, [1]),           # type 0, |S(0)| <= 0.3 asked
    (["k"], ["1", "a", "a"], 0, 2.0, [1, -1]),       # |S(0)| <= 2: no help
    (["k"], ["1", "a", "-a"], 0, 0.3, [1]),          # unstable: L(0) < -2 with sign +1
    (["-k"], ["1", "a", "-a"], 0, 0.3, [-1]),
])
def test_auto_sign_is_settled_only_when_the_other_sign_cannot_work(num, den, integrators,
                                                                  s_dc, expected):
    """Oracle: closed-loop roots (numpy) of random left-half-plane G of the rejected
    sign: each has a root with positive real part, or (with a DC sensitivity spec)
    misses |S(0)| <= s_dc."""
    from qftsynth.synthesis.structure import controller_signs

    structure = qs.ControllerStructure(integrators=integrators, real_zeros=1, real_poles=1,
                                       complex_poles=1)
    plant = qs.ExpressionPlant(num, den, [qs.Parameter("k", 1.0, 2.0),
                                          qs.Parameter("a", 1.0, 3.0)])
    specs = [qs.Spec.stability(1.3)]
    if s_dc is not None:
        specs.append(qs.Spec.output_disturbance(s_dc, band=(0.0, 1.0)))
    prob = qs.Problem(name="sign", plant=plant, specs=specs,
                      design_omega=[0.1, 1.0, 10.0], controller=structure)
    signs, why = controller_signs(prob, structure)
    assert signs == expected
    assert bool(why) == (len(signs) == 1)
    if len(signs) == 1:
        pn, pd = (np.array(p[0]) for p in plant.polynomials(plant.nominal_values()[None, :]))
        rng = np.random.default_rng(3)

        def works(sign):
            g = _random_g(structure, sign, rng)
            gn, gd = g.num_den()
            char = np.polyadd(np.polymul(pn, gn), np.polymul(pd, gd))
            char = np.trim_zeros(np.trim_zeros(char, "f"), "b")  # exact s factors cancel
            if np.roots(char).real.max() >= 0:
                return False
            if s_dc is None:
                return True
            loop0 = np.polyval(pn, 0.0) * g.freqresp(np.zeros(1))[0] / np.polyval(pd, 0.0)
            return abs(1.0 / (1.0 + loop0)) <= s_dc

        assert not any(works(-signs[0]) for _ in range(400))
        # the kept sign does work for some of them (the check above is not vacuous)
        assert any(works(signs[0]) for _ in range(400))
    # a given sign is kept as it is
    fixed = replace(structure, sign=-1)
    assert controller_signs(replace(prob, controller=fixed), fixed) == ([-1], "")


def test_pruned_polish_matches_the_polish_on_every_point():
    """The polish drops sampled points far inside every bound (prune_db,
    prune_far_db). Oracle: the same program with nothing dropped. From the same
    start both reach the same khf, and the pruned solution meets every spec on
    every sampled point, dropped ones included (verify on the samples)."""
    p, _, x0, tpl, stab, lbx, ubx = _toolbox1_polish_from_the_manual_design()
    pruned = polish_on_samples(p, p.controller, 1, x0, tpl, stab, lbx, ubx,
                               PolishOptions(margin_db=0.01))
    full = polish_on_samples(p, p.controller, 1, x0, tpl, stab, lbx, ubx,
                             PolishOptions(margin_db=0.01, prune_db=np.inf,
                                           prune_far_db=np.inf))
    assert pruned.feasible and full.feasible
    assert pruned.n_points < 0.7 * full.n_points, (pruned.n_points, full.n_points)
    assert abs(pruned.log10_khf - full.log10_khf) < 1e-4  # 0.002 dB
    rep = qs.verify(p, qs.Design(pruned.zpk, None), omega=tpl.omega,
                    values=tpl.parameters,
                    time_domain=False)
    for c in rep.checks:
        assert c.worst_excess_db <= -0.01 + 1e-6, (c.spec, c.worst_excess_db)


def test_polish_by_constraint_generation_matches_the_program_on_every_point(monkeypatch):
    """The polish solves on a working set of the points near their limits and adds
    the points its solution breaks (constraint generation). Oracle: the same
    program on every kept point at once. From the manual design both end on
    loops that meet every spec on every sampled point (verify on the samples),
    the generated one no higher (here it lands in a lower basin, 105.8 dB
    against 109.1 dB); from the oracle's optimum the generated program stays
    there, with a working set that is a small part of the points."""
    import qftsynth.synthesis.polish as polish

    p, _, x0, tpl, stab, lbx, ubx = _toolbox1_polish_from_the_manual_design()
    generated = polish_on_samples(p, p.controller, 1, x0, tpl, stab, lbx, ubx,
                                  PolishOptions(margin_db=0.01))
    with monkeypatch.context() as m:
        m.setattr(polish, "_WORKING_SHARE", 0.0)  # every point from the start
        every = polish_on_samples(p, p.controller, 1, x0, tpl, stab, lbx, ubx,
                                  PolishOptions(margin_db=0.01))
    assert generated.feasible and every.feasible
    assert every.n_working == every.n_points
    assert generated.log10_khf <= every.log10_khf + 1e-4
    for pol in (generated, every):
        rep = qs.verify(p, qs.Design(pol.zpk, None), omega=tpl.omega,
                        values=tpl.parameters, time_domain=False)
        for c in rep.checks:
            assert c.worst_excess_db <= -0.01 + 1e-6, (c.spec, c.worst_excess_db)
    again = polish_on_samples(p, p.controller, 1, every.x, tpl, stab, lbx, ubx,
                              PolishOptions(margin_db=0.01))
    assert again.feasible
    assert again.n_working < 0.4 * again.n_points, (again.n_working, again.n_points)
    assert abs(again.log10_khf - every.log10_khf) < 1e-4  # 0.002 dB


def test_refinement_samples_a_failing_peak_next_to_a_sample_but_not_on_one():
    """A resonance peak that moved by less than the neighbours' spacing (0.2 %)
    from a sampled frequency still fails there: it is added. A peak at a sampled
    frequency itself is not (the samples hold it already). Reference: the
    excess curves are written by hand."""
    from types import SimpleNamespace

    from qftsynth.synthesis.failures import new_frequencies

    p = qs.load_spec(qs.__path__[0] + "/../examples/toolbox_1.toml")
    omega = np.array([99.0, 99.8, 100.0, 100.1, 101.0, 500.0, 600.0, 700.0])
    excess = np.array([-1.0, -0.5, -0.2, 0.003, -0.4, -1.0, 0.5, -1.0])
    report = SimpleNamespace(omega=omega, spread=None, checks=[
        SimpleNamespace(kind="stability", excess_by_frequency=excess)])
    have = np.array([100.0, 600.0])
    new = new_frequencies(p, report, have, limit=8, neighbours=2, tol=0.0)
    assert np.any(np.isclose(new, 100.1, rtol=1e-12))        # 0.1 % from a sample
    assert not np.any(np.isclose(new, 600.0, rtol=1e-9))      # sampled already
    assert np.all(np.abs(np.log(new[:, None] / have[None, :])) > 1e-9)


@pytest.mark.parametrize("zeros, poles, gain", [
    ([-3.0], [-1.0, -10.0], 5.0),
    ([-2.0 + 5.0j, -2.0 - 5.0j], [-1.0, -40.0, -8.0 + 6.0j, -8.0 - 6.0j], 30.0),
    ([], [-0.5, -50.0], 25.0),
])
def test_convex_numerator_fits_a_band_around_a_known_prefilter(zeros, poles, gain):
    """The band is ±0.5 dB around a known F (reference: that F fits it with
    0.5 dB of room, and its numerator's |N(jω)|² is the best possible). Given F's
    poles, the convex fit (cvxpy/clarabel) must find a numerator with at least
    ~0.45 dB of room (its room is a ratio: t = 1 - 10^-0.05 = 0.109 at least,
    i.e. ≥ 10·log10(1.109) = 0.45 dB from the lower edge), checked on a grid 20×
    denser than the fit's, with every zero in the left half-plane."""
    from qftsynth.synthesis.prefilter import convex_numerator

    f_true = qs.ZPK(gain, np.array(zeros, complex), np.array(poles, complex))
    w_fit = np.logspace(-2, 3, 60)
    m = 20 * np.log10(np.abs(f_true.freqresp(w_fit)))
    f = convex_numerator(w_fit, m - 0.5, m + 0.5, np.array(poles, complex), len(zeros))
    assert f is not None
    assert np.all(f.zeros.real < 0)
    w = np.logspace(-2, 3, 1200)
    m_true = 20 * np.log10(np.abs(f_true.freqresp(w)))
    m_fit = 20 * np.log10(np.abs(f.freqresp(w)))
    room = np.min(np.minimum(m_fit - (m_true - 0.5), (m_true + 0.5) - m_fit))
    assert room >= 0.44, room


def test_convex_numerator_reports_a_band_it_cannot_meet():
    """A band whose lower edge rises as ω³ cannot be met by one zero over two fixed
    poles (|F| falls as 1/ω at high frequency): the room is negative, i.e. the
    numerator found leaves the band (reference: the asymptote)."""
    from qftsynth.synthesis.prefilter import convex_numerator

    w = np.logspace(-1, 2, 40)
    lo = 60 * np.log10(w)  # +60 dB/decade
    f = convex_numerator(w, lo - 0.1, lo + 0.1, np.array([-1.0, -2.0], complex), 1)
    if f is not None:
        m = 20 * np.log10(np.abs(f.freqresp(w)))
        assert np.min(np.minimum(m - (lo - 0.1), (lo + 0.1) - m)) < 0


def _cut_off_first_warm_search(monkeypatch, calls: list):
    """shape_loop, with round 1's warm-only search made to fail (its candidates
    marked as missing the bounds by 1 dB); ``calls`` gets (n_starts, warm given,
    max_iter) per call."""
    import dataclasses

    import qftsynth.synthesis.rounds as synth

    real = synth.shape_loop

    def cut_off(*args, warm=None, **kwargs):
        options = args[5]
        cands = real(*args, **kwargs) if warm is None else real(*args, warm=warm, **kwargs)
        calls.append((options.n_starts, bool(warm), options.max_iter))
        # round 0 starts from the global stage's seeds (warm, maybe no random starts);
        # round 1's warm-only search is the one cut off
        if warm and options.n_starts == 0 and len(calls) == 2:
            return [dataclasses.replace(c, min_margin_db=-1.0) for c in cands]
        return cands

    monkeypatch.setattr(synth, "shape_loop", cut_off)


def _run_cut_off(monkeypatch, max_rounds: int):
    """A synthesis of the first-order problem with round 1's warm-only search cut
    off (:func:`_cut_off_first_warm_search`): (shape_loop calls, progress log,
    result)."""
    calls: list = []
    _cut_off_first_warm_search(monkeypatch, calls)
    prob = _first_order_problem(qs.ControllerStructure(real_zeros=1, real_poles=2))
    log: list = []
    res = run_synthesis(prob, options=SynthOptions(n_starts=4, seed=1, polish=False,
                                                   frequencies_per_decade=1,
                                                   max_rounds=max_rounds),
                        progress=log.append)
    return calls, log, res


def test_last_refinement_round_searches_fresh_starts_when_every_warm_start_is_cut_off(
        monkeypatch):
    """When the refined bounds cut off every warm start of the last round the
    bounds stage may run, it searches again from fresh starts in that round
    instead of stopping (no round is left for a fresh global stage). Here round 1
    of 2 has its warm-only search made to fail; the round must still have
    feasible candidates, from the fresh starts. Without the fallback it would
    end with none ("no feasible start")."""
    calls, log, res = _run_cut_off(monkeypatch, max_rounds=2)
    assert any("no feasible start: searching again" in line for line in log), log
    assert calls[0][1] is True  # round 0: the global stage's seeds
    assert calls[1][:2] == (0, True) and calls[2][1] is False  # warm, then fresh starts
    assert res.rounds[1]["feasible"] > 0, res.rounds


def test_refinement_round_screens_again_when_every_warm_start_is_cut_off(monkeypatch):
    """With a round left, a refinement round whose warm starts the refined bounds
    all cut off goes to a fresh global stage on them in the next round, not to
    fresh random starts in this one (the screen finds the basins the new bounds
    leave in seconds; qftex15's loop 2 spent 27 s on random starts and hops), and
    its warm starts stop at their first pass (LoopShapeOptions.first_iter). The
    next round, screened afresh, must have feasible candidates."""
    from qftsynth.synthesis.loopshape import LoopShapeOptions

    calls, log, res = _run_cut_off(monkeypatch, max_rounds=3)
    assert not any("no feasible start: searching again" in line for line in log), log
    assert any("round 1: no warm start feasible; a fresh global stage" in line
               for line in log), log
    assert calls[1] == (0, True, LoopShapeOptions.first_iter)  # round 1: warm, first pass
    assert calls[2][1] is True  # round 2: the fresh global stage's seeds
    assert res.rounds[2]["feasible"] > 0, res.rounds


def test_specs_that_forbid_every_loop_are_diagnosed_without_a_search():
    """A tracking spec whose lower bound rises above its upper bound at some
    design frequency rules out every controller. Reference, by hand: at
    ω = 0.1 rad/s, upper = |1 + 0.12j| / |0.9975 + 0.1j| = 1.00466 (0.040 dB) and
    lower = 1 / |0.975 + 0.1995j| = 1.00482 (0.042 dB). The synthesizer must say
    so at once (no NLP start) and name that frequency."""
    problem = qs.loads_spec("""
name = "lower-above-upper"
[plant]
num = ["k"]
den = ["1", "0", "0"]
[plant.parameters]
k = { min = 0.5, max = 5.0 }
[frequencies]
design = [0.1, 1, 10]
[[specs]]
type = "tracking"
upper = { num = [1.2, 1], den = [0.25, 1, 1] }
lower = { num = [1], den = [0.5, 2.5, 2, 1] }
band = [0.0, 2.0]
[controller]
real_zeros = 1
real_poles = 1
""")
    up = abs(1 + 0.12j) / abs(0.9975 + 0.1j)
    lo = 1 / abs(0.975 + 0.1995j)
    assert lo > up  # the hand computation above
    res = run_synthesis(problem)
    assert not res.certified
    assert res.solver.get("starts", 0) == 0
    assert res.diagnosis[0].startswith("no controller can meet the specs")
    assert any("ω = 0.1 rad/s" in d and "below lower bound" in d for d in res.diagnosis), \
        res.diagnosis
    assert res.design.extra["controller_found"] is False


def test_a_round_whose_nlp_loses_every_seed_goes_on_from_the_seeds(monkeypatch):
    """When no NLP start ends feasible on the smoothed bound fields, the bound
    round takes the global stage's seeds themselves (each meets the exact bounds
    with a stabilizing gain): the synthesis still returns a searched controller,
    the global stage's best, checked densely like any bound-round result."""
    import qftsynth.synthesis.rounds as synth

    monkeypatch.setattr(synth, "shape_loop", lambda *a, **k: [])  # the NLP finds nothing
    p = qs.load_spec(qs.__path__[0] + "/../examples/toolbox_1.toml")
    said = []
    res = run_synthesis(p, options=SynthOptions(polish=False, max_rounds=1, time_limit=None),
                        progress=said.append)
    assert any("going on from the global stage's best seeds" in s for s in said), said
    assert res.design.extra["controller_found"] is True
    best = res.design.extra["global_stage"][0]["best_db"]
    assert res.design.khf_db == pytest.approx(best, abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2), st.integers(0, 2), st.integers(0, 2), st.integers(0, 1),
       st.integers(0, 2), st.integers(0, 2**31 - 1))
def test_vector_of_inverts_to_zpk(n_int, rz, rp, cz, cp, seed):
    """Parametrization.vector_of(structure, to_zpk(x)) gives x back (real roots of
    one kind sorted, ζ < 1), and None for a controller of another structure."""
    assume(rz + 2 * cz <= n_int + rp + 2 * cp)  # proper
    structure = qs.ControllerStructure(integrators=n_int, real_zeros=rz, real_poles=rp,
                                       complex_zeros=cz, complex_poles=cp)
    rng = np.random.default_rng(seed)
    param = Parametrization(structure, -1 if seed % 2 else 1)
    x = rng.uniform(-2.0, 3.0, param.n)
    sl = param.slices()
    for name in ("cz", "cp"):
        x[sl[name]][1::2] = rng.uniform(0.1, 0.95, (sl[name].stop - sl[name].start) // 2)
    for name in ("rz", "rp"):
        x[sl[name]] = np.sort(x[sl[name]])
    sign, back = Parametrization.vector_of(structure, param.to_zpk(x))
    assert sign == param.sign
    np.testing.assert_allclose(back, x, atol=1e-9)
    other = qs.ControllerStructure(integrators=n_int + 1, real_zeros=rz, real_poles=rp,
                                   complex_zeros=cz, complex_poles=cp)
    assert Parametrization.vector_of(other, param.to_zpk(x)) is None


def test_roll_off_with_both_signs_on_one_contour():
    """roll_off opens the closed bound contours above the root box upwards, once per
    controller sign. With ``sign = auto`` both signs can land on the same contour:
    the second pass found its intervals already open and raised IndexError (seen on
    the flywheel pendulum at T = 5 ms, benchmarks/fip_digital.py). Reference: the
    rule itself, written out — every phase node of a closed contour above the box
    ends with one interval, its lower end kept and open upwards."""
    from qftsynth.synthesis.prepare import roll_off

    problem = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    top = problem.root_range[1]
    n_phase, k_max = 36, 3
    omega = np.array([10.0, 10 * top])
    forb = np.full((2, n_phase, k_max, 2), np.nan)
    forb[1, :, 0] = [-5.0, 3.0]   # a contour closed all round the chart
    forb[1, :, 1] = [6.0, 8.0]
    bnd = qs.Bounds(omega=omega, phase_deg=np.linspace(-360, 0, n_phase, endpoint=False),
                    forbidden=forb, spec_names=("stability",),
                    spec_forbidden=forb[None], spec_active=np.ones((1, 2), bool),
                    infeasible=(), nominal_response=np.array([1.0 + 0j, 1e-3 + 0j]),
                    sampling="test", fine=(None, None))
    out = roll_off(bnd, problem, problem.controller, [1, -1])
    assert np.all(out.forbidden[1, :, 0, 0] == -5.0)
    assert np.all(np.isinf(out.forbidden[1, :, 0, 1]))
    assert np.all(np.isnan(out.forbidden[1, :, 1:]))
    assert np.array_equal(out.forbidden[0], bnd.forbidden[0], equal_nan=True)


def _maglev_small():
    """purohit_maglev_unstable (k/(s² − a), lead, |T| <= 1.2, a tracking band
    from 0.1 rad/s) on a 3-point grid and a 600-point check grid: its lead must
    cross over near 1,500 rad/s with a pole near 3,900 rad/s, above the default
    root box's top (100 × 30 rad/s)."""
    p = qs.load_spec(EXAMPLES.parent / "benchmarks" / "corpus" / "purohit_maglev_unstable.toml")
    return replace(p, sampling=qs.Sampling("grid", 3), check_omega=np.logspace(-2, 4, 600))


_FAST = SynthOptions(n_starts=0, hops=0, global_points=1024, max_rounds=1, polish=False)


def test_no_controller_in_the_default_root_box_widens_it_once():
    p = _maglev_small()
    said = []
    res = run_synthesis(p, options=_FAST, progress=said.append)
    lo, hi = p.root_range
    assert (lo, hi) == (0.001, 3000.0)
    assert any("no controller with its roots in [0.001, 3000] rad/s" in s for s in said), said
    assert res.certified, res.diagnosis
    assert res.design.extra["root_range"] == [lo / 10, hi * 10]
    assert res.design.extra["root_range_default"] == [lo, hi]
    assert np.max(np.abs(res.design.controller_zpk.poles)) > hi  # what the wider box was for
    assert qs.verify(p, res.design, time_domain=False).certified  # an independent check


def test_a_given_root_range_is_kept_and_the_closest_controller_returned():
    """With the default box given as [controller] root_range nothing widens it: no
    controller meets the bounds there, and the synthesis returns the closest one it
    finds, its roots in the box, with what it misses as the dense check says."""
    p = _maglev_small()
    p = replace(p, controller=replace(p.controller, root_range=p.root_range))
    res = run_synthesis(p, options=_FAST)
    assert not res.certified
    extra = res.design.extra
    assert extra["controller_found"] is False and extra["root_range"] == [0.001, 3000.0]
    g = res.design.controller_zpk
    roots = np.abs(np.concatenate([g.zeros, g.poles]))
    assert np.all((roots >= 0.001 * (1 - 1e-9)) & (roots <= 3000.0 * (1 + 1e-9)))
    closest = extra["closest"]
    assert closest["relaxation_db"] > 0
    rep = qs.verify(p, res.design, time_domain=False)
    failing = {c.spec: c.worst_excess_db for c in rep.checks if not c.passed}
    assert failing and len(closest["misses"]) == len(failing) + (rep.n_unstable > 0)
    for spec, excess in failing.items():
        assert any(m.startswith(f"{spec} by {excess:+.3f} dB") for m in closest["misses"])
    assert any("closest controller" in d for d in res.diagnosis)


def test_failures_below_the_design_frequencies_bound_that_whole_range():
    """below_design: one failure below the lowest design frequency brings bounds on
    the whole range down to a fifth of a decade below it, at the design grid's
    spacing; none when every failure is above the lowest design frequency."""
    from qftsynth.synthesis.failures import below_design

    have = np.array([0.01, 0.1, 1.0])
    got = below_design(np.array([0.003, 0.5]), have, 8.0)
    assert got.max() < 0.01 and got.min() == pytest.approx(0.003 / 10 ** 0.2)
    steps = np.diff(np.log10(np.append(got, 0.01)))
    assert np.allclose(steps, steps[0]) and steps[0] <= 1 / 8 + 1e-12
    assert below_design(np.array([0.02, 0.5]), have, 8.0).size == 0
    assert below_design(np.zeros(0), have, 8.0).size == 0


def test_toolbox_ex5_with_seed_2_reaches_the_basin_of_the_other_seeds():
    """QFT Toolbox example 5 (ACC benchmark, |T| <= 2.25, a zero and a complex pole
    pair): seeds 0 and 1 certified -73.50 and -73.64 dB, seed 2 only -68.12 dB
    (its NLP optimum failed the dense check below 0.01 rad/s, the lowest design
    frequency, and the rounds chased that peak one frequency at a time). With
    that range bounded at once, a fresh global stage, and the polish going on
    where IPOPT stopped at its iteration limit, seed 2 certifies within 0.1 dB of
    the best of the three seeds' bound-stage optima (-73.64 dB)."""
    p = qs.load_spec(EXAMPLES.parent / "benchmarks" / "corpus" / "toolbox_ex5_acc.toml")
    res = run_synthesis(p, options=SynthOptions(seed=2))
    assert res.certified, res.diagnosis
    assert res.design.khf_db <= -73.64 + 0.1
    assert qs.verify(p, res.design, time_domain=False).certified


def test_a_start_far_above_the_reference_is_given_up_and_goes_on_when_none_is_feasible(
        monkeypatch):
    """The bound-stage NLP gives up a start whose objective is still more than
    _HOPELESS_LOG10 above ``reference_log10`` after _HOPELESS_AFTER iterations
    (IPOPT's "User_Requested_Stop", through casadi's iteration callback). Here the
    rule fires from the first iteration against an unreachable reference (10⁻²⁰):
    every start stops at once. With the first pass's results then marked infeasible,
    the given-up starts go on without the rule (up to max_iter) and reach the
    optimum of the same search without a reference (the reference result)."""
    import dataclasses

    import qftsynth.synthesis.loopshape as ls
    from qftsynth.synthesis.loopshape import LoopShapeOptions, shape_loop
    from qftsynth.synthesis.prepare import prepare, roll_off

    prob = _first_order_problem(qs.ControllerStructure(real_zeros=1, real_poles=1))
    prep = prepare(prob, SynthOptions(frequencies_per_decade=1, n_jobs=1), {},
                    lambda s: None)
    structure = prep.structures[0]
    bnd = roll_off(prep.bounds, prob, structure, prep.signs)
    fields = bound_fields(bnd, phase_step_deg=1.0, dilation_deg=0.0)
    stab = [stability_poly(prob, prob.plant.nominal_values(), structure)]

    def search(reference):
        return shape_loop(structure, prep.signs, fields, bnd.nominal_response, stab,
                          LoopShapeOptions(n_starts=3, seed=0, hops=0),
                          w_range=(0.1, 10.0), root_range=prob.root_range,
                          reference_log10=reference)

    free = search(None)
    assert all(c.status == "Solve_Succeeded" and c.iterations > 2 for c in free), free
    best_free = min(c.log10_khf for c in free if c.feasible)
    monkeypatch.setattr(ls, "_HOPELESS_AFTER", 1)
    passes = []
    real_parallel = ls._solve_parallel

    def record(data, *args, **kwargs):
        out = real_parallel(data, *args, **kwargs)
        passes.append((data.reference_log10, [(c.status, c.iterations) for c in out]))
        if len(passes) == 1:  # the first pass: as if no start were feasible
            out = [dataclasses.replace(c, nominal_stable=False) for c in out]
        return out

    monkeypatch.setattr(ls, "_solve_parallel", record)
    given_up = search(-20.0)
    assert passes[0][0] == -20.0
    assert all(st == "User_Requested_Stop" and it <= 2 for st, it in passes[0][1]), passes
    # the second pass: the given-up starts, without the rule
    assert passes[1][0] is None
    assert all(st != "User_Requested_Stop" for st, _ in passes[1][1]), passes
    best = min(c.log10_khf for c in given_up if c.feasible)
    assert abs(best - best_free) < 1e-3, (best, best_free)


def test_polish_screen_failure_is_real_and_a_pass_goes_on_to_the_dense_check():
    """The polish's screen (the plants where the last dense check was worst) judges
    a round that still fails: its failure must be a real one (reference: |T| of
    that plant at that frequency through python-control, plant by plant), and a
    design that holds on the screen gets the whole dense check, box search
    included."""
    import control

    from qftsynth.analysis.check import verification_samples
    from qftsynth.synthesis.budget import Budget
    from qftsynth.synthesis.failures import PolishState, spec_failures
    from qftsynth.synthesis.polishrounds import polish_check, screen_rows

    p = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    h = p.hand_design("manual")
    good = qs.Design(h.controller, None, name="manual")
    opts = SynthOptions(n_jobs=1)
    state = PolishState.of(qs.templates(p), [], opts, Budget(None))
    full, screened = polish_check(p, good, state, opts, False)
    assert not screened and full.box is not None
    assert full.n_plants == qs.verify(p, good, time_domain=False, box_search=False).n_plants
    rows = state.screen
    assert rows is not None and 0 < rows.shape[0] <= 0.25 * full.n_plants
    assert np.array_equal(rows, screen_rows(full))
    # the manual's stability peak is near 66 rad/s: 2 dB more gain breaks it
    loud = qs.ZPK(h.controller.gain * 10 ** (2 / 20), h.controller.zeros, h.controller.poles)
    bad = qs.Design(loud, None, name="louder")
    quick, screened = polish_check(p, bad, state, opts, False)
    assert screened and quick.n_plants <= rows.shape[0] + 1
    fails = spec_failures(p, quick, tol=0.0)
    assert fails
    c = quick.check("stability")
    assert c.worst_excess_db > 0
    row = np.array([c.at_parameters[k] for k in p.plant.names])
    assert np.any(np.all(np.isclose(verification_samples(p)[0], row[None, :]), axis=1))
    k, a, b = row
    loop = control.tf([k], [1, a + b, a * b]) * bad.controller
    t = abs(control.feedback(loop, 1)(1j * c.at_frequency))
    assert 20 * np.log10(t / 1.2) == pytest.approx(c.worst_excess_db, abs=1e-6)
    # the held design again: the screen holds, so the dense check is run
    again, screened = polish_check(p, good, state, opts, False)
    assert not screened and again.n_plants == full.n_plants


def test_the_nlp_from_the_global_seeds_stays_in_their_basins():
    """Each global-stage seed meets the bounds with a stabilizing gain: the NLP from
    it must end feasible, within 1 dB of where it started (reference: the seed's own
    khf from the global stage's exact cost; the NLP's smoothed fields are a little
    more conservative than the exact bounds). With IPOPT's adaptive barrier uncapped,
    toolbox_2's three best seeds (97.30 dB) left for 155-195 dB and ended
    infeasible: the barrier pushed the loop far above its bounds, into more gain."""
    from qftsynth.synthesis.loopshape import LoopShapeOptions, shape_loop
    from qftsynth.synthesis.prepare import global_start, prepare, roll_off

    prob = qs.load_spec(EXAMPLES / "toolbox_2.toml")
    opts = SynthOptions(n_jobs=1)
    prep = prepare(prob, opts, {}, lambda s: None)
    structure = prep.structures[0]
    bnd = roll_off(prep.bounds, prob, structure, prep.signs)
    seeds = global_start(prob, structure, prep.signs, bnd, opts, lambda s: None).seeds[:3]
    assert len(seeds) == 3
    fields = bound_fields(bnd, phase_step_deg=opts.field_phase_step_deg, dilation_deg=0.0)
    stab = [stability_poly(prob, prob.plant.nominal_values(), structure)]
    out = shape_loop(structure, prep.signs, fields, bnd.nominal_response, stab,
                     LoopShapeOptions(margin_db=opts.margin_db, n_starts=0, seed=opts.seed,
                                      n_jobs=1, hops=0),
                     warm=[(s.sign, s.x) for s in seeds],
                     w_range=(prob.design_omega.min(), prob.design_omega.max()),
                     root_range=prob.root_range)
    assert len(out) == 3
    for seed, c in zip(seeds, sorted(out, key=lambda c: c.start), strict=True):
        assert c.feasible, (c.status, 20 * c.log10_khf)
        assert c.log10_khf <= seed.log10_khf + 0.05, (20 * c.log10_khf, 20 * seed.log10_khf)


def test_a_best_start_that_destabilizes_the_family_hands_the_next_one_to_the_polish():
    """toolbox_1's best NLP start (108.47 dB) leaves 1,311 loops of the verification
    set unstable; the next distinct start (110.41 dB, +4.7 dB at 213.6 rad/s) is
    near enough for the polish, which certifies in the first bound round at 111.23
    dB as before the rule (the synthesizer's khf for toolbox_1 since the global
    stage, docs/synthesis.md; the QFT Toolbox manual's own design: 114.82 dB)."""
    lines: list[str] = []
    res = run_synthesis(qs.load_spec(EXAMPLES / "toolbox_1.toml"),
                        options=SynthOptions(n_jobs=1), progress=lines.append)
    text = "\n".join(lines)
    assert res.certified, text
    assert 20 * np.log10(abs(res.design.controller_zpk.gain)) < 111.24, text
    assert "closed loops of the verification set are unstable" in text, text
    assert "the next start" in text and "small excess only" in text, text
    assert not any(line.startswith("round 1:") for line in lines), text
