"""Cascade synthesis outer first (qftsynth.synthesis.cascade; the QFT Toolbox's
example 8, Borghesani, Chait, Yaniv, QFT Toolbox User's Guide §5, qftex8.m): g1 on
p_outer/p_inner with the inner loop at infinite gain, g2 with g1 fixed, g1 again on
q = g2·p_o/(1 + g2·p_i); certified on the cascade itself (verify_multiloop), and
the loops reported in the order designed."""

from __future__ import annotations

from pathlib import Path

from ml_util import FAST

import qftsynth as qs
from qftsynth.analysis.multiloop import verify_multiloop
from qftsynth.synthesis.cascade import inner_with_outer_problem, outer_at_inf_problem

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
# examples 7 and 8 with fewer plants, a static inner controller, the outer loop first
_OUTER_FIRST = (EXAMPLES / "toolbox_cascade.toml").read_text().replace(
    "points = 5", "points = 3").replace(
    "[cascade]", "[verification]\npoints = 3\nrandom = 20\n\n[cascade]").replace(
    "[[controller]]                 # g2, the inner controller\nreal_poles = 2",
    "[[controller]]                 # g2, the inner controller").replace(
    "order = [2, 1]", "order = [1, 2]")


def test_outer_first_stages_and_synthesis(tmp_path):
    (tmp_path / "c.toml").write_text(_OUTER_FIRST)
    problem = qs.load_spec(tmp_path / "c.toml")
    first, lines = outer_at_inf_problem(problem, 1.0)
    assert first.plant.mode == "outer at inf" and any("left to the inner" in x
                                                      for x in lines)
    second, _ = inner_with_outer_problem(problem, qs.ZPK.constant(100.0), None)
    assert second.plant.mode == "inner with outer" and len(second.specs) == 4
    result = qs.run_synthesis(problem, options=FAST)
    assert result.method == "outer first" and result.loop_order == (0, 1)
    assert [lp.label for lp in result.loops] == ["outer", "inner"]
    assert result.certified, result.diagnosis
    assert verify_multiloop(problem, result.design, time_domain=False).certified
