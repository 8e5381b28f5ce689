"""A multi-loop synthesis with more or fewer global-stage root sets per loop.

    taskset -c 0 python benchmarks/bench_mlpoints.py [--spec examples/qftex15.toml]
        [--points 4096 16384] [--seeds 0] [--jobs 2]

For each ``--points`` (``SynthOptions.global_points``: the root sets each loop's
global stage screens per controller sign), runs
:func:`qftsynth.synthesis.multiloop.run_multiloop` on the spec without a time
limit and without the lower bound, once per ``--seeds`` (``SynthOptions.seed``: the
Sobol scrambling and the NLP starts), and prints one row: the points, the seed, each loop's
khf (dB), their sum, whether the multi-loop closed loop is certified, the wall
time, and per loop the seconds until it was certified on its bounds and the
NLP rounds it took. The sequential design is greedy (each loop's khf is
minimized with the earlier loops fixed), so a denser screen that finds a
cheaper loop 1 can leave a dearer loop 2: the sum, not each loop, is what to
compare, and over several seeds: which basin a loop's NLP reaches changes with
small changes of its bounds, so one seed's row says little about a change.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(spec: Path, points: int, jobs: int, seed: int = 0) -> str:
    import qftsynth as qs
    from qftsynth.synthesis.multiloop import run_multiloop
    from qftsynth.synthesis.options import SynthOptions

    problem = qs.load_spec(spec)
    t0 = time.perf_counter()
    done: list[str] = []
    rounds: dict[str, int] = {}

    def say(msg: str) -> None:
        label = msg.split(":", 1)[0]
        if " round " in f" {msg}" and "starts feasible" in msg:
            rounds[label] = rounds.get(label, 0) + 1
        if "certified on its bounds" in msg:
            done.append(f"{label} {time.perf_counter() - t0:.1f} s, "
                        f"{rounds.get(label, 0)} rounds")

    res = run_multiloop(problem, SynthOptions(global_points=points, seed=seed, time_limit=None,
                                              lower_bound=0.0, n_jobs=jobs), progress=say)
    wall = time.perf_counter() - t0
    khf = ", ".join(f"{v:.2f}" for v in res.khf_db)
    return (f"| {points} | {seed} | {khf} | {sum(res.khf_db):.2f} | "
            f"{'yes' if res.certified else 'no'} | {wall:.1f} | {'; '.join(done)} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", type=Path, default=ROOT / "examples" / "qftex15.toml")
    ap.add_argument("--points", nargs="*", type=int, default=[4096, 16384])
    ap.add_argument("--seeds", nargs="*", type=int, default=[0])
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    print(f"spec {args.spec.name}")
    print("| global points | seed | khf per loop dB | sum dB | certified | wall s | "
          "each loop certified on its bounds after |")
    print("|---|---|---|---|---|---|---|")
    for points in args.points:
        for seed in args.seeds:
            print(run(args.spec, points, args.jobs, seed), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
