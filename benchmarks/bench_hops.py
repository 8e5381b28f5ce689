"""Basin hopping as the search where the global stage finds no basin: the best
round-0 khf on the bounds against the hop rule, seed by seed.

    python benchmarks/bench_hops.py [--only toolbox_ex10_pendulum ...]
        [--hops 4 16] [--patience 0 16] [--swap 0 0.5] [--seeds 0 1 2 3 4 5]
        [--perturb 3] [--no-hand] [--near-too]

For each problem the bound-stage NLP of the synthesizer's round 0 (its bounds at
its design frequencies, nominal stability, the root box; as starts the global
stage's seeds, the spec's hand designs of the structure, or where there are
none the global stage's nearest stabilizable root sets when it found no seed,
and random starts per sign, as synth gives them) is solved with each hop rule and
seed, one process, ``n_jobs=1``. A hop rule is (hops, patience, swap):
``LoopShapeOptions.hops``, ``hop_patience`` and ``hop_swap``; by default synth's
base count alone, its budget alone (``hop_budget``: 4 per two root coordinates,
16 for toolbox example 10's 9), the budget with the same patience, and that with
synth's swap (what synth runs); ``--hops``, ``--patience`` and ``--swap`` give
one rule per entry (a list of one applies to every rule). ``--perturb K``: each
seed is also run from K - 1 variants of the starts perturbed at the rounding
level (relative 10⁻¹² Gaussian, variant 0 as given), what another machine's
last bits do to the path. Printed per problem and rule: the best feasible khf
of each (seed, variant) [dB] (``-``: none feasible), how many are within 0.5 dB
of the best over the whole table, the spread [dB] and the mean CPU seconds.
The default problem is toolbox example 10, whose global stage finds no
feasible root set for any seed. ``--no-hand`` leaves the hand designs out (a
problem as a new user brings it); ``--near-too`` adds the nearest sets beside
them (what synth does not do).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import qftsynth as qs
from qftsynth.synthesis.loopshape import LoopShapeOptions, shape_loop
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.prepare import global_start, hand_starts, hop_budget

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_global import round0  # noqa: E402  (the same round-0 data)

ROOT = Path(__file__).resolve().parents[1]
SYNTH_SWAP = 0.5  # the hop_swap synth's bound rounds give where the hops are the search


PERTURBATION = 1e-12  # relative: the last few bits of a double


def best_round0(problem: qs.Problem, rule: tuple[int, int, float], seed: int, hand: bool,
                near_too: bool = False, variant: int = 0) -> tuple[float, float]:
    """(best feasible round-0 khf on the bounds [dB], CPU s) with the hop rule
    (hops, patience, swap); ``variant`` > 0 perturbs the starts at the rounding level."""
    opts = SynthOptions(seed=seed, n_jobs=1)
    prep, st, bnd, fields, stab, w_range = round0(problem, opts)
    g = global_start(problem, st, prep.signs, bnd, opts, lambda s: None)
    own = hand_starts(problem, st, prep.signs) if hand else []
    near = [] if own and not near_too else [(d.sign, d.x) for d in g.near]
    warm = [(d.sign, d.x) for d in g.seeds] + own + near
    if variant:
        rng = np.random.default_rng(variant)
        warm = [(sg, x * (1.0 + PERTURBATION * rng.standard_normal(np.shape(x))))
                for sg, x in warm]
    hops, patience, swap = rule
    ls = LoopShapeOptions(n_starts=opts.n_starts, hops=hops, hop_patience=patience,
                          hop_swap=swap, seed=seed, n_jobs=1, margin_db=opts.margin_db)
    c0 = time.process_time()
    cands = shape_loop(st, prep.signs, fields, bnd.nominal_response, stab, ls, warm=warm,
                       w_range=w_range, root_range=problem.root_range)
    cpu = time.process_time() - c0
    feas = [c.log10_khf for c in cands if c.feasible]
    return (20 * min(feas) if feas else np.inf), cpu


def rules(args, base: int, budget: int) -> list[tuple[int, int, float]]:
    """The (hops, patience, swap) rules to run: synth's by default (see the module
    docstring), else one per entry of the longest of ``--hops``, ``--patience``,
    ``--swap``."""
    if args.hops is None and args.patience is None and args.swap is None:
        return [(base, 0, 0.0), (budget, 0, 0.0), (budget, budget, 0.0),
                (budget, budget, SYNTH_SWAP)]
    lists = [args.hops or [budget], args.patience or [0], args.swap or [0.0]]
    n = max(len(v) for v in lists)
    for v in lists:
        if len(v) not in (1, n):
            raise SystemExit("--hops, --patience and --swap: one entry, or as many as the "
                             "longest")
    return [tuple(v[i] if len(v) > 1 else v[0] for v in lists) for i in range(n)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=["toolbox_ex10_pendulum"],
                    help="corpus file stems")
    ap.add_argument("--hops", nargs="*", type=int, default=None, help="hop counts")
    ap.add_argument("--patience", nargs="*", type=int, default=None,
                    help="hop patience in solved hops (0: none)")
    ap.add_argument("--swap", nargs="*", type=float, default=None,
                    help="probability of a slot swap per hop")
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--perturb", type=int, default=1,
                    help="variants per seed (1: the starts as given)")
    ap.add_argument("--no-hand", action="store_true", help="no hand designs as starts")
    ap.add_argument("--near-too", action="store_true",
                    help="the global stage's nearest sets as starts beside the hand designs")
    args = ap.parse_args()
    runs = [(s, v) for s in args.seeds for v in range(max(1, args.perturb))]
    for name in args.only:
        problem = qs.load_spec(ROOT / "benchmarks" / "corpus" / f"{name}.toml")
        base = SynthOptions().hops
        budget = hop_budget(base, problem.controller)
        print(f"{name} ({problem.controller.describe()}; hand designs as starts: "
              f"{'no' if args.no_hand else 'yes'}" +
              ("; the nearest sets too" if args.near_too else "") + ")")
        print(f"{'hops':>5} {'pat.':>4} {'swap':>4}  " +
              " ".join(f"{f'{s}/{v}' if args.perturb > 1 else f'seed {s}':>7}"
                       for s, v in runs) + "  within 0.5  spread dB  CPU s")
        table = []
        for rule in rules(args, base, budget):
            got = [best_round0(problem, rule, s, not args.no_hand, args.near_too, v)
                   for s, v in runs]
            table.append((rule, got))
        best = min((k for _, got in table for k, _ in got), default=np.inf)
        for (hops, patience, swap), got in table:
            khf = np.array([g[0] for g in got])
            fin = khf[np.isfinite(khf)]
            spread = f"{fin.max() - fin.min():9.2f}" if fin.size == khf.size else "        -"
            close = int(np.sum(khf <= best + 0.5))
            print(f"{hops:>5} {patience:>4} {swap:>4.2g}  " +
                  " ".join(f"{k:7.2f}" if np.isfinite(k) else "      -" for k in khf) +
                  f"  {close:>4} of {khf.size:<3} {spread}  "
                  f"{np.mean([g[1] for g in got]):5.1f}", flush=True)


if __name__ == "__main__":
    main()
