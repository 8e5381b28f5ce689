"""Synthesis beyond the shipped examples: a plant with an uncertain time delay.

The certificate comes from the independent dense verification (exact e^{-jωT}
in the frequency checks; Padé only for the closed-loop poles)."""

from __future__ import annotations

import qftsynth as qs

DELAY = """
name = "delay-first-order"
[plant]
num = ["k"]
den = ["tau", "1"]
delay = "T"
[plant.parameters]
k = { min = 1.0, max = 2.0 }
tau = { min = 1.0, max = 3.0 }
T = { min = 0.05, max = 0.1 }
[templates]
points = 4
[frequencies]
design = [0.1, 0.5, 1, 5]
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "output_disturbance"
bound = { num = [1, 0], den = [1, 1] }
band = [0.0, 0.5]
[controller]
integrators = 1
real_zeros = 1
real_poles = 1
"""


def test_uncertain_delay_is_certified():
    problem = qs.loads_spec(DELAY)
    result = qs.run_synthesis(problem, options=qs.SynthOptions(n_starts=6))
    assert result.certified, result.diagnosis
    report = qs.verify(problem, result.design, time_domain=False)
    assert report.certified
    # the synthesizer aims below every bound, not only within tolerance_db
    assert max(c.worst_excess_db for c in report.checks) <= 0.0
    assert any("Padé" in n for n in report.notes)


def test_failures_below_the_design_range_are_named_by_spread_not_by_f_equal_one():
    """The diagnosis of a dead end below the design frequencies names what G fails
    there. P = k/(s + 1), k in [1, 2], G = 1: below the plant's pole
    T(0) = k/(1 + k) spans 1/2 … 2/3, a spread of 20·log10(4/3) = 2.499 dB against the
    band's 20·log10(1.05/0.99) = 0.511 dB (by hand: 1.988 dB). The tracking check
    itself (F = 1 in G's check) is left out: G alone does not answer for it."""
    import numpy as np

    from qftsynth.synthesis.failures import failures_below

    plant = qs.ExpressionPlant(["k"], ["1", "1"], [qs.Parameter("k", 1.0, 2.0)])
    prob = qs.Problem(name="spread", plant=plant,
                      specs=[qs.Spec.tracking(1.05, 0.99, band=(0.0, 10.0))],
                      design_omega=[1.0, 10.0])
    rep = qs.verify(prob, qs.Design(qs.ZPK(1.0)), time_domain=False, box_search=False)
    text = failures_below(prob, rep, 0.1)
    assert text.startswith("tracking spread by +")
    value = float(text.split("by ")[1].split(" dB")[0])
    assert abs(value - (20 * np.log10(4 / 3) - 20 * np.log10(1.05 / 0.99))) < 0.01
    assert "tracking by" not in text
    assert failures_below(prob, rep, rep.omega.min()) == "by less than the tolerance"


def test_a_prefilter_that_misses_a_band_g_leaves_room_for_is_named():
    """P = k/(s + 1), k in [1, 2], G = 1000/s: |T| is within 0.01 dB of 1 over the
    band for every plant (the spread holds), so F = 1 meets the band [0.99, 1.05]
    and F = 0.5 cannot (|F·T| ≈ 0.5): the diagnosis names the prefilter, not G."""
    from qftsynth.synthesis.prefiltering import prefilter_misfit

    plant = qs.ExpressionPlant(["k"], ["1", "1"], [qs.Parameter("k", 1.0, 2.0)])
    prob = qs.Problem(name="misfit", plant=plant,
                      specs=[qs.Spec.tracking(1.05, 0.99, band=(0.0, 1.0))],
                      design_omega=[0.1, 1.0])
    g = qs.ZPK(1000.0, [], [0.0])
    held = qs.verify(prob, qs.Design(g, qs.ZPK(1.0)), time_domain=False, box_search=False)
    missed = qs.verify(prob, qs.Design(g, qs.ZPK(0.5)), time_domain=False, box_search=False)
    assert held.certified and not missed.certified
    assert missed.spread.worst_db <= 0.0
    assert prefilter_misfit(prob, held) == []
    (line,) = prefilter_misfit(prob, missed)
    assert "does not follow it" in line and "grown" in line
