"""The design each problem gets, one line per problem, to compare two revisions.

    PYTHONPATH=<tree> python benchmarks/bench_designs.py [--dir benchmarks/corpus]
        [--multiloop qftex15 heat_exchanger_mimo ...] [--seed 0]

Runs :func:`qftsynth.synthesis.run.run_synthesis` on every spec file of ``--dir``
(one job, no time limit, no lower bound) and
:func:`qftsynth.synthesis.multiloop.run_multiloop` on each ``--multiloop`` example
(``examples/<name>.toml``; not cascades, which the CLI synthesizes), and prints
per problem: certified, khf [dB] (per loop for a multi-loop one) and the wall
time. Run it in two worktrees (``git worktree add``, PYTHONPATH set to each) and
diff the first three columns: a change meant to leave the search alone gives the
same lines. The wall times are only a guide (one job; pin each run to a core
with ``taskset`` to run two at once).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, default=None)
    ap.add_argument("--multiloop", nargs="*", default=[])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import qftsynth as qs
    from qftsynth.synthesis.multiloop import run_multiloop
    from qftsynth.synthesis.options import SynthOptions
    from qftsynth.synthesis.run import run_synthesis

    opts = SynthOptions(n_jobs=1, lower_bound=0.0, time_limit=None, seed=args.seed)
    print(f"qftsynth from {Path(qs.__file__).parent}")
    # the corpus by default; only the multi-loop examples when only they are named
    folder = args.dir or (None if args.multiloop else ROOT / "benchmarks" / "corpus")
    for f in sorted(folder.glob("*.toml")) if folder else []:
        t0 = time.perf_counter()
        res = run_synthesis(qs.load_spec(f), options=opts)
        extra = res.design.extra
        print(f"{f.stem:40s} {extra.get('certified')!s:5s} "
              f"{extra.get('khf_db', float('nan')):10.3f} {time.perf_counter() - t0:7.1f}",
              flush=True)
    for name in args.multiloop:
        t0 = time.perf_counter()
        res = run_multiloop(qs.load_spec(ROOT / "examples" / f"{name}.toml"), opts)
        khf = ", ".join(f"{v:.3f}" for v in res.khf_db)
        print(f"{name:40s} {res.certified!s:5s} {khf} {time.perf_counter() - t0:7.1f}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
