"""The obvious search on purohit_fopdt_pade: how close can a PI with roll-off come?

benchmarks/corpus/purohit_fopdt_pade.toml asks of G = K(s + z)/(s(s + p)) that
|T| <= 1.2 and that the family's tracking spread max|T|/min|T| stays within
upper/lower over [0, 50] rad/s, for P = k(1 - td s/2)/((s + a)(1 + td s/2)).
``qftsynth synth`` finds no such G and returns the closest one it finds (the
least relaxation of the bounds, then a Nelder-Mead descent of the worst
excess). This script is the independent, slow check of that verdict, written
from the spec file's numbers alone: every vertex-and-midpoint plant (27),
59 frequencies in the band, |T| on 200 frequencies up to 1000 rad/s, the
closed-loop poles of every plant by numpy.roots; a 12 x 12 x 12 grid over
(K, z, p), then scipy's Nelder-Mead from the grid's best and five more starts.

Run: python benchmarks/fopdt_brute_force.py   (about a minute)
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

PLANTS = [(k, a, td) for k in np.linspace(1, 3, 3) for a in np.linspace(1, 2, 3)
          for td in np.linspace(0.08, 0.12, 3)]
W = np.unique(np.concatenate([np.logspace(-2, np.log10(50), 50),
                              [0.1, 0.2, 0.5, 1, 2, 5, 8, 10, 50]]))
W_T = np.logspace(-2, 3, 200)


def plant(s):
    return np.array([k * (1 - td * s / 2) / ((s + a) * (1 + td * s / 2)) for k, a, td in PLANTS])


S, S_T = 1j * W, 1j * W_T
P, P_T = plant(S), plant(S_T)
UPPER = 4 / (S ** 2 + 3.3 * S + 4)
LOWER = 9 / (S ** 3 + 7 * S ** 2 + 15 * S + 9)
ROOM_DB = 20 * np.log10(np.abs(UPPER) / np.abs(LOWER))


def worst_excess(x: np.ndarray) -> float:
    """max(tracking spread excess, |T|/1.2 excess) [dB]; 100 + Re(pole) if a loop
    of the 27 is unstable."""
    k_g, z, p = 10.0 ** np.asarray(x, float)
    for k, a, td in PLANTS:
        num = np.polymul([k_g * k], np.polymul([-td / 2, 1], [1, z]))
        den = np.polymul([1, 0], np.polymul([1, p], np.polymul([1, a], [td / 2, 1])))
        worst_pole = np.roots(np.polyadd(den, num)).real.max()
        if worst_pole >= 0:
            return 100.0 + worst_pole
    g = k_g * (S + z) / (S * (S + p))
    t = np.abs(P * g / (1 + P * g))
    spread = 20 * np.log10(t.max(axis=0) / t.min(axis=0)) - ROOM_DB
    g_t = k_g * (S_T + z) / (S_T * (S_T + p))
    peak = 20 * np.log10(np.abs(P_T * g_t / (1 + P_T * g_t)).max() / 1.2)
    return max(float(spread.max()), float(peak))


def main() -> None:
    grid = [(worst_excess(np.log10([k, z, p])), (k, z, p))
            for k in np.logspace(-2, 3, 12) for z in np.logspace(-2, 3, 12)
            for p in np.logspace(-2, 3.7, 12)]
    best, at = min(grid)
    print(f"grid 12^3: least worst excess {best:+.3f} dB at K, z, p = "
          + ", ".join(f"{v:.4g}" for v in at))
    starts = [np.log10(at), [0, 0, 1], [1, 0, 1.5], [2, 0.5, 2], [3, 0, 3], [4, 0, 4]]
    print("Nelder-Mead from six starts:")
    for x0 in starts:
        r = minimize(worst_excess, x0, method="Nelder-Mead",
                     options={"xatol": 1e-6, "fatol": 1e-7, "maxiter": 4000})
        k, z, p = 10.0 ** r.x
        print(f"  {r.fun:+.4f} dB at K = {k:.4g}, z = {z:.4g}, p = {p:.4g} (K/p = {k / p:.4g})")


if __name__ == "__main__":
    main()
