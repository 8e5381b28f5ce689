"""Automatic synthesis against the hand-tuned designs of the shipped examples.

For every example with a ``[[hand_designs]]`` entry, runs ``qftsynth``'s
synthesizer with the SAME controller structure as the spec's ``[controller]``
table (the hand design's structure) and with one alternative structure, and
prints: problem, structure, hand khf (dB) and whether the hand design is
certified under the same dense checks, automatic khf (dB), certified, wall
time. Where the spec's ``[prefilter]`` differs from the hand design's
prefilter structure (fip_paper), the hand's G structure is run once more with
the hand's F structure too.

    python benchmarks/bench_vs_hand.py [--only toolbox_1] [--jobs 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import qftsynth as qs
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.run import run_synthesis

ROOT = Path(__file__).resolve().parents[1]

# the alternative structure tried beside the hand design's own
ALTERNATIVES = {
    "toolbox_1": qs.ControllerStructure(real_zeros=1, real_poles=2),
    "toolbox_2": qs.ControllerStructure(real_zeros=2, real_poles=3),
    # the relaxation of the paper's structure merges two zeros and two poles into
    # double roots (benchmarks/relaxation_floor.py): let them be complex pairs
    # (the same relative degree, so khf compares directly)
    "fip_paper": qs.ControllerStructure(integrators=2, real_zeros=1, complex_zeros=1,
                                        complex_poles=1),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=list(ALTERNATIVES))
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print("command: python benchmarks/bench_vs_hand.py " + " ".join(sys.argv[1:]))
    rows = []
    for name in args.only:
        problem = qs.load_spec(ROOT / "examples" / f"{name}.toml")
        hand = problem.hand_designs[0]
        hd = qs.Design(hand.controller, hand.prefilter, name=hand.name)
        hr = qs.verify(problem, hd, time_domain=False)
        runs = [("hand's", problem.controller, problem.prefilter),
                ("alternative", ALTERNATIVES[name], problem.prefilter)]
        if hand.prefilter is not None and problem.prefilter is not None:
            hand_f = qs.PrefilterStructure.of(hand.prefilter)
            if hand_f != problem.prefilter:
                runs.append(("hand's G and F", problem.controller, hand_f))
        for label, structure, pre in runs:
            prob = dataclasses.replace(problem, controller=structure, prefilter=pre)
            t0 = time.perf_counter()
            res = run_synthesis(prob, options=SynthOptions(seed=args.seed, n_jobs=args.jobs))
            dt = time.perf_counter() - t0
            what = structure.describe()
            if label == "hand's G and F":
                what += f"; F {pre.describe()}"
            rows.append((problem.name, f"{label}: {what}",
                         f"{hd.khf_db:.2f}", "yes" if hr.certified else "no",
                         f"{res.design.khf_db:.2f}", "yes" if res.certified else "no",
                         f"{dt:.1f}"))
            print(" | ".join(rows[-1]), flush=True)
    head = ("problem", "structure", "hand khf dB", "hand certified", "auto khf dB",
            "auto certified", "wall s")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    print()
    for r in [head, *rows]:
        print("  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
