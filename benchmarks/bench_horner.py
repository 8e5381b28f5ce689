"""The plant responses of the dense check: ``plant.horner`` in place against the
plain ``out = out * s + c``, in the same run.

    python benchmarks/bench_horner.py [--example toolbox_2] [--repeat 5]

Part 1 evaluates the example's verification plants' polynomials on its check
grid in the dense check's chunks (``verify`` takes 400,000 plant-frequency
points a chunk) both ways, says whether the two agree bit for bit (complex
values compared as their raw 64-bit words, so signed zeros count too) and
prints the best of ``--repeat`` times. Part 2 times a whole dense check
(``verify``, no box search, no step responses) of the example's first hand
design with each, alternated.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import qftsynth as qs
import qftsynth.model.plant as plant_module
from qftsynth.analysis.check import verification_samples

ROOT = Path(__file__).resolve().parents[1]


def plain_horner(coeffs: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The baseline: a new array for every coefficient."""
    out = np.zeros((coeffs.shape[0], s.shape[-1]), dtype=complex)
    for j in range(coeffs.shape[1]):
        out = out * s + coeffs[:, j:j + 1]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", default="toolbox_2")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print("command: python benchmarks/bench_horner.py " + " ".join(sys.argv[1:]))
    problem = qs.load_spec(ROOT / "examples" / f"{args.example}.toml")
    values = verification_samples(problem)[0]
    omega = np.union1d(problem.check_omega, problem.design_omega)
    num, den = problem.plant.polynomials(values)
    s = 1j * omega[None, :]
    rows = max(1, 400_000 // omega.size)
    chunks = [(num[i:i + rows], den[i:i + rows]) for i in range(0, values.shape[0], rows)]
    same = True
    best = {}
    for name, f in (("plain", plain_horner), ("in place", plant_module.horner)):
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            got = [(f(a, s), f(b, s)) for a, b in chunks]
            times.append(time.perf_counter() - t0)
        best[name] = min(times)
        if name == "plain":
            ref = got
        else:
            same = all(np.array_equal(x.view(np.uint64), y.view(np.uint64))
                       for pair_a, pair_b in zip(ref, got, strict=True)
                       for x, y in zip(pair_a, pair_b, strict=True))
    print(f"{problem.name}: {values.shape[0]} plants x {omega.size} frequencies, "
          f"{len(chunks)} chunks, numerator and denominator")
    print(f"  plain {best['plain']:.3f} s, in place {best['in place']:.3f} s, ratio "
          f"{best['plain'] / best['in place']:.2f}; bit for bit the same: {same}")
    hand = problem.hand_designs[0]
    design = qs.Design(hand.controller, hand.prefilter, problem=problem.name, name=hand.name)
    fast = plant_module.horner
    walls = {"plain": [], "in place": []}
    try:
        for _ in range(args.repeat):
            for name, f in (("plain", plain_horner), ("in place", fast)):
                plant_module.horner = f
                t0 = time.perf_counter()
                qs.verify(problem, design, time_domain=False, box_search=False)
                walls[name].append(time.perf_counter() - t0)
    finally:
        plant_module.horner = fast
    print(f"  a dense check of '{hand.name}': plain best {min(walls['plain']):.3f} s, "
          f"in place best {min(walls['in place']):.3f} s (alternated, {args.repeat} each)")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
