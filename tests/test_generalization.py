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
