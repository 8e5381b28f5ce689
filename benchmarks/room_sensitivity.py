"""What the polish's margins cost: khf against the room left for F and the other margins.

    python benchmarks/room_sensitivity.py [--example fip_paper | SPEC.toml]
                                          [--rooms 0.0002 0.001 0.002] [--margins 0.001]

Runs the synthesizer with default options except ``polish_tracking_margin_db``
(the room the G-alone polish leaves the prefilter on each side of the tracking
band) and ``polish_margin_db`` (the margin below every other bound), one run per
pair, and prints khf (dB), whether the design is certified, and the wall time.
On fip_paper the family's spread binds where the tracking band is only
0.36 dB wide, so the room costs khf almost one for one with the band it takes.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import qftsynth as qs
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.run import run_synthesis

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", default="fip_paper", help="example name or spec file")
    ap.add_argument("--rooms", type=float, nargs="+", default=[0.0002, 0.001, 0.002])
    ap.add_argument("--margins", type=float, nargs="+", default=[SynthOptions().polish_margin_db])
    args = ap.parse_args()
    print("command: python benchmarks/room_sensitivity.py " + " ".join(sys.argv[1:]))
    path = Path(args.example)
    if not path.suffix:
        path = ROOT / "examples" / f"{args.example}.toml"
    problem = qs.load_spec(path)
    print(f"{'room dB':>8} {'margin dB':>9} {'khf dB':>8} {'certified':>9} {'wall s':>7}")
    for room, margin in itertools.product(args.rooms, args.margins):
        t0 = time.perf_counter()
        res = run_synthesis(problem, options=SynthOptions(polish_tracking_margin_db=room,
                                                          polish_margin_db=margin))
        print(f"{room:8.4g} {margin:9.4g} {res.design.khf_db:8.3f} "
              f"{'yes' if res.certified else 'no':>9} {time.perf_counter() - t0:7.1f}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
