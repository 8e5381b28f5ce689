"""A multi-loop synthesis with tracking (qftsynth.synthesis.multiloop): each tracked
loop's prefilter is fitted on its equivalent plant with every other loop closed,
where t_ii = q·g_i/(1 + q·g_i) exactly, and the design (both prefilters in
design.json) is certified by the multi-loop check on T·F itself."""

from __future__ import annotations

import qftsynth as qs
from qftsynth.analysis.multiloop import verify_multiloop
from qftsynth.synthesis.options import SynthOptions

# (no time limit: the result then does not depend on how busy the machine is)
_FAST = SynthOptions(time_limit=None, global_points=256, n_starts=1, hops=1, polish_rounds=2,
                     max_rounds=4, n_jobs=1)
_TRACKING = """
name = "small2x2-tracking"
[plant]
num = [[["a"], ["0.1"]], [["0.2"], ["2"]]]
den = ["1", "1"]
[plant.parameters]
a = { min = 1.0, max = 2.0 }
[templates]
points = 3
[verification]
points = 5
random = 20
[frequencies]
design = [0.1, 1, 10]
[[specs]]
type = "output_disturbance"
name = "margin"
bound = 2.0
[[specs]]
type = "output_disturbance"
name = "interaction"
entries = "off_diagonal"
bound = { num = [1, 0], den = [1, 1] }
band = [0.0, 1.0]
[[controller]]
integrators = 1
[[controller]]
integrators = 1
[[specs]]
type = "tracking"
upper = { num = [1.5], den = [1, 1] }
lower = { num = [0.5], den = [1, 2, 1] }
band = [0.0, 1.0]
"""


def test_tracking_loops_get_their_prefilters_and_certify(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(_TRACKING)
    problem = qs.load_spec(path)
    result = qs.run_synthesis(problem, options=_FAST)
    assert result.certified, result.diagnosis
    assert result.design.prefilters is not None and len(result.design.prefilters) == 2
    report = verify_multiloop(problem, result.design, time_domain=False)
    assert report.certified
    assert {c.spec for c in report.checks} >= {"tracking tf11", "tracking tf22"}
    data = result.design.to_dict(result.report)
    assert len(data["prefilters"]) == 2
