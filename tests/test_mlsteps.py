"""Step targets of a multi-loop tracking spec on the multi-loop closed loop itself
(qftsynth.analysis.mlsteps): the user's targets decide the certificate, not the
band derived from them. The reference: python-control's own MIMO interconnection
(control.feedback of the plant's and controllers' state spaces) and its
control.step_response on the same time grid, with the figures computed here
by hand (overshoot over the final value, last exit from the settling band).
"""

from __future__ import annotations

import control
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.analysis.multiloop import verify_multiloop
from qftsynth.analysis.simulate import tracking_horizon
from qftsynth.lti.tf import ZPK
from qftsynth.model.design import MultiDesign

_SPEC = """
name = "small2x2-steps"
[plant]
num = [[["a"], ["0.1"]], [["0.2"], ["2"]]]
den = ["1", "1"]
[plant.parameters]
a = {{ min = 1.0, max = 2.0 }}
[frequencies]
design = [0.1, 1, 10]
[[specs]]
type = "output_disturbance"
name = "margin"
bound = 2.0
[[specs]]
type = "tracking"
name = "tracking"
step = {{ overshoot = {overshoot}, settling_time = {settling} }}
band = [0.0, 10.0]
[[controller]]
integrators = 1
real_poles = 1
[[controller]]
integrators = 1
real_poles = 1
"""

# g_i = k_i/(s (s/20 + 1)): lightly damped enough that the overshoot depends on a
G = (ZPK(15.0, [], [0.0, -20.0]), ZPK(8.0, [], [0.0, -20.0]))


def _problem(tmp_path, overshoot: float, settling: float):
    path = tmp_path / f"s{overshoot}_{settling}.toml"
    path.write_text(_SPEC.format(overshoot=overshoot, settling=settling))
    return qs.load_spec(path)


def _brute(a: float, loop: int, t: np.ndarray) -> tuple[float, float]:
    """(overshoot as a fraction of the final value, 2 % settling time) of y_loop to
    r_loop by python-control."""
    k = np.array([[a, 0.1], [0.2, 2.0]])
    plant = control.ss(-np.eye(2), k, np.eye(2), np.zeros((2, 2)))
    ctrl = control.append(*[control.ss(g.to_control()) for g in G])
    closed = control.feedback(plant * ctrl, np.eye(2))
    resp = control.step_response(closed, T=t, input=loop, output=loop)
    y = np.asarray(resp.outputs).reshape(-1)
    final = float(control.dcgain(closed)[loop, loop])
    out = np.flatnonzero(np.abs(y - final) > 0.02 * abs(final))
    settle = t[out[-1] + 1] if out.size and out[-1] + 1 < t.size else (np.inf if out.size
                                                                         else 0.0)
    return float(y.max() / final - 1.0), float(settle)


def test_step_rows_match_python_control(tmp_path):
    problem = _problem(tmp_path, 0.5, 50.0)
    design = MultiDesign(G)
    values = np.array([[1.0], [1.5], [2.0]])
    report = verify_multiloop(problem, design, values=values, time_domain=False)
    rows = {c.spec: c for c in report.step_checks}
    assert set(rows) == {f"tracking tf{i}{i}: {w}" for i in (1, 2)
                         for w in ("overshoot", "settling time", "final value")}
    spec = problem.specs[1]
    t = np.linspace(0.0, tracking_horizon(spec.spec, problem.design_omega), 2000)
    for loop in (0, 1):
        ref = [_brute(a, loop, t) for a in values[:, 0]]
        over = rows[f"tracking tf{loop + 1}{loop + 1}: overshoot"]
        assert over.value == pytest.approx(max(r[0] for r in ref), rel=1e-6, abs=1e-9)
        settle = rows[f"tracking tf{loop + 1}{loop + 1}: settling time"]
        # (the package interpolates the last exit between two samples; the brute
        # force takes the next sample)
        assert settle.value == pytest.approx(max(r[1] for r in ref), abs=2 * (t[1] - t[0]))
    assert report.certified  # 50 % and 50 s: loose
    assert "tracking tf11: overshoot" in report.table()
    d = report.to_dict()
    assert any(c["spec"] == "tracking tf22: overshoot" and c["target"] == 0.5
               for c in d["checks"])


def test_a_missed_target_fails_the_certificate_and_names_the_entry(tmp_path):
    loose = verify_multiloop(_problem(tmp_path, 0.5, 50.0), MultiDesign(G),
                             time_domain=False, box_search=False)
    over = max(c.value for c in loose.step_checks if c.kind == "step_overshoot")
    assert over > 0.01
    tight = verify_multiloop(_problem(tmp_path, round(over * 0.8, 4), 50.0), MultiDesign(G),
                             time_domain=False, box_search=False)
    assert not tight.certified
    failed = [c.spec for c in tight.step_checks if not c.passed]
    assert failed and all(": overshoot" in f for f in failed)
    # the derived band's rows are for information only: they do not decide
    assert all(c.informational for c in tight.checks if c.kind == "tracking")


def test_the_box_search_finds_at_least_the_sampled_worst(tmp_path):
    problem = _problem(tmp_path, 0.5, 50.0)
    sampled = verify_multiloop(problem, MultiDesign(G), time_domain=False, box_search=False)
    searched = verify_multiloop(problem, MultiDesign(G), time_domain=False, box_search=True)
    for a, b in zip(sampled.step_checks, searched.step_checks, strict=True):
        assert b.value >= a.value - 1e-12
    assert any("searched over the parameter box" in n for n in searched.notes)
