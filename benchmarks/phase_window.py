"""How narrow the allowed phase window of a tracking bound gets, against the
bounds' phase grid.

    python benchmarks/phase_window.py [--spec SPEC] [--omega 0.001 0.0157]
                                      [--phases 360 36000]

(default spec: benchmarks/corpus/nataraj_tharewal_dcmotor_corridor.toml)

At a frequency far below crossover, a narrow tracking band and a template
that spans a small fraction of a degree, moderate loop magnitudes are allowed
only in a phase window a fraction of a degree wide; elsewhere the bound asks
for far more. For each ``--phases`` grid this prints, per frequency, the lowest
nominal-loop magnitude the bounds allow anywhere in ±2° of the nominal plant's
phase and the phases where they allow it, and the lowest they allow at the
nominal plant's phase −0.05° (a loop whose controller lags by 0.05° there).
Each grid is uniform (``fine=False``); the last row, "360+f", is the first grid
with the finer grids that ``qftsynth.qft.bounds`` adds where the template is
narrow (``Bounds.fine``), as synth computes them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import qftsynth as qs
from qftsynth.qft.bounds import bounds

ROOT = Path(__file__).resolve().parents[1]


def lowest_allowed(b, j: int, phases: np.ndarray) -> tuple[float, tuple[float, float] | None]:
    """The lowest |L0| [dB, 0.25 dB steps] the bounds at index j allow at any of
    ``phases``, and the range of those phases."""
    for mag in np.arange(-20.0, 140.0, 0.25):
        m = b.margin_db(j, np.full(phases.size, mag), phases, by_index=True)
        ok = np.flatnonzero(m >= 0)
        if ok.size:
            return float(mag), (float(phases[ok.min()]), float(phases[ok.max()]))
    return float("inf"), None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default=str(ROOT / "benchmarks" / "corpus" /
                                          "nataraj_tharewal_dcmotor_corridor.toml"))
    ap.add_argument("--omega", type=float, nargs="*", default=[0.001, 0.0157])
    ap.add_argument("--phases", type=int, nargs="*", default=[360, 36000])
    args = ap.parse_args()
    print("command: python benchmarks/phase_window.py " + " ".join(sys.argv[1:]))
    problem = qs.load_spec(args.spec)
    omega = np.array(args.omega)
    tpl = qs.templates(problem, omega)
    p0 = tpl.response[tpl.nominal_index]
    spread = np.ptp(np.unwrap(np.angle(tpl.response), axis=0), axis=0) * 180 / np.pi
    print(f"{problem.name}: {tpl.n_plants} plants")
    print(f"{'phases':>7} {'bounds s':>8} {'ω rad/s':>9} {'template °':>10} "
          f"{'lowest dB':>9} {'where (deg)':>22} {'at P0 − 0.05° dB':>17}")
    runs = [(n, False) for n in args.phases] + [(args.phases[0], True)]
    for n_phase, fine in runs:
        t0 = time.perf_counter()
        b = bounds(problem, tpl, n_phase=n_phase, fine=fine)
        dt = time.perf_counter() - t0
        label = f"{n_phase}+f" if fine else str(n_phase)
        for j, w in enumerate(omega):
            ph0 = float(np.degrees(np.angle(p0[j])))
            low, where = lowest_allowed(b, j, ph0 + np.linspace(-2, 2, 8001))
            lag, _ = lowest_allowed(b, j, np.array([ph0 - 0.05]))
            where_txt = "-" if where is None else f"{where[0]:.3f} .. {where[1]:.3f}"
            print(f"{label:>7} {dt:8.1f} {w:9.4g} {spread[j]:10.4f} {low:9.2f} "
                  f"{where_txt:>22} {lag:17.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
