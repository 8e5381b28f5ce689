"""One polish solve (``polish.polish_on_samples``): IPOPT's default MUMPS settings
against the polish's (``polish._MUMPS``: AMD ordering, a 50 % workspace), and
every sampled point against only those that can bind (the polish's ``prune_db``
and ``prune_far_db``), in the same run.

    python benchmarks/bench_polish.py [--example toolbox_1] [--plants 10] [--repeat 2]
    python benchmarks/bench_polish.py --synthesis [--example toolbox_1]
    python benchmarks/bench_polish.py --synthesis --orderings 0 6 [--example SPEC.toml]

``--synthesis`` instead records every polish program of a synthesis of the
example (``run_synthesis``, one job) and solves each again twice: by constraint
generation (the polish's working set, ``polish._WORKING_PER_GROUP``) and with
every kept point in the program at once (``polish._WORKING_SHARE = 0``). Both
must reach the same khf (or the working set a lower one: a solution that holds
on every point is a local optimum of the whole program too). With ``--orderings``,
each program is solved again under each MUMPS ordering named (ICNTL(7): 0 AMD,
2 AMF, 3 SCOTCH, 4 PORD, 5 METIS, 6 QAMD, 7 automatic) instead: the same
program and start, only the linear solver's elimination order differs.
``--example`` is an example's name or a spec file's path (a corpus problem).

The program: the example's controller structure, started from its hand design
(same structure), with every spec imposed on the template-boundary plants of a
grid of ``--plants`` points per uncertain parameter at the synthesizer's design
frequencies. Prints the sampled points, IPOPT's status, iterations, khf and the
best wall time of ``--repeat`` solves per setting, and the ratios against the
first row. The MUMPS settings must reach the same khf (only the linear solver's
ordering and workspace differ); the pruned program should too (the points it
drops lie far inside every bound at the start).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import qftsynth as qs
import qftsynth.synthesis.polish as pl
from qftsynth.model.plant import sample_parameters
from qftsynth.synthesis.loopshape import LoopShapeOptions
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.parametrization import Parametrization, parameters_of
from qftsynth.synthesis.prepare import design_frequencies
from qftsynth.synthesis.structure import stability_poly

ROOT = Path(__file__).resolve().parents[1]


def synthesis_programs(problem, orderings: list[int] | None = None) -> int:
    """The polish programs of one synthesis, by constraint generation and on every
    point, or under each MUMPS ordering of ``orderings``."""
    import qftsynth.synthesis.polishrounds as synth

    calls = []
    solve = synth.polish_on_samples

    def record(*a, **k):
        calls.append((a, dict(k)))
        return solve(*a, **k)

    synth.polish_on_samples = record
    try:
        qs.run_synthesis(problem, options=SynthOptions(time_limit=None, n_jobs=1))
    finally:
        synth.polish_on_samples = solve
    print(f"{problem.name}: {len(calls)} polish programs in its synthesis")
    print(f"{'call':>4} {'points':>7} {'setting':22} {'working':>8} {'status':>18} "
          f"{'iter':>5} {'khf dB':>10} {'s':>7}")
    share, mumps = pl._WORKING_SHARE, dict(pl._MUMPS)
    if orderings:
        settings = [(f"MUMPS ordering {o}", share, {**mumps, "ipopt.mumps_pivot_order": o})
                    for o in orderings]
    else:
        settings = [("constraint generation", share, mumps), ("every point", 0.0, mumps)]
    totals = [0.0] * len(settings)
    for k, (a, kw) in enumerate(calls):
        kw["options"] = replace(kw["options"], max_seconds=600.0)
        for j, (label, value, solver) in enumerate(settings):
            pl._WORKING_SHARE, pl._MUMPS = value, solver
            t0 = time.perf_counter()
            pol = pl.polish_on_samples(*a, **kw)
            dt = time.perf_counter() - t0
            totals[j] += dt
            print(f"{k:4d} {pol.n_points:7d} {label:22} {pol.n_working:8d} "
                  f"{pol.status[:18]:>18} {pol.iterations:5d} {20 * pol.log10_khf:10.4f} "
                  f"{dt:7.2f}", flush=True)
    pl._WORKING_SHARE, pl._MUMPS = share, mumps
    print("total: " + ", ".join(f"{label} {t:.1f} s" for (label, _, _), t in
                                zip(settings, totals, strict=True))
          + f"; ratio {totals[1] / max(totals[0], 1e-9):.2f} (second / first)")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", default="toolbox_1")
    ap.add_argument("--plants", type=int, default=10, help="grid points per parameter")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--synthesis", action="store_true",
                    help="the polish programs of a synthesis, with and without "
                         "constraint generation")
    ap.add_argument("--orderings", nargs="*", type=int, default=None,
                    help="with --synthesis: MUMPS orderings (ICNTL(7)) to compare instead")
    args = ap.parse_args()
    print("command: python benchmarks/bench_polish.py " + " ".join(sys.argv[1:]))
    spec = Path(args.example) if args.example.endswith(".toml") else \
        ROOT / "examples" / f"{args.example}.toml"
    problem = qs.load_spec(spec)
    if args.synthesis:
        return synthesis_programs(problem, args.orderings)
    hand = next(h for h in problem.hand_designs)
    structure = problem.controller
    sign = 1 if hand.controller.gain > 0 else -1
    param = Parametrization(structure, sign)
    x0 = parameters_of(param, hand.controller)
    opts = LoopShapeOptions()
    lbx, ubx = param.bounds(problem.design_omega.min() / 10 ** opts.root_decades,
                            problem.design_omega.max() * 10 ** opts.root_decades, opts.zeta)
    lbx, ubx = np.minimum(lbx, x0), np.maximum(ubx, x0)
    omega = design_frequencies(problem, SynthOptions().frequencies_per_decade)
    values = sample_parameters(problem.plant.parameters, "grid", args.plants)
    tpl = qs.templates(problem, omega, values=values)
    stab = [stability_poly(problem, problem.plant.nominal_values(), structure)]
    shift = SynthOptions().stability_shift * float(problem.design_omega.min())
    print(f"{problem.name}: {structure.describe()}, start = hand design "
          f"'{hand.name}', {values.shape[0]} plants x {omega.size} frequencies")
    print(f"{'setting':44} {'points':>7} {'status':>18} {'iter':>5} {'khf dB':>8} "
          f"{'best s':>7}")
    tuned = dict(pl._MUMPS)
    prune = (SynthOptions().polish_prune_db, SynthOptions().polish_prune_far_db)
    settings = (("IPOPT's MUMPS defaults, every point", {}, (np.inf, np.inf)),
                ("polish MUMPS (AMD, 50 % workspace), every point", tuned, (np.inf, np.inf)),
                ("polish MUMPS, points that can bind", tuned, prune))
    best = []
    for label, mumps, (near, far) in settings:
        pl._MUMPS = mumps
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            pol = pl.polish_on_samples(
                problem, structure, sign, x0, tpl, stab, lbx, ubx,
                pl.PolishOptions(margin_db=SynthOptions().polish_margin_db,
                                 tracking_margin_db=SynthOptions().polish_tracking_margin_db,
                                 stability_shift=shift, max_iter=150,
                                 prune_db=near, prune_far_db=far))
            times.append(time.perf_counter() - t0)
        best.append(min(times))
        print(f"{label[:44]:44} {pol.n_points:7d} {pol.status[:18]:>18} {pol.iterations:5d} "
              f"{20 * pol.log10_khf:8.3f} {best[-1]:7.2f}", flush=True)
    pl._MUMPS = tuned
    print(f"ratio first row / second: {best[0] / best[1]:.2f}; first / third: "
          f"{best[0] / best[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
