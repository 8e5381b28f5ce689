"""Synthesis on one problem of each class the synthesis issue names, beyond the examples.

    python benchmarks/bench_classes.py [--only unstable lightly_damped ...]

Each problem is written here in the spec format (data, parsed by the loader):
an open-loop unstable plant, a lightly damped one, an integrating non-minimum
phase one, a double integrator with a large gain uncertainty, and an
uncertain time delay. Plant forms are the textbook classes; the parameter
ranges and specs are chosen here. Prints per problem: whether the default
synthesis certifies (with the independent dense check), khf (dB), the worst
excess over every spec (dB; ≤ 0 holds) and the wall time, or the diagnosis
when it does not certify.
"""

from __future__ import annotations

import argparse
import sys
import time

import qftsynth as qs
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.run import run_synthesis

COMMON = """
[[specs]]
type = "stability"
bound = 1.3
"""

PROBLEMS = {
    "unstable": """
name = "unstable-first-order"
[plant]
num = ["k"]
den = ["1", "-a"]
[plant.parameters]
k = { min = 1.0, max = 5.0 }
a = { min = 1.0, max = 3.0 }
[frequencies]
design = [0.1, 1, 5, 10, 50]
[[specs]]
type = "output_disturbance"
bound = 0.2
band = [0.0, 1.0]
[controller]
integrators = 1
real_zeros = 1
real_poles = 1
""",
    "lightly_damped": """
name = "lightly-damped-second-order"
[plant]
num = ["k*wn**2"]
den = ["1", "2*z*wn", "wn**2"]
[plant.parameters]
k = { min = 1.0, max = 2.0 }
wn = { min = 0.8, max = 1.2 }
z = { min = 0.02, max = 0.1 }
[frequencies]
design = [0.05, 0.2, 0.8, 1, 1.2, 5, 20]
[[specs]]
type = "output_disturbance"
bound = 0.3
band = [0.0, 0.1]
[controller]
integrators = 1
real_zeros = 1
complex_zeros = 1
real_poles = 2
""",
    "nonminimum_phase": """
name = "integrating-nonminimum-phase"
[plant]
num = ["-k/z", "k"]
den = ["1", "1", "0"]
[plant.parameters]
k = { min = 1.0, max = 3.0 }
z = { min = 2.0, max = 4.0 }
[frequencies]
design = [0.01, 0.1, 0.3, 1, 3, 10]
[[specs]]
type = "output_disturbance"
bound = 0.5
band = [0.0, 0.05]
[controller]
real_poles = 1
""",
    "double_integrator": """
name = "double-integrator"
[plant]
num = ["k"]
den = ["1", "0", "0"]
[plant.parameters]
k = { min = 0.5, max = 5.0 }
[frequencies]
design = [0.1, 0.5, 1, 2, 5, 10, 50]
[[specs]]
type = "tracking"
upper = { num = [1.2, 1], den = [0.25, 1, 1] }
lower = { num = [1], den = [0.5, 2, 2.5, 1] }
band = [0.0, 2.0]
[controller]
real_zeros = 2
real_poles = 2
[prefilter]
real_poles = 2
""",
    "delay": """
name = "delay-integrating"
[plant]
num = ["k"]
den = ["1", "0"]
delay = "T"
[plant.parameters]
k = { min = 1.0, max = 4.0 }
T = { min = 0.05, max = 0.2 }
[frequencies]
design = [0.05, 0.2, 0.5, 1, 2, 5]
[[specs]]
type = "output_disturbance"
bound = { num = [1, 0], den = [1, 0.5] }
band = [0.0, 0.5]
[controller]
real_poles = 2
""",
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=list(PROBLEMS), choices=list(PROBLEMS))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print("command: python benchmarks/bench_classes.py " + " ".join(sys.argv[1:]))
    print(f"{'problem':28} {'certified':>9} {'check':>6} {'khf dB':>8} {'worst dB':>9} "
          f"{'wall s':>7}")
    for name in args.only:
        problem = qs.loads_spec(PROBLEMS[name] + COMMON)
        t0 = time.perf_counter()
        res = run_synthesis(problem, options=SynthOptions(seed=args.seed))
        dt = time.perf_counter() - t0
        check = qs.verify(problem, res.design, time_domain=False)
        worst = max(c.worst_excess_db for c in check.checks)
        print(f"{problem.name:28} {'yes' if res.certified else 'no':>9} "
              f"{'yes' if check.certified else 'no':>6} {res.design.khf_db:8.2f} "
              f"{worst:+9.2e} {dt:7.1f}", flush=True)
        if not res.certified:
            print(f"  diagnosis: {res.diagnosis}")
        print(f"  G = {res.design.controller_zpk.describe()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
