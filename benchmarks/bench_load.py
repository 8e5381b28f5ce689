"""The same synthesis quiet and under load: is the design the same?

    python benchmarks/bench_load.py [--only NAME ...] [--dir DIR] [--jobs 1] [--seed 0]
                                    [--hogs N] [--out DIR]

Runs each problem of ``benchmarks/corpus/`` (``--only``: file stems; ``--dir``:
another folder of spec files) twice with no time limit
(``SynthOptions(time_limit=None)``, ``--time-limit 0``): on the machine as it
is, then with a CPU hog beside it (``--hogs`` processes spinning ``while True:
pass``, one per CPU by default, started just before the loaded run and killed
after it). Each run is a child process of :mod:`bench_corpus` (the same code as
its rows) that writes its design.json under ``--out``. The two design.json files
are compared field by field, timings aside: the controller, the prefilter, khf
(``high_frequency_gain``, ``khf_db``), ``certified`` and the ``checks``; every
budget inside the synthesizer is counted in work, so they should be equal
(issue 26: results must not depend on the machine's load).

One row per problem: the wall time quiet and loaded [s], whether the design is
the same (else the fields that differ), and khf of each [dB]; then the totals.
The first lines state the environment (:func:`bench_corpus.environment_lines`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_corpus import CORPUS, environment_lines, problem_stems, run_child  # noqa: E402

# the design.json fields compared (timings, wall times and the like are not)
COMPARED = ("controller", "prefilter", "high_frequency_gain", "khf_db", "certified",
            "checks")
# keys inside the compared fields that are timings (dropped before comparing)
TIMING_KEYS = {"seconds", "wall_s", "timings_s", "timings"}


def start_hogs(n: int) -> list[subprocess.Popen]:
    """``n`` processes each spinning one CPU."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for _ in range(n)]


def stop_hogs(hogs: list[subprocess.Popen]) -> None:
    """Kill the hogs started here, each by its own process."""
    for p in hogs:
        p.kill()
    for p in hogs:
        p.wait()


def _without_timings(obj):
    if isinstance(obj, dict):
        return {k: _without_timings(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_without_timings(v) for v in obj]
    return obj


def differing_fields(a: dict, b: dict) -> list[str]:
    """The COMPARED fields in which two design.json contents differ (timings aside)."""
    return [k for k in COMPARED
            if _without_timings(a.get(k)) != _without_timings(b.get(k))]


def run(stem: str, args, out: Path, hogs: int) -> tuple[dict, dict | None]:
    """(bench_corpus child's row, design.json content or None) of one run, with
    ``hogs`` CPU hogs beside it."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "design.json"
    if path.exists():
        path.unlink()
    spinning = start_hogs(hogs) if hogs else []
    try:
        row = run_child(stem, args, design_out=out)
    finally:
        stop_hogs(spinning)
    return row, json.loads(path.read_text()) if path.exists() else None


def _khf(row: dict) -> str:
    return f"{row['khf_db']:.2f}" if "khf_db" in row else "error"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None, help="spec file stems")
    ap.add_argument("--dir", type=Path, default=CORPUS,
                    help="the folder of spec files (default benchmarks/corpus)")
    ap.add_argument("--jobs", type=int, default=1, help="the synthesizer's n_jobs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hogs", type=int, default=os.cpu_count() or 1,
                    help="CPU hogs beside the loaded run (default: one per CPU)")
    ap.add_argument("--out", type=Path, default=None,
                    help="where the design.json files go (default: a temporary folder)")
    args = ap.parse_args()
    args.dir = args.dir.resolve()
    args.time_limit = 0.0  # no limit: the wall clock decides nothing
    stems = problem_stems(args.dir, args.only)
    print("command: python benchmarks/bench_load.py " + " ".join(sys.argv[1:]))
    for line in environment_lines():
        print(line)
    print(f"each problem quiet, then beside {args.hogs} CPU hog(s); no time limit; "
          f"--jobs {args.jobs}, --seed {args.seed}")
    print(f"{'problem':36} {'quiet s':>8} {'loaded s':>9}  {'same design?':38} "
          f"{'khf quiet':>9} {'khf loaded':>10}")
    with tempfile.TemporaryDirectory(prefix="bench_load_") as tmp:
        root = args.out or Path(tmp)
        totals = {"quiet": 0.0, "loaded": 0.0}
        n_same = 0
        for stem in stems:
            quiet, d_quiet = run(stem, args, root / stem / "quiet", 0)
            loaded, d_loaded = run(stem, args, root / stem / "loaded", args.hogs)
            totals["quiet"] += quiet["wall_s"]
            totals["loaded"] += loaded["wall_s"]
            if d_quiet is None or d_loaded is None:
                same = "no design.json: " + (quiet.get("error") or loaded.get("error", ""))
            else:
                diff = differing_fields(d_quiet, d_loaded)
                n_same += not diff
                same = "yes" if not diff else "no: " + ", ".join(diff)
            print(f"{stem:36} {quiet['wall_s']:8.1f} {loaded['wall_s']:9.1f}  {same[:38]:38} "
                  f"{_khf(quiet):>9} {_khf(loaded):>10}", flush=True)
    ratio = totals["loaded"] / totals["quiet"] if totals["quiet"] else float("nan")
    print(f"\ntotal {totals['quiet']:.1f} s quiet, {totals['loaded']:.1f} s loaded "
          f"({ratio:.2f}x); the same design for {n_same} of {len(stems)} problems")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
