"""A crude global reference: differential evolution over G's and F's roots on a penalty.

    python benchmarks/de_reference.py [--example fip_paper | SPEC.toml] [--seed 1] [--maxiter 600]

The synthesis issue quotes such a search as the reference for khf. This one
minimizes log10 khf + 100·(sum of the spec excesses in dB over the design
frequencies and the design plant set) + a penalty on the nominal closed-loop
poles' largest real part, over the same log-scaled parameters the synthesizer
uses (G by its zpk gain and roots with sign +1, F by its DC gain and roots), with
scipy.optimize.differential_evolution. Only stability and tracking specs are
penalized. It then runs the dense verification on the result and prints khf
(dB), the penalty left, whether it is certified, and the wall time, beside the
synthesizer's own result when ``--synth`` is given.

It is brute force on purpose (numpy over every design plant, no bounds, no
gradients): an independent check of where the optimum of a problem lies, not
a fast path.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import differential_evolution

import qftsynth as qs
from qftsynth.qft.templates import plant_samples
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.parametrization import DCParametrization, Parametrization
from qftsynth.synthesis.prepare import design_frequencies
from qftsynth.synthesis.run import run_synthesis

ROOT = Path(__file__).resolve().parents[1]


def penalty_function(problem: qs.Problem):
    """(cost(z), n_g, g_param, f_param) for z = [G parameters, F parameters]."""
    values, _, _ = plant_samples(problem)
    w = design_frequencies(problem, SynthOptions().frequencies_per_decade)
    resp = qs.templates(problem, w, values=values).response
    g_param = Parametrization(problem.controller, 1)
    pre = problem.prefilter or qs.PrefilterStructure()
    f_param = DCParametrization(pre.as_controller())
    num, den = problem.plant.polynomials(problem.plant.nominal_values())
    specs = [s for s in problem.specs if s.kind in ("stability", "tracking")]

    def cost(z: np.ndarray) -> float:
        g = g_param.to_zpk(z[:g_param.n])
        t_db = 20 * np.log10(np.abs(1.0 / (1.0 + 1.0 / (resp * g.freqresp(w)[None, :]))))
        excess = 0.0
        for spec in specs:
            act = spec.active(w)
            up = 20 * np.log10(spec.upper_mag(w))
            if spec.kind == "stability":
                excess += np.maximum(t_db.max(axis=0) - up, 0.0)[act].sum()
            else:
                f_db = 20 * np.log10(np.abs(f_param.to_zpk(z[g_param.n:]).freqresp(w)))
                ft = t_db + f_db[None, :]
                lo = 20 * np.log10(spec.lower_mag(w))
                excess += (np.maximum(ft.max(axis=0) - up, 0.0)
                           + np.maximum(lo - ft.min(axis=0), 0.0))[act].sum()
        gn, gd = g.num_den()
        char = np.polyadd(np.polymul(num[0], gn), np.polymul(den[0], gd))
        unstable = max(0.0, float(np.roots(char).real.max()) + 1e-3)
        return float(z[0] + 100.0 * excess + 1000.0 * unstable)

    return cost, g_param, f_param


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", default="fip_paper",
                    help="a shipped example's name, or the path of any spec file")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--maxiter", type=int, default=600)
    ap.add_argument("--synth", action="store_true", help="also run the synthesizer")
    args = ap.parse_args()
    print("command: python benchmarks/de_reference.py " + " ".join(sys.argv[1:]))
    spec = Path(args.example) if args.example.endswith(".toml") else \
        ROOT / "examples" / f"{args.example}.toml"
    problem = qs.load_spec(spec)
    cost, g_param, f_param = penalty_function(problem)
    w_lo = problem.design_omega.min() / 100.0
    w_hi = problem.design_omega.max() * 100.0
    box = [(-2.0, 12.0)] + [(np.log10(w_lo), np.log10(w_hi))] * (g_param.n - 1)
    if problem.has_tracking:
        box += [(-0.05, 0.05)] + [(np.log10(w_lo), np.log10(w_hi) + 2.0)] * (f_param.n - 1)
    t0 = time.perf_counter()
    res = differential_evolution(cost, box, seed=args.seed, maxiter=args.maxiter, popsize=20,
                                 tol=1e-10, polish=False, init="sobol")
    dt = time.perf_counter() - t0
    g = g_param.to_zpk(res.x[:g_param.n])
    f = f_param.to_zpk(res.x[g_param.n:]) if problem.has_tracking else None
    rep = qs.verify(problem, qs.Design(g, f), time_domain=False)
    worst = max((c.worst_excess_db for c in rep.checks), default=0.0)
    print(f"{'search':14} {'khf dB':>8} {'penalty':>9} {'certified':>9} {'worst dB':>9} "
          f"{'wall s':>7}")
    print(f"{'DE':14} {20 * res.x[0]:8.2f} {res.fun - res.x[0]:9.2e} "
          f"{'yes' if rep.certified else 'no':>9} {worst:+9.3f} {dt:7.1f}")
    print(f"  G = {g.describe()}")
    if f is not None:
        print(f"  F = {f.describe()}")
    if args.synth:
        t0 = time.perf_counter()
        syn = run_synthesis(problem)
        print(f"{'synthesizer':14} {syn.design.khf_db:8.2f} {'':>9} "
              f"{'yes' if syn.certified else 'no':>9} {'':>9} {time.perf_counter() - t0:7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
