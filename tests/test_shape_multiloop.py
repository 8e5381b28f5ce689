"""``qftsynth shape`` of multi-loop problems (CONTRACT §8, §9) over the JSON API, on a
server started here on 127.0.0.1: a cascade (the QFT Toolbox's examples 7 and 8)
with one chart per loop and the other loop fixed, its check, synthesis and save
read back by ``qftsynth check``; a pre-compensated problem (Garcia-Sanz's heat
exchanger, method 2) with design.json's ``precompensator`` and
``controller_matrix``, the prefilter band and fit per tracked entry; two tabs on
different loops; and a malformed request of every route answered 400 (404, 405)
with nothing changed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from ml_util import FAST
from shape_util import running, write_tiny

from qftsynth.cli import main
from qftsynth.io.spec import load_spec
from qftsynth.model.design import MultiDesign, load_design
from qftsynth.shape.app import open_session

ROOT = Path(__file__).resolve().parents[1]
# the toolbox's examples 7 and 8 with fewer plants (the check in seconds)
CASCADE = (ROOT / "examples" / "toolbox_cascade.toml").read_text().replace(
    "points = 5", "points = 3").replace(
    "[cascade]", "[verification]\npoints = 3\nrandom = 20\n\n[cascade]")
# the heat exchanger by method 2 with fewer plants and check frequencies
HEAT = (ROOT / "examples" / "heat_exchanger_method2.toml").read_text().replace(
    "[frequencies]", "[verification]\npoints = 2\nrandom = 8\n\n[frequencies]\n"
    "check = { min = 0.0001, max = 10000.0, points = 300 }").replace(
    'method = "vertices"', 'method = "random"\npoints = 24')


def _spec(tmp_path: Path, text: str, name: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _quiet(spec: Path, out: Path, **kw):
    return open_session(str(spec), out=str(out), say=lambda s: None, **kw)


def test_cascade_one_chart_per_loop_check_save(tmp_path, capsys):
    spec = _spec(tmp_path, CASCADE, "cascade")
    out = tmp_path / "out"
    session = _quiet(spec, out)
    with running(session) as (_, api):
        st = api("GET", "/api/state")[1]
        # the inner loop first ([loops] order = [2, 1], example 7), g1 closed around it
        assert st["loops"]["labels"] == ["outer", "inner"] and st["loops"]["active"] == 2
        assert st["loops"]["cascade"] and "p_inner + g1·p_outer" in st["loops"]["plant"]
        assert st["khf_db_per_loop"] == pytest.approx([102.7976, 154.8073], abs=1e-3)
        assert st["nominal_stability"]["stable"] is True
        assert "stability#1 inner" in st["margins"]["specs"]
        g2 = st["elements"]["controller"]
        assert g2 == st["elements"]["controllers"][1]
        g2[0] = {"kind": "gain", "k": g2[0]["k"] * 2}
        code, st2 = api("PUT", "/api/design", {"elements": {"controller": g2},
                                               "version": st["version"]})
        assert code == 200
        assert st2["khf_db_per_loop"] == pytest.approx([102.7976, 154.8073 + 6.0206],
                                                       abs=1e-3)
        assert st2["margins"] != st["margins"]

        # the outer loop on the chart: g1 on q = g2·p_o/(1 + g2·p_i), g2 the current one
        code, st3 = api("POST", "/api/loop", {"loop": 1})
        assert code == 200 and st3["loops"]["active"] == 1 and st3["view"] > st2["view"]
        assert "g2·p_outer/(1 + g2·p_inner)" in st3["loops"]["plant"]
        chart = api("GET", "/api/chart")[1]
        w = np.array(chart["omega"])
        s = 1j * w
        g2s = _response(st3["design"]["controllers"][1], s)
        p_i, p_o = 1.0, 1.0 / ((s + 1.0) * (s + 20.0))  # the nominal k = 1, a = 1, b = 20
        q = g2s * p_o / (1 + g2s * p_i)
        np.testing.assert_allclose(np.array(chart["plant_re"]) + 1j * np.array(chart["plant_im"]),
                                   q, rtol=1e-9, atol=1e-14)

        # another tab still showing the inner loop: its change goes to the inner loop
        g2b = [{"kind": "gain", "k": g2[0]["k"] * 2}] + g2[1:]
        code, st4 = api("PUT", "/api/design", {"elements": {"controller": g2b, "loop": 2},
                                               "label": "tab B"})
        assert code == 200 and st4["loops"]["active"] == 1
        assert st4["elements"]["controllers"][1] == g2b
        assert st4["elements"]["controllers"][0] == st3["elements"]["controllers"][0]
        assert api("POST", "/api/preview", {"elements": {"controller": g2, "loop": 2}})[0] == 409

        # back to example 7: the check on the cascade itself, its figures
        api("POST", "/api/undo", {})
        st5 = api("POST", "/api/undo", {})[1]
        assert st5["history"]["position"] == 0
        assert api("POST", "/api/check", {})[0] == 202
        st6 = api.wait_idle(120)
        ch = st6["check"]
        assert ch["certified"] is True and "inner (outer open)" in ch["table"]
        assert "stability#2 outer" in ch["closed_loop"]
        row = ch["closed_loop"]["input_disturbance"]
        assert len(row["max_db"]) == len(ch["omega"]) and row["curves_db"]
        labels = [e["label"] for e in ch["steps"]["entries"]]
        assert labels == ["y_inner ← r", "y_outer ← r"]
        code, st7 = api("POST", "/api/save", {"name": "cascade"})
        assert code == 200 and st7["saved"]["certificate_included"]
        assert "controllers = [" in st7["saved"]["hand_design_toml"]
    saved = json.loads((out / "cascade.json").read_text())
    assert saved["certified"] is True and len(saved["controllers"]) == 2
    capsys.readouterr()
    assert main(["check", str(spec), "--design", str(out / "cascade.json")]) == 0
    printed = capsys.readouterr().out
    assert ch["table"].splitlines()[2] in printed and "CERTIFIED" in printed
    again = _quiet(spec, out)  # resumed: the history, and the loop on the chart
    assert again.history == session.history and again.active == 0


def _response(d: dict, s: np.ndarray) -> np.ndarray:
    """gain·Π(s − z)/Π(s − p) of a {gain, zeros, poles} dict."""
    out = np.full(s.shape, complex(d["gain"]))
    for r in d["zeros"]:
        out = out * (s - complex(*r))
    for r in d["poles"]:
        out = out / (s - complex(*r))
    return out


def test_cascade_synthesize_from_here(tmp_path):
    """The cascade synthesizer with the current design among its starts; its result
    an undoable step (a static inner controller: the synthesis in seconds)."""
    text = CASCADE.replace("[[controller]]                 # g2, the inner controller\n"
                           "real_poles = 2", "[[controller]]                 # g2, the inner "
                           "controller")
    spec = _spec(tmp_path, text, "static")
    session = _quiet(spec, tmp_path / "out", hand="example7")
    with running(session, time_limit=0, synth_options=FAST) as (_, api):
        st0 = api("GET", "/api/state")[1]
        assert api("POST", "/api/synthesize", {})[0] == 202
        st = api.wait_idle(240)
        assert st["last_job"]["error"] is None, st["last_job"]
        assert st["history"]["length"] == 2
        assert st["history"]["labels"][-1].startswith("synthesize from here")
        assert st["check"]["certified"] is True and st["check"]["version"] == st["version"]
        assert len(st["design"]["controllers"]) == 2
        back = api("POST", "/api/undo", {})[1]
        assert back["design"]["controllers"] == st0["design"]["controllers"]


def test_precompensator_design_band_fit_check(tmp_path, capsys):
    spec = _spec(tmp_path, HEAT, "heat")
    problem = load_spec(spec)
    out = tmp_path / "out"
    session = _quiet(spec, out)
    with running(session) as (_, api):
        st = api("GET", "/api/state")[1]
        d = st["design"]
        # design.json as synth writes it: diag(g), Gα and G = Gα·diag(g)
        h = problem.hand_designs[0]
        want = MultiDesign(h.controllers, h.prefilters, problem=problem.name,
                           precompensator=problem.precompensator).to_dict()
        for key in ("precompensator", "controller_matrix"):
            assert len(d[key]) == 2 and _close(d[key], want[key]), key
        assert st["problem"]["has_tracking"] and st["problem"]["prefilter_labels"] == \
            ["f1 (t11)", "f2 (t22)"]
        # loop 1 on the chart: its equivalent plant of the extended plant E = P0·Gα,
        # e11 − e12·e21·g2/(1 + e22·g2)
        chart = api("GET", "/api/chart")[1]
        w = np.array(chart["omega"])
        s = 1j * w
        k = {"k11": 7.0, "t11": 4.0, "k12": 9.0, "t12": 5.0, "k21": 3.0, "t21": 8.0,
             "k22": 5.0, "t22": 2.0}
        p = [[k[f"k{i}{j}"] / (k[f"t{i}{j}"] * s + 1) for j in (1, 2)] for i in (1, 2)]
        a = [[(1.24 * s + 0.16) / (s + 0.01), (-1.53 * s - 0.19) / (s + 0.01)],
             [(-0.18 * s - 0.10) / (s + 0.01), (1.24 * s + 0.16) / (s + 0.01)]]
        e = [[p[i][0] * a[0][j] + p[i][1] * a[1][j] for j in (0, 1)] for i in (0, 1)]
        g2 = 0.4 * (s / 0.1 + 1) / (s * (s / 40 + 1))
        q = e[0][0] - e[0][1] * e[1][0] * g2 / (1 + e[1][1] * g2)
        np.testing.assert_allclose(np.array(chart["plant_re"]) + 1j * np.array(chart["plant_im"]),
                                   q, rtol=1e-8)
        assert len(chart["prefilter_tracking"]) == 2

        bad = dict(d, precompensator=[[{"gain": 1}, {"gain": 0}], [{"gain": 0}, {"gain": 1}]])
        code, err = api("PUT", "/api/design", bad)
        assert code == 400 and err["key"] == "precompensator"
        code, err = api("PUT", "/api/design", dict(d, prefilters=d["prefilters"] * 2))
        assert code == 400 and err["key"] == "prefilters"
        code, err = api("PUT", "/api/design", {"elements": {"controller": st["elements"]
                                                            ["controller"], "prefilters": [[]]}})
        assert code == 400 and err["key"] == "elements.prefilters"
        assert api("GET", "/api/state")[1]["version"] == st["version"]
        # a design.json that synth writes is read back whole (its Gα the spec's)
        code, st1 = api("PUT", "/api/design", dict(d, controllers=d["controllers"][::-1]))
        assert code == 200 and st1["history"]["length"] == 2
        st1 = api("POST", "/api/undo", {})[1]

        # the band the loops leave for each prefilter, then f2 fitted in it
        assert api("POST", "/api/band", {})[0] == 202
        band = api.wait_idle(120)["band"]
        assert [e["label"] for e in band["entries"]] == ["f1 (t11)", "f2 (t22)"]
        for entry in band["entries"]:
            lo, hi = np.array(entry["lo_db"], float), np.array(entry["hi_db"], float)
            assert lo.size > 10 and np.nanmedian(hi - lo) > 0
        assert api("POST", "/api/fit_prefilter", {"entry": 3})[1]["key"] == "entry"
        assert api("POST", "/api/fit_prefilter", {"entry": 2})[0] == 202
        st2 = api.wait_idle(120)
        assert st2["last_job"]["error"] is None, st2["last_job"]
        assert st2["history"]["labels"][-1].startswith("fit f2")
        assert st2["design"]["prefilters"][0] == st1["design"]["prefilters"][0]
        assert st2["band"]["version"] == st2["version"]

        # the check on P with G = Gα·diag(g): its figures per entry
        assert api("POST", "/api/check", {})[0] == 202
        ch = api.wait_idle(120)["check"]
        assert "tracking tf22" in ch["closed_loop"] and "lower_db" in \
            ch["closed_loop"]["tracking tf22"]
        assert [e["label"] for e in ch["steps"]["entries"]] == \
            ["y1 ← r1", "y1 ← r2", "y2 ← r1", "y2 ← r2"]
        assert len(ch["steps"]["t"]) == len(ch["steps"]["entries"][0]["y"][0])
        code, st3 = api("POST", "/api/save", {"name": "heat"})
        assert code == 200 and "galpha = [[control.zpk(" in st3["saved"]["python_control"]
    saved = json.loads((out / "heat.json").read_text())
    assert _close(saved["precompensator"], want["precompensator"])
    assert len(saved["controller_matrix"]) == 2
    assert load_design(out / "heat.json").precompensator is not None
    capsys.readouterr()
    code = main(["check", str(spec), "--design", str(out / "heat.json")])
    printed = capsys.readouterr().out
    assert code == (0 if ch["certified"] else 1)
    assert "tracking     tf22" in printed and ch["table"].splitlines()[-9] in printed


def _close(a, b) -> bool:
    """Two matrices of {gain, zeros, poles} alike to 1e-9."""
    for ra, rb in zip(a, b, strict=True):
        for x, y in zip(ra, rb, strict=True):
            if not np.isclose(x["gain"], y["gain"], rtol=1e-9):
                return False
            for part in ("zeros", "poles"):
                u = sorted((complex(*r) for r in x[part]), key=lambda z: (z.real, z.imag))
                v = sorted((complex(*r) for r in y[part]), key=lambda z: (z.real, z.imag))
                if len(u) != len(v) or not np.allclose(u, v, rtol=1e-9):
                    return False
    return True


_BAD = [  # (method, path, body or raw bytes, status)
    ("PUT", "/api/design", b'{"controller": {"gain": NaN}}', 400),
    ("PUT", "/api/design", b'{"controller": {"gain": Infinity}}', 400),
    ("PUT", "/api/design", b"\xff\xfe", 400),
    ("PUT", "/api/design", b"[" * 100000, 400),
    ("PUT", "/api/design", b'"a string"', 400),
    ("PUT", "/api/design", [1, 2], 400),
    ("PUT", "/api/design", {"controller": {"gain": 1, "zeros": [[1, 2, 3]]}}, 400),
    ("PUT", "/api/design", {"controller": {"gain": 1, "zeros": "abc"}}, 400),
    ("PUT", "/api/design", {"elements": {"controller": "x"}}, 400),
    ("PUT", "/api/design", {"elements": {"controller": [{"kind": "complex_pole", "zeta": 0.5,
                                                         "omega": 1e200}]}}, 400),
    ("PUT", "/api/design", {"elements": {"controller": [], "loop": "2"}}, 400),
    ("PUT", "/api/design", {"label": 5, "elements": {"controller": []}}, 400),
    ("PUT", "/api/design", {"version": "a", "elements": {"controller": []}}, 400),
    ("PUT", "/api/undo", {}, 405),
    ("POST", "/api/undo", {"version": [1]}, 400),
    ("POST", "/api/redo", {"version": 1.5}, 400),
    ("POST", "/api/save", {"name": "../x"}, 400),
    ("POST", "/api/save", {"name": 5}, 400),
    ("POST", "/api/preview", {"elements": {"controller": [{"kind": "gain"}]}}, 400),
    ("POST", "/api/check", [1], 400),
    ("POST", "/api/cancel", "x", 400),
    ("POST", "/api/nothing", {}, 404),
    ("DELETE", "/api/design", None, 405),
    ("PATCH", "/api/design", None, 405),
]
_BAD_MULTI = [
    ("PUT", "/api/design", {"elements": {"controller": [], "loop": 7}}, 400),
    ("PUT", "/api/design", {"elements": {"controller": [], "prefilters": [[]]}}, 400),
    ("PUT", "/api/design", {"elements": {"controller": [], "prefilter": []}}, 400),
    ("PUT", "/api/design", {"controllers": [{"gain": 1}] * 2, "prefilters": {"a": 1}}, 400),
    ("PUT", "/api/design", {"controllers": [{"gain": 1}] * 2, "format": "x"}, 400),
    ("POST", "/api/loop", {"loop": None}, 400),
    ("POST", "/api/loop", {"loop": True}, 400),
]


@pytest.mark.parametrize("multi", [False, True])
def test_every_malformed_request_is_refused_and_changes_nothing(tmp_path, multi):
    if multi:
        session = _quiet(ROOT / "examples" / "qftex15.toml", tmp_path / "out")
    else:
        session = _quiet(write_tiny(tmp_path), tmp_path / "out", hand="start")
    before = json.loads(session.session_path.read_text())
    with running(session) as (server, api):
        st0 = api("GET", "/api/state")[1]
        for method, path, body, status in _BAD + (_BAD_MULTI if multi else []):
            raw = body if isinstance(body, bytes) else None
            code, err = api(method, path, None if raw else body, raw=raw)
            assert code == status, (method, path, body, err)
            assert isinstance(err.get("error"), str) and err["error"], err
            st = api("GET", "/api/state")[1]
            assert st["version"] == st0["version"] and st["history"] == st0["history"], \
                (method, path, body)
        # HEAD: 405 like the other methods not served, and no body (RFC 9110)
        import http.client

        host, port = server.server_address[:2]
        conn = http.client.HTTPConnection(host, port, timeout=10)
        conn.request("HEAD", "/api/state")
        resp = conn.getresponse()
        assert resp.status == 405 and resp.getheader("Allow") == "GET, PUT, POST"
        assert resp.read() == b""
        conn.close()
    assert json.loads(session.session_path.read_text())["history"] == before["history"]
