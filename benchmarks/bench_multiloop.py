"""The multi-loop synthesizer on the published multi-loop problems, against the
published designs: khf per loop and their sum, certified on the multi-loop closed
loop.

    python benchmarks/bench_multiloop.py [--only qftex15 toolbox_cascade heat_exchanger
                                          heat_exchanger_extended distillation_lv
                                          distillation_lv_loose]
                                         [--time-limit 900] [--jobs 2] [--seed 0]

Per problem: the wall time, whether the result is certified by the multi-loop
check (dense grid, box search, eigenvalues of the multi-loop state matrix), each
loop's khf [dB] and structure and root box, and the published designs' (the QFT
Toolbox's example 15, qftex15.m: g1 126.25 dB + g2 115.69 dB = 241.94 dB; examples
7 and 8, qftex7.m / qftex8.m, cascade: the outer G1 and inner G2; numbers from
../shared/multiloop-problems.md, each re-checked here by the same multi-loop check)
with the structure each has and whether its roots lie in the synthesizer's root box.

Garcia-Sanz's heat exchanger (his book's example 8.1, as the public script
HX_MIMO_2x2_Method2.m of github.com/oygx210/QFT transcribes it): ``heat_exchanger``
is the problem with a diagonal controller on P (the published design is not
diagonal, so it has none to compare with); ``heat_exchanger_extended`` the diagonal
part Gb of his G = Ga·Gb on the extended plant P·Ga, against the published Gb (the
saved shaping files', and the book's equations'). The LV distillation column
(Skogestad & Postlethwaite, section 3.7.2, ±20 % input gains) is a stress test with
no published design: ``distillation_lv`` with specs no diagonal controller meets (the
diagnosis is printed), ``distillation_lv_loose`` with specs one meets. At the end,
one table of every problem run: khf per loop, their sum, the published sum where
there is one, certified, wall time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import qftsynth as qs
from qftsynth.analysis.multiloop import verify_multiloop
from qftsynth.model.design import multiloop_hand_design
from qftsynth.model.problem import ControllerStructure
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.run import run_synthesis

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = {"qftex15": ROOT / "examples" / "qftex15.toml",
            "toolbox_cascade": ROOT / "examples" / "toolbox_cascade.toml",
            "heat_exchanger": ROOT / "examples" / "heat_exchanger_mimo.toml",
            "heat_exchanger_extended": ROOT / "examples" / "heat_exchanger_extended.toml",
            "distillation_lv": ROOT / "examples" / "distillation_lv.toml",
            "distillation_lv_loose": ROOT / "examples" / "distillation_lv_loose.toml"}
# the rows of the closing table, one per problem run
SUMMARY: list[str] = []


def _structure(g) -> str:
    """The pole-zero structure of a ZPK as the [controller] counts read it."""
    def count(roots):
        r = np.asarray(roots, complex)
        zero = np.abs(r) <= 1e-9
        pair = (np.abs(r.imag) > 1e-9 * np.maximum(1.0, np.abs(r))) & ~zero
        return int(np.sum(zero)), int(np.sum(~pair & ~zero)), int(np.sum(pair)) // 2

    _, rz, cz = count(g.zeros)
    ip, rp, cp = count(g.poles)
    return ControllerStructure(integrators=ip, real_zeros=rz, real_poles=rp,
                               complex_zeros=cz, complex_poles=cp).describe()


def _box(g) -> tuple[float, float]:
    roots = np.abs(np.concatenate([g.zeros, g.poles]))
    roots = roots[roots > 1e-9]
    return (float(roots.min()), float(roots.max())) if roots.size else (np.nan, np.nan)


def _row(label: str, khf: float, structure: str, box, root_range, synth: bool) -> str:
    if synth:  # a complex pair's ωn is what the box bounds (with ζ ≤ 1.5 it may be real)
        where = f"searched in [{root_range[0]:.3g}, {root_range[1]:.3g}]"
        if box[0] <= root_range[0] * 1.01 or box[1] >= root_range[1] * 0.99:
            where += ", **a root on the box's edge**"
    else:
        inside = root_range[0] * (1 - 1e-9) <= box[0] and box[1] <= root_range[1] * (1 + 1e-9)
        where = "inside the synthesizer's box" if inside else "**outside** the box"
    return (f"| {label} | {khf:.2f} | {structure} | {box[0]:.3g} … {box[1]:.3g} | "
            f"{where} |")


def run(name: str, path: Path, opts: SynthOptions) -> None:
    problem = qs.load_spec(path)
    t0 = time.perf_counter()
    result = run_synthesis(problem, options=opts)
    seconds = time.perf_counter() - t0
    design = result.design
    boxes = {lp.loop: lp.synthesis.design.extra.get("root_range") or
             lp.problem.root_range for lp in result.loops}
    print(f"\n## {name}: synthesized in {seconds:.0f} s, "
          f"{'CERTIFIED' if result.certified else 'NOT CERTIFIED'} on the multi-loop closed "
          f"loop ({result.method}; order "
          f"{', '.join(problem.loop_labels[i] for i in result.loop_order)})\n")
    print("| design / loop | khf dB | structure | root magnitudes rad/s | root box |")
    print("|---|---|---|---|---|")
    for i, label in enumerate(problem.loop_labels):
        g = design.controllers[i]
        print(_row(f"synth {label}", design.khf_db[i], _structure(g), _box(g), boxes[i],
                   True))
    print(f"| **synth sum** | **{sum(design.khf_db):.2f}** | | | |")
    published_sums = []
    for hand in problem.hand_designs:
        published = multiloop_hand_design(problem, hand)
        check = verify_multiloop(problem, published, time_domain=False)
        for i, label in enumerate(problem.loop_labels):
            g = published.controllers[i]
            print(_row(f"{hand.name} {label}", published.khf_db[i], _structure(g), _box(g),
                       boxes[i], False))
        print(f"| **{hand.name} sum** | **{sum(published.khf_db):.2f}** "
              f"({'certified' if check.certified else 'NOT certified'} here) | | | |")
        published_sums.append(f"{hand.name} {sum(published.khf_db):.2f}"
                              f"{'' if check.certified else ' (not certified)'}")
    print()
    for lp in result.loops:
        print(f"- {problem.loop_labels[lp.loop]} root box searched: {boxes[lp.loop]}")
    for note in result.notes:
        print(f"- note: {note}")
    for line in result.diagnosis:
        print(f"- diagnosis: {line}")
    print()
    print(result.report.table())
    undesigned = [problem.loop_labels[lp.loop] for lp in result.loops if not lp.certified]
    khf = ", ".join(f"{x:.2f}" for x in design.khf_db) + (
        f" ({', '.join(undesigned)}: none met its bounds)" if undesigned else "")
    SUMMARY.append(f"| {name} | {khf} | "
                   f"{sum(design.khf_db):.2f} | {'; '.join(published_sums) or '—'} | "
                   f"{'yes' if result.certified else 'no'} | {seconds:.0f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=list(PROBLEMS), choices=list(PROBLEMS))
    ap.add_argument("--time-limit", type=float, default=900.0,
                    help="the whole multi-loop run's wall-time limit [s], 0 = none")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    opts = SynthOptions(seed=args.seed, n_jobs=args.jobs,
                        time_limit=args.time_limit or None)
    for name in args.only:
        run(name, PROBLEMS[name], opts)
    print("\n| problem | synth khf per loop dB | sum dB | published sum dB | certified | "
          "time s |")
    print("|---|---|---|---|---|---|")
    print("\n".join(SUMMARY))


if __name__ == "__main__":
    main()
