"""Draw docs/figures/shape.png: ``qftsynth shape`` on the QFT Toolbox manual's
example 2 with the manual's design, in headless Chromium (Debian's ``chromium``,
driven by playwright).

    python docs/make_shape_figure.py
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def main() -> None:
    from playwright.sync_api import sync_playwright

    from qftsynth.shape.app import open_session
    from qftsynth.shape.server import make_server

    with tempfile.TemporaryDirectory() as tmp:
        session = open_session(str(ROOT / "examples" / "toolbox_2.toml"), hand="manual",
                               out=tmp, say=lambda s: None)
        server = make_server(session)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 820})
            page.goto(server.url)
            page.wait_for_selector("body[data-ready='1']", timeout=60000)
            page.select_option("#dragmode", "lead_lag")
            # the pointer over the loop's point at ω = 2 rad/s: the readout below the chart
            x, y = page.evaluate("""(() => { const i = designIndex()[3];
                return axes().toPx(App.loop.ph[i], App.loop.mag[i]); })()""")
            page.mouse.move(x, y)
            time.sleep(0.3)
            out = ROOT / "docs" / "figures" / "shape.png"
            page.screenshot(path=str(out))
            browser.close()
        server.shutdown()
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
