"""How low can khf go for a controller structure? A relaxation solved from many starts.

    python benchmarks/relaxation_floor.py [--example fip_paper | SPEC.toml] [--starts 28]
                                          [--random 4] [--hand] [--seed 0] [--max-iter 300]

Every design certified with *some* prefilter satisfies, at each design
frequency (the check grid contains them) and each plant of the verification
set: every non-tracking spec, and the tracking spread condition
lower ≤ f_j·|T_i| ≤ upper with one free magnitude f_j per frequency (F's own
magnitude is one such choice). Nominal closed-loop stability holds too. This
script solves that program (``polish.polish_on_samples`` with no margins,
on templates of the verification plants, reduced to their boundaries) from
every distinct feasible result of the synthesizer's own bounds stage and from
random starts (``--hand``: the hand designs of the same structure too), and
prints the khf each start reaches. A certified design of the structure cannot go below the
program's global minimum; the printed minimum over starts estimates it (local
solves of a non-convex program: an estimate, not a proof).

For fip_paper this says where the paper's structure stops under this
repository's certificate, whatever the prefilter.
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import time
from pathlib import Path
from queue import Empty

import numpy as np

import qftsynth as qs
from qftsynth.analysis.check import verification_samples
from qftsynth.qft.bounds import bounds as compute_bounds
from qftsynth.qft.templates import plant_samples
from qftsynth.synthesis.loopshape import LoopShapeOptions, bound_fields, shape_loop
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.parametrization import Parametrization, parameters_of
from qftsynth.synthesis.polish import PolishOptions, polish_on_samples
from qftsynth.synthesis.prepare import design_frequencies
from qftsynth.synthesis.structure import larger_structures, stability_poly

ROOT = Path(__file__).resolve().parents[1]


def _problem(name: str) -> qs.Problem:
    path = Path(name)
    if not path.suffix:
        path = ROOT / "examples" / f"{name}.toml"
    return qs.load_spec(path)


def _with_hard_limit(fn, seconds: float):
    """fn() in a forked process, None if it has not returned after ``seconds``.
    IPOPT's own wall-time cap is checked between iterations; from some starts one
    iteration of the large polish program ran for many minutes."""
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=lambda: queue.put(fn()), daemon=True)
    proc.start()
    try:
        return queue.get(timeout=seconds)
    except Empty:
        return None
    finally:
        proc.terminate()
        proc.join()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", default="fip_paper", help="example name or spec file")
    ap.add_argument("--starts", type=int, default=SynthOptions().n_starts,
                    help="screened random starts of the bounds stage")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iter", type=int, default=300)
    ap.add_argument("--max-seconds", type=float, default=120.0, help="IPOPT wall time per start")
    ap.add_argument("--root-decades", type=float, default=LoopShapeOptions().root_decades,
                    help="roots searched in [ω_min/10^d, ω_max·10^d] of the design "
                         "frequencies (the synthesizer's range by default)")
    ap.add_argument("--hand", action="store_true",
                    help="start from the hand designs of the same structure too (the "
                         "paper's FIP design ends infeasible after minutes)")
    ap.add_argument("--random", type=int, default=4,
                    help="random starts of the relaxation itself (roots log-uniform over "
                         "the design band widened a decade, gain of the best bounds-stage "
                         "start), besides the bounds stage's distinct results and the hand "
                         "designs of the same structure)")
    args = ap.parse_args()
    print("command: python benchmarks/relaxation_floor.py " + " ".join(sys.argv[1:]))
    problem = _problem(args.example)
    opts = SynthOptions(seed=args.seed, n_starts=args.starts)
    structure = larger_structures(problem.controller)[0]
    signs = [1, -1] if problem.controller.sign == "auto" else [int(problem.controller.sign)]
    omega = design_frequencies(problem, opts.frequencies_per_decade)

    t0 = time.perf_counter()
    values, _, _ = plant_samples(problem)
    tpl = qs.templates(problem, omega, values=values)
    bnd = compute_bounds(problem, tpl, n_phase=opts.n_phase, n_jobs=1)
    fields = bound_fields(bnd, phase_step_deg=360.0 / opts.n_phase, dilation_deg=0.0)
    stab = [stability_poly(problem, problem.plant.nominal_values(), structure)]
    ls = LoopShapeOptions(margin_db=opts.margin_db, n_starts=args.starts, seed=args.seed)
    cands = shape_loop(structure, signs, fields, bnd.nominal_response, stab, ls,
                       w_range=(problem.design_omega.min(), problem.design_omega.max()))
    feas = sorted([c for c in cands if c.feasible], key=lambda c: c.log10_khf)
    print(f"{problem.name}: structure {structure.describe()}; {omega.size} design "
          f"frequencies; bounds stage: {len(feas)} of {len(cands)} starts feasible "
          f"({time.perf_counter() - t0:.0f} s)")

    ver_values, _, sampling = verification_samples(problem)
    ver_tpl = qs.templates(problem, omega, values=ver_values)
    print(f"relaxation on the verification plants ({sampling}), no margins")
    ranges = LoopShapeOptions()
    shift = opts.stability_shift * float(problem.design_omega.min())
    starts = []
    seen = set()
    for k, c in enumerate(feas):
        key = (c.sign, tuple(np.round(c.x, 3)))
        if key not in seen:
            seen.add(key)
            starts.append((f"bounds {k}", c.sign, c.x, 20 * c.log10_khf))
    for hand in problem.hand_designs if args.hand else ():
        try:
            sign = 1 if hand.controller.gain > 0 else -1
            x = parameters_of(Parametrization(structure, sign), hand.controller)
        except (ValueError, IndexError):
            continue  # another structure
        starts.append((f"hand {hand.name}", sign, x, 20 * x[0]))
    rng = np.random.default_rng(args.seed)
    lo_w = np.log10(problem.design_omega.min()) - 1.0
    hi_w = np.log10(problem.design_omega.max()) + 1.0
    for k in range(args.random):
        sign = feas[0].sign if feas else signs[0]
        param = Parametrization(structure, sign)
        x = rng.uniform(lo_w, hi_w, param.n)
        x[0] = feas[0].x[0] if feas else 0.0
        sl = param.slices()
        for name in ("cz", "cp"):
            idx = np.arange(sl[name].start, sl[name].stop)
            x[idx[1::2]] = rng.uniform(0.3, 0.9, idx[1::2].size)
        starts.append((f"random {k}", sign, x, float("nan")))

    print(f"{'start':>10} {'start dB':>9} {'relaxed dB':>11} {'status':>34} "
          f"{'s':>5}  G roots (|zeros| / |poles|, rad/s)")
    best = np.inf
    for label, sign, x0, start_db in starts:
        param = Parametrization(structure, sign)
        lbx, ubx = param.bounds(problem.design_omega.min() / 10 ** args.root_decades,
                                problem.design_omega.max() * 10 ** args.root_decades,
                                ranges.zeta)
        lbx, ubx = np.minimum(lbx, x0), np.maximum(ubx, x0)
        t1 = time.perf_counter()

        def solve(sign=sign, x0=x0, lbx=lbx, ubx=ubx):
            return polish_on_samples(problem, structure, sign, x0, ver_tpl, stab, lbx, ubx,
                                     PolishOptions(margin_db=0.0, tracking_margin_db=0.0,
                                                   stability_shift=shift,
                                                   max_iter=args.max_iter,
                                                   max_seconds=args.max_seconds,
                                                   prune_db=np.inf,
                                                   prune_far_db=np.inf))  # every point

        pol = _with_hard_limit(solve, args.max_seconds + 60.0)
        if pol is None:
            print(f"{label:>10} {start_db:9.2f} {'-':>11} {'stopped (hard time limit)':>34} "
                  f"{time.perf_counter() - t1:5.0f}", flush=True)
            continue
        z = pol.zpk
        roots = (" ".join(f"{v:.4g}" for v in np.sort(np.abs(z.zeros))) + " / " +
                 " ".join(f"{v:.4g}" for v in np.sort(np.abs(z.poles))))
        ok = pol.feasible
        if ok:
            best = min(best, 20 * pol.log10_khf)
        print(f"{label:>10} {start_db:9.2f} {20 * pol.log10_khf:11.2f} "
              f"{pol.status + ('' if ok else ' (infeasible)'):>34} "
              f"{time.perf_counter() - t1:5.0f}  {roots}", flush=True)
    print(f"lowest relaxed khf over {len(starts)} starts: {best:.2f} dB "
          f"({time.perf_counter() - t0:.0f} s in all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
