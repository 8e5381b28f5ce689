"""``qftsynth shape``: the JSON API of CONTRACT §9 on a server started here on
127.0.0.1 (and stopped at the end), the session file, the saved files, the
command's bad input; the element forms against their transfer functions."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from shape_util import running, write_tiny

from qftsynth.analysis.verify import verify
from qftsynth.cli import main
from qftsynth.errors import SpecError
from qftsynth.io.spec import load_spec
from qftsynth.lti.tf import ZPK
from qftsynth.model.design import hand_design, load_design
from qftsynth.shape.app import open_session
from qftsynth.shape.elements import check_elements, elements_to_zpk, zpk_to_elements

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def tiny(tmp_path):
    spec = write_tiny(tmp_path)
    session = open_session(str(spec), hand="start", out=str(tmp_path / "out"),
                           say=lambda s: None)
    return spec, session


def _factor(el, w):
    """Each element's own formula at s = jω (the toolbox's normalized forms)."""
    s = 1j * w
    k = el["kind"]
    if k == "gain":
        return el["k"]
    if k == "real_zero":
        return 1 + s / el["omega"]
    if k == "real_pole":
        return 1 / (1 + s / el["omega"])
    if k in ("complex_zero", "complex_pole"):
        q = (s / el["omega"]) ** 2 + 2 * el["zeta"] * s / el["omega"] + 1
        return q if k == "complex_zero" else 1 / q
    if k == "lead_lag":
        sn = math.sin(math.radians(el["phase_deg"]))
        a = (1 + sn) / (1 - sn)
        return (1 + s * math.sqrt(a) / el["omega"]) / (1 + s / (el["omega"] * math.sqrt(a)))
    if k == "notch":
        w0 = el["omega"]
        return (s * s + 2 * el["zeta_zero"] * w0 * s + w0 ** 2) / \
            (s * s + 2 * el["zeta_pole"] * w0 * s + w0 ** 2)
    if k == "integrator":
        return s ** -el["order"]
    return s ** el["order"]


ELEMENTS = [{"kind": "gain", "k": -3.0}, {"kind": "real_zero", "omega": 2.0},
            {"kind": "real_pole", "omega": -3.0}, {"kind": "complex_pole", "zeta": 0.3,
                                                   "omega": 50.0},
            {"kind": "lead_lag", "phase_deg": 40.0, "omega": 10.0},
            {"kind": "lead_lag", "phase_deg": -25.0, "omega": 0.3},
            {"kind": "notch", "omega": 20.0, "zeta_zero": 0.05, "zeta_pole": 0.5},
            {"kind": "integrator", "order": 2.0}, {"kind": "differentiator", "order": 1.0}]


def test_elements_are_the_toolbox_forms_and_round_trip():
    w = np.logspace(-2, 3, 40)
    want = np.ones_like(w, complex)
    for el in ELEMENTS:
        want = want * _factor(el, w)
    g = elements_to_zpk(check_elements(ELEMENTS, "e", False))
    assert np.allclose(g.freqresp(w), want, rtol=1e-12)
    back = zpk_to_elements(g)
    assert np.allclose(elements_to_zpk(back).freqresp(w), want, rtol=1e-10)
    # in z: the matched map, unit DC gain per element; T/(z-1) for an integrator
    period = 1e-3
    gz = elements_to_zpk(ELEMENTS[:5], period)
    assert np.allclose(gz(np.array([1.0])), -3.0)
    z = np.exp(1j * w[:20] * period)
    assert np.allclose(elements_to_zpk(zpk_to_elements(gz, period), period)(z), gz(z),
                       rtol=1e-9)
    zz = ZPK(2.0, [-1.0, 0.5], [0.3, 0.2 + 0.1j, 0.2 - 0.1j, 1.0])
    els = zpk_to_elements(zz, 0.01)
    assert {"kind": "z_zero", "z": -1.0} in els
    assert np.allclose(elements_to_zpk(els, 0.01)(z), zz(z), rtol=1e-9)


@pytest.mark.parametrize("bad, key", [
    ([{"kind": "pole"}], "e[0].kind"),
    ([{"kind": "gain", "k": "1"}], "e[0].k"),
    ([{"kind": "gain", "k": 1, "x": 2}], "e[0]"),
    ([{"kind": "complex_pole", "zeta": 1.2, "omega": 3}], "e[0].zeta"),
    ([{"kind": "lead_lag", "phase_deg": 95, "omega": 3}], "e[0].phase_deg"),
    ([{"kind": "integrator", "order": 1.5}], "e[0].order"),
    ([{"kind": "z_zero", "z": -1}], "e[0].kind"),
    ({"kind": "gain"}, "e"),
])
def test_malformed_elements_name_the_key(bad, key):
    with pytest.raises(SpecError) as exc:
        check_elements(bad, "e", False)
    assert exc.value.key == key


def test_state_margins_and_a_bad_design_refused(tiny):
    spec, session = tiny
    with running(session) as (server, api):
        assert server.server_address[0] == "127.0.0.1"
        code, st = api("GET", "/api/state")
        assert code == 200
        assert {"problem", "design", "margins", "busy"} <= set(st)
        assert st["busy"] is None
        assert st["design"]["format"] == "qftsynth.design/1"
        assert st["design"]["controller"]["gain"] == pytest.approx(60.0)
        assert st["margins"]["omega"] == [0.5, 2.0, 20.0]
        assert set(st["margins"]["specs"]) == {"stability", "tracking"}
        assert st["nominal_stability"]["stable"] is True
        before = json.dumps(st["design"]), st["version"], st["margins"]
        for body, key in [({"controller": {"gain": "x", "zeros": [], "poles": []}},
                           "controller"),
                          ({"prefilter": None}, "controller"),
                          ({"controller": {"gain": 1, "zeros": [[1, 2]], "poles": []}},
                           "controller"),
                          ({"controllers": [{"gain": 1}]}, "controllers"),
                          ({"controller": {"gain": 1}, "format": "other/1"}, "format"),
                          ({"controller": {"gain": 1}, "sampling_period": 0.01},
                           "sampling_period"),
                          ({"elements": {"controller": [{"kind": "real_pole", "omega": 0}]}},
                           "elements.controller[0].omega"),
                          ({"elements": {"controller": [], "extra": []}}, "elements"),
                          ([1, 2], None)]:
            code, err = api("PUT", "/api/design", body)
            assert code == 400, body
            assert err["key"] == key and err["error"], (body, err)
            if key:
                assert key in err["error"]
        code, err = api("PUT", "/api/design", raw=b"{not json")
        assert code == 400 and "JSON" in err["error"]
        code, st = api("GET", "/api/state")
        assert (json.dumps(st["design"]), st["version"], st["margins"]) == before

        # a preview (the page's live margins while dragging) changes nothing
        code, pv = api("POST", "/api/preview", {"elements": {"controller": [
            {"kind": "gain", "k": 10.0}, {"kind": "real_zero", "omega": 2.0},
            {"kind": "real_pole", "omega": 40.0}]}})
        assert code == 200 and pv["margins"] != st["margins"]
        assert api("POST", "/api/preview", {"elements": {"controller": [{"kind": "x"}]}}
                   )[1]["key"] == "elements.controller[0].kind"
        assert api("GET", "/api/state")[1]["version"] == st["version"]

        # a changed design changes the margins; undo and redo walk the history
        new = {"controller": {"gain": 200.0, "zeros": [[-2.0, 0.0]], "poles": [[-40.0, 0.0]]},
               "prefilter": None}
        code, st2 = api("PUT", "/api/design", {**new, "version": st["version"]})
        assert code == 200
        assert st2["design"]["controller"]["gain"] == pytest.approx(200.0)
        assert st2["margins"] != st["margins"]
        lift = 20 * math.log10(200 / 60)
        # (the same design as the preview's: DC gain 200·2/40 = 10)
        got, want = st2["margins"]["specs"]["tracking"], pv["margins"]["specs"]["tracking"]
        assert got[:2] == pytest.approx(want[:2]) and got[2] is want[2] is None
        m0, m1 = st["margins"]["specs"]["tracking"][0], st2["margins"]["specs"]["tracking"][0]
        assert m1 != m0 and abs(m1 - m0) <= lift + 1e-6
        code, st3 = api("PUT", "/api/design", {**new, "version": st["version"]})
        assert code == 409  # made on a stale version: refused, nothing changed
        code, st3 = api("POST", "/api/undo", {})
        assert st3["design"]["controller"]["gain"] == pytest.approx(60.0)
        code, st4 = api("POST", "/api/redo", {})
        assert st4["design"]["controller"]["gain"] == pytest.approx(200.0)
        assert st4["history"]["length"] == 2


def test_two_tabs_on_one_version(tiny):
    """Two changes made on the same version: one lands, the other is refused."""
    _, session = tiny
    with running(session) as (_, api):
        v = api("GET", "/api/state")[1]["version"]
        codes = []

        def put(k):
            codes.append(api("PUT", "/api/design", {"elements": {"controller": [
                {"kind": "gain", "k": k}]}, "version": v})[0])

        threads = [threading.Thread(target=put, args=(k,)) for k in (2.0, 3.0)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(codes) == [200, 409]
        st = api("GET", "/api/state")[1]
        assert st["version"] == v + 1 and st["history"]["length"] == 2


def test_check_save_and_resume(tiny, tmp_path):
    spec, session = tiny
    out = tmp_path / "out"
    with running(session) as (_, api):
        code, st = api("POST", "/api/check", {})
        assert code == 202 and st["busy"]["task"] == "check"
        assert api("POST", "/api/check", {})[0] == 409  # one job at a time
        st = api.wait_idle()
        ch = st["check"]
        assert ch["version"] == st["version"]
        assert [c["spec"] for c in ch["checks"]][:2] == ["stability", "tracking"]
        assert "worst excess dB" in ch["table"]
        assert ch["closed_loop"]["stability"]["max_db"]
        code, err = api("POST", "/api/save", {"name": "../evil"})
        assert code == 400 and err["key"] == "name"
        code, st = api("POST", "/api/save", {"name": "mine"})
        assert code == 200
        files = st["saved"]["files"]
        assert all(Path(f).parent == out.resolve() for f in files.values())
        assert not (tmp_path / "evil.json").exists()
    # design.json is read by load_design and by `qftsynth check`, and PUT back as it is
    # (its certificate and other result keys read past)
    d = load_design(files["design_json"])
    with running(session) as (_, api):
        saved = json.loads(Path(files["design_json"]).read_text())
        saved["controller"]["gain"] = 61.0
        code, st = api("PUT", "/api/design", saved)
        assert code == 200 and st["design"]["controller"]["gain"] == pytest.approx(61.0)
        api("POST", "/api/undo", {})
    assert d.controller_zpk.gain == pytest.approx(60.0)
    assert json.loads(Path(files["design_json"]).read_text())["checks"]
    assert main(["check", str(spec), "--design", files["design_json"]]) in (0, 1)
    # the [[hand_designs]] entry is a hand design of the spec
    text = spec.read_text().replace('name = "start"', 'name = "other"')
    spec2 = tmp_path / "with_hand.toml"
    spec2.write_text(text + "\n" + Path(files["hand_design_toml"]).read_text())
    h = hand_design(load_spec(spec2), "mine")
    assert np.allclose(h.controller_zpk.freqresp([1.0, 10.0]),
                       d.controller_zpk.freqresp([1.0, 10.0]))
    # the python-control script builds the same G
    run = subprocess.run([sys.executable, "-c", Path(files["python_control"]).read_text()
                          + "\nimport numpy; print(abs(G(10j)))"], capture_output=True,
                         text=True, check=True)
    assert float(run.stdout) == pytest.approx(abs(d.controller_zpk.freqresp([10.0])[0]))
    # the session resumes where it was
    again = open_session(str(spec), out=str(out), say=lambda s: None)
    assert again.history == session.history and again.position == session.position
    assert again.state()["saved"]["files"] == files


def test_synthesize_cancel_and_result_undoable(tiny):
    _, session = tiny
    with running(session, time_limit=4.0) as (_, api):
        st0 = api("GET", "/api/state")[1]
        api("POST", "/api/synthesize", {})
        code, st = api("POST", "/api/cancel", {})
        assert code == 200
        st = api.wait_idle()
        assert st["last_job"]["error"] == "cancelled"
        assert st["version"] == st0["version"]
        code, st = api("POST", "/api/synthesize", {})
        assert code == 202 and st["busy"]["cancellable"]
        st = api.wait_idle(90)
        assert st["last_job"]["error"] is None, st["last_job"]
        assert st["history"]["length"] == 2
        assert st["history"]["labels"][1].startswith("synthesize from here")
        assert st["check"]["version"] == st["version"]
        st = api("POST", "/api/undo", {})[1]
        assert st["design"]["controller"] == st0["design"]["controller"]


def test_prefilter_band_and_fit(tiny):
    _, session = tiny
    with running(session) as (_, api):
        api("POST", "/api/band", {})
        st = api.wait_idle()
        band = st["band"]
        assert band["version"] == st["version"] and len(band["omega"]) > 10
        # (where G's spread exceeds the band, lo > hi: no F fits there)
        assert all(isinstance(x, float) for x in band["lo_db"] + band["hi_db"])
        api("POST", "/api/fit_prefilter", {})
        st = api.wait_idle()
        assert st["last_job"]["error"] is None, st["last_job"]
        f = st["elements"]["prefilter"]
        assert f and sum(e["kind"] == "real_pole" for e in f) + \
            2 * sum(e["kind"] == "complex_pole" for e in f) >= 2
        assert st["design"]["prefilter"] is not None


def test_loopback_only_and_static_files(tiny):
    _, session = tiny
    with running(session) as (server, api):
        code, _ = api("GET", "/api/state", headers={"Host": "evil.example:80"})
        assert code == 403
        # a page of another site posting here (its browser sends its Origin)
        code, _ = api("POST", "/api/save", {"name": "x"},
                      headers={"Origin": "http://evil.example"})
        assert code == 403 and not (session.out_dir / "x.json").exists()
        host = server.url.removeprefix("http://").rstrip("/")
        assert api("GET", "/api/state", headers={"Origin": f"http://{host}"})[0] == 200
        import urllib.request

        with urllib.request.urlopen(server.url) as r:
            page = r.read().decode()
        assert "/static/plotly.min.js" in page and "http" not in page.split("<body>")[1]
        with urllib.request.urlopen(server.url + "static/plotly.min.js") as r:
            assert r.status == 200 and len(r.read()) > 1_000_000
        assert api("GET", "/static/../session.py")[0] == 404


def test_sampled_problem_state(tmp_path):
    """A sampled-data problem: G in z, its z-plane roots kept through the elements."""
    session = open_session(str(ROOT / "examples" / "toolbox_2_digital.toml"),
                           out=str(tmp_path), say=lambda s: None)
    with running(session) as (_, api):
        st = api("GET", "/api/state")[1]
        assert st["problem"]["sampling_period"] == 0.001
        assert st["design"]["sampling_period"] == 0.001
        g = {"gain": 50.0, "zeros": [[-1.0, 0.0], [0.99, 0.0]], "poles": [[1.0, 0.0],
                                                                     [0.5, 0.2], [0.5, -0.2]]}
        code, st2 = api("PUT", "/api/design", {"controller": g, "sampling_period": 0.001})
        assert code == 200
        kinds = [e["kind"] for e in st2["elements"]["controller"]]
        assert "z_zero" in kinds and "integrator" in kinds and "complex_pole" in kinds
        got = st2["design"]["controller"]
        assert got["gain"] == pytest.approx(50.0)
        # (pytest.approx takes no nested lists: compare the sorted pairs as arrays)
        np.testing.assert_allclose(np.array(sorted(map(tuple, got["zeros"])), float),
                                   np.array(sorted(map(tuple, g["zeros"])), float),
                                   rtol=1e-6, atol=1e-12)
        assert st2["margins"] != st["margins"]
        code, err = api("PUT", "/api/design", {"controller": g, "sampling_period": None})
        assert code == 400 and err["key"] == "sampling_period"


def test_cli_bad_input_exits_2_before_serving(tmp_path, capsys):
    spec = write_tiny(tmp_path)
    assert main(["shape", str(tmp_path / "missing.toml"), "--no-browser"]) == 2
    assert main(["shape", str(spec), "--port", "70000", "--no-browser"]) == 2
    assert main(["shape", str(spec), "--hand", "nobody", "--no-browser",
                 "--out", str(tmp_path / "o")]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert main(["shape", str(spec), "--design", str(bad), "--no-browser",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and "Traceback" not in err
    assert main(["shape", str(ROOT / "examples" / "toolbox_cascade.toml"), "--no-browser",
                 "--hand", "nobody", "--out", str(tmp_path / "o")]) == 2
    assert main(["shape", str(ROOT / "examples" / "qftex15.toml"), "--no-browser",
                 "--design", str(tmp_path / "missing.json"), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


def test_multiloop_one_loop_on_the_chart(tmp_path):
    """A 2x2 problem (the QFT Toolbox's example 15): the design in the form of CONTRACT
    §8, one loop on the chart with the other closed, its margins following its own
    controller, another loop put on the chart, the §8 form PUT, saved and resumed."""
    spec = ROOT / "examples" / "qftex15.toml"
    session = open_session(str(spec), out=str(tmp_path), say=lambda s: None)
    with running(session) as (_, api):
        st = api("GET", "/api/state")[1]
        assert st["loops"]["active"] == 1 and st["loops"]["labels"] == ["loop 1", "loop 2"]
        assert len(st["design"]["controllers"]) == 2 and "controller" not in st["design"]
        assert st["nominal_stability"]["stable"] is True
        assert st["khf_db_per_loop"] == pytest.approx([126.2486, 115.6879], abs=1e-3)
        g1 = st["elements"]["controller"]
        g1[0] = {"kind": "gain", "k": g1[0]["k"] * 2}
        code, st2 = api("PUT", "/api/design", {"elements": {"controller": g1},
                                               "version": st["version"]})
        assert code == 200
        assert st2["khf_db_per_loop"][0] == pytest.approx(126.2486 + 6.0206, abs=1e-3)
        assert st2["khf_db_per_loop"][1] == pytest.approx(115.6879, abs=1e-3)
        assert st2["margins"] != st["margins"]
        view = st2["view"]
        code, st3 = api("POST", "/api/loop", {"loop": 2})
        assert code == 200 and st3["loops"]["active"] == 2 and st3["view"] > view
        assert st3["elements"]["controller"] == st3["elements"]["controllers"][1]
        assert api("POST", "/api/loop", {"loop": 3})[1]["key"] == "loop"
        code, err = api("PUT", "/api/design", {"controller": {"gain": 1}})
        assert code == 400 and err["key"] == "controller"
        code, err = api("PUT", "/api/design", {"controllers": [{"gain": 1}]})
        assert code == 400 and err["key"] == "controllers"
        code, st4 = api("PUT", "/api/design", {"controllers": st["design"]["controllers"]})
        assert code == 200
        assert st4["khf_db_per_loop"] == pytest.approx(st["khf_db_per_loop"])
        code, st5 = api("POST", "/api/save", {"name": "ml"})
        assert code == 200
        assert "controllers = [" in st5["saved"]["hand_design_toml"]
        assert st5["saved"]["python_control"].count("control.zpk(") == 2
    d = load_design(tmp_path / "ml.json")
    assert len(d.controllers) == 2
    again = open_session(str(spec), out=str(tmp_path), say=lambda s: None)
    assert again.history == session.history


def test_the_page_ships_in_the_wheel():
    """Every static file of the page matches pyproject's package data (so a wheel,
    not only a source tree, serves it)."""
    import fnmatch
    import tomllib

    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = data["tool"]["setuptools"]["package-data"]["qftsynth"]
    static = ROOT / "qftsynth" / "shape" / "static"
    files = [f"shape/static/{p.name}" for p in static.iterdir()]
    assert len(files) >= 4
    for f in files:
        assert any(fnmatch.fnmatch(f, pat) for pat in patterns), f


def test_bounds_are_computed_once_per_session(tmp_path, monkeypatch):
    import qftsynth.shape.session as session_module

    calls = []
    real = session_module.compute_bounds
    monkeypatch.setattr(session_module, "compute_bounds",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    spec = write_tiny(tmp_path)
    session = open_session(str(spec), hand="start", out=str(tmp_path / "out"),
                           say=lambda s: None)
    with running(session) as (_, api):
        for k in (2.0, 3.0, 4.0):
            assert api("PUT", "/api/design", {"elements": {"controller": [
                {"kind": "gain", "k": k}, {"kind": "real_pole", "omega": 30.0}]}})[0] == 200
        api("POST", "/api/undo", {})
        api("POST", "/api/preview", {"elements": {"controller": [{"kind": "gain", "k": 9.0}]}})
        api("GET", "/api/chart")
    assert len(calls) == 1


def test_synthesize_does_not_replace_a_certified_design_by_a_worse_one(tiny):
    # the rule of "synthesize from here": a certified current design (its last check
    # at this version) gives way only to a certified result of no higher khf
    from qftsynth.shape import jobs

    _, session = tiny
    design = session.design()
    khf = float(design.khf_db)
    job = jobs.Job("synthesize", session.version)
    session.last_check = {"version": session.version, "certified": True}
    assert "not certified" in jobs._keeps_current(session, job, design, False, khf - 5.0)
    assert "above the certified design" in jobs._keeps_current(session, job, design, True,
                                                               khf + 0.5)
    assert jobs._keeps_current(session, job, design, True, khf - 0.5) == ""
    # a current design known not certified gives way to anything
    session.last_check = {"version": session.version, "certified": False}
    assert jobs._keeps_current(session, job, design, False, khf + 9.0) == ""
    # a check of another version says nothing: the current design is checked now
    session.last_check = {"version": session.version - 1, "certified": True}
    certified_now = bool(verify(session.problem, design).certified)
    kept = jobs._keeps_current(session, job, design, False, khf)
    assert bool(kept) == certified_now
    assert any("checking the design it started from" in line for line in job.lines)
