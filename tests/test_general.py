"""General closed-loop specs |(A + B·G)/(C + D·G)| <= |W| and margins specs.

References used here, each independent of the code under test:
- the general bound against a brute-force evaluation: A..D computed with
  numpy.polyval from the parameter values, P0 likewise, the ratio evaluated
  directly for every template plant on a (phase, magnitude) grid of L0;
- a general spec written to be a stability (A=0, B=P, C=1, D=P) or an output
  disturbance spec (A=1, B=0, C=1, D=P): the existing spec types' kernels;
- margins: python-control's ``stability_margins`` (its polynomial method) on the
  same loops;
- a synthesized design's margins: python-control again, on every verified plant.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.model.design import hand_design
from qftsynth.model.general import FamilyTF
from qftsynth.model.margins import loop_margins, m_circle_equivalent, margin_disc
from qftsynth.model.plant import ExpressionPlant, Parameter

BASE = """
name = "general-test"
[plant]
num = ["k"]
den = [1, "a", 0]
[plant.let]
ka = "k*a"
[plant.parameters]
k = { nominal = 1.0, min = 1.0, max = 3.0 }
a = { nominal = 2.0, min = 1.0, max = 10.0 }
[templates]
points = 3
[frequencies]
design = [0.5, 2, 8]
check = { min = 0.01, max = 100.0, points = 300 }
[verification]
points = 4
random = 20
SPECS
[controller]
real_zeros = 1
real_poles = 1
[[hand_designs]]
name = "lead"
controller = { gain = 50.0, zeros = [-1.0], poles = [-20.0] }
"""


def _load(specs: str) -> qs.Problem:
    return qs.loads_spec(BASE.replace("SPECS", specs), file="general-test.toml")


# -- the general bound against brute force ------------------------------------------------

_GENERAL = """
[[specs]]
type = "general"
A = { num = ["a"], den = [1, "k"] }
B = { gain = "0.3*ka", zeros = [-2], poles = [-5] }
C = "1 + k/10"
D = { num = ["k"], den = [1, "a", 0] }
bound = { num = [1, 1], den = [1, 4] }
"""


def _direct_terms(k, a, s):
    """A..D of _GENERAL written out, from the parameter values."""
    A = a / (s + k)
    B = 0.3 * k * a * (s + 2) / (s + 5)
    C = (1 + k / 10) * np.ones_like(s)
    D = k / (s * s + a * s)
    return A, B, C, D


def test_general_bound_matches_brute_force():
    problem = _load(_GENERAL)
    tpl = qs.templates(problem)
    bnd = qs.bounds(problem, tpl, n_phase=72, k_max=6)
    vals = tpl.parameters
    k, a = vals[:, 0], vals[:, 1]
    k0, a0 = problem.plant.nominal_values()
    mags_db = np.linspace(-60, 60, 481)
    checked = 0
    for j, w in enumerate(bnd.omega):
        s = 1j * w
        p0 = k0 / np.polyval([1, a0, 0], s)
        A, B, C, D = _direct_terms(k[:, None], a[:, None], s)
        W = abs((s + 1) / (s + 4))
        for i, psi in enumerate(bnd.phase_deg):
            l0 = 10 ** (mags_db / 20) * np.exp(1j * np.radians(psi))
            g = l0[None, :] / p0
            ratio = np.abs((A + B * g) / (C + D * g))
            forbidden = np.any(ratio > W, axis=0)
            table = bnd.spec_forbidden[0, j, i]
            inside = np.zeros(mags_db.size, bool)
            near = np.zeros(mags_db.size, bool)
            for lo, hi in table:
                if np.isnan(lo):
                    continue
                inside |= (mags_db > lo) & (mags_db < hi)
                near |= (np.abs(mags_db - lo) < 1e-6) | (np.abs(mags_db - hi) < 1e-6)
            assert np.array_equal(inside[~near], forbidden[~near]), (w, psi)
            checked += int(np.sum(~near))
    assert checked > 100_000
    # the bound is not trivial: some phases forbid something, some allow something
    assert np.any(~np.isnan(bnd.spec_forbidden[0, ..., 0]))


def test_general_terms_evaluated_per_sample():
    """A..D are evaluated with each sample's parameters (and lets)."""
    problem = _load(_GENERAL)
    spec = problem.specs[0]
    rows = np.array([[1.0, 1.0], [3.0, 10.0], [2.0, 4.0]])
    w = np.array([0.3, 3.0])
    resp = problem.plant.response(rows, w)
    got = spec.terms.at(problem.plant, rows, w, resp.num / resp.den)
    want = _direct_terms(rows[:, :1], rows[:, 1:], 1j * w[None, :])
    for g_, w_ in zip(got, want, strict=True):
        np.testing.assert_allclose(g_, w_, rtol=1e-13)


# -- a general spec identical to an existing type -----------------------------------------

@pytest.mark.parametrize("kind, general", [
    ("stability", 'A = 0\nB = { num = ["k"], den = [1, "a", 0] }\nC = 1\n'
                  'D = { num = ["k"], den = [1, "a", 0] }\nbound = 1.3\n'),
    ("output_disturbance", 'A = 1\nB = 0\nC = 1\nD = { num = ["k"], den = [1, "a", 0] }\n'
                           "bound = { num = [0.5, 0], den = [1, 1] }\nband = [0.0, 5.0]\n"),
])
def test_general_reproduces_existing_type(kind, general):
    bound = {"stability": "bound = 1.3\n",
             "output_disturbance": "bound = { num = [0.5, 0], den = [1, 1] }\n"
                                   "band = [0.0, 5.0]\n"}[kind]
    problem = _load(f'[[specs]]\ntype = "{kind}"\n{bound}\n[[specs]]\ntype = "general"\n'
                    f"{general}")
    tpl = qs.templates(problem)
    for pairs in ("none", "all"):
        bnd = qs.bounds(problem, tpl, pairs=pairs)
        a, b = bnd.spec_forbidden[0], bnd.spec_forbidden[1]
        assert np.array_equal(np.isnan(a), np.isnan(b))
        fin = np.isfinite(a)
        assert np.array_equal(fin, np.isfinite(b))
        np.testing.assert_allclose(a[fin], b[fin], atol=1e-7)
    for name in ("lead",):
        design = hand_design(problem, problem.hand_design(name))
        rep = qs.verify(problem, design, box_search=False)
        c0, c1 = rep.checks
        assert c0.passed == c1.passed
        assert c0.worst_excess_db == pytest.approx(c1.worst_excess_db, abs=1e-9)
        np.testing.assert_allclose(np.where(np.isfinite(c0.excess_by_frequency),
                                            c0.excess_by_frequency, 0),
                                   np.where(np.isfinite(c1.excess_by_frequency),
                                            c1.excess_by_frequency, 0), atol=1e-9)


# -- margins ------------------------------------------------------------------------------

def test_margin_disc_guarantees_the_margins():
    """The disc |L + c| < r holds [-g, -1/g] and the arc within PM of -1 (boundary
    points computed directly), and the M-circle equivalent is the textbook one."""
    for gm, pm in ((6.0, 40.0), (6.0, None), (None, 45.0), (12.0, 30.0), (3.0, 70.0)):
        c, r = margin_disc(gm, pm)
        if gm is not None:
            g = 10 ** (gm / 20)
            assert abs(-g + c) <= r + 1e-12 and abs(-1 / g + c) <= r + 1e-12
        if pm is not None:
            z = -np.exp(1j * np.radians(pm))
            assert abs(z + c) <= r + 1e-12
        assert c > r  # L = 0 (high frequency) is allowed
    # Åström & Murray, Feedback Systems §9.3: M = 1/(2 sin(PM/2)) for the phase margin
    assert m_circle_equivalent(None, 40.0) == pytest.approx(1 / (2 * math.sin(math.radians(20))))
    assert m_circle_equivalent(6.0, None) == pytest.approx(1 / (10 ** 0.3 - 1))


def _family(num, den, params):
    return ExpressionPlant(num, den, [Parameter(k, lo, hi) for k, (lo, hi) in params.items()])


_LOOPS = [
    # (plant num, den, parameter box, controller): ordinary, no -180 crossing,
    # no gain crossover, conditionally stable (crosses -180 above 0 dB)
    (["k"], ["1", "a + b", "a*b"], {"k": (1, 10), "a": (1, 5), "b": (20, 30)},
     qs.ZPK(379 * 247 ** 2 / 42, [-42.0], [-123.5 + 213.9j, -123.5 - 213.9j])),
    (["k"], ["1", "a", "0"], {"k": (1, 3), "a": (1, 2)}, qs.ZPK.constant(2.0)),
    (["k"], ["1", "3*a", "3*a**2", "a**3"], {"k": (0.2, 0.6), "a": (1, 1.5)},
     qs.ZPK.constant(1.0)),
    (["k", "2*k", "k"], ["1", "0", "0", "0"], {"k": (0.5, 3)}, qs.ZPK.constant(1.0)),
    (["k"], ["1", "2", "1", "0"], {"k": (0.5, 4)}, qs.ZPK(3.0, [-0.5], [-5.0])),
]


@pytest.mark.parametrize("case", range(len(_LOOPS)))
def test_loop_margins_match_python_control(case):
    num, den, params, g = _LOOPS[case]
    plant = _family(num, den, params)
    problem = qs.Problem("m", plant, (qs.Spec.margins(6.0, 40.0),), np.array([1.0]))
    rng = np.random.default_rng(case)
    lo = np.array([v[0] for v in params.values()])
    hi = np.array([v[1] for v in params.values()])
    rows = lo + rng.random((12, lo.size)) * (hi - lo)
    omega = np.logspace(-3, 4, 3000)
    resp = plant.response(rows, omega)
    lm = loop_margins(problem, g, rows, omega, resp.num / resp.den * g.freqresp(omega)[None, :])
    for i, row in enumerate(rows):
        gm, pm, _, wpc, wgc, _ = control.stability_margins(plant.lti(row[None, :]) *
                                                           g.to_control())
        want_gm = 20 * np.log10(gm) if np.isfinite(gm) else np.inf
        if np.isinf(want_gm):
            assert np.isinf(lm.gain_margin_db[i])
        else:
            assert lm.gain_margin_db[i] == pytest.approx(want_gm, abs=1e-6)
            assert lm.gain_omega[i] == pytest.approx(wpc, rel=1e-6)
        if np.isinf(pm):
            assert np.isinf(lm.phase_margin_deg[i])
        else:
            assert lm.phase_margin_deg[i] == pytest.approx(pm, abs=1e-6)
            assert lm.phase_omega[i] == pytest.approx(wgc, rel=1e-6)


def test_margins_check_row_is_the_family_worst():
    """verify's margins row: the worst over the verified plants of python-control's
    margins; design.json keys present."""
    num, den, params, g = _LOOPS[0]
    problem = qs.loads_spec("""
name = "tb1-margins"
[plant]
num = ["k"]
den = ["1", "a + b", "a*b"]
[plant.parameters]
k = { nominal = 1.0, min = 1.0, max = 10.0 }
a = { nominal = 1.0, min = 1.0, max = 5.0 }
b = { nominal = 20.0, min = 20.0, max = 30.0 }
[frequencies]
design = [0.1, 5, 10, 100]
[verification]
points = 3
random = 10
[[specs]]
type = "margins"
gain_margin_db = 6.0
phase_margin_deg = 60.0
""")
    design = qs.Design.from_tf(g.to_control(), name="manual")
    rep = qs.verify(problem, design, box_search=False)
    gms, pms = [], []
    for row in rep.parameters:
        gm, pm, *_ = control.stability_margins(problem.plant.lti(row[None, :]) *
                                               g.to_control())
        gms.append(abs(20 * np.log10(gm)))
        pms.append(pm)
    c = rep.checks[0]
    assert c.margins["worst_gain_margin_db"] == pytest.approx(min(gms), abs=1e-6)
    assert c.margins["worst_phase_margin_deg"] == pytest.approx(min(pms), abs=1e-6)
    # PM 60 is not met (python-control's worst PM is below it): the row fails
    assert min(pms) < 60 and not c.passed and not rep.certified
    assert c.margins["phase_margin_shortfall_deg"] == pytest.approx(60 - min(pms), abs=1e-6)
    d = c.to_dict()
    for key in ("worst_gain_margin_db", "worst_phase_margin_deg", "gain_margin_shortfall_db",
                "phase_margin_shortfall_deg", "synthesis_disc"):
        assert key in d


def test_synthesized_margins_design_holds_by_python_control():
    problem = _load('[[specs]]\ntype = "margins"\ngain_margin_db = 8.0\n'
                    "phase_margin_deg = 45.0\n\n[[specs]]\ntype = \"output_disturbance\"\n"
                    "bound = 0.2\nband = [0.0, 0.2]\n")
    # (no time limit: on a busy machine 60 s cut the polish short; the result is the
    # same on any machine only without one)
    result = qs.run_synthesis(problem, options=qs.SynthOptions(n_jobs=1, time_limit=None),
                              progress=print)
    rep = result.report
    assert rep.certified, rep.table()
    g = result.design.controller
    for row in rep.parameters:
        gm, pm, *_ = control.stability_margins(problem.plant.lti(row[None, :]) * g)
        assert abs(20 * np.log10(gm)) >= 8.0 - 1e-3
        assert pm >= 45.0 - 1e-3


# -- API ----------------------------------------------------------------------------------

def test_api_constructors():
    plant = _family(["k"], ["1", "a", "0"], {"k": (1, 3), "a": (1, 2)})
    spec = qs.Spec.general(0, (["k"], [1, "a", 0]), 1, FamilyTF.the_plant(), 1.2)
    problem = qs.Problem("api", plant, (spec, qs.Spec.margins(phase_margin_deg=45.0)),
                         np.array([1.0, 3.0]))
    assert problem.specs[0].terms.bound and problem.specs[1].kind == "margins"
    with pytest.raises(qs.SpecError, match="unknown name 'q'"):
        qs.Problem("api", plant, (qs.Spec.general(0, "q", 1, 1, 1.2),), np.array([1.0]))
    with pytest.raises(qs.SpecError, match="C \\+ D·G is identically zero"):
        qs.Spec.general(1, 1, 0, 0, 1.0)
    with pytest.raises(qs.SpecError, match="needs gain_margin_db, phase_margin_deg"):
        qs.Spec.margins()
