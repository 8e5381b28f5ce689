"""Which first stage finds the best basin: the global stage against random multistart.

    python benchmarks/bench_global.py [--only toolbox_1 ...] [--seeds 0 1 2]
                                      [SPEC.toml ...]
    python benchmarks/bench_global.py --refine [toolbox_1 toolbox_2 fip_paper]

For each problem the bound-stage NLP (the QFT bounds at the synthesizer's
design frequencies, nominal stability, the same root box) is solved from

- ``global``: the global stage's seeds (a scrambled Sobol screen of the
  log-root box with the exact lowest feasible stabilizing gain of each root
  set, refined by Nelder–Mead; :mod:`qftsynth.synthesis.globalstage`), and
- ``multistart``: the synthesizer's former first stage, 12 screened random
  starts per sign plus 16 basin-hopping rounds,

for each seed. Printed per problem and method: the best feasible khf on the
bounds (dB) for each seed, the spread over the seeds (dB), and the mean CPU
seconds. Both are judged on the same program, so the lower khf is the better
basin; neither is verified here (the synthesizer's dense check and polish come
after either). Problems: the shipped examples by name, or spec files.

``--refine``: the global stage alone (the synthesizer's bounds, nominal check
and options) with its Nelder–Mead refinements one start at a time by scipy
(``batched=False``, the reference) and all starts in lockstep with one batched
cost call per step (``batched=True``, the default), each run twice in turn;
printed: the wall seconds of each run, their ratio, the best seed (dB) of each
and the cost evaluations of each (the same method: equal up to where a
descent's last step stops at the evaluation limit); then the cost of one root
set's exact cost evaluated alone and as one of a batch of 400 (the same 400
random root sets of the box, ms per set), the reason for batching.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import qftsynth as qs
from qftsynth.synthesis.loopshape import LoopShapeOptions, bound_fields, shape_loop
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.prepare import global_start, prepare, roll_off
from qftsynth.synthesis.structure import stability_poly

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["toolbox_1", "toolbox_2",
           "benchmarks/corpus/nataraj_tharewal_dcmotor_corridor.toml",
           "benchmarks/corpus/purohit_maglev_marginal.toml",
           "benchmarks/corpus/purohit_fopdt_pade.toml"]


def load(name: str) -> qs.Problem:
    path = Path(name) if name.endswith(".toml") else ROOT / "examples" / f"{name}.toml"
    return qs.load_spec(path if path.is_absolute() else ROOT / path)


def round0(problem: qs.Problem, opts: SynthOptions):
    """The synthesizer's round-0 NLP data: (prepared stage, structure, bounds,
    bound fields, nominal stability polynomials, design band)."""
    prep = prepare(problem, opts, {}, lambda s: None)
    st = prep.structures[0]
    bnd = roll_off(prep.bounds, problem, st, prep.signs)
    fields = bound_fields(bnd, phase_step_deg=opts.field_phase_step_deg, dilation_deg=0.0)
    stab = [stability_poly(problem, problem.plant.nominal_values(), st)]
    return prep, st, bnd, fields, stab, (problem.design_omega.min(), problem.design_omega.max())


def best_khf(problem: qs.Problem, method: str, seed: int) -> tuple[float, float]:
    """(best feasible khf on the bounds [dB], CPU s) of one first stage."""
    opts = SynthOptions(seed=seed, n_jobs=1)
    prep, st, bnd, fields, stab, w_range = round0(problem, opts)
    c0 = time.process_time()
    if method == "global":
        g = global_start(problem, st, prep.signs, bnd, opts, lambda s: None)
        ls = LoopShapeOptions(n_starts=0, hops=0, seed=seed, n_jobs=1)
        cands = shape_loop(st, prep.signs, fields, bnd.nominal_response, stab, ls,
                           warm=[(s.sign, s.x) for s in g.seeds], w_range=w_range)
    else:
        ls = LoopShapeOptions(n_starts=12, hops=16, seed=seed, n_jobs=1)
        cands = shape_loop(st, prep.signs, fields, bnd.nominal_response, stab, ls,
                           w_range=w_range)
    cpu = time.process_time() - c0
    feas = [c.log10_khf for c in cands if c.feasible]
    return (20 * min(feas) if feas else np.inf), cpu


def refine(names: list[str]) -> None:
    from dataclasses import replace

    from qftsynth.synthesis.globalstage import GlobalOptions, _Problem, global_stage
    from qftsynth.synthesis.parametrization import Parametrization
    from qftsynth.synthesis.prepare import nominal_check

    print(f"{'problem':34} {'scipy s':>15} {'batched s':>15} {'ratio':>6} "
          f"{'best dB':>17} {'evals':>13} {'ms/set alone':>12} {'in a batch':>10}")
    for name in names:
        problem = load(name)
        opts = SynthOptions()
        prep = prepare(problem, opts, {}, lambda s: None)
        st = prep.structures[0]
        bnd = roll_off(prep.bounds, problem, st, prep.signs)
        plant = stability_poly(problem, problem.plant.nominal_values(), st)
        base = GlobalOptions(n_points=opts.global_points, n_seeds=opts.global_seeds,
                             margin_db=opts.margin_db, seed=opts.seed)
        args = (st, prep.signs, bnd, plant, problem.root_range)
        nominal = nominal_check(problem)
        times = {False: [], True: []}
        got = {}
        for _ in range(2):
            for batched in (False, True):
                t0 = time.perf_counter()
                got[batched] = global_stage(*args, replace(base, batched=batched),
                                            nominal=nominal)
                times[batched].append(time.perf_counter() - t0)
        ratio = np.mean(times[False]) / np.mean(times[True])
        sign = prep.signs[0]
        param = Parametrization(st, sign)
        lo, hi = param.bounds(*problem.root_range, LoopShapeOptions().zeta)
        roots = np.random.default_rng(3).uniform(lo[1:], hi[1:], size=(400, param.n - 1))
        prob = _Problem(param, bnd, bnd.nominal_response, plant, opts.margin_db,
                        opts.stability_shift * float(problem.design_omega.min()),
                        nominal=nominal)
        t0 = time.perf_counter()
        for r in roots:
            prob.costs(r[None, :])
        alone = (time.perf_counter() - t0) / roots.shape[0] * 1e3
        t0 = time.perf_counter()
        prob.costs(roots)
        batch = (time.perf_counter() - t0) / roots.shape[0] * 1e3
        print(f"{problem.name[:34]:34} {' '.join(f'{t:6.2f}' for t in times[False]):>15} "
              f"{' '.join(f'{t:6.2f}' for t in times[True]):>15} {ratio:6.2f} "
              f"{got[False].best_db:8.2f} {got[True].best_db:8.2f} "
              f"{got[False].evaluations:6d} {got[True].evaluations:6d} "
              f"{alone:12.3f} {batch:10.3f}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problems", nargs="*", default=None)
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    ap.add_argument("--refine", action="store_true",
                    help="time the global stage with its refinements one at a time "
                         "(scipy) and batched")
    args = ap.parse_args()
    print("command: python benchmarks/bench_global.py " + " ".join(sys.argv[1:]))
    if args.refine:
        refine(args.problems or ["toolbox_1", "toolbox_2", "fip_paper"])
        return 0
    args.problems = args.problems or DEFAULT
    print(f"{'problem':34} {'method':10} {'khf dB per seed':>30} {'spread':>7} {'cpu s':>6}")
    for name in args.problems:
        problem = load(name)
        for method in ("global", "multistart"):
            runs = [best_khf(problem, method, s) for s in args.seeds]
            khf = np.array([r[0] for r in runs])
            per = " ".join(f"{k:8.2f}" for k in khf)
            spread = float(np.ptp(khf)) if np.all(np.isfinite(khf)) else np.inf
            print(f"{problem.name[:34]:34} {method:10} {per:>30} {spread:7.2f} "
                  f"{np.mean([r[1] for r in runs]):6.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
