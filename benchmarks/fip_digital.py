"""The flywheel-pendulum paper's three open questions, answered with numbers.

The paper (shared/paper, §IV) leaves open how the QFT controller's control
action compares with other compensators, whether it copes with the sampling
period of a digital controller, and what quantization does. This script

1. synthesizes the continuous design of examples/fip_paper.toml, and for each
   sampling period T (default 0.1 ms … 10 ms, one period of computation delay)
   (a) checks that design discretized by Tustin as the sampled loop it becomes,
   (b) synthesizes G(z), F(z) directly at T for the same specs (the tracking
   band cut at π/T where it reaches past it): certified or not, |G(−1)|, the
   nominal loop's crossover ω_c and ω_c·T;
2. at the board's period (``--board``, default 1 ms) relaxes the specs as little
   as needed if none certifies there: the tracking models α(s), β(s) time-scaled
   to α(s/κ), β(s/κ) (every step target κ times slower, the band κ times
   narrower), the largest κ on a bisection that certifies;
3. simulates the nonlinear pendulum (sin θ₁, the paper's equations (5)-(6)
   before linearization) at the board's period with one period of computation
   delay, the motor's voltage limit and the encoder's 2,000 steps per turn, for
   the digital QFT design, the paper's PID (its derivative filtered, then Tustin)
   and an observer-based LQR (python-control's dlqr and dlqe): the largest
   initial angle each catches, peak voltage, the steady-state voltage ripple the
   encoder causes, and the response to a reference step.

Every number printed is computed in the run. Usage::

    python benchmarks/fip_digital.py [--periods 1e-4 2e-4 ...] [--board 1e-3]
                                     [--time-limit 240] [--out docs/figures] [--quick]

``--quick`` runs two periods and a coarse angle search (minutes, for a look).
The full run takes about 45 minutes on the 2-core development machine.

Sources: the plant and its parameters are the paper's (§II); the voltage limit
is the motor's nominal voltage, 30 V: the paper's motor constants (R_a 2.07 Ω,
L_a 0.620 mH, K_t 52.5 mN·m/A, "Maxon brushed 90 watt") are those of the maxon
RE 35 90 W graphite-brush motor with the 30 V winding (maxon catalogue, RE 35
Ø35 mm, 90 W, order number 273754: nominal voltage 30 V); the encoder is the
paper's 500 counts per turn, quadrature decoded (2,000 steps per turn).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

import qftsynth as qs
from qftsynth.analysis.simulate import NonlinearPlant, simulate
from qftsynth.io.spec import discretize
from qftsynth.lti.tf import ZPK
from qftsynth.model.design import Design
from qftsynth.model.wplane import nyquist_gain
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.run import run_synthesis

ROOT = Path(__file__).resolve().parents[1]
V_MAX = 30.0                     # V, maxon RE 35 (30 V winding) nominal voltage
ENCODER_STEP = 2 * math.pi / 2000  # rad, 500 counts per turn, quadrature
DEG = math.pi / 180


# -- problems ---------------------------------------------------------------------

def sampled_problem(base: qs.Problem, period: float, delay: int = 1,
                    kappa: float = 1.0, stability: float | None = None,
                    tracking: bool = True, larger: bool = False) -> qs.Problem:
    """``base`` with a digital loop at ``period``: design frequencies above π/T
    dropped, every band cut at π/T, the check grid to π/T; with ``kappa`` < 1 the
    tracking models time-scaled, α(s/κ) and β(s/κ), and the tracking band and
    design frequencies scaled by κ; ``stability`` replaces the bound 1.2 on
    |L/(1+L)|; ``tracking=False`` drops the tracking spec (and the prefilter);
    ``larger``: the controller gets one more real zero and one more real pole than
    the paper's structure."""
    ny = math.pi / period
    specs = []
    for s in base.specs:
        lo, hi = s.band
        bound, lower = s.bound, s.lower
        if s.kind == "tracking" and not tracking:
            continue
        if s.kind == "stability" and stability is not None:
            bound = ZPK.constant(stability)
        if s.kind == "tracking" and kappa != 1.0:
            bound, lower = _time_scaled(bound, kappa), _time_scaled(lower, kappa)
            hi = hi * kappa
        specs.append(dataclasses.replace(s, bound=bound, lower=lower, band=(lo, min(hi, ny))))
    w = base.design_omega * (kappa if kappa != 1.0 else 1.0)
    w = np.unique(np.concatenate([w, base.design_omega]))
    w = w[w <= ny * (1 - 1e-9)]
    return dataclasses.replace(base, digital=qs.DigitalLoop(period, delay), specs=tuple(specs),
                               design_omega=w, check_omega=None, hand_designs=(),
                               prefilter=base.prefilter if tracking else None,
                               controller=dataclasses.replace(
                                   base.controller, real_zeros=base.controller.real_zeros + 1,
                                   real_poles=base.controller.real_poles + 1)
                               if larger else base.controller,
                               name=f"{base.name}-T{period * 1e3:g}ms-d{delay}-k{kappa:g}-M"
                               f"{stability or 1.2:g}{'' if tracking else '-stability'}"
                               f"{'-larger' if larger else ''}")


def _time_scaled(m: ZPK | None, kappa: float) -> ZPK | None:
    """M(s/κ): roots times κ, gain so that M(0) is unchanged (a step response κ
    times slower)."""
    if m is None:
        return None
    rel = m.poles.size - m.zeros.size
    return ZPK(m.gain * kappa ** rel, m.zeros * kappa, m.poles * kappa)


def crossover(problem: qs.Problem, design: Design) -> float:
    """The highest frequency where the nominal loop's |L| crosses 1 [rad/s]."""
    top = math.pi / problem.digital.period if problem.digital else 1e6
    w = np.logspace(-1, math.log10(top * (1 - 1e-6)), 4000)
    nominal = problem.plant.nominal_values()[None, :]
    p = problem.loop_plant.response(nominal, w).value[0]
    mag = np.abs(p * design.controller_response(w))
    above = np.flatnonzero(mag >= 1.0)
    return float(w[above[-1]]) if above.size else math.nan


def _digital(design: Design, period: float, name: str) -> Design:
    return Design(design.controller_zpk, design.prefilter_zpk, problem=design.problem, name=name,
                  sampling_period=period)


# -- the nonlinear pendulum -------------------------------------------------------

def fip_constants(problem: qs.Problem, row: np.ndarray | None = None) -> dict[str, float]:
    """The paper's constants (its §II: ρ, ν, φ, γ, ζ) at a parameter row (default
    nominal) of examples/fip_paper.toml."""
    fam = problem.plant
    row = fam.nominal_values() if row is None else row
    p = dict(zip(fam.names, row, strict=True))
    rho = p["Kb"] * p["Kt"] / p["Ra"] + p["b2"]
    nu = p["Kt"] / p["Ra"]
    phi = 1.0 / (p["J1"] + p["m2"] * p["l1"] ** 2)
    gamma = (p["m1"] * p["lC1"] + p["m2"] * p["l1"]) * p["g"]
    zeta = 1.0 / p["JC2"] + phi
    return {"rho": rho, "nu": nu, "phi": phi, "gamma": gamma, "zeta": zeta, "b1": p["b1"]}


def fip_plant(c: dict[str, float], theta0: float) -> NonlinearPlant:
    """Equations (5)-(6) with sin θ₁; state (θ₁, θ₁', θ₂'). The measured output is
    −θ₁: the linearization of (5)-(6) gives Θ₁/E_a = −νφs/(…), the example's plant
    (and the paper's printed transfer function) +νφs/(…), i.e. the rod angle
    counted the other way; checked against the example in :func:`_check_sign`."""
    gp, b1p, pr, nup = c["gamma"] * c["phi"], c["b1"] * c["phi"], c["phi"] * c["rho"], \
        c["nu"] * c["phi"]
    rz, nz = c["rho"] * c["zeta"], c["nu"] * c["zeta"]

    def rhs(_t, x, u):
        s1 = math.sin(x[0])
        return np.array([x[1],
                         gp * s1 - b1p * x[1] + pr * x[2] - nup * u,
                         -gp * s1 + b1p * x[1] - rz * x[2] + nz * u])

    return NonlinearPlant(rhs=rhs, output=lambda x: -x[0], x0=[theta0, 0.0, 0.0],
                          name="nonlinear FIP")


def _check_sign(problem: qs.Problem, c: dict[str, float]) -> float:
    """Largest relative difference between the example's nominal P(jω) and the
    nonlinear model's linearization (numerical Jacobian) with output −θ₁."""
    plant = fip_plant(c, 0.0)
    eps = 1e-7
    a = np.zeros((3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = eps
        a[:, j] = (plant.rhs(0, e, 0.0) - plant.rhs(0, -e, 0.0)) / (2 * eps)
    b = (plant.rhs(0, np.zeros(3), eps) - plant.rhs(0, np.zeros(3), -eps)) / (2 * eps)
    cc = np.array([-1.0, 0.0, 0.0])
    w = np.logspace(0, 3.5, 30)
    got = np.array([cc @ np.linalg.solve(1j * x * np.eye(3) - a, b) for x in w])
    want = problem.plant.response(problem.plant.nominal_values()[None, :], w).value[0]
    return float(np.max(np.abs(got / want - 1)))


# -- the other compensators -------------------------------------------------------

def pid_design(period: float, problem: qs.Problem) -> Design:
    """The paper's PID (9.960s² + 2680s + 160000)/s with its derivative term filtered,
    9.960s/(1 + sT) (a pole at 1/T, below the Nyquist frequency π/T), then Tustin."""
    kd, kp, ki = 9.960, 2680.0, 160000.0
    tau = period
    # Kp + Ki/s + Kd s/(1 + τs) = [(Kp τ + Kd) s² + (Kp + Ki τ) s + Ki] / [s (τ s + 1)]
    num = np.array([kp * tau + kd, kp + ki * tau, ki])
    den = np.array([tau, 1.0, 0.0])
    g = ZPK.from_coeffs(num, den)
    return Design(discretize(g, period, "tustin"), None, problem=problem.name,
                  name="paper PID (filtered, Tustin)", sampling_period=period)


def lqg_design(period: float, problem: qs.Problem, delay: int = 1) -> tuple[Design, dict]:
    """An observer-based LQR on the linear model at the centre of the parameter box
    (geometric means: the plant a designer without QFT would pick for a family
    spanning a factor 2), discrete at ``period`` with the computation delay as a
    state (python-control: c2d, dlqr, dlqe). Weights by Bryson's rule: 5° of angle
    against the full voltage; the Kalman predictor with
    an input disturbance of 1 V rms against the encoder's quantization noise
    (variance q²/12). As G(z) from e = r − y to the command (1 degree of freedom,
    no prefilter)."""
    import control

    fam = problem.plant
    centre = np.array([math.sqrt(p.min * p.max) if p.uncertain else p.nominal
                       for p in fam.parameters])
    sys_c = control.ss(fam.lti(centre))
    sys_d = control.c2d(sys_c, period, "zoh")
    a, b, c = np.asarray(sys_d.A), np.asarray(sys_d.B), np.asarray(sys_d.C)
    n = a.shape[0]
    aa, ba, ca = a, b, c
    for _ in range(delay):  # x⁺ = A x + B u_prev, u_prev⁺ = v
        m = aa.shape[0]
        aa = np.block([[aa, ba], [np.zeros((1, m)), np.zeros((1, 1))]])
        ba = np.vstack([np.zeros((m, 1)), [[1.0]]])
        ca = np.hstack([ca, [[0.0]]])
    m = aa.shape[0]
    q = ca.T @ ca / (5 * DEG) ** 2 + 1e-6 * np.eye(m)
    r = np.array([[1.0 / V_MAX ** 2]])
    k, _, _ = control.dlqr(aa, ba, q, r)
    qn = np.array([[1.0]])
    rn = np.array([[ENCODER_STEP ** 2 / 12]])
    lg, _, _ = control.dlqe(aa, ba, ca, qn, rn)
    lp = aa @ lg  # predictor form: x̂[k+1|k] = A x̂ + B v + A L (y − C x̂)
    ac = aa - ba @ k - lp @ ca
    ctrl = control.ss(ac, lp, k, 0, period)  # from −y (= e at r = 0) to v
    tf = control.tf(ctrl)
    num = np.asarray(tf.num[0][0], float)
    den = np.asarray(tf.den[0][0], float)
    g = ZPK.from_coeffs(num, den)
    info = {"states": n, "K": k.ravel().tolist(),
            "observer_poles_abs_max": float(np.max(np.abs(np.linalg.eigvals(aa - lp @ ca)))),
            "regulator_poles_abs_max": float(np.max(np.abs(np.linalg.eigvals(aa - ba @ k))))}
    return Design(g, None, problem=problem.name, name="observer-based LQR",
                  sampling_period=period), info


# -- the nonlinear runs -----------------------------------------------------------

def catches(problem, design, c, theta0, t_final=3.0, quant=True):
    sim = simulate(problem, design, t_final=t_final, reference=0.0, plant=fip_plant(c, theta0),
                   saturation=V_MAX, quantization=ENCODER_STEP if quant else None)
    theta = sim.states[:, 0]
    tail = theta[int(0.8 * theta.size):]
    ok = sim.bounded and bool(np.all(np.abs(tail) < 2 * DEG))
    return ok, sim


def largest_caught(problem, design, c, steps=14, t_final=3.0) -> float:
    """Largest initial angle (deg, 0 … 90) caught, by bisection after a coarse scan
    (the first failing angle of the scan bounds the search)."""
    scan = np.arange(1.0, 91.0, 4.0)
    last_ok = 0.0
    first_bad = None
    for a in scan:
        if catches(problem, design, c, a * DEG, t_final)[0]:
            last_ok = float(a)
        else:
            first_bad = float(a)
            break
    if first_bad is None:
        return 90.0
    lo, hi = last_ok, first_bad
    for _ in range(steps - len(scan) if steps > len(scan) else 4):
        mid = 0.5 * (lo + hi)
        if catches(problem, design, c, mid * DEG, t_final)[0]:
            lo = mid
        else:
            hi = mid
    return lo


def step_run(problem, design, c, amp_deg=5.0, t_final=0.3):
    return simulate(problem, design, t_final=t_final, reference=amp_deg * DEG,
                    plant=fip_plant(c, 0.0), saturation=V_MAX, quantization=ENCODER_STEP)


def _period_row(base, cont: Design, t: float, delay: int, opts: SynthOptions) -> dict:
    """One row of the sweep: (a) the continuous design by Tustin, checked sampled;
    (b) a design synthesized at T."""
    pt = sampled_problem(base, t, delay)
    tus = Design(discretize(cont.controller_zpk, t, "tustin"),
                 discretize(cont.prefilter_zpk, t, "tustin")
                 if cont.prefilter_zpk is not None else None,
                 problem=pt.name, name="tustin", sampling_period=t)
    rep_a = qs.verify(pt, tus, time_domain=False)
    worst_a = max([c.worst_excess_db for c in rep_a.checks if math.isfinite(c.worst_excess_db)]
                  or [math.nan])
    verdict_a = "certified" if rep_a.certified else (
        f"fails ({rep_a.n_unstable} of {rep_a.n_plants} unstable)" if rep_a.n_unstable
        else "fails")
    ok_b, d, wall = _certifies(pt, opts)
    khf = d.khf_db if d is not None else math.nan
    wc = crossover(pt, d) if d is not None else math.nan
    print(f"| {delay} | {t * 1e3:g} | {math.pi / t:.4g} | {verdict_a} | {_fmt(worst_a, '+.2f')} | "
          f"{'certified' if ok_b else 'not certified'} | {_fmt(khf) if ok_b else '—'} | "
          f"{_fmt(wc, '.4g') if ok_b else '—'} | {_fmt(wc * t, '.2f') if ok_b else '—'} | "
          f"{wall:.0f} |", flush=True)
    return {"T": t, "delay": delay, "a": rep_a.certified, "b": ok_b, "khf": khf, "wc": wc,
            "design": d}


# -- relaxing the specs ------------------------------------------------------------

def _bisect(test, good: float, bad: float, steps: int, found=None):
    """``steps`` bisections between a value where ``test`` succeeds and one where it
    fails; ``test(x) -> (ok, result)``. Returns (the last good value, its result)."""
    for _ in range(steps):
        mid = 0.5 * (good + bad)
        ok, res = test(mid)
        if ok:
            good, found = mid, res
        else:
            bad = mid
    return good, found


_CACHE: dict = {}
_CACHE_PATH: Path | None = None


def _certifies(problem: qs.Problem, opts: SynthOptions) -> tuple[bool, Design | None, float]:
    """Synthesize: (certified, design or None, wall s). With ``--cache`` a result
    found there is reused (its wall time is the one measured when it was made)."""
    import pickle

    key = problem.name
    if key in _CACHE:
        return _CACHE[key]
    t = time.perf_counter()
    try:
        res = run_synthesis(problem, options=opts)
        out = (bool(res.report.certified), res.design, time.perf_counter() - t)
    except qs.QFTError as e:
        print(f"  ({problem.name}: {e})", file=sys.stderr)
        out = (False, None, time.perf_counter() - t)
    _CACHE[key] = out
    if _CACHE_PATH is not None:
        _CACHE_PATH.write_bytes(pickle.dumps(_CACHE))
    return out


def relax(base: qs.Problem, period: float, delay: int, opts: SynthOptions, quick: bool):
    """The paper's specs relaxed as little as needed to certify at ``period``, one
    spec after the other: first the smallest stability bound M (|L/(1+L)| ≤ M, the
    paper's 1.2) with which the stability spec alone certifies (bisection on
    [1.2, 2.4]); then, with that M, the largest κ (tracking models α(s/κ), β(s/κ):
    every step target 1/κ times slower) with which both certify (halving from 1
    down to 1/64, then a bisection)."""
    print(f"\n## Relaxed specs at the board's period T = {period * 1e3:g} ms, d = {delay}\n")
    print("| step | stability bound M | κ | certified | \\|G(−1)\\| dB | wall s |")
    print("|---|---|---|---|---|---|")

    def attempt(**kw):
        return _certifies(sampled_problem(base, period, delay, **kw), opts)

    def row(step, m, k, ok, des, wall):
        db = _fmt(des.khf_db) if ok else "—"
        print(f"| {step} | {m:.3g} | {'—' if k is None else f'{k:.3g}'} | "
              f"{'yes' if ok else 'no'} | {db} | {wall:.0f} |", flush=True)

    lo, hi = 1.2, 2.4
    ok, res, wall = attempt(stability=lo, tracking=False)
    row("stability alone", lo, None, ok, res, wall)
    if not ok:
        ok, res, wall = attempt(stability=hi, tracking=False)
        row("stability alone", hi, None, ok, res, wall)
        if not ok:
            print("no stability bound up to 2.4 certifies at the board's period")
            return None
        def stable_at(mm):
            ok, res, wall = attempt(stability=mm, tracking=False)
            row("stability alone", mm, None, ok, res, wall)
            return ok, res

        # certifies at hi, not at lo: the smallest bound that does
        m, _ = _bisect(stable_at, good=hi, bad=lo, steps=2 if quick else 4)
    else:
        m = lo
    k_lo, k_hi, best = 0.0, 1.0, None
    ok, res, wall = attempt(kappa=1.0, stability=m)
    row("with tracking", m, 1.0, ok, res, wall)
    if ok:
        best = (1.0, res)
    else:
        for k in (0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625):
            ok, res, wall = attempt(kappa=k, stability=m)
            row("with tracking", m, k, ok, res, wall)
            if ok:
                k_lo, best = k, (k, res)
                break
            k_hi = k
        if best is None:
            print("no κ down to 1/64 certifies with that stability bound and the paper's "
                  "structure")
            _, des, _ = attempt(stability=m, tracking=False)
            for k in (1.0, 0.015625):  # why: the family's tracking spread with that G
                pk = sampled_problem(base, period, delay, kappa=k, stability=m)
                rep = qs.verify(pk, Design(des.controller_zpk, None, problem=pk.name, name="g",
                                           sampling_period=period),
                                time_domain=False, box_search=False)
                print(f"  the stability-alone G against the tracking spec at κ = {k:g}: the "
                      f"family's spread (F-independent) exceeds the allowed one by "
                      f"{rep.spread.worst_db:+.2f} dB at {rep.spread.at_frequency:.3g} "
                      "rad/s")
            out = {"T": period, "design": des, "kappa": None, "stability": m,
                   "problem": sampled_problem(base, period, delay, stability=m,
                                              tracking=False)}
            # one real zero and one real pole more: the tracking spec with the least
            # relaxation tried first, then the widest stability bound
            for mm, k in ((m, 0.25), (m, 0.0625), (2.4, 0.25), (2.4, 0.0625)):
                ok, res, wall = attempt(kappa=k, stability=mm, larger=True)
                row("with tracking, one zero and one pole more", mm, k, ok, res, wall)
                if ok:
                    out["tracking"] = {"design": res, "kappa": k, "stability": mm,
                                       "problem": sampled_problem(base, period, delay, kappa=k,
                                                                  stability=mm, larger=True)}
                    print(f"\nwith one real zero and one real pole more than the paper's "
                          f"structure: |L/(1+L)| ≤ {mm:.3g} and the step targets {1 / k:g}× "
                          f"slower ({40 / k:.0f} ms settling) certify")
                    break
            return out
        def tracks_at(k):
            ok, res, wall = attempt(kappa=k, stability=m)
            row("with tracking", m, k, ok, res, wall)
            return ok, res

        # certifies at k_lo, not at k_hi: the largest κ that does
        best = _bisect(tracks_at, good=k_lo, bad=k_hi, steps=1 if quick else 2,
                       found=best[1])
    kappa, des = best
    print(f"\nrelaxed specs that certify at T = {period * 1e3:g} ms: |L/(1+L)| ≤ {m:.3g} (the "
          f"paper: 1.2) and the tracking models time-scaled by κ = {kappa:.3g} (step targets "
          f"{1 / kappa:.3g}× slower: {40 / kappa:.0f} ms settling instead of 40 ms)")
    return {"T": period, "design": des, "kappa": kappa, "stability": m,
            "problem": sampled_problem(base, period, delay, kappa=kappa, stability=m)}


# -- main -------------------------------------------------------------------------

def _fmt(x, spec=".2f"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return format(x, spec)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--periods", type=float, nargs="+",
                    default=[5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2])
    ap.add_argument("--board", type=float, default=1e-3, help="the board's period [s]")
    ap.add_argument("--delays", type=int, nargs="+", default=[0, 1],
                    help="computation delays of the sweep [periods]")
    ap.add_argument("--delay", type=int, default=1,
                    help="computation delay at the board [periods]")
    ap.add_argument("--time-limit", type=float, default=240.0, help="per synthesis [s]")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cache", type=Path, default=None,
                    help="keep every synthesis result in this file and reuse them")
    args = ap.parse_args(argv)
    global _CACHE_PATH
    if args.cache is not None:
        import pickle

        _CACHE_PATH = args.cache
        if args.cache.exists():
            _CACHE.update(pickle.loads(args.cache.read_bytes()))
    if args.quick:
        args.periods = [1e-4, 1e-3]
        args.delays = [0]
    t_start = time.perf_counter()
    base = qs.load_spec(ROOT / "examples" / "fip_paper.toml")
    opts = SynthOptions(time_limit=args.time_limit)

    print("# The flywheel pendulum as a digital loop\n")
    ok_c, cont_design, wall_c = _certifies(base, opts)
    print(f"continuous design (examples/fip_paper.toml): khf {cont_design.khf_db:.2f} dB, "
          f"certified {ok_c}, crossover {crossover(base, cont_design):.4g} rad/s "
          f"({wall_c:.0f} s)\n")

    print("## Sampling periods\n")
    print("| d | T [ms] | π/T [rad/s] | (a) Tustin of the continuous design | worst excess dB | "
          "(b) synthesized at T | \\|G(−1)\\| dB | ω_c [rad/s] | ω_c·T | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    sweep = []
    for delay in args.delays:
        for t in args.periods:
            sweep.append(_period_row(base, cont_design, t, delay, opts))
    for delay in args.delays:
        ok = [s["T"] for s in sweep if s["b"] and s["delay"] == delay]
        print(f"\nd = {delay}: longest period with a certified design for the paper's specs: "
              + (f"{max(ok) * 1e3:g} ms" if ok else "none in the sweep"))

    # the board
    tb = args.board
    board = next((s for s in sweep if math.isclose(s["T"], tb) and s["b"] and
                  s["delay"] == args.delay), None)
    if board is None:
        board = relax(base, tb, args.delay, opts, args.quick)
        if board is None:
            return 1
    else:
        board["problem"] = sampled_problem(base, tb, args.delay)
    pb = board["problem"]
    m = board.get("stability", 1.2)
    designs = [_digital(board["design"], tb, f"digital QFT (M = {m:.3g})")]
    # the same synthesis with the widest stability bound the relaxation tried: a
    # smaller margin buys a much lower |G(−1)| (the gain the encoder's steps meet)
    if m < 2.4:
        ok_w, wide, _ = _certifies(sampled_problem(base, tb, args.delay, stability=2.4,
                                                   tracking=False), opts)
        if ok_w:
            designs.append(_digital(wide, tb, "digital QFT (M = 2.4)"))
    trk = board.get("tracking")
    if trk is not None:
        designs.append(_digital(trk["design"], tb, f"digital QFT with tracking (M = "
                                f"{trk['stability']:.3g}, κ = {trk['kappa']:.3g}, larger)"))
    pid = pid_design(tb, pb)
    lqg, info = lqg_design(tb, pb, args.delay)
    designs += [pid, lqg]
    c = fip_constants(base)
    print(f"\n## The nonlinear pendulum at T = {tb * 1e3:g} ms, d = {args.delay}, "
          f"|e_a| ≤ {V_MAX:g} V, encoder step {ENCODER_STEP / DEG:.3f}°\n")
    print(f"linearization of (5)-(6) with output −θ₁ against the example's nominal P(jω): "
          f"largest relative difference {_check_sign(base, c):.2e}")
    print(f"LQR: regulator |z| max {info['regulator_poles_abs_max']:.4f}, observer |z| max "
          f"{info['observer_poles_abs_max']:.4f}\n")
    print("Family: the linear sampled loop on the 5,126 verification plants (the board's "
          f"spec: |L/(1+L)| ≤ {m:.3g}"
          + (f", tracking time-scaled by κ = {board['kappa']:.3g})" if board.get("kappa")
             else ", no tracking spec)")
          + ". |G(−1)|·q: the size of the voltage step one encoder count causes at the "
          "Nyquist frequency. Ripple: peak-to-peak e_a over the last 0.9 s of a 3 s catch "
          "from 5°, with the encoder and with an ideal sensor.\n")
    rows = []
    sims = {}
    for d in designs:
        rep = qs.verify(pb, d, time_domain=False, box_search=False)
        ang = largest_caught(pb, d, c, steps=16 if not args.quick else 8)
        ok5, s5 = catches(pb, d, c, 5 * DEG)
        _, s5q = catches(pb, d, c, 5 * DEG, quant=False)
        st = step_run(pb, d, c)
        sims[d.name] = (s5, st)
        rows.append((d, rep, ang, s5, s5q, st))
    print("| controller | \\|G(−1)\\| dB | \\|G(−1)\\|·q [V] | family (linear, sampled loop) | "
          "largest caught θ₁(0) | peak \\|e_a\\| catching 5° [V] | ripple, encoder "
          "[V p-p] | ripple, ideal sensor [V p-p] | 5° step: overshoot % | 5 % settling [ms] "
          "| peak \\|e_a\\| [V] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for d, rep, ang, s5, s5q, st in rows:
        if rep.n_unstable:
            fam = f"{rep.n_unstable} of {rep.n_plants} unstable"
        else:  # the largest |L/(1+L)| over the family, from the stability row's excess
            peak = m * 10 ** (rep.check("stability").worst_excess_db / 20)
            fam = f"all {rep.n_plants} stable, max \\|L/(1+L)\\| {peak:.3g}"
        g1 = nyquist_gain(d.controller_zpk)
        print(f"| {d.name} | {20 * math.log10(g1):.1f} | {g1 * ENCODER_STEP:.3g} | {fam} | "
              f"{ang:.1f}° | {s5.peak_u:.1f} | {s5.ripple_u(0.3):.3g} | {s5q.ripple_u(0.3):.2g} | "
              f"{_fmt(st.overshoot_pct, '.1f')} | {_fmt(st.settling_time * 1e3, '.0f')} | "
              f"{st.peak_u:.1f} |", flush=True)
    if args.out:
        _figures(args.out, sweep, sims, tb, board if "stability" in board else None)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")
    return 0


def _figures(out: Path, sweep, sims, tb, board=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8.5, 4.8))
    colors = {0: "tab:green", 1: "tab:blue", 2: "tab:purple"}
    for delay in sorted({s["delay"] for s in sweep}):
        rows = [s for s in sweep if s["delay"] == delay]
        t = np.array([s["T"] for s in rows]) * 1e3
        okb = np.array([s["b"] for s in rows])
        khf = np.array([s["khf"] for s in rows])
        c = colors.get(delay, "0.3")
        if okb.any():
            ax.semilogx(t[okb], khf[okb], "o-", color=c,
                        label=f"d = {delay}: synthesized at T, certified (|G(−1)|)")
        if (~okb).any():  # on the bottom edge: there is no |G(−1)| to show
            ax.semilogx(t[~okb], np.full((~okb).sum(), 0.04 + 0.06 * delay), "x", color=c,
                        ms=9, transform=ax.get_xaxis_transform(), clip_on=False,
                        label=f"d = {delay}: no certified design found (time limit; "
                        "drawn on the bottom edge)")
    if board is not None:
        ax.semilogx([board["T"] * 1e3], [board["design"].khf_db], "*", color="tab:red", ms=14,
                    label=f"board, relaxed specs (M = {board['stability']:.3g}, " + (
                        f"κ = {board['kappa']:.3g})" if board["kappa"] else "no tracking)"))
    ax.set_xlabel("sampling period T [ms]")
    ax.set_ylabel("|G(−1)| [dB]")
    ax.set_title("FIP, the paper's specs: digital designs synthesized at each period "
                 "(d: periods of computation delay)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fip_digital_periods.png", dpi=110)
    plt.close(fig)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex="col")
    for name, (s5, st) in sims.items():
        axes[0, 0].plot(s5.t * 1e3, s5.states[:, 0] / DEG, lw=1, label=name)
        axes[1, 0].plot(s5.t * 1e3, s5.u, lw=0.8, label=name)
        axes[0, 1].plot(st.t * 1e3, -st.states[:, 0] / DEG, lw=1, label=name)
        axes[1, 1].plot(st.t * 1e3, st.u, lw=0.8, label=name)
    axes[0, 0].set_ylabel("θ₁ [deg]")
    axes[0, 0].set_title(f"catching from θ₁ = 5° (T = {tb * 1e3:g} ms, encoder, 30 V)",
                         fontsize=9)
    axes[0, 1].set_title("a 5° reference step (the angle as the loop counts it, −θ₁)",
                         fontsize=9)
    axes[0, 1].set_ylabel("−θ₁ [deg]")
    for a in axes[1]:
        a.set_ylabel("e_a [V]")
        a.set_xlabel("t [ms]")
    for a in axes.ravel():
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    axes[0, 0].set_xlim(0, 600)
    fig.tight_layout()
    fig.savefig(out / "fip_digital_nonlinear.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
