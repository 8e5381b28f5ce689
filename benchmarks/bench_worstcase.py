"""Cost and findings of the box search (qftsynth.analysis.worstcase) on the shipped examples.

For every hand design of examples/*.toml (and any design.json given as
SPEC=DESIGN arguments), verify once without and once with the box search and
print the extra wall time, the points evaluated, and per spec the sampled
worst excess against the worst found over the parameter box.

    python benchmarks/bench_worstcase.py [examples/toolbox_2.toml=out/design.json ...]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import qftsynth as qs

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _cases(argv: list[str]) -> list[tuple[qs.Problem, qs.Design]]:
    cases = []
    for spec in sorted(EXAMPLES.glob("*.toml")):
        problem = qs.load_spec(spec)
        if not isinstance(problem, qs.Problem):  # a multi-loop example (CONTRACT §8)
            continue
        for h in problem.hand_designs:
            cases.append((problem, qs.Design(h.controller, h.prefilter, problem=problem.name,
                                             name=h.name)))
    for arg in argv:
        spec, design = arg.split("=", 1)
        cases.append((qs.load_spec(spec), qs.load_design(design)))
    return cases


def main(argv: list[str], repeats: int = 3) -> None:
    # the search's own wall time (BoxSearch.seconds, best of the repeats) is the extra
    # cost: on a shared machine the difference of two verify timings is mostly noise
    print("| problem | design | sampled verify s | box search s | points | spec: sampled → "
          "box worst (dB) | certified (samples → box) |")
    print("|---|---|---|---|---|---|---|")
    for problem, design in _cases(argv):
        base = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            report = qs.verify(problem, design, time_domain=False)
            base.append(time.perf_counter() - t0 - report.box.seconds)
        seconds = min(qs.verify(problem, design, time_domain=False).box.seconds
                      for _ in range(repeats))
        box = report.box
        specs = "; ".join(f"{c.spec} {c.sampled_excess_db:+.4g} → {c.excess_db:+.4g}"
                          for c in box.specs)
        print(f"| {problem.name} | {design.name} | {min(base):.2f} | {seconds:.3f} "
              f"| {box.evaluations} | {specs} | {report.certified_on_samples} → "
              f"{report.certified} |")


if __name__ == "__main__":
    main(sys.argv[1:])
