"""The dense check with its chunks of plants on one thread and on two, in the same run.

    python benchmarks/bench_check_threads.py [--repeat 3]

For each case, ``verify_continuous`` of one design (no box search, no time
domain: what the synthesizer's rounds call many times) with ``n_jobs=1`` and
``n_jobs=2``; prints the best of ``--repeat`` runs of each, their ratio, and
whether both gave the same worst excesses and plants (they must: the chunks are
folded in order). The cases: three SISO hand designs (toolbox_1, toolbox_2,
fip_paper) and qftex15's loop 2 on its equivalent plant with the published g1
closed (its terms cached after a first check, as in a synthesis).

Then the small-matrix inverses the multi-loop check uses: 200,000 complex n × n
matrices (n = 2, 3) by ``qftsynth.lti.smallmat.inv_small`` (the adjugate) and by
numpy's LAPACK ``inv``, best of ``--repeat``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import qftsynth as qs
from qftsynth.analysis.check import verify_continuous
from qftsynth.synthesis.multiloop import stage_problem

ROOT = Path(__file__).resolve().parents[1]


def _cases():
    for name in ("toolbox_1", "toolbox_2", "fip_paper"):
        problem = qs.load_spec(ROOT / "examples" / f"{name}.toml")
        hand = problem.hand_designs[0]
        yield name, problem, qs.Design(hand.controller, hand.prefilter, problem=problem.name,
                                       name=hand.name)
    ml = qs.load_spec(ROOT / "examples" / "qftex15.toml")
    hand = ml.hand_designs[0]
    loop2, _ = stage_problem(ml, 1, {0: hand.controllers[0]}, ())
    yield "qftex15 loop 2", loop2, qs.Design(hand.controllers[1], None, problem=loop2.name,
                                             name=hand.name)


def _key(report):
    return [(c.spec, c.worst_excess_db, c.at_frequency) for c in report.checks], \
        [np.asarray(c.worst_plant_by_frequency).copy() for c in report.checks]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"{'case':<16} {'plants':>6} {'freqs':>6} {'1 thread s':>10} {'2 threads s':>11} "
          f"{'ratio':>6} same")
    for name, problem, design in _cases():
        verify_continuous(problem, design, time_domain=False, box_search=False)  # (caches)
        best = {}
        keys = {}
        for _ in range(args.repeat):
            for n_jobs in (1, 2):
                t0 = time.perf_counter()
                rep = verify_continuous(problem, design, time_domain=False, box_search=False,
                                        n_jobs=n_jobs)
                best[n_jobs] = min(best.get(n_jobs, np.inf), time.perf_counter() - t0)
                keys[n_jobs] = _key(rep)
        same = keys[1][0] == keys[2][0] and all(
            np.array_equal(a, b) for a, b in zip(keys[1][1], keys[2][1], strict=True))
        print(f"{name:<16} {rep.n_plants:>6} {rep.omega.size:>6} {best[1]:>10.2f} "
              f"{best[2]:>11.2f} {best[1] / best[2]:>6.2f} {'yes' if same else 'NO'}")
    inverses(args.repeat)


def inverses(repeat: int) -> None:
    from qftsynth.lti.smallmat import inv_small

    rng = np.random.default_rng(0)
    print(f"\n{'n':>2} {'adjugate s':>10} {'LAPACK s':>9} {'ratio':>6}")
    for n in (2, 3):
        m = rng.normal(size=(100, 2000, n, n)) + 1j * rng.normal(size=(100, 2000, n, n))
        best = {}
        for _ in range(repeat):
            for name, fn in (("adjugate", inv_small), ("lapack", np.linalg.inv)):
                t0 = time.perf_counter()
                fn(m)
                best[name] = min(best.get(name, np.inf), time.perf_counter() - t0)
        print(f"{n:>2} {best['adjugate']:>10.3f} {best['lapack']:>9.3f} "
              f"{best['lapack'] / best['adjugate']:>6.2f}")


if __name__ == "__main__":
    main()
