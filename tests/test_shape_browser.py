"""``qftsynth shape`` in a real browser: headless Chromium (Debian's ``chromium``,
driven by playwright without a browser download) loads the page, adds an element,
drags the loop, undoes, runs the check and saves; the server started here on
127.0.0.1. Skipped only when chromium (or playwright) is absent.

Set QFTSYNTH_SHAPE_SHOTS=DIR to keep the screenshots (docs/shape.md's figure is one).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from shape_util import running, write_tiny

from qftsynth.model.design import load_design
from qftsynth.shape.app import open_session

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="chromium is not installed")


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def _shots(tmp_path: Path) -> Path:
    d = Path(os.environ.get("QFTSYNTH_SHAPE_SHOTS") or tmp_path)
    d.mkdir(parents=True, exist_ok=True)
    return d


def _same_zpk(js: dict, server: dict) -> None:
    """The page's G (elements.js) is the server's (elements.py): gain and roots."""
    assert js["gain"] == pytest.approx(server["gain"], rel=1e-12)
    for part in ("zeros", "poles"):
        a = sorted((complex(*r) for r in js[part]), key=lambda z: (z.real, z.imag))
        b = sorted((complex(*r) for r in server[part]), key=lambda z: (z.real, z.imag))
        assert len(a) == len(b) and all(abs(x - y) <= 1e-12 * max(1, abs(y))
                                        for x, y in zip(a, b, strict=True)), part


def _title(page, selector: str) -> str:
    """The text of a plot's title (an SVG element)."""
    return page.evaluate(f"document.querySelector({selector!r}).textContent")


def _state(page) -> dict:
    return page.evaluate("fetch('/api/state').then(r => r.json())")


def _wait_version(page, version: int) -> dict:
    page.wait_for_function(f"App.state && App.state.version >= {version}", timeout=15000)
    return _state(page)


def test_page_add_drag_undo_check_save(browser, tmp_path):
    spec = write_tiny(tmp_path)
    out = tmp_path / "out"
    session = open_session(str(spec), hand="start", out=str(out), say=lambda s: None)
    shots = _shots(tmp_path)
    errors: list[str] = []
    requests: list[str] = []
    with running(session) as (server, _):
        page = browser.new_page(viewport={"width": 1400, "height": 860})
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("request", lambda r: requests.append(r.url))
        page.goto(server.url)
        page.wait_for_selector("body[data-ready='1']", timeout=30000)
        # plotly's traces: M-circles, each bound's region and edge; the loop on its layer
        assert page.evaluate("document.querySelectorAll('#nichols .scatterlayer .trace')"
                             ".length") == 1 + 2 * 3
        assert page.evaluate("document.querySelector('#loop-layer path')"
                             ".getAttribute('d').length") > 1000
        st0 = _state(page)
        page.screenshot(path=str(shots / "shape-start.png"))

        # add an element: a real pole at the middle design frequency
        page.select_option("#g-add-kind", "real_pole")
        page.click("#g-add")
        st1 = _wait_version(page, st0["version"] + 1)
        kinds = [e["kind"] for e in st1["elements"]["controller"]]
        assert kinds.count("real_pole") == 2 and st1["history"]["length"] == 2
        _same_zpk(page.evaluate("QE.toZpk(App.local.controller, App.T)"),
                  st1["design"]["controller"])

        # drag the loop's point at ω = 2 rad/s up by 60 px: the gain solved from the move
        i, x, y = page.evaluate("""(() => {
            const i = designIndex()[1], ax = axes();
            const [x, y] = ax.toPx(App.loop.ph[i], App.loop.mag[i]);
            return [i, x, y]; })()""")
        mag_before = page.evaluate(f"App.loop.mag[{i}]")
        page.mouse.move(x, y)
        page.mouse.down()
        for k in range(1, 7):
            page.mouse.move(x, y - 10 * k)
        page.mouse.up()
        st2 = _wait_version(page, st1["version"] + 1)
        assert st2["history"]["labels"][-1] == "drag (gain)"
        mag_after = page.evaluate(f"App.loop.mag[{i}]")
        assert mag_after > mag_before + 3.0
        gain = lambda st: st["design"]["controller"]["gain"]  # noqa: E731
        assert gain(st2) > gain(st1) * 1.4
        assert st2["margins"] != st1["margins"]
        page.screenshot(path=str(shots / "shape-dragged.png"))

        # undo: back to the design before the drag
        page.click("#undo")
        st3 = _wait_version(page, st2["version"] + 1)
        assert st3["design"]["controller"] == st1["design"]["controller"]
        assert page.evaluate(f"App.loop.mag[{i}]") == pytest.approx(mag_before, abs=1e-9)

        # the dense check, then its page
        page.click("#check")
        page.wait_for_function("App.state.check && !App.state.busy", timeout=60000)
        page.click("#tab-check")
        page.wait_for_selector("#check-table:not(:empty)")
        assert "worst excess dB" in page.inner_text("#check-table")
        page.wait_for_selector("#clchart .scatterlayer .trace")
        page.screenshot(path=str(shots / "shape-check.png"))

        # save
        page.click("#tab-save")
        page.fill("#save-name", "browser")
        page.click("#save")
        page.wait_for_function("App.state.saved && App.state.saved.files", timeout=15000)
        assert "[[hand_designs]]" in page.inner_text("#save-toml")
        assert "control.zpk" in page.inner_text("#save-py")
        page.close()
    assert not errors, errors
    assert all(u.startswith(server.url) for u in requests), "a request left the app"
    d = load_design(out / "browser.json")
    assert d.controller_zpk.gain == pytest.approx(st3["design"]["controller"]["gain"])
    assert (out / "browser-hand.toml").exists() and (out / "browser-control.py").exists()
    assert (out / "shape-session.json").exists()


_SOLVES = """(() => { const out = [];
  const cases = [[1, 0, 10, "gain"], [3, 25, 0, "real_zero"], [4, 20, 3, "lead_lag"],
                 [3, -20, -3, "real_pole"], [4, -30, 4, "complex_pole"],
                 [2, 15, 2, "complex_zero"], [5, 30, 0, "real_zero"], [6, 35, 5, "lead_lag"]];
  for (const [j, dx, dy, mode] of cases) {
    document.getElementById("dragmode").value = mode;
    const i = designIndex()[j], L = loopOf(App.local.controller);
    const start = {i, ph: L.ph[i], mag: L.mag[i], selected: null,
                   els: JSON.parse(JSON.stringify(App.local.controller))};
    const els = dragTo(start, i, L.ph[i] + dx, L.mag[i] + dy);
    if (!els) { out.push([mode, null, null]); continue; }
    const N = loopOf(els);
    out.push([mode, N.ph[i] - L.ph[i] - (mode === "gain" ? 0 : dx), N.mag[i] - L.mag[i] - dy]);
  }
  return out; })()"""


def test_drag_lands_the_point_on_the_pointer_in_z(browser, tmp_path):
    """A sampled problem: each element solved from a move puts the loop's point where
    the move asked, in z (the matched map), for every kind of element."""
    root = Path(__file__).resolve().parents[1]
    session = open_session(str(root / "examples" / "toolbox_2_digital.toml"),
                           out=str(tmp_path), say=lambda s: None)
    with running(session) as (server, _):
        page = browser.new_page(viewport={"width": 1400, "height": 860})
        page.goto(server.url)
        page.wait_for_selector("body[data-ready='1']", timeout=30000)
        rows = page.evaluate(_SOLVES)
        # the page's G(z) of a design with every kind of element is the server's
        st, js = page.evaluate("""fetch('/api/design', {method: 'PUT', body: JSON.stringify(
            {elements: {controller: [{kind: 'gain', k: 40}, {kind: 'real_zero', omega: 3},
             {kind: 'lead_lag', phase_deg: 30, omega: 20}, {kind: 'complex_pole',
             zeta: 0.4, omega: 300}, {kind: 'notch', omega: 50, zeta_zero: 0.05,
             zeta_pole: 0.5}, {kind: 'integrator', order: 1}, {kind: 'z_zero', z: -0.6}],
             prefilter: null}})}).then(r => r.json()).then(st =>
             [st, QE.toZpk(st.elements.controller, App.T)])""")
        page.close()
    _same_zpk(js, st["design"]["controller"])
    for mode, d_phase, d_mag in rows:
        assert d_phase is not None, mode
        assert abs(d_phase) < 1e-6 and abs(d_mag) < 1e-6, (mode, d_phase, d_mag)


_DRAGS = """((cases) => { const out = [];
  for (const [j, dx, dy, mode, extra] of cases) {
    document.getElementById("dragmode").value = mode;
    const i = designIndex()[j];
    const els = JSON.parse(JSON.stringify(App.local.controller));
    let selected = null;
    if (extra) { els.push(extra); selected = els.length - 1; }
    let d = dx;
    if (typeof dx === "string") {  // "kind:n": n orders of an integrator's (differentiator's) phase
      const [kind, n] = dx.split(":");
      const one = QE.elementAt({kind, order: 1}, App.chart.omega[i], App.T);
      let ph = Math.atan2(one[1], one[0]) * 180 / Math.PI;
      if (kind === "integrator" && ph > 0) ph -= 360;
      d = Number(n) * ph;
    }
    const L = loopOf(els);
    const start = {i, ph: L.ph[i], mag: L.mag[i], selected, els};
    const got = dragTo(start, i, L.ph[i] + d, L.mag[i] + dy);
    if (!got) { out.push([mode, null, null, null]); continue; }
    const N = loopOf(got);
    out.push([mode, N.ph[i] - L.ph[i] - d, N.mag[i] - L.mag[i] - dy, got[got.length - 1]]);
  }
  return out; })"""
_NOTCH = {"kind": "notch", "omega": 3.0, "zeta_zero": 0.1, "zeta_pole": 0.5}
_CASES = [[1, -20, -3, "notch", None], [2, 15, -2, "notch", None],
          [1, 10, -2, "selected", _NOTCH],
          [0, "integrator:1", 5, "integrator", None],
          [2, "differentiator:2", -4, "differentiator", None],
          [1, "integrator:1", 2, "selected", {"kind": "integrator", "order": 1}]]


@pytest.mark.parametrize("sampled", [False, True])
def test_drag_notch_integrator_differentiator(browser, tmp_path, sampled):
    """A new notch (ωn and ζ of its zeros solved, ζ of its poles kept), the selected
    notch, a new integrator and differentiator (the order from the move's phase, the
    gain the magnitude), the selected integrator: the dragged point lands where the
    move asked, continuous and in z (a sampled problem's elements refined there)."""
    if sampled:
        spec = Path(__file__).resolve().parents[1] / "examples" / "toolbox_2_digital.toml"
        session = open_session(str(spec), out=str(tmp_path), say=lambda s: None)
    else:
        session = open_session(str(write_tiny(tmp_path)), hand="start",
                               out=str(tmp_path / "out"), say=lambda s: None)
    with running(session) as (server, _):
        page = browser.new_page(viewport={"width": 1400, "height": 860})
        page.goto(server.url)
        page.wait_for_selector("body[data-ready='1']", timeout=30000)
        rows = page.evaluate(_DRAGS, _CASES)
        page.close()
    for (_, d_phase, d_mag, el), case in zip(rows, _CASES, strict=True):
        assert d_phase is not None, case
        d_phase = (d_phase + 180.0) % 360.0 - 180.0  # (the loop's phase unwrapped anew)
        assert abs(d_phase) < 1e-6 and abs(d_mag) < 1e-6, (case, d_phase, d_mag)
        assert el["kind"] == (case[4]["kind"] if case[4] else case[3])
    assert rows[3][3]["order"] == 1 and rows[4][3]["order"] == 2 and rows[5][3]["order"] == 2
    assert rows[2][3]["zeta_pole"] == 0.5  # (the selected notch's pole damping kept)


def test_cascade_page_two_loops_drag_check_save(browser, tmp_path):
    from test_shape_multiloop import CASCADE

    spec = tmp_path / "cascade.toml"
    spec.write_text(CASCADE)
    out = tmp_path / "out"
    session = open_session(str(spec), out=str(out), say=lambda s: None)
    shots = _shots(tmp_path)
    errors: list[str] = []
    with running(session) as (server, _):
        page = browser.new_page(viewport={"width": 1400, "height": 860})
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(server.url)
        page.wait_for_selector("body[data-ready='1']", timeout=30000)
        assert page.inner_text(".looptab.on") == "inner"
        assert "p_inner + g1·p_outer" in page.inner_text("#loops")
        assert page.is_hidden("#tab-prefilter")  # (no tracking spec)
        st0 = _state(page)
        page.screenshot(path=str(shots / "shape-cascade-inner.png"))

        # drag the inner loop's point at ω = 1 up: the inner loop's gain, g1 as it was
        x, y = page.evaluate("""(() => { const i = designIndex()[1];
            return axes().toPx(App.loop.ph[i], App.loop.mag[i]); })()""")
        page.mouse.move(x, y)
        page.mouse.down()
        for k in range(1, 5):
            page.mouse.move(x, y - 10 * k)
        page.mouse.up()
        st1 = _wait_version(page, st0["version"] + 1)
        assert st1["history"]["labels"][-1] == "drag (gain)"
        c0, c1 = st0["design"]["controllers"], st1["design"]["controllers"]
        assert c1[0] == c0[0] and c1[1]["gain"] > c0[1]["gain"] * 1.3

        # the outer loop on the chart: its bounds with the new inner loop closed
        page.click(".looptab:not(.on)")
        page.wait_for_function("App.state.loops.active === 1 && App.drawnView === App.state.view",
                               timeout=30000)
        assert "outer" in _title(page, "#nichols .gtitle")
        assert "g2·p_outer/(1 + g2·p_inner)" in page.inner_text("#loops")
        page.screenshot(path=str(shots / "shape-cascade-outer.png"))

        page.click("#undo")
        _wait_version(page, st1["version"] + 1)
        page.click("#check")
        page.wait_for_function("App.state.check && !App.state.busy", timeout=60000)
        page.click("#tab-check")
        page.wait_for_selector("#clchart .scatterlayer .trace")
        assert "inner (outer open)" in page.inner_text("#check-table")
        assert page.evaluate("document.getElementById('stepentry').options.length") == 2
        page.select_option("#stepentry", "1")
        page.wait_for_function("document.querySelector('#stepchart .gtitle').textContent"
                               ".includes('y_outer')")
        page.screenshot(path=str(shots / "shape-cascade-check.png"))
        page.click("#tab-save")
        page.fill("#save-name", "cascade")
        page.click("#save")
        page.wait_for_function("App.state.saved && App.state.saved.files", timeout=15000)
        page.close()
    assert not errors, errors
    d = load_design(out / "cascade.json")
    assert [g.gain for g in d.controllers] == pytest.approx(
        [g["gain"] for g in st0["design"]["controllers"]])


def test_multiloop_prefilter_page_and_check_figures(browser, tmp_path):
    """The heat exchanger by method 2 (a pre-compensator): the prefilter page's band
    per tracked entry, f2 edited and fitted; the check's step responses per entry."""
    from test_shape_multiloop import HEAT

    spec = tmp_path / "heat.toml"
    spec.write_text(HEAT)
    session = open_session(str(spec), out=str(tmp_path / "out"), say=lambda s: None)
    shots = _shots(tmp_path)
    errors: list[str] = []
    with running(session) as (server, _):
        page = browser.new_page(viewport={"width": 1400, "height": 860})
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(server.url)
        page.wait_for_selector("body[data-ready='1']", timeout=30000)
        # a margin of -inf (deep inside a bound that has no floor: the published design
        # of examples/heat_exchanger_mimo.toml has some) is shown, not a failed page
        assert page.evaluate("""(() => { const m = App.state.margins.specs;
            m[Object.keys(m)[0]][0] = "-inf"; renderMargins();
            return document.querySelector("#margins td.bad").textContent; })()""") == "−∞"
        page.click("#tab-prefilter")  # the band is computed when the page opens
        page.wait_for_function("App.state.band && App.state.band.entries && !App.state.busy",
                               timeout=60000)
        assert page.evaluate("document.querySelectorAll('#fsel .looptab').length") == 2
        page.click("#fsel .looptab:not(.on)")
        assert "f2 (t22)" in _title(page, "#fchart .gtitle")
        st0 = _state(page)
        page.select_option("#f-add-kind", "real_pole")
        page.click("#f-add")
        st1 = _wait_version(page, st0["version"] + 1)
        f0, f1 = st0["elements"]["prefilters"], st1["elements"]["prefilters"]
        assert f1[0] == f0[0] and len(f1[1]) == len(f0[1]) + 1
        page.click("#fit")
        page.wait_for_function("App.state.history.labels.at(-1).startsWith('fit f2') && "
                               "!App.state.busy", timeout=60000)
        page.wait_for_function("App.state.band.version === App.state.version")
        assert page.evaluate("document.querySelectorAll('#fchart .scatterlayer .trace')"
                             ".length") == 3  # |f2| and the band's two edges
        page.screenshot(path=str(shots / "shape-prefilter-multiloop.png"))
        page.click("#check")
        page.wait_for_function("App.state.check && !App.state.busy", timeout=60000)
        page.click("#tab-check")
        page.wait_for_selector("#stepchart .scatterlayer .trace")
        assert page.evaluate("document.getElementById('stepentry').options.length") == 4
        page.select_option("#stepentry", "2")
        page.wait_for_function("document.querySelector('#stepchart .gtitle').textContent"
                               ".includes('y2 ← r1')")
        page.select_option("#clspec", "tracking tf22")
        page.wait_for_function("document.querySelector('#clchart .gtitle').textContent"
                               ".includes('tf22')")
        page.screenshot(path=str(shots / "shape-check-multiloop.png"))
        page.close()
    assert not errors, errors
