"""design.json round trip and validation (CONTRACT §2)."""

from __future__ import annotations

import json

import control
import numpy as np
import pytest

import qftsynth as qs


def test_round_trip(tmp_path):
    g = qs.ZPK(3.07e6, [-1.1], [-700.0, -20 + 35j, -20 - 35j])
    f = qs.ZPK(16.0, [], [-2.8 + 2.8566j, -2.8 - 2.8566j])
    d = qs.Design(g, f, problem="toolbox-2", name="x")
    path = tmp_path / "design.json"
    d.save(path)
    data = json.loads(path.read_text())
    assert data["format"] == "qftsynth.design/1"
    assert data["high_frequency_gain"] == pytest.approx(3.07e6)
    assert [-1.1, 0.0] in data["controller"]["zeros"]
    back = qs.load_design(path)
    w = np.logspace(-2, 3, 50)
    assert np.allclose(back.controller_zpk.freqresp(w), g.freqresp(w))
    assert np.allclose(back.prefilter_zpk.freqresp(w), f.freqresp(w))


def test_high_frequency_gain_is_limit():
    """khf = lim s^r G(s): check against python-control at a large s."""
    g = qs.ZPK(5.0, [-2.0], [-1.0, -3.0, -4.0])
    tf = g.to_control()
    s = 1e7j
    assert abs(s ** 2 * tf(s)) == pytest.approx(5.0, rel=1e-5)
    d = qs.Design(g)
    assert isinstance(d.controller, control.TransferFunction)
    assert d.prefilter is None


@pytest.mark.parametrize("content, key", [
    ("{", None),
    ('{"format": "other/1", "controller": {"gain": 1}}', "format"),
    ('{"format": "qftsynth.design/1"}', "controller"),
    ('{"format": "qftsynth.design/1", "controller": {"gain": "x"}}', "controller"),
    ('{"format": "qftsynth.design/1", "controller": {"gain": 1, "zeros": [[1]]}}', "controller"),
    ('{"format": "qftsynth.design/1", "controller": {"gain": 1, "poles": [[-1, 2]]}}',
     "controller"),
    ('{"format": "qftsynth.design/1", "controller": {"gain": 1, "pols": []}}', "controller"),
])
def test_bad_design_files(tmp_path, content, key):
    path = tmp_path / "d.json"
    path.write_text(content)
    with pytest.raises(qs.SpecError) as err:
        qs.load_design(path)
    assert str(path) in str(err.value)
    if key:
        assert key in str(err.value)
