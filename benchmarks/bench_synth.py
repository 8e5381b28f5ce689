"""Wall time of ``qftsynth synth`` per example on this machine, by stage.

    python benchmarks/bench_synth.py [--jobs 2] [--only toolbox_1 toolbox_2 fip_paper]
                                     [--set polish_prune_db=inf ...]

Prints one row per example: total wall time (including verification), time
per stage, khf (dB), whether the result is certified and its worst excess over
every spec (dB; ≤ 0 means every bound held), against the targets
of the synthesis issue (toolbox examples < 10 s, fip_paper < 30 s), beside the
README's figures before the global stage (``BEFORE``).
``--set NAME=VALUE`` changes a field of ``SynthOptions`` (numbers and true/false
only), e.g. ``--set polish_prune_db=inf polish_prune_far_db=inf`` for a polish
on every sampled point.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import qftsynth as qs
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.run import run_synthesis

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = {"toolbox_1": 10.0, "toolbox_2": 10.0, "fip_paper": 30.0}
# the README's figures before the global stage (commit b5fa869, same machine, one core
# for the NLP starts): wall s and khf dB, the baseline the speed targets are set against
BEFORE = {"toolbox_1": (48.6, 111.23), "toolbox_2": (43.4, 96.94), "fip_paper": (88.6, 186.80)}


def parse_options(pairs: list[str]) -> dict:
    """``NAME=VALUE`` pairs as SynthOptions fields, each converted to its field's
    type (data, never evaluated)."""
    defaults = SynthOptions()
    kinds = {f.name: type(getattr(defaults, f.name)) for f in dataclasses.fields(SynthOptions)}
    out = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or name not in kinds:
            raise SystemExit(f"--set {pair!r}: expected NAME=VALUE with NAME one of "
                             + ", ".join(sorted(kinds)))
        kind = kinds[name]
        try:
            if kind is bool:
                if value.lower() not in ("true", "false"):
                    raise ValueError(value)
                out[name] = value.lower() == "true"
            else:
                out[name] = kind(value)
        except ValueError:
            raise SystemExit(f"--set {pair!r}: {value!r} is not a {kind.__name__}") from None
    return out


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the joblib workers
    are counted when they exit; a loaded machine stretches wall time, not this)."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=list(TARGET_S))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                    help="SynthOptions fields to change")
    args = ap.parse_args()
    changes = parse_options(args.set)
    print("command: python benchmarks/bench_synth.py " + " ".join(sys.argv[1:]))
    print(f"{'example':12} {'wall s':>8} {'target s':>9} {'before s':>9} {'khf dB':>8} "
          f"{'before dB':>9} {'certified':>9} {'worst dB':>9} {'cpu s':>7}  stages")
    for name in args.only:
        problem = qs.load_spec(ROOT / "examples" / f"{name}.toml")
        t0 = time.perf_counter()
        c0 = _cpu()
        res = run_synthesis(problem, options=SynthOptions(n_jobs=args.jobs, **changes))
        dt = time.perf_counter() - t0
        cpu = _cpu() - c0
        stages = ", ".join(f"{k} {v:.1f}" for k, v in res.timings.items() if k != "total")
        worst = max(c.worst_excess_db for c in res.report.checks)
        before = BEFORE.get(name, (float("nan"), float("nan")))
        print(f"{name:12} {dt:8.1f} {TARGET_S.get(name, float('nan')):9.0f} {before[0]:9.1f} "
              f"{res.design.khf_db:8.2f} {before[1]:9.2f} {'yes' if res.certified else 'no':>9} "
              f"{worst:+9.2e} {cpu:7.1f}  {stages}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
