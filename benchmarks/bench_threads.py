"""BLAS threads against one thread on the tiny matrices qftsynth computes with.

    python benchmarks/bench_threads.py [--calls N] [--hog]

Times ``scipy.linalg.expm`` of a 6 × 6 matrix (a closed loop's state matrix in the
step responses) N times with OpenBLAS's default thread pool and with one thread
(threadpoolctl, as qftsynth.threads.single_blas_thread sets), in the same run;
``--hog`` first starts one busy process per core, as a loaded machine has.
Prints the seconds and their ratio.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np
from scipy.linalg import expm

from qftsynth.threads import single_blas_thread


def _spin() -> None:
    while True:
        pass


def _time(a: np.ndarray, calls: int) -> float:
    t0 = time.perf_counter()
    for _ in range(calls):
        expm(a)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--hog", action="store_true", help="a busy process per core beside it")
    args = ap.parse_args()
    hogs = [mp.Process(target=_spin, daemon=True) for _ in range(os.cpu_count() or 1)] \
        if args.hog else []
    for h in hogs:
        h.start()
    try:
        a = np.random.default_rng(0).standard_normal((6, 6))
        default = _time(a, args.calls)
        with single_blas_thread():
            one = _time(a, args.calls)
    finally:
        for h in hogs:
            h.terminate()
    hog = " with a busy process per core" if hogs else ""
    print(f"expm of a 6x6 matrix, {args.calls} calls{hog}:")
    print(f"  BLAS default threads  {default:8.3f} s")
    print(f"  one BLAS thread       {one:8.3f} s")
    print(f"  ratio                 {default / one:8.1f}")


if __name__ == "__main__":
    main()
