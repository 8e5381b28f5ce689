"""Is the heater step-target problem feasible for a PI and a first-order F? A brute
force that shares no code with qftsynth's synthesizer or verifier.

    python benchmarks/heater_brute_force.py [--grid 5] [--h 0.025] [--check KP Z P]

benchmarks/steptargets/heater_delay_step.toml: P = k e^{-θs}/(τs + 1), k 1–2,
τ 5–10 s, θ 0.5–1 s; |T| ≤ 1.3; step targets 5 % overshoot and 40 s settling
(2 % band). G = kp·(s + z)/s, F = p/(s + p) (DC gain 1).

For a grid of (kp, z, p), every plant of a ``--grid``^3 grid over (k, τ, θ) is
checked: |T(jω)| = |L/(1 + L)| on 400 frequencies from 1e-3 to 30 rad/s, the
closed loop's stability by the Nyquist criterion on the same loop (L has one
pole at 0, the rest stable: the winding of 1 + L), and the step response of F·T
simulated exactly for the lag and the dead time with the PI and F integrated
at step ``--h`` (the plant's lag and F by their exact one-step maps, the delay
as a shift of whole steps: θ/h is an integer on the grid). Prints the number
of (kp, z, p) that meet everything, the best margins found, and one feasible
triple if any.
"""

from __future__ import annotations

import argparse
import itertools
import math

import numpy as np


def closed_loop_peak(kp, z, k, tau, theta, w):
    s = 1j * w
    loop = kp * (s + z) / s * k * np.exp(-theta * s) / (tau * s + 1)
    return np.abs(loop / (1 + loop)), loop


def crosses_left_of_minus_one(loop):
    """Whether L crosses the negative real axis left of −1 (per plant row): for
    this loop (an integrator, a stable lag, a delay: no open-loop pole in the
    right half-plane) none means no encirclement of −1, a stable closed loop; a
    crossing is counted as unstable (conservative: a PI loop here has none)."""
    im = loop.imag
    flip = np.sign(im[..., :-1]) != np.sign(im[..., 1:])
    t = im[..., :-1] / np.where(flip, im[..., :-1] - im[..., 1:], 1.0)
    re = loop.real[..., :-1] + t * (loop.real[..., 1:] - loop.real[..., :-1])
    return np.any(flip & (re < -1.0), axis=-1)


def steps(kp, z, p, k, tau, theta, h, t_end):
    """y(t) of F·T for a unit reference, rows = (controller, plant) pairs: the PI
    integrated by the rectangle rule, the lag by its exact ZOH map, F by its exact
    map, the delay as a shift of whole steps (θ/h an integer)."""
    n = int(round(t_end / h))
    d = np.rint(theta / h).astype(int)
    a = np.exp(-h / tau)
    af = np.exp(-p * h)
    m = kp.size
    u_hist = np.zeros((n, m))
    y = np.zeros((n, m))
    x = np.zeros(m)
    r = np.zeros(m)
    integ = np.zeros(m)
    cols = np.arange(m)
    for i in range(n):
        r = af * r + (1 - af)
        e = r - x
        integ += kp * z * e * h
        u_hist[i] = kp * e + integ
        j = i - d
        u_del = np.where(j >= 0, u_hist[np.maximum(j, 0), cols], 0.0)
        y[i] = x
        x = a * x + (1 - a) * k * u_del
    return y


def metrics(y, h, band=0.02):
    """(overshoot, settling time) per column of y (final value 1)."""
    over = np.maximum(0.0, y.max(axis=0) - 1.0)
    outside = np.abs(y - 1.0) > band
    last = y.shape[0] - np.argmax(outside[::-1], axis=0)
    settle = np.where(outside.any(axis=0), last * h, 0.0)
    return over, settle


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=5)
    ap.add_argument("--h", type=float, default=0.025)
    ap.add_argument("--check", type=float, nargs=3, metavar=("KP", "Z", "P"),
                    help="check this G = KP(s + Z)/s, F = P/(s + P) only")
    args = ap.parse_args(argv)
    w = np.logspace(-3, math.log10(30), 400)
    k, tau, theta = (np.array(v) for v in zip(*itertools.product(
        np.linspace(1, 2, args.grid), np.linspace(5, 10, args.grid),
        np.linspace(0.5, 1.0, args.grid)), strict=True))
    assert np.allclose(theta / args.h, np.rint(theta / args.h)), "θ/h must be whole"
    triples = np.array([args.check]) if args.check else \
        np.array(list(itertools.product(np.geomspace(0.2, 3, 12), np.geomspace(0.02, 0.5, 12),
                                        np.geomspace(0.05, 2, 10))))
    s = 1j * w
    plant = k[:, None] * np.exp(-theta[:, None] * s) / (tau[:, None] * s + 1)
    ok = []
    peaks = []
    for kp, z, _ in triples:
        loop = kp * (s + z) / s * plant
        peak = np.abs(loop / (1 + loop)).max()
        ok.append(peak <= 1.3 and not crosses_left_of_minus_one(loop).any())
        peaks.append(peak)
    ok = np.array(ok)
    print(f"{len(k)} plants; (kp, z, p) triples: {len(triples)}, "
          f"{int(ok.sum())} with |T| <= 1.3 and a stable loop for every plant")
    cand = triples[ok]
    n_p = k.size
    over, settle = np.zeros(len(cand)), np.zeros(len(cand))
    for c0 in range(0, len(cand), 40):  # 40 controllers × the plants at a time
        part = cand[c0:c0 + 40]
        y = steps(np.repeat(part[:, 0], n_p), np.repeat(part[:, 1], n_p),
                  np.repeat(part[:, 2], n_p), np.tile(k, len(part)), np.tile(tau, len(part)),
                  np.tile(theta, len(part)), args.h, 120.0)
        o, st = metrics(y, args.h)
        over[c0:c0 + 40] = o.reshape(len(part), n_p).max(axis=1)
        settle[c0:c0 + 40] = st.reshape(len(part), n_p).max(axis=1)
    meet = (over <= 0.05) & (settle <= 40.0)
    print(f"of those, meeting 5 % overshoot and 40 s settling on every plant: "
          f"{int(meet.sum())}")
    if args.check:
        print(f"max|T| {peaks[0]:.3f}, worst overshoot {100 * over[0]:.2f} %, worst settling "
              f"{settle[0]:.2f} s")
        return
    if meet.any():
        i = np.flatnonzero(meet)[np.argmin(settle[meet])]
        kp, z, p = cand[i]
        print(f"fastest: G = {kp:.4g}·(s + {z:.4g})/s, F = {p:.4g}/(s + {p:.4g}): "
              f"max|T| {np.array(peaks)[ok][i]:.3f}, overshoot {100 * over[i]:.2f} %, "
              f"settling {settle[i]:.1f} s; khf of G (its gain) {20 * math.log10(kp):.2f} dB")
        j = np.flatnonzero(meet)[np.argmin(cand[meet][:, 0])]
        kp, z, p = cand[j]
        print(f"lowest gain: G = {kp:.4g}·(s + {z:.4g})/s, F = {p:.4g}/(s + {p:.4g}): "
              f"overshoot {100 * over[j]:.2f} %, settling {settle[j]:.1f} s, "
              f"khf {20 * math.log10(kp):.2f} dB")
    else:
        i = int(np.argmin(np.maximum(over / 0.05, settle / 40.0)))
        print(f"closest: G = {cand[i][0]:.4g}·(s + {cand[i][1]:.4g})/s, F = {cand[i][2]:.4g}"
              f"/(s + {cand[i][2]:.4g}): overshoot {100 * over[i]:.2f} %, settling "
              f"{settle[i]:.1f} s")


if __name__ == "__main__":
    main()
