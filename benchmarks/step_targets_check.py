"""Step-target problems: synthesize, then check the result independently in time.

    python benchmarks/step_targets_check.py [SPEC ...] [--plants N] [--jobs N] [--seed N]
                                            [--time-limit S] [--design-dir DIR]

For each spec (default: every problem of benchmarks/steptargets/ and the shipped
examples/pitch_rate_step.toml and examples/fip_step.toml) it runs the synthesizer
and then checks the design it returns on plants the synthesizer never saw: N
random points of the parameter box (seeded apart from the verification set) and
every vertex of the box. The check is independent of qftsynth's simulation:

- a continuous loop: python-control's ``feedback`` and ``step_response`` of
  F·P·G/(1 + P·G) on a dense grid (20,001 samples), a dead time as
  python-control's 10th-order Padé approximant (qftsynth uses the exact delay in
  frequency and its own 6th-order Padé in time);
- a sampled loop: the continuous plant's state space stepped exactly (scipy's
  matrix exponential) on 20 sub-steps per period, the controller's difference
  equation from G(z)'s coefficients updated at the sampling instants, the input
  held between them: the continuous output between the samples is checked too.

From each response: overshoot above the final value (the closed loop's DC gain),
the last time it leaves the settling band, the 10–90 % rise. It prints, per
problem, synth's verdict, khf, the time, and the worst figures of the independent
check against the targets; "agrees" when the independent check finds every
target held exactly when synth certified them.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from importlib import metadata
from pathlib import Path

import control
import numpy as np
from scipy.linalg import expm

import qftsynth as qs

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = sorted((ROOT / "benchmarks" / "steptargets").glob("*.toml")) + [
    ROOT / "examples" / "pitch_rate_step.toml", ROOT / "examples" / "fip_step.toml"]


def _box_points(problem, n: int, seed: int) -> np.ndarray:
    params = problem.plant.parameters
    rng = np.random.default_rng(seed)
    lo = np.array([p.min for p in params])
    hi = np.array([p.max for p in params])
    random = lo + rng.random((n, lo.size)) * (hi - lo)
    uncertain = [i for i, p in enumerate(params) if p.uncertain]
    corners = []
    for bits in itertools.product((0, 1), repeat=len(uncertain)):
        row = 0.5 * (lo + hi)
        row[[i for i, p in enumerate(params) if not p.uncertain]] = \
            lo[[i for i, p in enumerate(params) if not p.uncertain]]
        for b, i in zip(bits, uncertain, strict=True):
            row[i] = hi[i] if b else lo[i]
        corners.append(row)
    return np.vstack([random, np.array(corners)])


def _figures(t: np.ndarray, y: np.ndarray, final: float, band: float) -> tuple:
    rel = y / final
    overshoot = max(0.0, float(rel.max()) - 1.0)
    out = np.flatnonzero(np.abs(rel - 1.0) > band)
    settling = 0.0 if out.size == 0 else (math.inf if out[-1] >= t.size - 1
                                          else float(t[out[-1] + 1]))
    up10 = np.flatnonzero(rel >= 0.1)
    up90 = np.flatnonzero(rel >= 0.9)
    rise = float(t[up90[0]] - t[up10[0]]) if up90.size and up10.size else math.inf
    return overshoot, settling, rise


def _continuous(problem, design, row: np.ndarray, t: np.ndarray, band: float) -> tuple:
    p = problem.plant.lti(row[None, :])
    delay = float(problem.plant.delays(row[None, :])[0])
    if delay > 0:
        p = p * control.tf(*control.pade(delay, 10))
    g, f = design.controller, design.prefilter
    # (exact common factors cancelled first: the pendulum's zero at s = 0 against G's
    # integrators; without it python-control keeps a pole at s = 0 in the closed loop)
    loop = control.feedback(control.minreal(p * g, verbose=False), 1)
    if not np.all(np.real(loop.poles()) < 0):
        return math.inf, math.inf, math.inf
    sys_ = f * loop if f is not None else loop
    y = control.step_response(sys_, T=t).outputs
    return _figures(t, np.asarray(y).ravel(), float(np.real(sys_.dcgain())), band)


class _Difference:
    """num(z)/den(z) as the difference equation y[k] = Σ b_i x[k−i] − Σ_{i≥1} a_i y[k−i]
    (coefficients of z^{-i}, the denominator's leading one normalized to 1)."""

    def __init__(self, tf) -> None:
        num = np.asarray(tf.num[0][0], float).ravel()
        den = np.asarray(tf.den[0][0], float).ravel()
        n = den.size
        self.b = np.concatenate([np.zeros(n - num.size), num]) / den[0]
        self.a = den / den[0]
        self.x = np.zeros(n)
        self.y = np.zeros(n)

    def __call__(self, x_k: float) -> float:
        self.x = np.roll(self.x, 1)
        self.x[0] = x_k
        y_k = float(self.b @ self.x - self.a[1:] @ self.y[:-1])
        self.y = np.roll(self.y, 1)
        self.y[0] = y_k
        return y_k


def _sampled(problem, design, row: np.ndarray, t_end: float, band: float) -> tuple:
    period = problem.digital.period
    n_sub = 20
    h = period / n_sub
    p = control.ss(problem.plant.lti(row[None, :]))
    a, b, c, d = (np.asarray(m, float) for m in (p.A, p.B, p.C, p.D))
    nx = a.shape[0]
    aug = np.zeros((nx + 1, nx + 1))
    aug[:nx, :nx], aug[:nx, nx:] = a * h, b * h
    e = expm(aug)  # exact for the input held over a sub-step
    ad, bd = e[:nx, :nx], e[:nx, nx:]
    g = _Difference(design.controller)
    f = _Difference(design.prefilter) if design.prefilter is not None else (lambda r: r)
    delay = int(problem.digital.computation_delay)
    queue = [0.0] * delay  # u computed d periods before it is applied
    n_k = int(math.ceil(t_end / period))
    x = np.zeros((nx, 1))
    ys = np.empty(n_k * n_sub)
    for k in range(n_k):
        y_k = float((c @ x)[0, 0])  # the sample (D = 0: a strictly proper plant)
        queue.append(g(f(1.0) - y_k))
        u = queue.pop(0)
        for j in range(n_sub):
            ys[k * n_sub + j] = float((c @ x)[0, 0] + d[0, 0] * u)
            x = ad @ x + bd * u
    t = h * np.arange(ys.size)
    return _figures(t, ys, _sampled_dc(problem, design, row), band)


def _sampled_dc(problem, design, row: np.ndarray) -> float:
    period = problem.digital.period
    pd = control.c2d(problem.plant.lti(row[None, :]), period, "zoh")
    loop = control.feedback(pd * design.controller, 1)
    sys_ = design.prefilter * loop if design.prefilter is not None else loop
    return float(np.real(sys_.dcgain()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("specs", nargs="*", type=Path, default=DEFAULT)
    ap.add_argument("--plants", type=int, default=300)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=300.0)
    ap.add_argument("--design-dir", type=Path, default=None,
                    help="check the design.json files of a folder (one per problem, "
                         "DIR/<name>/design.json) instead of synthesizing")
    args = ap.parse_args()
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, control "
          f"{control.__version__}, qftsynth {metadata.version('qftsynth')}")
    rows = []
    for spec in args.specs:
        problem = qs.load_spec(spec)
        targets = problem.tracking_spec.step
        t0 = time.perf_counter()
        if args.design_dir is not None:
            design = qs.load_design(args.design_dir / problem.name / "design.json")
            certified = bool(design.extra.get("certified"))
        else:
            res = qs.run_synthesis(problem, options=qs.SynthOptions(
                seed=args.seed, n_jobs=args.jobs, time_limit=args.time_limit or None))
            design, certified = res.design, res.certified
        seconds = time.perf_counter() - t0
        points = _box_points(problem, args.plants, 12345 + args.seed)
        t_end = 3.0 * targets.settling_time
        worst = [0.0, 0.0, 0.0]
        for row in points:
            if problem.digital is None:
                got = _continuous(problem, design, row, np.linspace(0, t_end, 20001),
                                  targets.settling_band)
            else:
                got = _sampled(problem, design, row, t_end, targets.settling_band)
            worst = [max(a, b) for a, b in zip(worst, got, strict=True)]
        held = worst[0] <= targets.overshoot and worst[1] <= targets.settling_time and (
            targets.rise_time is None or worst[2] <= targets.rise_time)
        rows.append((problem.name, certified, design.khf_db, seconds, worst, targets, held,
                     points.shape[0]))
        print(f"{problem.name}: synth {'certified' if certified else 'NOT certified'}, "
              f"khf {design.khf_db:.2f} dB, {seconds:.1f} s; independent check on "
              f"{points.shape[0]} plants: overshoot {100 * worst[0]:.2f} % (target "
              f"{100 * targets.overshoot:g} %), settling {worst[1]:.4g} s (target "
              f"{targets.settling_time:g} s)"
              + (f", rise {worst[2]:.4g} s (target {targets.rise_time:g} s)"
                 if targets.rise_time is not None else "")
              + f": {'agrees' if held == certified else 'DISAGREES'}", flush=True)
    print()
    print("| problem | synth | khf dB | s | plants | worst overshoot | worst settling | "
          "independent |")
    print("|---|---|---|---|---|---|---|---|")
    for name, cert, khf, sec, worst, tg, held, n in rows:
        print(f"| {name} | {'certified' if cert else 'not certified'} | {khf:.2f} | "
              f"{sec:.1f} | {n} | {100 * worst[0]:.2f} % (≤ {100 * tg.overshoot:g} %) | "
              f"{worst[1]:.4g} s (≤ {tg.settling_time:g} s) | "
              f"{'held' if held else 'MISSED'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
