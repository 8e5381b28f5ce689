"""A multi-loop synthesis with tracking (qftsynth.synthesis.multiloop): each tracked
loop's prefilter is fitted on its equivalent plant with every other loop closed,
where t_ii = q·g_i/(1 + q·g_i) exactly, and the design (both prefilters in
design.json) is certified by the multi-loop check on T·F itself."""

from __future__ import annotations

from ml_util import FAST, small_spec

import qftsynth as qs
from qftsynth.analysis.multiloop import verify_multiloop

_TRACKING = small_spec("small2x2-tracking", '[[["a"], ["0.1"]], [["0.2"], ["2"]]]',
                       extra="""[[specs]]
type = "tracking"
upper = { num = [1.5], den = [1, 1] }
lower = { num = [0.5], den = [1, 2, 1] }
band = [0.0, 1.0]
""")


def test_tracking_loops_get_their_prefilters_and_certify(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(_TRACKING)
    problem = qs.load_spec(path)
    result = qs.run_synthesis(problem, options=FAST)
    assert result.certified, result.diagnosis
    assert result.design.prefilters is not None and len(result.design.prefilters) == 2
    report = verify_multiloop(problem, result.design, time_domain=False)
    assert report.certified
    assert {c.spec for c in report.checks} >= {"tracking tf11", "tracking tf22"}
    data = result.design.to_dict(result.report)
    assert len(data["prefilters"]) == 2
