"""qftsynth shape: how fast the chart follows an edit, measured from the browser.

For each shipped single-loop example (``--multiloop``: each multi-loop one, its
first loop on the chart with the others closed): a session (templates and bounds, timed), the
page in headless Chromium (Debian's chromium, driven by playwright), then N edits
of the gain. Per edit: *script*, the page's own work (the loop computed from the
elements, the chart's loop layer redrawn); *redraw*, from the edit until that is
painted (two animation frames, about 33 ms of which is the frame clock at 60 Hz);
*round trip*, until the
server's answer (margins per spec and design frequency, nominal stability, khf)
is shown too. Target (issue 29): redraw < 100 ms. Prints a table.

    python benchmarks/bench_shape.py [--edits 20] [--multiloop] [--examples toolbox_1 …]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def shipped_examples(multiloop: bool = False) -> list[Path]:
    """The shipped examples: the single-loop ones, or the multi-loop ones (their
    loop on the chart edited, the other loops closed)."""
    from qftsynth.io.spec import load_spec
    from qftsynth.model.problem import Problem

    out = []
    for path in sorted((ROOT / "examples").glob("*.toml")):
        if isinstance(load_spec(path), Problem) != multiloop:
            out.append(path)
    return out


def measure(browser, spec: Path, edits: int) -> dict:
    from qftsynth.shape.app import open_session
    from qftsynth.shape.server import make_server

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        session = open_session(str(spec), out=tmp, say=lambda s: None)
        setup = time.perf_counter() - t0
        server = make_server(session)
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 860})
            t0 = time.perf_counter()
            page.goto(server.url)
            page.wait_for_selector("body[data-ready='1']", timeout=60000)
            load = time.perf_counter() - t0
            page.evaluate("qftBench(2)")  # warm-up
            res = page.evaluate(f"qftBench({edits})")
            points = page.evaluate("App.chart.omega.length")
            page.close()
        finally:
            server.shutdown()
            server.server_close()
    b = session.bounds
    return {"example": spec.stem, "plants": "", "freqs": b.omega.size, "points": points,
            "setup": setup, "load": load, "script": res["script"], "local": res["local"],
            "round": res["round"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edits", type=int, default=20)
    ap.add_argument("--examples", nargs="*", help="example stems (default: every "
                    "single-loop example)")
    ap.add_argument("--multiloop", action="store_true", help="the multi-loop examples "
                    "instead (cascades and pre-compensators included)")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    specs = shipped_examples(args.multiloop)
    if args.examples:
        specs = [s for s in specs if s.stem in args.examples]
    rows = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
        for spec in specs:
            rows.append(measure(browser, spec, args.edits))
            r = rows[-1]
            print(f"  {r['example']}: done", file=sys.stderr, flush=True)
        browser.close()
    head = (f"{'example':<18} {'bounds ω':>8} {'loop pts':>8} {'setup s':>7} {'page s':>6} "
            f"{'script ms':>9} {'redraw ms (median / max)':>25} "
            f"{'round trip ms (median / max)':>29}")
    print(head)
    print("-" * len(head))
    for r in rows:
        loc, rt = r["local"], r["round"]
        print(f"{r['example']:<18} {r['freqs']:>8} {r['points']:>8} {r['setup']:>7.2f} "
              f"{r['load']:>6.2f} {statistics.median(r['script']):>9.1f} "
              f"{statistics.median(loc):>14.1f} / {max(loc):>7.1f} "
              f"{statistics.median(rt):>17.1f} / {max(rt):>8.1f}")
    worst = max(max(r["local"]) for r in rows)
    print(f"\nslowest redraw after an edit: {worst:.1f} ms (target < 100 ms): "
          + ("met" if worst < 100 else "NOT met"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
