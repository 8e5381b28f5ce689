"""Draw docs/figures/shape.png: ``qftsynth shape`` on the QFT Toolbox manual's
example 2 with the manual's design, and docs/figures/shape-cascade.png: its
examples 7 and 8 (a cascade) with example 7's design, the outer loop on the
chart with the inner loop closed; in headless Chromium (Debian's ``chromium``,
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
    shot("toolbox_2.toml", "manual", "shape.png", "lead_lag", 3)
    shot("toolbox_cascade.toml", "example7", "shape-cascade.png", "gain", 3, loop=1)


def shot(spec: str, hand: str, name: str, mode: str, point: int, loop: int | None = None
         ) -> None:
    """The page of ``spec`` with ``hand``, the pointer over the loop's point at design
    frequency ``point`` (the readout below the chart); ``loop`` on the chart."""
    from playwright.sync_api import sync_playwright

    from qftsynth.shape.app import open_session
    from qftsynth.shape.server import make_server

    with tempfile.TemporaryDirectory() as tmp:
        session = open_session(str(ROOT / "examples" / spec), hand=hand, out=tmp,
                               say=lambda s: None)
        if loop is not None:
            session.select_loop(loop)
        server = make_server(session)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 820})
            page.goto(server.url)
            page.wait_for_selector("body[data-ready='1']", timeout=60000)
            page.select_option("#dragmode", mode)
            x, y = page.evaluate(f"""(() => {{ const i = designIndex()[{point}];
                return axes().toPx(App.loop.ph[i], App.loop.mag[i]); }})()""")
            page.mouse.move(x, y)
            time.sleep(0.3)
            out = ROOT / "docs" / "figures" / name
            page.screenshot(path=str(out))
            browser.close()
        server.shutdown()
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
