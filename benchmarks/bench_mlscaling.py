"""How the cost of a multi-loop design grows with the number of loops n and with the
number of plant samples: the stages the sequential design repeats per loop.

    python benchmarks/bench_mlscaling.py [--loops 2 3 4] [--plants 250 1000 4000]

The family: p_ij = k_ij/(s + 1) (n × n, diagonally dominant, the (1, 1) gain
uncertain), the specs of tests/test_ml3x3.py (|s_ii| ≤ 2; |s_ij| ≤ |s/(s + 1)| up
to 1 rad/s), a fixed controller g_i = 0.5/s on every loop. Per (n, plant samples):

- ``bounds``: the templates and QFT bounds of the first loop designed (every other
  loop pending: Horowitz's identity and the g = 0 / g = ∞ brackets), on the
  templates' own plants (fixed: 20);
- ``check 1st``: one dense check (the SISO check a loop's synthesis repeats at every
  candidate) of the last loop's problem (every other loop closed) on the given
  number of plants × the check grid, computed cold;
- ``check again``: the same check once more, on a family that keeps its sampled
  terms (the synthesis checks many designs on one family): the ratio to the first
  is what the value cache saves;
- ``ml check``: ``verify_multiloop`` of diag(g) on the multi-loop closed loop
  (dense grid, eigenvalues; no box search), the certificate's cost.

Each time is the best of ``--repeat`` runs; the ratio columns are against the
smallest case measured in the same run (so a loaded machine slows both).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import qftsynth as qs
from qftsynth.analysis.check import verify_continuous
from qftsynth.analysis.multiloop import verify_multiloop
from qftsynth.lti.tf import ZPK
from qftsynth.model.design import Design, MultiDesign
from qftsynth.qft.bounds import bounds
from qftsynth.qft.templates import templates
from qftsynth.synthesis.multiloop import stage_problem


def spec_text(n: int, plants: int) -> str:
    gains = [["a" if i == j == 0 else f"{(i + 1.0) * 2.0 if i == j else 0.2:g}"
              for j in range(n)] for i in range(n)]
    num = "[" + ", ".join("[" + ", ".join(f'["{k}"]' for k in row) + "]" for row in gains) + "]"
    return f"""
name = "scaling{n}x{n}"
[plant]
num = {num}
den = ["1", "1"]
[plant.parameters]
a = {{ min = 1.0, max = 2.0 }}
[templates]
points = 20
[verification]
points = {max(2, plants // 2)}
random = {plants - max(2, plants // 2)}
[frequencies]
design = [0.1, 1, 10]
[[specs]]
type = "output_disturbance"
name = "margin"
bound = 2.0
[[specs]]
type = "output_disturbance"
name = "interaction"
entries = "off_diagonal"
bound = {{ num = [1, 0], den = [1, 1] }}
band = [0.0, 1.0]
""" + "[[controller]]\nintegrators = 1\n" * n


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def measure(n: int, plants: int, repeat: int, folder: Path) -> dict:
    path = folder / f"s{n}_{plants}.toml"
    path.write_text(spec_text(n, plants))
    problem = qs.load_spec(path)
    g = ZPK(0.5, [], [0.0])
    order = tuple(range(n))
    first, _ = stage_problem(problem, 0, {}, order[1:])
    t_bounds = best(lambda: bounds(first, templates(first)), repeat)
    designed = {i: g for i in range(n - 1)}

    def cold() -> None:
        last, _ = stage_problem(problem, n - 1, designed, ())
        verify_continuous(last, Design(g, None), box_search=False, time_domain=False)

    t_cold = best(cold, repeat)
    last, _ = stage_problem(problem, n - 1, designed, ())
    verify_continuous(last, Design(g, None), box_search=False, time_domain=False)
    t_warm = best(lambda: verify_continuous(last, Design(g, None), box_search=False,
                                            time_domain=False), repeat)
    multi = MultiDesign(tuple(g for _ in range(n)))
    t_ml = best(lambda: verify_multiloop(problem, multi, box_search=False,
                                         time_domain=False), repeat)
    rep = verify_continuous(last, Design(g, None), box_search=False, time_domain=False)
    checked = rep.sampling.rsplit("=", 1)[-1].split()[0]  # "… = 251 plants"
    return {"n": n, "plants": plants, "checked": checked, "omega": rep.omega.size,
            "bounds": t_bounds, "cold": t_cold, "warm": t_warm, "ml": t_ml}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loops", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--plants", type=int, nargs="+", default=[250, 1000, 4000])
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    folder = Path("/tmp") / "qftsynth-bench-mlscaling"
    folder.mkdir(exist_ok=True)
    rows = [measure(n, p, args.repeat, folder) for n in args.loops for p in args.plants]
    base = rows[0]
    print("| n | plants (check) | bounds s | × | check 1st s | × | check again s | again/1st "
          "| ml check s | × |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['checked']} | {r['bounds']:.2f} | "
              f"{r['bounds'] / base['bounds']:.2f} | {r['cold']:.2f} | "
              f"{r['cold'] / base['cold']:.2f} | {r['warm']:.2f} | "
              f"{r['warm'] / r['cold']:.2f} | {r['ml']:.2f} | {r['ml'] / base['ml']:.2f} |")
    print(f"\n(check grid: {base['omega']} frequencies; the ratios × against n = "
          f"{base['n']}, {base['plants']} plants)")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
