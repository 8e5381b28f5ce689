"""Make examples/toolbox_2_rig.csv: "measured" frequency responses with noise.

The plant family of examples/toolbox_2.toml, P(s) = k·a/(s(s + a)), at a 5 × 5
grid of (k, a) in [1, 10] × [1, 10] (25 cases), each at 200 log-spaced
frequencies from 0.01 to 3000 rad/s, with bounded noise added the way a rig
measurement carries it: the magnitude times (1 + e_m), e_m uniform in
[−0.5 %, +0.5 %], the phase plus e_p, uniform in [−0.5°, +0.5°], independent
for every case and frequency (seeded: the file is the same on every run).

Run from the repository root:  python examples/make_rig_frd.py
The spec that uses the file is examples/toolbox_2_rig.toml.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

#: the grid of the cases, the frequencies and the noise (see the module docstring)
K_VALUES = np.linspace(1.0, 10.0, 5)
A_VALUES = np.linspace(1.0, 10.0, 5)
OMEGA = np.logspace(-2, np.log10(3000.0), 200)
MAG_NOISE = 0.005       # relative, uniform in [−MAG_NOISE, +MAG_NOISE]
PHASE_NOISE_DEG = 0.5   # uniform in [−PHASE_NOISE_DEG, +PHASE_NOISE_DEG]
SEED = 14


def cases() -> list[tuple[str, float, float]]:
    """(label, k, a) of every case, in file order."""
    return [(f"k={k:g} a={a:g}", float(k), float(a)) for k in K_VALUES for a in A_VALUES]


def model_response(k: float, a: float, omega: np.ndarray) -> np.ndarray:
    """P(jω) = k·a/(jω(jω + a)), shape (n_freq,)."""
    s = 1j * omega
    return k * a / (s * (s + a))


def noisy_responses(seed: int = SEED) -> tuple[list[str], np.ndarray]:
    """Labels and the noisy responses, shape (n_cases, n_freq)."""
    rng = np.random.default_rng(seed)
    labels, rows = [], []
    for label, k, a in cases():
        p = model_response(k, a, OMEGA)
        e_m = rng.uniform(-MAG_NOISE, MAG_NOISE, OMEGA.size)
        e_p = np.deg2rad(rng.uniform(-PHASE_NOISE_DEG, PHASE_NOISE_DEG, OMEGA.size))
        labels.append(label)
        rows.append(p * (1.0 + e_m) * np.exp(1j * e_p))
    return labels, np.array(rows)


def write(path: Path, seed: int = SEED) -> None:
    labels, resp = noisy_responses(seed)
    with path.open("w", newline="", encoding="utf-8") as fh:
        fh.write("# toolbox_2's plant k*a/(s(s+a)) on a 5x5 (k, a) grid, 0.5 % / 0.5 deg "
                 f"uniform noise, seed {seed}; made by examples/make_rig_frd.py\n")
        out = csv.writer(fh)
        out.writerow(["case", "omega", "re", "im"])
        for label, row in zip(labels, resp, strict=True):
            for w, p in zip(OMEGA, row, strict=True):
                out.writerow([label, f"{w:.10g}", f"{p.real:.10g}", f"{p.imag:.10g}"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).with_name("toolbox_2_rig.csv")))
    parser.add_argument("--seed", type=int, default=SEED)
    args = parser.parse_args()
    write(Path(args.out), args.seed)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
