"""The bound-stage NLP's round-0 starts of each problem, solved again under IPOPT
option variants: the best feasible khf, the feasible starts and the CPU time.

    python benchmarks/bench_nlp_starts.py [--only toolbox_2 toolbox_ex5_acc ...]
        [--variant '{"ipopt.mu_max": 1e5}' '{}' ...]

Each problem's synthesis runs (one process, ``n_jobs=1``) until its first NLP
round; that round's data and starts are kept and the synthesis stops. Each
variant (JSON: casadi/IPOPT options laid over the solver's own) then solves every
start one after the other in this process, so the variants of one problem are
measured back to back. A start's entry is ``khf/iterations``, ``*`` when feasible.
Problems are the shipped examples' and the corpus's file stems. The default
variants: ``{"ipopt.mu_max": 1e5}`` (IPOPT's own cap, i.e. the barrier uncapped, as
before ce20f24) and ``{}`` (the solver as it is: mu_max 1e-2).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["toolbox_1", "toolbox_2", "fip_paper", "dycops_dcmotor_fourth_order",
           "horowitz_sidi_dcmotor", "nataraj_tharewal_dcmotor_houpis", "purohit_fopdt_delay",
           "purohit_maglev_unstable_pid", "toolbox_ex5_acc", "toolbox_ex9_flexible",
           "garcia_sanz_heat_exchanger_loop1", "nataraj_kubal_acc90",
           "purohit_maglev_unstable", "toolbox_ex1_proper"]


class _FirstRound(Exception):
    pass


def first_round(path: Path):
    """(NLP data, starts) of the synthesis's first NLP round."""
    import qftsynth as qs
    import qftsynth.synthesis.loopshape as ls
    from qftsynth.synthesis.options import SynthOptions
    from qftsynth.synthesis.run import run_synthesis

    got = []
    real = ls._solve_parallel

    def record(data, starts, workers, *args, **kwargs):
        got.append((data, list(starts)))
        raise _FirstRound

    ls._solve_parallel = record
    try:
        run_synthesis(qs.load_spec(path), options=SynthOptions(time_limit=0, n_jobs=1))
    except _FirstRound:
        pass
    finally:
        ls._solve_parallel = real
    return got[0] if got else None


def solve(data, starts, variant: dict):
    """Every start under ``variant``: (candidates, CPU seconds)."""
    import casadi as ca

    import qftsynth.synthesis.loopshape as ls

    real = ca.nlpsol

    def nlpsol(name, plugin, nlp, opts):
        return real(name, plugin, nlp, {**opts, **variant} if name == "loopshape" else opts)

    ca.nlpsol = nlpsol
    try:
        t0 = time.process_time()
        out = ls._solve_batch(data, starts)
        return out, time.process_time() - t0
    finally:
        ca.nlpsol = real


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=DEFAULT)
    ap.add_argument("--variant", nargs="*", default=['{"ipopt.mu_max": 1e5}', "{}"])
    args = ap.parse_args()
    variants = [json.loads(v) for v in args.variant]
    print("command: python benchmarks/bench_nlp_starts.py " + " ".join(sys.argv[1:]))
    totals = [0.0] * len(variants)
    for name in args.only:
        path = ROOT / "examples" / f"{name}.toml"
        if not path.exists():
            path = ROOT / "benchmarks" / "corpus" / f"{name}.toml"
        rec = first_round(path)
        if rec is None:
            print(f"{name}: no NLP round")
            continue
        data, starts = rec
        print(f"{name} ({len(starts)} starts)")
        for k, v in enumerate(variants):
            out, cpu = solve(data, starts, v)
            totals[k] += cpu
            feas = [c for c in out if c.feasible]
            best = 20 * min((c.log10_khf for c in feas), default=np.inf)
            print(f"  {json.dumps(v):28s} cpu {cpu:6.2f} s  best {best:8.2f} dB  feasible "
                  f"{len(feas)}/{len(out)}  " + " ".join(
                      f"{20 * c.log10_khf:.1f}{'*' if c.feasible else ''}/{c.iterations}"
                      for c in out))
    print("CPU seconds in all: " + ", ".join(f"{json.dumps(v)} {t:.1f}"
                                             for v, t in zip(variants, totals, strict=True)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
