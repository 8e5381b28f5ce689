"""Templates of a costly callable plant: serial against parallel (joblib, loky).

The plant is a flexible structure: a chain of 20 masses joined by springs,
with 20 lightly damped modes (modal damping ζ), force in and position out at
the first mass: a 40-state ``control.StateSpace`` built by a module-level
factory for each parameter sample (stiffness k, mass m, damping ratio ζ
uncertain). Its templates are computed with ``qftsynth.qft.templates`` at
``n_jobs=1`` and ``n_jobs=2`` (joblib's default loky backend) in the same run,
for both ways :class:`qftsynth.CallablePlant` can evaluate P(jω):

* ``control``: the system's own evaluation ``sys(1j*omega)`` (python-control
  solves (jωI − A) x = B frequency by frequency in Python): what
  CallablePlant did before the batched path existed;
* ``auto`` (the default): one batched LAPACK solve over all frequencies,
  bit-identical here to the ``control`` result.

The threading backend, selected with ``joblib.parallel_config`` only, is timed
too (LAPACK releases the GIL, and threads need no worker start-up).

Wall times are the best of ``--repeat`` runs (other processes on the machine
inflate single runs). The first parallel call, which starts the worker
processes and imports numpy, python-control and qftsynth in them, is timed
separately. A pure-Python calibration shows the speed-up the machine allows
at the moment (2 cores, possibly shared).

Run: python benchmarks/bench_templates.py [--points 8] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time

import control
import joblib
import numpy as np

import qftsynth as qs
from qftsynth.model.plant import CallablePlant, Parameter

N_MASSES = 20

PARAMETERS = (
    Parameter("k", 0.8, 1.25, 1.0),      # spring stiffness [N/m]
    Parameter("m", 0.9, 1.1, 1.0),       # each mass [kg]
    Parameter("zeta", 0.005, 0.02, 0.01),  # modal damping ratio of every mode
)


def flexible_chain(k: float, m: float, zeta: float) -> control.StateSpace:
    """Force on mass 1 -> position of mass 1; 20 masses, wall spring at mass 1, free end."""
    n = N_MASSES
    stiffness = k * (2.0 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1))
    stiffness[-1, -1] = k
    # modal damping: the same ζ for every mode, from the undamped modes of K/m
    w2, modes = np.linalg.eigh(stiffness / m)
    damping = modes @ np.diag(2.0 * zeta * np.sqrt(w2)) @ modes.T   # D/m
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-stiffness / m, -damping]])
    b = np.zeros((2 * n, 1))
    b[n, 0] = 1.0 / m
    c = np.zeros((1, 2 * n))
    c[0, 0] = 1.0
    return control.ss(a, b, c, [[0.0]])


def burn(n: int) -> int:
    total = 0
    for i in range(n):
        total += i * i
    return total


def timed(fn) -> tuple[float, float, object]:
    """(wall time, CPU time of this process, result) of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def best_times(fns, repeat: int) -> list[tuple[float, float, object]]:
    """Best (wall, cpu, result) of each function, runs interleaved.

    Interleaving gives each function the same share of whatever else the
    machine is running at the time.
    """
    best = [(np.inf, np.inf, None)] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            run = timed(fn)
            if run[0] < best[i][0]:
                best[i] = run
    return best


def calibrate(repeat: int) -> float:
    work = [2_000_000] * 6
    (serial, _, _), (parallel, _, _) = best_times(
        [lambda: [burn(n) for n in work],
         lambda: joblib.Parallel(n_jobs=2)(joblib.delayed(burn)(n) for n in work)], repeat)
    return serial / parallel


def problem(evaluation: str, n_freq: int, points: int) -> qs.Problem:
    # from half the first mode to twice the last one (nominal ω1 = 0.077, ω20 = 2.0 rad/s)
    omega = np.logspace(np.log10(0.035), np.log10(4.0), n_freq)
    return qs.Problem(f"chain-{evaluation}", CallablePlant(flexible_chain, PARAMETERS,
                                                          evaluation=evaluation),
                      (qs.Spec.stability(1.2),), omega, sampling=qs.Sampling("grid", points))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=8,
                        help="grid points per uncertain parameter (3 parameters)")
    parser.add_argument("--freqs", type=int, nargs="+", default=[20, 50],
                        help="numbers of frequencies to time")
    parser.add_argument("--repeat", type=int, default=3, help="runs per timing (best kept)")
    args = parser.parse_args()
    print("$ " + shlex.join([os.path.relpath(sys.executable), *sys.argv]))
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, control "
          f"{control.__version__}, joblib {joblib.__version__}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"plant: {2 * N_MASSES}-state chain of {N_MASSES} lightly damped modes, "
          f"{args.points}^3 grid + nominal\n")

    t0 = time.perf_counter()
    cold = problem("auto", args.freqs[0], 2)
    qs.templates(cold, n_jobs=2)
    cold_s = time.perf_counter() - t0
    ideal = [calibrate(args.repeat)]

    header = (f"{'evaluation':<10} {'samples':>7} {'freqs':>5} {'n_jobs=1 [s]':>12} "
              f"{'n_jobs=2 [s]':>12} {'speed-up':>8} {'CPU ms/sample':>13} {'identical':>9}")
    print(header)
    print("-" * len(header))
    results = {}
    for n_freq in args.freqs:
        probs = [problem(evaluation, n_freq, args.points) for evaluation in ("control", "auto")]
        runs = best_times([lambda p=p, j=j: qs.templates(p, n_jobs=j)
                           for p in probs for j in (1, 2)], args.repeat)
        for i, evaluation in enumerate(("control", "auto")):
            (t1, cpu1, serial), (t2, _, par) = runs[2 * i], runs[2 * i + 1]
            same = np.array_equal(serial.response, par.response)
            results[evaluation, n_freq] = (t1, serial)
            print(f"{evaluation:<10} {serial.n_plants:>7} {n_freq:>5} {t1:>12.3f} {t2:>12.3f} "
                  f"{t1 / t2:>7.2f}x {1e3 * cpu1 / serial.n_plants:>13.2f} {str(same):>9}")
    prob = problem("auto", args.freqs[-1], args.points)
    with joblib.parallel_config(backend="threading"):
        (t1, _, serial), (t2, _, par) = best_times(
            [lambda: qs.templates(prob, n_jobs=1), lambda: qs.templates(prob, n_jobs=2)],
            args.repeat)
    same = np.array_equal(serial.response, par.response)
    print(f"{'auto, thr.':<10} {serial.n_plants:>7} {args.freqs[-1]:>5} {t1:>12.3f} "
          f"{t2:>12.3f} {t1 / t2:>7.2f}x {'':>13} {str(same):>9}")
    print("(n_jobs=2: loky processes, joblib's default; 'auto, thr.': "
          "joblib.parallel_config(backend=\"threading\"))")
    print()
    print(f"first n_jobs=2 call of the run (starts 2 loky workers, imports in them): "
          f"{cold_s:.2f} s; later calls reuse the workers")
    ideal.append(calibrate(args.repeat))
    print(f"calibration, pure-Python work split over 2 loky workers: {ideal[0]:.2f}x before, "
          f"{ideal[1]:.2f}x after the table (the ceiling while other processes run)")
    for n_freq in args.freqs:
        (tc, ref), (ta, fast) = results["control", n_freq], results["auto", n_freq]
        err = np.max(np.abs(fast.response - ref.response) / np.abs(ref.response))
        print(f"{n_freq} frequencies: batched solve vs sys(1j*omega): {tc / ta:.2f}x "
              f"faster serially, max relative difference {err:.1e}")

    # chunking: what one task per sample costs against a few large chunks per worker
    prob = problem("auto", args.freqs[-1], args.points)
    values = qs.templates(prob, n_jobs=1).parameters
    omega = prob.design_omega
    n = values.shape[0]
    print(f"\nchunking ({n} samples, {omega.size} frequencies, n_jobs=2, batched solve):")
    print(f"{'chunk size':>12} {'tasks':>6} {'wall [s]':>9}")
    chunks = (1, 8, None)
    runs = best_times([lambda c=c: prob.plant.response(values, omega, n_jobs=2, chunk_size=c)
                       for c in chunks], args.repeat)
    for chunk, (wall, _, _) in zip(chunks, runs, strict=True):
        size = chunk or -(-n // 6)
        label = f"{size} (default)" if chunk is None else str(size)
        print(f"{label:>12} {-(-n // size):>6} {wall:>9.3f}")


if __name__ == "__main__":
    main()
