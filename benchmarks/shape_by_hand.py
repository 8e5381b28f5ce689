"""qftsynth shape as a new user would use it: the QFT Toolbox manual's example 1
designed by dragging from G = 1 in headless Chromium, certified, saved, and the
saved design.json read back by ``qftsynth check`` (docs/shape.md, "A design by
hand").

    python benchmarks/shape_by_hand.py [--shots DIR]

Prints each step's margins, the check table, and ``qftsynth check``'s verdict
(exit 0 when certified).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SPEC = ROOT / "examples" / "toolbox_1.toml"


def drag(page, j: int, d_phase: float, d_mag: float, mode: str) -> dict:
    """Drag the loop's point at the j-th design frequency by (d_phase deg, d_mag dB),
    solving ``mode``; returns the state after the server's answer."""
    page.select_option("#dragmode", mode)
    x, y, x1, y1 = page.evaluate(f"""(() => {{ const i = designIndex()[{j}], ax = axes();
      const [x, y] = ax.toPx(App.loop.ph[i], App.loop.mag[i]);
      const [x1, y1] = ax.toPx(App.loop.ph[i] + {d_phase}, App.loop.mag[i] + {d_mag});
      return [x, y, x1, y1]; }})()""")
    v = page.evaluate("App.state.version")
    page.mouse.move(x, y)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(x + (x1 - x) * k / 10, y + (y1 - y) * k / 10)
    page.mouse.up()
    page.wait_for_function(f"App.state.version > {v}", timeout=15000)
    st = page.evaluate("App.state")
    margins = {k: ["·" if m is None else m if isinstance(m, str) else f"{m:+.2f}" for m in v]
               for k, v in st["margins"]["specs"].items()}
    print(f"{st['history']['labels'][-1]:<28} margins {margins}")
    return st


def check(page) -> str:
    v = page.evaluate("App.state.version")
    page.click("#check")
    # (a check of an earlier version may be shown until this one is done)
    page.wait_for_function(f"App.state.check && App.state.check.version === {v} && "
                           "!App.state.busy", timeout=300000)
    return page.evaluate("App.state.check.table")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shots", help="folder for a screenshot after each step")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    from qftsynth.shape.app import open_session
    from qftsynth.shape.server import make_server

    out = Path(tempfile.mkdtemp(prefix="shape-by-hand-"))
    session = open_session(str(SPEC), out=str(out), say=lambda s: None)
    server = make_server(session)
    threading.Thread(target=server.serve_forever, daemon=True).start()

    def shot(page, name):
        if args.shots:
            Path(args.shots).mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(Path(args.shots) / f"{name}.png"))

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 860})
        page.goto(server.url)
        page.wait_for_selector("body[data-ready='1']", timeout=60000)
        # 1. the ω = 0.1 point onto the allowed side of its bound (the view follows)
        drag(page, 0, 0, 30, "gain")
        page.evaluate("App.range = null; drawNichols(true)")
        drag(page, 0, 0, 23, "gain")
        shot(page, "1-gain")
        # 2. phase lead at ω = 100, then the gain it took back
        drag(page, 3, 40, 0, "lead_lag")
        drag(page, 0, 0, 5.5, "gain")
        shot(page, "2-lead")
        print(check(page))
        # 3. more lead (the bound between 10 and 100 rad/s the check found), more gain
        page.click("#g-elements .el:nth-child(2) .kind")
        drag(page, 3, 12, 0, "selected")
        drag(page, 0, 0, 0.8, "gain")
        shot(page, "3-more-lead")
        print(check(page))
        page.click("#tab-save")
        page.click("#save")
        page.wait_for_function("App.state.saved", timeout=15000)
        files = page.evaluate("App.state.saved.files")
        browser.close()
    server.shutdown()
    print(f"saved: {files['design_json']}")
    run = subprocess.run([sys.executable, "-m", "qftsynth", "check", str(SPEC), "--design",
                          files["design_json"]], capture_output=True, text=True)
    print(run.stdout.strip().splitlines()[0])
    print(f"qftsynth check: {run.stdout.strip().splitlines()[-1]} (exit {run.returncode})")
    return run.returncode


if __name__ == "__main__":
    raise SystemExit(main())
