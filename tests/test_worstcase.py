"""The worst case over the parameter box (qftsynth.analysis.worstcase) against brute force.

Constructed cases where the verification samples are coarse on purpose
(``VerificationSampling(points=4, random=0)``: 4 values per parameter), so
that the worst case lies between them:

- a lightly damped closed loop T = ωn²/(s² + 2ζωn s + 2ωn²) (P = ωn²/(s² +
  2ζωn s + ωn²), G = 1) whose resonance at √2·ωn meets a notch of the bound
  W at ω0 = √2·1.5 only for ωn near 1.5, between the samples 4/3 and 5/3;
- P = ωn²/((s + 1)(s² + 2ζωn s + ωn²)) under G = K: by Routh the closed loop
  is unstable iff 2ζ(ωn + 1/ωn) + 4ζ² < K, i.e. for ωn near 1 only
  (K = 0.2105, ζ = 0.05: ωn in (0.932, 1.073)), between the samples 0.9 and 1.3.

The oracles below are slow and obvious: complex arithmetic written out from
the formulas above on fine grids (a coarse grid over the whole box and the
whole check range, then a finer grid around its worst point), and
``numpy.roots`` of the characteristic polynomial written out by hand. Nothing
in them comes from qftsynth.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import control
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.analysis.worstcase import BoxSearchOptions, search_box
from qftsynth.io.report import markdown_report

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
W0 = math.sqrt(2.0) * 1.5          # notch of the bound, where ωn = 1.5 resonates
WN = (1.0, 2.0)
ZETA = (0.04, 0.06)
COARSE = qs.VerificationSampling(points=4, random=0)


def _notch_mag(omega: np.ndarray) -> np.ndarray:
    """|W(jω)|, W = 20 (s² + 2·0.02·ω0 s + ω0²)/(s² + 2·0.1·ω0 s + ω0²): 20 away from
    ω0, 4 at ω0."""
    s = 1j * omega
    return np.abs(20 * (s ** 2 + 2 * 0.02 * W0 * s + W0 ** 2) / (s ** 2 + 2 * 0.1 * W0 * s
                                                                  + W0 ** 2))


def _notch_weight() -> qs.ZPK:
    return qs.ZPK.from_coeffs([20, 20 * 2 * 0.02 * W0, 20 * W0 ** 2], [1, 2 * 0.1 * W0, W0 ** 2])


def _resonant_parameters() -> list[qs.Parameter]:
    # nominals at a vertex: the nominal joins the verification set, and the middle
    # of the box is exactly where the worst case is
    return [qs.Parameter("wn", *WN, nominal=1.0), qs.Parameter("zeta", *ZETA, nominal=0.06),
            qs.Parameter.fixed("gain", 1.0)]


def _resonant_plant() -> qs.ExpressionPlant:
    return qs.ExpressionPlant(["gain*wn**2"], ["1", "2*zeta*wn", "wn**2"],
                              _resonant_parameters())


def _resonant_tf(wn: float, zeta: float, gain: float) -> control.TransferFunction:
    return control.tf([gain * wn ** 2], [1.0, 2 * zeta * wn, wn ** 2])


def _notch_problem(plant: qs.PlantFamily) -> qs.Problem:
    return qs.Problem(name="notch", plant=plant, specs=[qs.Spec("stability", _notch_weight())],
                      design_omega=[0.5, 5.0], verification=COARSE)


def _closed_loop_t(wn: np.ndarray, zeta: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """|T(jω)| of P = ωn²/(s² + 2ζωn s + ωn²) under G = 1, broadcast over the inputs."""
    s = 1j * omega
    p = wn ** 2 / (s ** 2 + 2 * zeta * wn * s + wn ** 2)
    return np.abs(p / (1 + p))


def _brute_force_max(fun, axes: list[np.ndarray], refine: list[float], points: list[int]
                     ) -> tuple[float, tuple[float, ...]]:
    """Maximum of ``fun`` on the tensor grid of ``axes``, then on a finer grid of
    ``points`` per axis spanning ±``refine`` around the coarse maximum (clipped to the
    coarse axis' range). Returns (value, point)."""
    def grid_max(ax):
        mesh = np.meshgrid(*ax, indexing="ij", sparse=True)
        v = fun(*mesh)
        j = np.unravel_index(int(np.argmax(v)), v.shape)
        return float(v[j]), tuple(float(a[i]) for a, i in zip(ax, j, strict=True))

    value, at = grid_max(axes)
    fine = [np.linspace(max(a.min(), x - r), min(a.max(), x + r), n)
            for a, x, r, n in zip(axes, at, refine, points, strict=True)]
    return grid_max(fine)


@pytest.fixture(scope="module")
def notch_report():
    problem = _notch_problem(_resonant_plant())
    return problem, qs.verify(problem, qs.Design(qs.ZPK(1.0)), time_domain=False)


def test_peak_between_samples_found_and_design_not_certified(notch_report):
    problem, report = notch_report
    assert report.n_plants == 17                       # 4 x 4 grid + the nominal
    assert report.certified_on_samples                 # every sample holds, by 3.8 dB
    assert report.check("stability").worst_excess_db < -3.0
    box = report.box.spec("stability")
    assert box.excess_db > 6.0 and not box.held
    assert not report.box.held and not report.certified
    # between the samples 4/3 and 5/3, at the notch
    assert 1.40 < box.parameters["wn"] < 1.60
    assert box.omega == pytest.approx(W0, rel=0.01)
    assert "gain" not in report.box.searched and box.parameters["gain"] == 1.0
    assert box.evaluations > 0
    assert any("not over the parameter box" in n for n in report.notes)

    # oracle: 20 log10(|T|/|W|) over (ωn, ζ, ω) on the whole box and check range
    omega = report.omega

    def excess(wn, zeta, w):
        return 20 * np.log10(_closed_loop_t(wn, zeta, w) / _notch_mag(w))

    axes = [np.linspace(*WN, 101), np.linspace(*ZETA, 5),
            np.logspace(np.log10(omega.min()), np.log10(omega.max()), 6001)]
    oracle, at = _brute_force_max(excess, axes, refine=[0.02, 0.005, 0.005 * W0],
                                  points=[201, 51, 401])
    assert box.excess_db == pytest.approx(oracle, abs=1e-3)
    assert box.parameters["wn"] == pytest.approx(at[0], abs=2e-3)
    assert box.parameters["zeta"] == pytest.approx(at[1], abs=1e-3)


def test_callable_plant_gives_the_same_worst_case(notch_report):
    _, expected = notch_report
    plant = qs.CallablePlant(_resonant_tf, _resonant_parameters())
    report = qs.verify(_notch_problem(plant), qs.Design(qs.ZPK(1.0)), time_domain=False)
    got = report.box.spec("stability")
    assert got.excess_db == pytest.approx(expected.box.spec("stability").excess_db, abs=1e-6)
    assert not report.certified and report.certified_on_samples


def test_box_search_off_keeps_the_sampled_certificate(notch_report):
    problem, with_box = notch_report
    report = qs.verify(problem, qs.Design(qs.ZPK(1.0)), time_domain=False, box_search=False)
    assert report.box is None
    assert report.certified and report.certified == report.certified_on_samples
    # the search can run afterwards on that report, with the same result
    box = search_box(problem, qs.Design(qs.ZPK(1.0)), report)
    assert box.spec("stability").excess_db == pytest.approx(
        with_box.box.spec("stability").excess_db, abs=1e-9)
    # one start and one iteration cannot climb from the samples to the peak
    short = search_box(problem, qs.Design(qs.ZPK(1.0)), report,
                       options=BoxSearchOptions(starts=1, max_iterations=1))
    assert short.spec("stability").excess_db < box.spec("stability").excess_db - 1.0


def test_spread_of_a_plant_pair_between_samples():
    """Tracking without a prefilter: max|T|/min|T| against |upper|/|lower| with upper the
    notch weight and lower 0.25. The pair (ωn ≈ 1.5 resonant at ω0, ωn = 1) is not in
    the samples; the spread is searched over both plants of the pair at once."""
    problem = qs.Problem(name="notch-spread", plant=_resonant_plant(),
                         specs=[qs.Spec.tracking(_notch_weight(), 0.25, band=(0.0, 10.0))],
                         design_omega=[0.5, 5.0], verification=COARSE)
    report = qs.verify(problem, qs.Design(qs.ZPK(1.0)), time_domain=False)
    assert report.spread.worst_db < -3.0            # the samples' spread holds
    spread = report.box.spread
    assert spread is not None and spread.excess_db > 2.0 and not spread.held
    assert spread.parameters_min is not None

    omega = report.omega
    band = omega[omega <= 10.0]

    def spread_db(w, n_wn, n_zeta):
        # all plants of an (ωn, ζ) grid at every ω of w: max over min of |T| in dB
        wn = np.linspace(*WN, n_wn)[:, None, None]
        zeta = np.linspace(*ZETA, n_zeta)[None, :, None]
        t = _closed_loop_t(wn, zeta, w[None, None, :]).reshape(-1, w.size)
        return 20 * np.log10(t.max(axis=0) / t.min(axis=0)) - 20 * np.log10(
            _notch_mag(w) / 0.25)

    coarse = np.logspace(np.log10(band.min()), np.log10(band.max()), 3001)
    w_at = coarse[int(np.argmax(spread_db(coarse, 101, 5)))]
    oracle = float(np.max(spread_db(np.linspace(w_at * 0.99, w_at * 1.01, 401), 401, 11)))
    assert spread.excess_db == pytest.approx(oracle, abs=2e-3)
    assert spread.parameters["wn"] == pytest.approx(1.5, abs=0.02)
    assert spread.parameters_min["wn"] == pytest.approx(1.0, abs=1e-6)


def test_unstable_plant_between_stable_samples():
    k = 0.2105
    plant = qs.ExpressionPlant(["wn**2"], ["1", "1 + 2*zeta*wn", "2*zeta*wn + wn**2", "wn**2"],
                               [qs.Parameter("wn", 0.5, 1.7, nominal=0.5),
                                qs.Parameter("zeta", 0.05, 0.06, nominal=0.06)])
    problem = qs.Problem(name="lag-and-mode", plant=plant, specs=[qs.Spec.stability(1e6)],
                         design_omega=[0.1, 10.0], verification=COARSE)
    report = qs.verify(problem, qs.Design(qs.ZPK(k)), time_domain=False)
    assert report.n_unstable == 0 and report.certified_on_samples
    poles = report.box.poles
    assert not poles.stable and not report.certified
    assert poles.sampled_max_real < 0 < poles.max_real
    assert 0.93 < poles.parameters["wn"] < 1.08       # between the samples 0.9 and 1.3

    # oracle: numpy.roots of (s+1)(s² + 2ζωn s + ωn²) + K ωn², written out
    oracle, at = -math.inf, None
    for wn, zeta in itertools.product(np.linspace(0.5, 1.7, 1201), np.linspace(0.05, 0.06, 6)):
        char = [1.0, 1 + 2 * zeta * wn, 2 * zeta * wn + wn ** 2, wn ** 2 * (1 + k)]
        re = float(np.max(np.roots(char).real))
        if re > oracle:
            oracle, at = re, (wn, zeta)
    assert oracle > 0
    assert poles.max_real == pytest.approx(oracle, rel=1e-3)
    assert poles.parameters["wn"] == pytest.approx(at[0], abs=2e-3)
    assert poles.parameters["zeta"] == pytest.approx(at[1], abs=1e-9)
    assert poles.pole.real == pytest.approx(poles.max_real)


@pytest.fixture(scope="module")
def toolbox1():
    problem = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    h = problem.hand_design("manual")
    design = qs.Design(h.controller, h.prefilter, problem=problem.name, name=h.name)
    return problem, design, qs.verify(problem, design, time_domain=False)


def test_design_with_margin_stays_certified(toolbox1):
    """The toolbox manual's example 1 design holds with margin (stability -0.34 dB):
    the box finds nothing beyond its samples and the certificate stands."""
    _, _, report = toolbox1
    assert report.certified and report.certified_on_samples and report.box.held
    for c in report.box.specs:
        sampled = report.check(c.spec).worst_excess_db
        assert sampled - 1e-9 <= c.excess_db <= report.box.tolerance_db
        assert c.excess_db - sampled < 0.01
    assert report.box.spec("stability").excess_db == pytest.approx(-0.34, abs=0.05)
    assert report.box.poles.stable and report.box.poles.max_real < -1.0


def test_design_json_and_report_carry_the_box(toolbox1, tmp_path):
    problem, design, report = toolbox1
    data = design.to_dict(report)
    assert data["certified"] is True and data["certified_on_samples"] is True
    entries = data["box_worst_case"]
    assert [e["spec"] for e in entries] == [c["spec"] for c in data["checks"]]
    for e in entries:
        assert {"excess_db", "omega", "parameters", "held", "sampled_excess_db",
                "evaluations"} <= set(e)
        assert set(e["parameters"]) == {"k", "a", "b"}
    assert data["box_search"]["held"] is True
    assert data["box_search"]["closed_loop_poles"]["max_real_part"] < 0
    path = tmp_path / "design.json"
    design.save(path, report)
    back = qs.load_design(path)
    # a check without the box search must not keep the old box result
    no_box = qs.verify(problem, back, time_domain=False, box_search=False)
    again = json.loads(json.dumps(back.to_dict(no_box)))
    assert "box_worst_case" not in again and "box_search" not in again
    md = markdown_report(problem, design, report)
    assert "## Worst case over the parameter box" in md
    assert "Nothing found over the box exceeds a bound" in md


def test_report_says_where_the_box_exceeds(notch_report):
    problem, report = notch_report
    md = markdown_report(problem, qs.Design(qs.ZPK(1.0), name="G = 1"), report)
    section = md.split("## Worst case over the parameter box")[1].split("\n## ")[0]
    assert "**The box search found what the samples did not show**" in section
    assert "| stability |" in section and "**no**" in section
    assert "NOT CERTIFIED" in md


# -- rigorous mode -------------------------------------------------------------------------

def test_interval_enclosures_hold_at_every_sample():
    """Interval extensions (the FIP plant: five parameters and five let names) enclose
    the exact values at random points of random sub-boxes and frequency intervals."""
    from qftsynth.analysis.interval import (
        Interval,
        plant_coefficient_intervals,
        polyval_box,
        zpk_box,
        zpk_magnitude_range,
    )

    rng = np.random.default_rng(7)
    problem = qs.load_spec(EXAMPLES / "fip_paper.toml")
    plant = problem.plant
    p_min = np.array([p.min for p in plant.parameters])
    p_max = np.array([p.max for p in plant.parameters])
    n = 40
    a, b = (p_min + rng.random((2, n, p_min.size)) * (p_max - p_min))
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    w_lo = 10 ** rng.uniform(-1, 3.5, n)
    w_hi = w_lo * 10 ** rng.uniform(0, 0.5, n)
    num, den, _ = plant_coefficient_intervals(plant, lo, hi)
    pn, pd = polyval_box(num, w_lo, w_hi), polyval_box(den, w_lo, w_hi)
    g = problem.hand_design("paper_pid").controller
    gn, gd = zpk_box(g, w_lo, w_hi)
    g_min, g_max = zpk_magnitude_range(g, w_lo, w_hi)
    for _ in range(100):
        x = lo + rng.random(lo.shape) * (hi - lo)
        w = w_lo + rng.random(n) * (w_hi - w_lo)
        s = 1j * w
        n_x, d_x = plant.polynomials(x)
        for box, coeffs in ((pn, n_x), (pd, d_x)):
            v = sum(coeffs[:, i] * s ** (coeffs.shape[1] - 1 - i) for i in range(coeffs.shape[1]))
            assert np.all(box.re.contains(v.real) & box.im.contains(v.imag))
        gnv, gdv = g.num_den_at(s)
        assert np.all(gn.re.contains(gnv.real) & gn.im.contains(gnv.imag))
        assert np.all(gd.re.contains(gdv.real) & gd.im.contains(gdv.imag))
        assert np.all((g_min <= np.abs(g(s))) & (np.abs(g(s)) <= g_max))
    # the elementary functions, powers and quotients on intervals that straddle 0
    x = Interval(np.array([-2.0, -0.5, 0.1, 1.0]), np.array([-1.0, 0.5, 0.2, 7.0]))
    pos = Interval(np.array([0.1, 0.5, 2.0, 3.0]), np.array([0.2, 1.0, 2.5, 30.0]))
    two, half = Interval.point(2.0), Interval.point(0.5)
    cases = [(x * x, lambda v, q: v * v), (x.power(two), lambda v, q: v ** 2),
             (x.power(Interval.point(3.0)), lambda v, q: v ** 3), (x.cos(), lambda v, q: np.cos(v)),
             (x.sin(), lambda v, q: np.sin(v)), (x.absolute(), lambda v, q: np.abs(v)),
             (x / pos, lambda v, q: v / q), (pos.power(half), lambda v, q: np.sqrt(q)),
             (pos.power(x), lambda v, q: q ** v),
             (pos.monotone(np.log, domain_lo=0.0), lambda v, q: np.log(q)),
             (x - pos, lambda v, q: v - q)]
    for _ in range(200):
        v = x.lo + rng.random(4) * (x.hi - x.lo)
        q = pos.lo + rng.random(4) * (pos.hi - pos.lo)
        for enclosure, fn in cases:
            assert np.all(enclosure.contains(fn(v, q)))


@pytest.mark.parametrize("scale, proof", [(3.0, "proven"), (1.0, "counterexample")])
def test_rigorous_mode_proves_or_refutes_the_notch(scale, proof):
    """The notch case with the bound scaled: 3x holds everywhere (by about 2.65 dB) and
    the interval bounds prove it, with an upper bound no lower than brute force finds;
    1x is refuted."""
    w = qs.ZPK(scale * _notch_weight().gain, _notch_weight().zeros, _notch_weight().poles)
    problem = qs.Problem(name="notch", plant=_resonant_plant(), specs=[qs.Spec("stability", w)],
                         design_omega=[0.5, 5.0], verification=COARSE)
    report = qs.verify(problem, qs.Design(qs.ZPK(1.0)), time_domain=False,
                       box_options=BoxSearchOptions(rigorous=True))
    c = report.box.spec("stability")
    assert c.proof == proof
    assert report.box.poles.proof == "proven"      # s² + 2ζωn s + 2ωn²: always stable
    if proof == "counterexample":
        assert not report.certified and not report.box.proven
        return
    assert report.certified and report.box.proven
    omega = report.omega

    def excess(wn, zeta, w):
        return 20 * np.log10(_closed_loop_t(wn, zeta, w) / (scale * _notch_mag(w)))

    axes = [np.linspace(*WN, 101), np.linspace(*ZETA, 5),
            np.logspace(np.log10(omega.min()), np.log10(omega.max()), 6001)]
    oracle, _ = _brute_force_max(excess, axes, [0.02, 0.005, 0.005 * W0], [101, 11, 201])
    assert oracle < 0
    assert oracle <= c.upper_bound_db <= report.box.tolerance_db
    assert c.excess_db == pytest.approx(oracle, abs=1e-3)
    assert c.boxes > 0


def test_kharitonov_interval_polynomials():
    """s³ + a s² + b s + c is Hurwitz iff a, b, c > 0 and a·b > c (Routh)."""
    from qftsynth.analysis.interval import Interval
    from qftsynth.analysis.rigorous import kharitonov_stable

    def cubic(c_hi):
        one = Interval.point(np.ones(2))
        ab = Interval(np.array([1.0, 1.0]), np.array([2.0, 2.0]))
        return [one, ab, ab, Interval(np.array([0.5, 0.5]), np.array(c_hi))]

    # a·b ≥ 1 > 0.9: all stable; c up to 1.5 includes a = b = 1, c = 1.5: unstable
    assert kharitonov_stable(cubic([0.9, 1.5])).tolist() == [True, False]


@pytest.mark.parametrize("gain, proof", [(0.15, "proven"), (0.2105, "counterexample")])
def test_rigorous_mode_on_the_closed_loop_poles(gain, proof):
    """The lag-and-mode plant: K = 0.15 < 4ζ + 4ζ² = 0.21 keeps every closed loop
    stable (Routh), proven over the box; K = 0.2105 does not, refuted."""
    plant = qs.ExpressionPlant(["wn**2"], ["1", "1 + 2*zeta*wn", "2*zeta*wn + wn**2", "wn**2"],
                               [qs.Parameter("wn", 0.5, 1.7, nominal=0.5),
                                qs.Parameter("zeta", 0.05, 0.06, nominal=0.06)])
    problem = qs.Problem(name="lag-and-mode", plant=plant, specs=[qs.Spec.stability(1e6)],
                         design_omega=[0.1, 10.0], verification=COARSE)
    # one start, one iteration: the local search alone does not settle it
    opts = BoxSearchOptions(rigorous=True, starts=1, max_iterations=1)
    poles = qs.verify(problem, qs.Design(qs.ZPK(gain)), time_domain=False,
                      box_options=opts).box.poles
    assert poles.proof == proof
    assert poles.stable == (proof == "proven")
    if proof == "counterexample":
        assert poles.max_real > 0 and 0.93 < poles.parameters["wn"] < 1.08
    else:
        assert poles.boxes > 0


def test_rigorous_mode_needs_expressions(notch_report):
    plant = qs.CallablePlant(_resonant_tf, _resonant_parameters())
    problem = qs.Problem(name="notch", plant=plant, specs=[qs.Spec.stability(100.0)],
                         design_omega=[0.5, 5.0], verification=COARSE)
    box = qs.verify(problem, qs.Design(qs.ZPK(1.0)), time_domain=False,
                    box_options=BoxSearchOptions(rigorous=True)).box
    assert box.spec("stability").proof == "unavailable" and not box.proven


def test_counterexamples_name_the_plants_to_add(notch_report):
    problem, report = notch_report
    found = report.box.counterexamples()
    assert found and all(name == "stability" for name, _ in found)
    name, worst = found[0]
    assert worst.value == report.box.spec("stability").excess_db
    assert set(worst.parameters) == set(problem.plant.names)
    # the plant and frequency found, verified as a sample, fail the sampled check too
    row = np.array([[worst.parameters[k] for k in problem.plant.names]])
    again = qs.verify(problem, qs.Design(qs.ZPK(1.0)), values=row, omega=[worst.omega],
                      time_domain=False)
    assert again.box is None
    assert again.check("stability").worst_excess_db == pytest.approx(worst.value, abs=1e-9)
