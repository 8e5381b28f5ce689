"""Basin hopping as the search where the global stage finds no basin: the best
round-0 khf on the bounds against the number of hops, seed by seed.

    python benchmarks/bench_hops.py [--only toolbox_ex10_pendulum ...]
        [--hops 4 16] [--seeds 0 1 2 3 4 5] [--no-hand]

For each problem the bound-stage NLP of the synthesizer's round 0 (its bounds at
its design frequencies, nominal stability, the root box; as starts the global
stage's seeds, the spec's hand designs of the structure, or where there are
none the global stage's nearest stabilizable root sets when it found no seed,
and random starts per sign, as synth gives them) is solved with each hop count and seed, one
process, ``n_jobs=1``. Printed
per problem and hop count: the best feasible khf of each seed [dB] (``-``: none
feasible), the spread over the seeds [dB] and the mean CPU seconds. The default
problem is toolbox example 10, whose global stage finds no feasible root set
for any seed; synth's hop budget there is ``_hop_budget`` (4 per two root
coordinates: 16 for its 9). ``--no-hand`` leaves the hand designs out (a problem
as a new user brings it); ``--near-too`` adds the nearest sets beside them (what
synth does not do).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import qftsynth as qs
from qftsynth.loopshape import LoopShapeOptions, shape_loop
from qftsynth.synth import SynthOptions, _global, _hand_starts, _hop_budget

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_global import round0  # noqa: E402  (the same round-0 data)

ROOT = Path(__file__).resolve().parents[1]


def best_round0(problem: qs.Problem, hops: int, seed: int, hand: bool,
                near_too: bool = False) -> tuple[float, float]:
    """(best feasible round-0 khf on the bounds [dB], CPU s)."""
    opts = SynthOptions(seed=seed, n_jobs=1)
    prep, st, bnd, fields, stab, w_range = round0(problem, opts)
    g = _global(problem, st, prep.signs, bnd, opts, lambda s: None)
    own = _hand_starts(problem, st, prep.signs) if hand else []
    near = [] if own and not near_too else [(d.sign, d.x) for d in g.near]
    warm = [(d.sign, d.x) for d in g.seeds] + own + near
    ls = LoopShapeOptions(n_starts=opts.n_starts, hops=hops, seed=seed, n_jobs=1,
                          margin_db=opts.margin_db)
    c0 = time.process_time()
    cands = shape_loop(st, prep.signs, fields, bnd.nominal_response, stab, ls, warm=warm,
                       w_range=w_range, root_range=problem.root_range)
    cpu = time.process_time() - c0
    feas = [c.log10_khf for c in cands if c.feasible]
    return (20 * min(feas) if feas else np.inf), cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=["toolbox_ex10_pendulum"],
                    help="corpus file stems")
    ap.add_argument("--hops", nargs="*", type=int, default=None,
                    help="hop counts (default: synth's base 4 and its budget)")
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--no-hand", action="store_true", help="no hand designs as starts")
    ap.add_argument("--near-too", action="store_true",
                    help="the global stage's nearest sets as starts beside the hand designs")
    args = ap.parse_args()
    for name in args.only:
        problem = qs.load_spec(ROOT / "benchmarks" / "corpus" / f"{name}.toml")
        base = SynthOptions().hops
        hop_list = args.hops or sorted({base, _hop_budget(base, problem.controller)})
        print(f"{name} ({problem.controller.describe()}; hand designs as starts: "
              f"{'no' if args.no_hand else 'yes'}" +
              ("; the nearest sets too" if args.near_too else "") + ")")
        print(f"{'hops':>5}  " + "  ".join(f"seed {s:>2}" for s in args.seeds) +
              "  spread dB  CPU s")
        for hops in hop_list:
            got = [best_round0(problem, hops, s, not args.no_hand, args.near_too)
                   for s in args.seeds]
            khf = np.array([g[0] for g in got])
            fin = khf[np.isfinite(khf)]
            spread = f"{fin.max() - fin.min():9.2f}" if fin.size == khf.size else "        -"
            print(f"{hops:>5}  " + "  ".join(f"{k:7.2f}" if np.isfinite(k) else "      -"
                                             for k in khf) +
                  f"  {spread}  {np.mean([g[1] for g in got]):5.1f}", flush=True)


if __name__ == "__main__":
    main()
