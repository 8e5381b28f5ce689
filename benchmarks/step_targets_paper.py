"""The flywheel-pendulum paper's step targets, turned into tracking bounds.

The paper (shared/paper, §III) asks for 20 % overshoot and 40 ms settling and
prints the bounds it made from them by hand:
α(s) = 32.39 (s + 1500)/(s² + 200 s + 48100) (its upper bound) and
β(s) = 1.429e7/((s + 300)(s + 219.3)²) (its lower bound). This prints what
qftsynth derives from the same targets (qftsynth.model.steptargets), the step
figures of both pairs (computed with scipy.signal, independently of the
derivation's own simulation), and how far apart the magnitudes are over the
paper's tracking band, 0.1 … 1000 rad/s.

    python benchmarks/step_targets_paper.py [--band 0.02]
"""

from __future__ import annotations

import argparse

import numpy as np
import scipy.signal

from qftsynth.lti.tf import ZPK
from qftsynth.model.steptargets import StepTargets, _zpk_text, derive_tracking_models

ALPHA = ZPK(32.39, [-1500.0], np.roots([1.0, 200.0, 48100.0]))  # paper §III, upper
BETA = ZPK(1.429e7, [], [-300.0, -219.3, -219.3])                 # paper §III, lower


def figures(model: ZPK, band: float, t_end: float = 0.3) -> tuple[float, float, float, float]:
    """(overshoot %, settling time into ±band [ms], 10-90 % rise [ms], DC gain) by scipy."""
    t = np.linspace(0.0, t_end, 300_001)
    _, y = scipy.signal.step(scipy.signal.ZerosPolesGain(model.zeros, model.poles,
                                                         model.gain), T=t)
    final = float(np.real(model.freqresp(np.array([0.0]))[0]))
    out = np.flatnonzero(np.abs(y - final) > band * final)
    settling = t[out[-1] + 1] if out.size else 0.0
    rise = t[np.argmax(y >= 0.9 * final)] - t[np.argmax(y >= 0.1 * final)]
    return 100 * max(0.0, (y.max() - final) / final), 1e3 * settling, 1e3 * rise, final


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--band", type=float, default=0.02, help="settling band (default 0.02)")
    args = ap.parse_args(argv)
    models = derive_tracking_models(StepTargets(0.20, 0.040, settling_band=args.band))
    rows = [("paper α (upper)", ALPHA), ("derived upper", models.upper),
            ("paper β (lower)", BETA), ("derived lower", models.lower)]
    print(f"targets: 20 % overshoot, settling into ±{100 * args.band:g} % within 40 ms\n")
    print("| model | transfer function | overshoot | settling | 10–90 % rise | DC gain |")
    print("|---|---|---|---|---|---|")
    for name, m in rows:
        os_, ts, tr, dc = figures(m, args.band)
        print(f"| {name} | {_zpk_text(m)} | {os_:.2f} % | {ts:.1f} ms | {tr:.2f} ms | "
              f"{dc:.4f} |")
    w = np.logspace(-1, 3, 400)
    print("\nmagnitude, derived − paper, over 0.1 … 1000 rad/s:")
    for name, mine, theirs in (("upper", models.upper, ALPHA), ("lower", models.lower, BETA)):
        d = 20 * np.log10(np.abs(mine.freqresp(w)) / np.abs(theirs.freqresp(w)))
        j = int(np.argmax(np.abs(d)))
        print(f"  {name}: {d.min():+.2f} … {d.max():+.2f} dB (largest {d[j]:+.2f} dB at "
              f"{w[j]:.4g} rad/s)")
    width_paper = 20 * np.log10(np.abs(ALPHA.freqresp(w)) / np.abs(BETA.freqresp(w)))
    width = 20 * np.log10(np.abs(models.upper.freqresp(w)) / np.abs(models.lower.freqresp(w)))
    for at in (1.0, 10.0, 100.0, 1000.0):
        k = int(np.argmin(np.abs(w - at)))
        print(f"  band width at {at:g} rad/s: paper {width_paper[k]:.2f} dB, derived "
              f"{width[k]:.2f} dB")


if __name__ == "__main__":
    main()
