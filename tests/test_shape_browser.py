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
