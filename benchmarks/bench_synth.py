"""Wall time of ``qftsynth synth`` per example on this machine, by stage.

    python benchmarks/bench_synth.py [--jobs 2] [--only toolbox_1 toolbox_2 fip_paper]

Prints one row per example: total wall time (including verification), time
per stage, khf (dB), whether the result is certified and its worst excess over
every spec (dB; ≤ 0 means every bound held), against the targets
of the synthesis issue (toolbox examples < 60 s, fip_paper < 5 min).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import qftsynth as qs
from qftsynth.synth import SynthOptions, run_synthesis

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = {"toolbox_1": 60.0, "toolbox_2": 60.0, "fip_paper": 300.0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=list(TARGET_S))
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args()
    print("command: python benchmarks/bench_synth.py " + " ".join(sys.argv[1:]))
    print(f"{'example':12} {'wall s':>8} {'target s':>9} {'khf dB':>8} {'certified':>9} "
          f"{'worst dB':>9}  stages")
    for name in args.only:
        problem = qs.load_spec(ROOT / "examples" / f"{name}.toml")
        t0 = time.perf_counter()
        res = run_synthesis(problem, options=SynthOptions(n_jobs=args.jobs))
        dt = time.perf_counter() - t0
        stages = ", ".join(f"{k} {v:.1f}" for k, v in res.timings.items() if k != "total")
        worst = max(c.worst_excess_db for c in res.report.checks)
        print(f"{name:12} {dt:8.1f} {TARGET_S.get(name, float('nan')):9.0f} "
              f"{res.design.khf_db:8.2f} {'yes' if res.certified else 'no':>9} "
              f"{worst:+9.2e}  {stages}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
