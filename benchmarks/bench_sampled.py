"""Exact ZOH equivalents of plant families: cost against the number of plants.

    python benchmarks/bench_sampled.py [--sizes 100 1000 10000]

For n random third-order plants with a fractional delay (the augmented
exponentials of qftsynth.model.sampled, two per plant), prints per n: the seconds of
``qftsynth.model.sampled.expm_batch`` on the stack of augmented matrices against
``scipy.linalg.expm`` on the same stack (measured in the same run), their
ratio, the largest relative difference between the two, and the seconds of
``zoh_rows`` for the whole family; then the growth exponent of each cost
(slope of log seconds against log n; 1 = linear).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy.linalg

from qftsynth.model.sampled import expm_batch, zoh_rows


def _family(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    poles = -rng.uniform(0.1, 200.0, size=(n, 3))
    den = np.stack([np.poly(p) for p in poles])
    num = np.stack([np.array([0.0, 0.0, rng.uniform(1, 5), rng.uniform(1, 50)])
                    for _ in range(n)])
    return num, den, rng.uniform(0.0, 0.0023, size=n)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="*", type=int, default=[100, 1000, 10000])
    ap.add_argument("--period", type=float, default=0.001)
    args = ap.parse_args()
    print("command: python benchmarks/bench_sampled.py " + " ".join(sys.argv[1:]))
    print(f"{'plants':>8} {'expm_batch s':>12} {'scipy s':>9} {'ratio':>7} "
          f"{'max rel diff':>12} {'zoh_rows s':>10}")
    rng = np.random.default_rng(0)
    rows = []
    for n in args.sizes:
        num, den, delay = _family(n, rng)
        a = np.zeros((n, 4, 4))  # [[A, B], [0, 0]] of each plant's companion form
        a[:, 0, :3] = -den[:, 1:]
        a[:, 1, 0] = a[:, 2, 1] = 1.0
        a[:, 0, 3] = 1.0
        a *= args.period
        t0 = time.perf_counter()
        mine = expm_batch(a)
        t_mine = time.perf_counter() - t0
        t0 = time.perf_counter()
        ref = scipy.linalg.expm(a)
        t_ref = time.perf_counter() - t0
        diff = float(np.max(np.abs(mine - ref) / np.maximum(1.0, np.abs(ref))))
        t0 = time.perf_counter()
        zoh_rows(num, den, args.period, delay)
        t_zoh = time.perf_counter() - t0
        rows.append((n, t_mine, t_ref, t_zoh))
        print(f"{n:8d} {t_mine:12.4f} {t_ref:9.3f} {t_ref / t_mine:7.1f} {diff:12.2e} "
              f"{t_zoh:10.4f}", flush=True)
    if len(rows) >= 2:
        arr = np.array(rows, float)
        logn = np.log(arr[:, 0])
        for j, label in ((1, "expm_batch"), (2, "scipy expm"), (3, "zoh_rows")):
            print(f"growth exponent of {label}: {np.polyfit(logn, np.log(arr[:, j]), 1)[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
