"""A long reference search for the best khf of each corpus problem's structure.

    nice -n 10 python benchmarks/corpus_reference.py [--only NAME ...] [--seeds 0 1]
                                                    [--time-limit 360] [--out FILE]
                                                    [--widen-decades D]

For every spec file in ``benchmarks/corpus/`` (``--only``: file stems) and the
controller sign the spec allows ("auto": both, screened), differential evolution
(scipy) minimizes log10 khf plus a penalty over the same log-scaled parameters
the synthesizer uses (:class:`qftsynth.synthesis.parametrization.Parametrization`), inside the
synthesizer's root box ``Problem.root_range`` ([ω_min/100, 100·ω_max] of the
spec's design frequencies; ζ of complex pairs in [0.1, 1.5]). ``--widen-decades
D`` searches that box D decades wider at each end instead, the box
:func:`qftsynth.run_synthesis` searches when no controller of the
structure meets the bounds in the default one (``SynthOptions.widen_root_decades``;
not for a ``[controller] root_range``, which the synthesizer never widens, nor a
sampled-data problem, whose box the synthesizer takes in the w-plane). The
penalty imposes EVERY spec on the design plant set at the design frequencies
(the spec's plus 16 per decade over the check range, as the synthesizer adds 8):
stability |T|, output disturbance |S|, input disturbance |P S|, control effort
|G S| against their bounds, and tracking as the F-independent spread
max|T|/min|T| against upper/lower; plus the nominal closed loop's poles (Padé
for a delay). A Nelder-Mead polish of the penalty and
an SLSQP solve (log10 khf subject to every excess) follow. With a
tracking spec, F of the problem's prefilter structure (grown as the
synthesizer grows an unspecified one) is then fitted into the band
[lower/min|T|, upper/max|T|] over the verification plant set on the dense grid:
by the project's prefilter fit (F costs no feedback: khf is G's alone), and
where that leaves the band, by a second evolution of our own
(:class:`qftsynth.synthesis.parametrization.DCParametrization`).
:func:`qftsynth.verify` (box search included) judges the result; while it fails
and time is left, the failing frequencies, plants and unstable loops join the
penalty and the evolution restarts from the best point; when only tracking
fails (no F of the structure follows the band G leaves), the later rounds shape
G and F together, tracking imposed with F itself. The best certified result
over the seeds is kept (else the best uncertified one).

Results go to ``benchmarks/corpus/reference.json`` (merged: a run keeps, per
problem, the better of its result and the stored one, certified first, and
lists the other in ``other_runs``), written after every problem: khf (dB),
certified, G and F (zpk, design.json form), the worst excess per spec, the
command, seeds, wall time, the root box and the roots on its edge. An entry of a
widened box goes to a map of its own, ``"widened"``: {file stem: {"D": entry}}
(D as ``f"{D:g}"``; the entry also holds ``root_box_default`` and
``widen_decades``), merged the same way, so it never replaces or mixes with the
default box's entry in ``"problems"``.

Brute force on purpose (numpy over every sampled plant, no bounds, no
gradients): an independent estimate of where each problem's optimum lies, not a
fast path. ``--time-limit`` is per problem and split over the seeds; with both
signs allowed a fifth of each seed's share screens them (a short evolution
each) and the rest goes to the better one (to both, halved, when neither
screening found a stable nominal loop).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import differential_evolution, minimize

import qftsynth as qs
from qftsynth.analysis.check import verification_samples
from qftsynth.lti.poly import pade_coefficients, trailing_zeros
from qftsynth.lti.tf import ZPK, polymul_rows
from qftsynth.model.problem import ControllerStructure, PrefilterStructure, Problem
from qftsynth.qft.templates import plant_samples
from qftsynth.synthesis.parametrization import DCParametrization, Parametrization
from qftsynth.synthesis.prefilter import fit_prefilter_grown, prefilter_root_range
from qftsynth.synthesis.prepare import design_frequencies

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "benchmarks" / "corpus"
ZETA = (0.1, 1.5)              # the synthesizer's damping range for complex pairs
LOG10_GAIN = (-8.0, 14.0)      # |zpk gain| searched
MARGIN_DB = 0.01               # every spec imposed this far inside its bound
EDGE_DECADES = 0.01            # a root this close to the box end "sits on the edge"
FREQUENCIES_PER_DECADE = 16.0  # added to the spec's design frequencies (synthesizer: 8)


# ---------------------------------------------------------------------------
# the root box
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class RootBox:
    """Where G's roots are searched [rad/s], as the synthesizer's bounds stage."""

    w_lo: float
    w_hi: float

    @classmethod
    def of(cls, problem: Problem, widen_decades: float = 0.0) -> RootBox:
        """The synthesizer's default box (``Problem.root_range``), ``widen_decades``
        wider at each end as ``qftsynth.synthesis.search.search_structures`` widens it."""
        lo, hi = problem.root_range
        return cls(lo / 10 ** widen_decades, hi * 10 ** widen_decades)

    def bounds(self, param: Parametrization) -> list[tuple[float, float]]:
        lo, hi = param.bounds(self.w_lo, self.w_hi, ZETA)
        lo[0], hi[0] = LOG10_GAIN
        return list(zip(lo, hi, strict=True))

    def edge_roots(self, g: ZPK) -> list[str]:
        """G's roots (|root|; ωn of a pair) within EDGE_DECADES of the box's ends, ζ
        of a pair at its limits, and |gain| at the ends of the gain box (at the floor
        the specs do not bound khf from below)."""
        out = []
        lo, hi = math.log10(self.w_lo), math.log10(self.w_hi)
        for label, roots in (("zero", g.zeros), ("pole", g.poles)):
            seen = set()
            for r in roots:
                m = abs(r)
                if m < 1e-12 or r.imag < 0 or (round(m, 9), r.imag > 0) in seen:
                    continue
                seen.add((round(m, 9), r.imag > 0))
                kind = f"complex {label} pair" if r.imag > 0 else f"real {label}"
                v = math.log10(m)
                if v >= hi - EDGE_DECADES:
                    out.append(f"{kind} at {m:.4g} rad/s (top {self.w_hi:.4g})")
                elif v <= lo + EDGE_DECADES:
                    out.append(f"{kind} at {m:.4g} rad/s (bottom {self.w_lo:.4g})")
                if r.imag > 0:
                    zeta = -r.real / m
                    if zeta <= ZETA[0] + 1e-3:
                        out.append(f"{kind} zeta {zeta:.3g} at its limit")
        k = math.log10(abs(g.gain))
        if k <= LOG10_GAIN[0] + EDGE_DECADES:
            out.append(f"gain at the floor of the gain box ({10 ** LOG10_GAIN[0]:.0e}): the "
                       "specs do not bound khf from below")
        elif k >= LOG10_GAIN[1] - EDGE_DECADES:
            out.append(f"gain at the top of the gain box ({10 ** LOG10_GAIN[1]:.0e})")
        return out


# ---------------------------------------------------------------------------
# the penalty on G
# ---------------------------------------------------------------------------

def _loop_rows(problem: Problem, values: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(num, den) of each plant in descending powers, a delay as a 6th-order Padé."""
    pn, pd = problem.plant.polynomials(values)
    delays = problem.plant.delays(values)
    if np.any(delays > 0):
        dn, dd = pade_coefficients(delays, 6)
        pn, pd = polymul_rows(pn, dn), polymul_rows(pd, dd)
    return [(np.trim_zeros(a, "f"), np.trim_zeros(b, "f")) for a, b in zip(pn, pd, strict=True)]


def max_pole_real(g: ZPK, row: tuple[np.ndarray, np.ndarray]) -> float:
    """Largest real part of the closed-loop poles of one plant with G (common
    factors s of P·G cancelled)."""
    gn, gd = g.num_den()
    num = np.polymul(row[0], gn)
    den = np.polymul(row[1], gd)
    cancel = int(min(trailing_zeros(num[None, :])[0], trailing_zeros(den[None, :])[0]))
    char = np.polyadd(num, den)
    if cancel:
        char = char[:char.size - cancel]
    char = np.trim_zeros(char, "f")
    if char.size <= 1:
        return -math.inf
    return float(np.roots(char).real.max())


@dataclass
class PointSet:
    """Where the penalty imposes the specs: frequencies, plants (their responses)
    and the plants whose closed loop must be stable."""

    omega: np.ndarray
    values: np.ndarray
    stable_values: np.ndarray
    response: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.response = np.empty((0, 0), complex)

    def evaluate(self, problem: Problem) -> None:
        self.omega = np.unique(self.omega)
        self.values = np.unique(self.values, axis=0)
        self.response = qs.templates(problem, self.omega, values=self.values).response


class Penalty:
    """cost(x) = log10 khf + 100·(sum of spec excesses + margin, dB) + 1000·(nominal
    and listed closed loops unstable).

    x holds G's parameters, and with ``prefilter`` (the joint stage) F's after
    them: tracking is then lower <= |F T| <= upper itself, else the F-free spread.
    """

    def __init__(self, problem: Problem, param: Parametrization, points: PointSet,
                 prefilter: DCParametrization | None = None) -> None:
        self.param = param
        self.prefilter = prefilter
        self.points = points
        w = points.omega
        self.w_min = float(problem.design_omega.min())
        self.terms = []
        for spec in problem.specs:
            act = spec.active(w)
            if not np.any(act):
                continue
            if spec.kind == "tracking":
                up = 20 * np.log10(spec.upper_mag(w[act]))
                lo = 20 * np.log10(spec.lower_mag(w[act]))
                # a thin band (0.01 dB at 0.1 rad/s in some problems) keeps a fifth
                # of itself as the margin, and leaves F room in the rest
                margin = np.minimum(MARGIN_DB, 0.2 * np.maximum(up - lo, 0.0))
                if prefilter is None:
                    self.terms.append(("spread", act, up - lo - margin))
                else:
                    self.terms.append(("tracking", act, (up - 0.5 * margin, lo + 0.5 * margin)))
            else:
                limit = 20 * np.log10(spec.upper_mag(w[act])) - MARGIN_DB
                self.terms.append((spec.kind, act, limit))
        self.rows = _loop_rows(problem, points.stable_values)

    @property
    def n_g(self) -> int:
        return self.param.n

    def split(self, x: np.ndarray) -> tuple[ZPK, ZPK | None]:
        g = self.param.to_zpk(x[:self.n_g])
        f = None if self.prefilter is None else self.prefilter.to_zpk(x[self.n_g:])
        return g, f

    def excess(self, x: np.ndarray) -> float:
        """Sum over specs and frequencies of max(0, worst excess over plants + margin) [dB]."""
        return float(np.maximum(self.excess_vector(x), 0.0).sum())

    def excess_vector(self, x: np.ndarray) -> np.ndarray:
        """Worst excess over plants [dB] beyond the bound less its margin, per spec
        and frequency."""
        g, f = self.split(x)
        gj = g.freqresp(self.points.omega)[None, :]
        p = self.points.response
        loop = p * gj
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = 1.0 / np.abs(1.0 + loop)
            mags = {"stability": np.abs(loop) * inv, "output_disturbance": inv,
                    "input_disturbance": np.abs(p) * inv, "control_effort": np.abs(gj) * inv}
            out = []
            for kind, act, limit_db in self.terms:
                if kind == "spread":
                    t = mags["stability"][:, act]
                    e = 20 * np.log10(t.max(axis=0) / t.min(axis=0)) - limit_db
                elif kind == "tracking":
                    f_db = 20 * np.log10(np.abs(f.freqresp(self.points.omega[act])))
                    t = mags["stability"][:, act]
                    e = np.maximum(20 * np.log10(t.max(axis=0)) + f_db - limit_db[0],
                                   limit_db[1] - 20 * np.log10(t.min(axis=0)) - f_db)
                else:
                    e = 20 * np.log10(mags[kind][:, act].max(axis=0)) - limit_db
                out.append(np.where(np.isfinite(e), e, 1e3))
        return np.concatenate(out) if out else np.zeros(0)

    def instability(self, x: np.ndarray) -> float:
        g = self.param.to_zpk(x[:self.n_g])
        shift = 1e-4 * self.w_min
        worst = max(max_pole_real(g, row) for row in self.rows)
        if not np.isfinite(worst):
            return 0.0 if worst < 0 else 1.0
        u = (worst + shift) / self.w_min
        return 0.0 if u <= 0 else 1.0 + math.log1p(u)

    def __call__(self, x: np.ndarray) -> float:
        return float(x[0] + 100.0 * self.excess(x) + 1000.0 * self.instability(x))


# ---------------------------------------------------------------------------
# the prefilter
# ---------------------------------------------------------------------------

def _band_omega(problem: Problem) -> np.ndarray:
    spec = problem.tracking_spec
    w = np.union1d(problem.check_omega, problem.design_omega)
    if spec.band[0] == 0.0:   # verification checks a band from 0 towards DC too
        w = np.union1d(w, np.logspace(np.log10(w.min()) - 3, np.log10(w.min()), 31))
    return w[spec.active(w)]


def admissible_band(problem: Problem, g: ZPK
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ω, lo_db, hi_db, max|T|, min|T|): the band |F| must lie in over the
    verification plant set, and the family's envelope."""
    spec = problem.tracking_spec
    w = _band_omega(problem)
    values, _, _ = verification_samples(problem)
    t_max = np.zeros(w.size)
    t_min = np.full(w.size, np.inf)
    gj = g.freqresp(w)[None, :]
    step = max(1, 2_000_000 // max(1, w.size))
    for start in range(0, values.shape[0], step):
        p = qs.templates(problem, w, values=values[start:start + step]).response
        loop = p * gj
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.abs(loop / (1.0 + loop))
        t_max = np.fmax(t_max, t.max(axis=0))
        t_min = np.fmin(t_min, t.min(axis=0))
    with np.errstate(divide="ignore"):
        lo = 20 * np.log10(spec.lower_mag(w) / t_min)
        hi = 20 * np.log10(spec.upper_mag(w) / t_max)
    return w, lo, hi, t_max, t_min


def fit_prefilter(problem: Problem, g: ZPK, seed: int, seconds: float
                  ) -> tuple[ZPK | None, str, float]:
    """F inside the admissible band, structure as given (or grown as the
    synthesizer grows a default one): the project's prefilter fit
    (:func:`qftsynth.synthesis.prefilter.fit_prefilter_grown`; F costs no feedback, khf is
    G's alone) and, where that leaves the band, an evolution of our own.
    Returns (F, structure and method, worst violation dB)."""
    w, lo, hi, t_max, t_min = admissible_band(problem, g)

    def violation(f: ZPK) -> float:
        f_db = 20 * np.log10(np.abs(f.freqresp(w)))
        return float(np.max(np.maximum(lo - f_db, f_db - hi)))

    best: tuple[ZPK | None, str, float] = (None, "", math.inf)
    try:
        fit = fit_prefilter_grown(problem, w, t_max, t_min, seed=seed)
        f = fit.zpk
        best = (f, f"{PrefilterStructure.of(f).describe()} (qftsynth.synthesis.prefilter)",
                violation(f))
    except (ValueError, RuntimeError) as exc:   # an ill-posed band: evolve below
        print(f"      prefilter fit: {exc}", flush=True)
    if best[2] <= 0.5 * problem.verification.tolerance_db:
        return best
    width = hi - lo
    # inside the band by a quarter of its width (at most 0.002 dB), and at most
    # half the verification tolerance outside it where the band is thinner than
    # that (near DC a band from 0 closes to nothing: T(0) = upper(0) = lower(0) = 1)
    slack = 0.5 * problem.verification.tolerance_db
    margin = np.clip(0.25 * width, 0.0, 0.002)
    lo_m, hi_m = lo + margin - slack, hi - margin + slack
    f_lo, f_hi = prefilter_root_range(problem)
    # F(0) is x[0]: pinned to the band at the lowest frequency
    if np.isfinite(lo[0] + hi[0]):
        dc_box = (min(lo_m[0], hi_m[0]) / 20.0, max(lo_m[0], hi_m[0]) / 20.0)
    else:
        dc_box = (-1.0, 1.0)
    structures = problem.prefilter.growth() if problem.prefilter else [PrefilterStructure()]
    deadline = time.perf_counter() + seconds
    for k, structure in enumerate(structures):
        fp = DCParametrization(structure.as_controller())
        lb, ub = fp.bounds(f_lo, f_hi)
        lb[0], ub[0] = dc_box

        def cost(x, fp=fp):
            f_db = 20 * np.log10(np.abs(fp.to_zpk(x).freqresp(w)))
            v = np.maximum(lo_m - f_db, 0.0) + np.maximum(f_db - hi_m, 0.0)
            return float(np.where(np.isfinite(v), v, 1e3).sum())

        left = max(5.0, (deadline - time.perf_counter()) / (len(structures) - k))
        stop = time.perf_counter() + left
        res = differential_evolution(cost, list(zip(lb, ub, strict=True)), seed=seed,
                                     popsize=20, maxiter=4000, tol=0.0, polish=False,
                                     init="sobol",
                                     callback=lambda xk, convergence=None, stop=stop, c=cost:
                                     c(xk) == 0.0 or time.perf_counter() > stop)
        x = res.x
        if cost(x) > 0.0:
            loc = minimize(cost, x, method="Nelder-Mead", bounds=list(zip(lb, ub, strict=True)),
                           options={"maxfev": 600 * x.size, "xatol": 1e-9, "fatol": 1e-12})
            x = loc.x if loc.fun < cost(x) else x
        f = fp.to_zpk(x)
        f_db = 20 * np.log10(np.abs(f.freqresp(w)))
        worst = float(np.max(np.maximum(lo - f_db, f_db - hi)))
        if worst < best[2]:
            best = (f, f"{structure.describe()} (differential evolution)", worst)
        if worst <= 0.0:
            break
    return best


# ---------------------------------------------------------------------------
# one search: a seed and a sign
# ---------------------------------------------------------------------------

@dataclass
class Result:
    sign: int
    seed: int
    x: np.ndarray
    g: ZPK
    f: ZPK | None
    prefilter: str
    report: qs.Report
    rounds: int
    evaluations: int

    @property
    def khf_db(self) -> float:
        return 20 * math.log10(abs(self.g.gain))

    @property
    def certified(self) -> bool:
        return bool(self.report.certified)


def _initial_points(problem: Problem) -> PointSet:
    values, _, _ = plant_samples(problem)
    w = design_frequencies(problem, FREQUENCIES_PER_DECADE)
    nominal = problem.plant.nominal_values()[None, :]
    return PointSet(omega=w, values=values, stable_values=nominal)


def _failing_peaks(excess: np.ndarray, tol: float, limit: int = 8) -> list[int]:
    """Indices of the worst local maxima of an excess curve above ``tol``."""
    e = np.where(np.isfinite(excess), excess, -np.inf)
    left = np.r_[-np.inf, e[:-1]]
    right = np.r_[e[1:], -np.inf]
    peaks = np.flatnonzero((e > tol) & (e >= left) & (e >= right))
    return [int(i) for i in peaks[np.argsort(e[peaks])[::-1][:limit]]]


def _refine(points: PointSet, problem: Problem, report: qs.Report) -> bool:
    """Add what the verification found failing; True if anything was added."""
    tol = problem.verification.tolerance_db
    names = problem.plant.names
    new_w, new_p, new_s = [], [], []

    def row(params: dict) -> np.ndarray:
        base = problem.plant.nominal_values().copy()
        for i, n in enumerate(names):
            if n in params:
                base[i] = params[n]
        return base

    for c in report.checks:
        if c.worst_excess_db > tol and np.isfinite(c.at_frequency):
            new_w.append(c.at_frequency)
            new_p.append(row(c.at_parameters))
            # the verifier's field names have moved before: read them defensively
            excess = getattr(c, "excess_by_frequency", getattr(c, "excess", None))
            if excess is not None:
                for i in _failing_peaks(excess, tol):
                    new_w.append(float(report.omega[i]))
                    plants = getattr(c, "worst_plant_by_frequency", None)
                    if plants is not None:
                        new_p.append(report.parameters[int(plants[i])])
    if report.spread is not None and report.spread.worst_db > tol:
        new_w.append(report.spread.at_frequency)
    if report.box is not None:
        for b in report.box.specs + ((report.box.spread,) if report.box.spread else ()):
            if b.excess_db > tol and np.isfinite(b.omega):
                new_w.append(b.omega)
                new_p.append(row(b.parameters))
                if b.parameters_min:
                    new_p.append(row(b.parameters_min))
        if report.box.poles is not None and not report.box.poles.stable:
            new_s.append(row(report.box.poles.parameters))
    for i in report.unstable_indices[:10]:
        new_s.append(report.parameters[int(i)])
    if not (new_w or new_p or new_s):
        return False
    points.omega = np.concatenate([points.omega, np.asarray(new_w, float)])
    if new_p:
        points.values = np.vstack([points.values, np.asarray(new_p)])
    if new_s:
        points.stable_values = np.unique(np.vstack([points.stable_values, np.asarray(new_s)]),
                                         axis=0)
    return True


def screen_sign(problem: Problem, box: RootBox, signs: list[int], seed: int,
                seconds: float, say) -> tuple[int, np.ndarray | None]:
    """With both signs allowed: a short evolution on the initial points for each,
    and the sign whose best cost is lower (with its best point); sign 0 when
    neither found a stable nominal loop."""
    if len(signs) == 1:
        return signs[0], None
    points = _initial_points(problem)
    points.evaluate(problem)
    found = []
    for sign in signs:
        param = Parametrization(problem.controller, sign)
        cost = Penalty(problem, param, points)
        stop = time.perf_counter() + seconds / len(signs)
        res = differential_evolution(cost, box.bounds(param), seed=seed, popsize=15,
                                     maxiter=100000, tol=0.0, polish=False, init="sobol",
                                     callback=lambda xk, convergence=None, s=stop:
                                     time.perf_counter() > s)
        say(f"    screening sign {sign:+d} seed {seed}: cost {res.fun:.4g} "
            f"(log10 khf {res.x[0]:.3f})")
        found.append((res.fun, sign, res.x))
    found.sort(key=lambda t: t[0])
    if found[0][0] >= 1000.0:   # no stable nominal loop found with either sign
        return 0, None
    return found[0][1], found[0][2]


def _constrained_polish(cost: Penalty, x: np.ndarray, bounds: list[tuple[float, float]]
                        ) -> tuple[np.ndarray, int]:
    """SLSQP from ``x``: minimize log10 khf with every (spec, frequency) excess as a
    constraint (finite-difference gradients); kept only where the penalty says it
    is better (a step into an unstable loop is rejected there)."""
    if not cost.terms:
        return x, 0
    with np.errstate(all="ignore"):
        res = minimize(lambda z: z[0], x, method="SLSQP", bounds=bounds,
                       constraints=[{"type": "ineq", "fun": lambda z: -cost.excess_vector(z)}],
                       options={"maxiter": 300, "ftol": 1e-10})
    if np.all(np.isfinite(res.x)) and cost(res.x) < cost(x):
        return res.x, int(res.nfev)
    return x, int(res.nfev)


def _population_around(x: np.ndarray, bounds: list[tuple[float, float]], seed: int,
                       size: int = 15, spread: float = 0.03) -> np.ndarray:
    """A refinement round's initial population: ``x`` and ``size``·n points scattered
    around it by ``spread`` of each parameter's range."""
    lo, hi = np.array(bounds).T
    rng = np.random.default_rng(seed)
    pop = x[None, :] + rng.normal(0.0, spread, (size * x.size, x.size)) * (hi - lo)[None, :]
    pop[0] = x
    return np.clip(pop, lo, hi)


def _joint_start(problem: Problem, g: ZPK, f: ZPK | None, structure_bounds
                 ) -> tuple[DCParametrization, np.ndarray, list[tuple[float, float]]]:
    """F's parametrization, parameters and box for the joint stage, from the
    prefilter fitted last (its structure), with F(0) pinned to the admissible band
    at the lowest band frequency as G leaves it (within half the tolerance)."""
    structure = PrefilterStructure.of(f) if f is not None else \
        (problem.prefilter or PrefilterStructure())
    fp = DCParametrization(structure.as_controller())
    f_lo, f_hi = prefilter_root_range(problem)
    lb, ub = fp.bounds(f_lo, f_hi)
    _, lo, hi, _, _ = admissible_band(problem, g)
    slack = 0.5 * problem.verification.tolerance_db
    if np.isfinite(lo[0] + hi[0]):
        lb[0], ub[0] = (min(lo[0], hi[0]) - slack) / 20.0, (max(lo[0], hi[0]) + slack) / 20.0
    xf = fp.of(f) if f is not None else 0.5 * (lb + ub)
    xf = np.clip(xf, lb, ub)
    return fp, xf, structure_bounds + list(zip(lb, ub, strict=True))


def _only_tracking_fails(problem: Problem, report: qs.Report) -> bool:
    tol = problem.verification.tolerance_db
    failing = {c.kind for c in report.checks if c.worst_excess_db > tol}
    return failing == {"tracking"} and report.n_unstable == 0


def search(problem: Problem, box: RootBox, sign: int, seed: int, seconds: float,
           say, x0: np.ndarray | None = None) -> Result:
    """Evolution, polish, F, verification; refined while it fails and time is left.
    When only tracking fails (F of the structure cannot follow the band G leaves),
    the later rounds shape G and F together (tracking with F itself)."""
    param = Parametrization(problem.controller, sign)
    g_bounds = box.bounds(param)
    bounds = g_bounds
    points = _initial_points(problem)
    deadline = time.perf_counter() + seconds
    best: Result | None = None
    rounds = evaluations = 0
    f_param: DCParametrization | None = None
    while True:
        rounds += 1
        points.evaluate(problem)
        cost = Penalty(problem, param, points, f_param)
        # most of the time goes to the first evolution; refinements restart from
        # the best point with what remains
        left = deadline - time.perf_counter()
        budget = 0.6 * left if rounds == 1 else 0.5 * left
        stop = time.perf_counter() + max(budget, 1.0)
        init = "sobol" if rounds == 1 else _population_around(x0, bounds, seed + rounds)
        res = differential_evolution(cost, bounds, seed=seed + 1000 * rounds, popsize=15,
                                     maxiter=100000, tol=0.0, polish=False, init=init,
                                     x0=x0 if rounds == 1 else None,
                                     mutation=(0.5, 1.0), recombination=0.7,
                                     callback=lambda xk, convergence=None, s=stop:
                                     time.perf_counter() > s)
        evaluations += res.nfev
        loc = minimize(cost, res.x, method="Nelder-Mead", bounds=bounds,
                       options={"maxfev": 400 * len(bounds), "xatol": 1e-6, "fatol": 1e-9})
        evaluations += loc.nfev
        x = loc.x if loc.fun <= res.fun else res.x
        x, n = _constrained_polish(cost, x, bounds)
        evaluations += n
        g, f = cost.split(x)
        pre = "" if f is None else f"{PrefilterStructure.of(f).describe()} (joint with G)"
        if problem.has_tracking and f_param is None:
            f, pre, _ = fit_prefilter(problem, g, seed,
                                      max(10.0, 0.15 * (deadline - time.perf_counter())))
        report = qs.verify(problem, qs.Design(g, f, problem=problem.name, name="reference"),
                           time_domain=False)
        res_now = Result(sign, seed, x, g, f, pre, report, rounds, evaluations)
        worst = max(c.worst_excess_db for c in report.checks)
        say(f"    sign {sign:+d} seed {seed} round {rounds}{' (joint G, F)' if f_param else ''}: "
            f"khf {res_now.khf_db:.2f} dB, penalty {cost(x) - x[0]:.3g}, "
            f"worst {worst:+.4f} dB, unstable {report.n_unstable}, "
            f"certified {report.certified}")
        if best is None or _better(res_now, best):
            best = res_now
        if report.certified or time.perf_counter() > deadline - 5.0:
            break
        if not _refine(points, problem, report):
            break
        x0 = x
        if f_param is None and problem.has_tracking and _only_tracking_fails(problem, report):
            f_param, xf, bounds = _joint_start(problem, g, f, g_bounds)
            x0 = np.concatenate([x[:param.n], xf])
    best.rounds, best.evaluations = rounds, evaluations
    return best


def _better(a: Result, b: Result) -> bool:
    if a.certified != b.certified:
        return a.certified
    if a.certified:
        return a.khf_db < b.khf_db
    wa = max(c.worst_excess_db for c in a.report.checks) + 10.0 * a.report.n_unstable
    wb = max(c.worst_excess_db for c in b.report.checks) + 10.0 * b.report.n_unstable
    return wa < wb


# ---------------------------------------------------------------------------
# per problem, and the file
# ---------------------------------------------------------------------------

def signs_of(structure: ControllerStructure) -> list[int]:
    return [1, -1] if structure.sign == "auto" else [int(structure.sign)]


def check_widening(problem: Problem, path: Path, widen_decades: float) -> None:
    """Refuse a widened box the synthesizer would never search."""
    if widen_decades < 0:
        raise SystemExit(f"--widen-decades must be >= 0, got {widen_decades:g}")
    if widen_decades == 0:
        return
    if problem.controller.root_range is not None:
        raise SystemExit(f"{path.name}: [controller] root_range is given; the synthesizer "
                         "never widens it (drop --widen-decades)")
    if problem.digital is not None:
        raise SystemExit(f"{path.name}: a sampled-data problem's root box is taken in the "
                         "w-plane, which this search does not model (drop --widen-decades)")


def reference(path: Path, seeds: list[int], seconds: float, say,
              widen_decades: float = 0.0) -> dict:
    problem = qs.load_spec(path)
    check_widening(problem, path, widen_decades)
    box = RootBox.of(problem, widen_decades)
    signs = signs_of(problem.controller)
    t0 = time.perf_counter()
    runs = []
    share = seconds / len(seeds)
    for seed in seeds:
        t_seed = time.perf_counter()
        sign, x0 = screen_sign(problem, box, signs, seed, 0.2 * share, say)
        left = share - (time.perf_counter() - t_seed)
        # screening found no stable loop with either sign: search both in full
        for s in ([sign] if sign else signs):
            runs.append(search(problem, box, s, seed, left / (1 if sign else len(signs)),
                               say, x0))
    wall = time.perf_counter() - t0
    best = runs[0]
    for r in runs[1:]:
        if _better(r, best):
            best = r
    rep = best.report
    entry = {
        "file": str(path.relative_to(ROOT)),
        "problem": problem.name,
        "structure": problem.controller.describe(),
        "signs_searched": signs,
        "root_box": [box.w_lo, box.w_hi],
        "zeta_box": list(ZETA),
        "khf_db": best.khf_db,
        "certified": best.certified,
        "certified_on_samples": bool(rep.certified_on_samples),
        "worst_excess_db": {c.spec: float(c.worst_excess_db) for c in rep.checks},
        "n_unstable": int(rep.n_unstable),
        "controller": best.g.to_dict(),
        "controller_text": best.g.describe(),
        "prefilter": None if best.f is None else best.f.to_dict(),
        "prefilter_text": None if best.f is None else best.f.describe(),
        "prefilter_structure": best.prefilter or None,
        "sign": best.sign,
        "seed": best.seed,
        "seeds": seeds,
        "roots_on_box_edge": box.edge_roots(best.g),
        "gain_at_floor": math.log10(abs(best.g.gain)) <= LOG10_GAIN[0] + EDGE_DECADES,
        "runs": [{"seed": r.seed, "sign": r.sign, "khf_db": r.khf_db,
                  "certified": r.certified, "rounds": r.rounds, "evaluations": r.evaluations}
                 for r in runs],
        "wall_s": wall,
        "time_limit_s": seconds,
    }
    if widen_decades > 0:
        entry["root_box_default"] = list(problem.root_range)
        entry["widen_decades"] = widen_decades
    return entry


def _keep_better(new: dict, old: dict | None) -> dict:
    """The better of a new and a stored entry (certified first, then the lower khf,
    then -- both uncertified -- the lower worst excess); the other is summarized
    in ``other_runs``."""
    if old is None:
        return new

    def rank(e: dict) -> tuple:
        worst = max(e["worst_excess_db"].values(), default=0.0) + 10.0 * e["n_unstable"]
        return (not e["certified"], e["khf_db"] if e["certified"] else worst)

    keep, other = (new, old) if rank(new) <= rank(old) else (old, new)
    history = old.get("other_runs", []) + new.get("other_runs", [])
    history.append({k: other[k] for k in ("command", "khf_db", "certified", "wall_s",
                                          "seeds", "time_limit_s") if k in other})
    keep = dict(keep)
    keep["other_runs"] = history
    return keep


def _zpk_of(d: dict) -> ZPK:
    return ZPK(d["gain"], np.array([complex(*z) for z in d["zeros"]], complex),
               np.array([complex(*p) for p in d["poles"]], complex))


def annotate(path: Path) -> int:
    """Recompute ``roots_on_box_edge`` and ``gain_at_floor`` of every stored entry
    (those of widened boxes against their own box)."""
    data = json.loads(path.read_text())
    stored = [(stem, 0.0, entry) for stem, entry in data["problems"].items()]
    stored += [(stem, float(d), entry) for stem, by_d in data.get("widened", {}).items()
               for d, entry in by_d.items()]
    for stem, d, entry in stored:
        problem = qs.load_spec(CORPUS / f"{stem}.toml")
        g = _zpk_of(entry["controller"])
        entry["roots_on_box_edge"] = RootBox.of(problem, d).edge_roots(g)
        entry["gain_at_floor"] = math.log10(abs(g.gain)) <= LOG10_GAIN[0] + EDGE_DECADES
        label = stem if d == 0 else f"{stem} (widened {d:g})"
        print(f"{label:36} {'; '.join(entry['roots_on_box_edge']) or '-'}")
    path.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
    return 0


def command_line() -> str:
    niceness = os.nice(0)
    prefix = f"nice -n {niceness} " if niceness > 0 else ""
    return prefix + "python benchmarks/corpus_reference.py " + " ".join(sys.argv[1:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None, help="corpus file stems")
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1])
    ap.add_argument("--time-limit", type=float, default=360.0,
                    help="seconds per problem, split over the seeds (with both signs "
                    "allowed, a fifth of each seed's share screens the two)")
    ap.add_argument("--out", type=Path, default=CORPUS / "reference.json")
    ap.add_argument("--widen-decades", type=float, default=0.0,
                    help="search the root box this many decades wider at each end, as "
                    "the synthesizer widens it (SynthOptions.widen_root_decades); stored "
                    "apart from the default box's entries, under \"widened\"")
    ap.add_argument("--annotate", action="store_true",
                    help="only recompute the box-edge notes of the entries in --out "
                    "from their stored G (no search)")
    args = ap.parse_args()
    if args.annotate:
        return annotate(args.out)
    files = sorted(CORPUS.glob("*.toml"))
    if args.only:
        unknown = set(args.only) - {f.stem for f in files}
        if unknown:
            raise SystemExit(f"--only: no corpus file {', '.join(sorted(unknown))}")
        files = [f for f in files if f.stem in args.only]
    command = command_line()
    print(f"command: {command}")
    data = json.loads(args.out.read_text()) if args.out.exists() else {}
    data.setdefault("format", "qftsynth.corpus-reference/1")
    problems = data.setdefault("problems", {})
    d = args.widen_decades
    for path in files:   # before any search: a refused file stops the run at once
        check_widening(qs.load_spec(path), path, d)

    def say(msg: str) -> None:
        print(msg, flush=True)

    print(f"{'problem':36} {'khf dB':>8} {'certified':>9} {'wall s':>7}  edge roots")
    for path in files:
        if d > 0:
            box = RootBox.of(qs.load_spec(path), d)
            say(f"  {path.stem}: root box [{box.w_lo:.4g}, {box.w_hi:.4g}] rad/s "
                f"(the default widened {d:g} decades at each end)")
        else:
            say(f"  {path.stem}:")
        entry = reference(path, args.seeds, args.time_limit, say, d)
        entry["command"] = command
        if d > 0:
            slot = data.setdefault("widened", {}).setdefault(path.stem, {})
            slot[f"{d:g}"] = _keep_better(entry, slot.get(f"{d:g}"))
        else:
            problems[path.stem] = _keep_better(entry, problems.get(path.stem))
        args.out.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
        print(f"{path.stem:36} {entry['khf_db']:8.2f} {'yes' if entry['certified'] else 'no':>9} "
              f"{entry['wall_s']:7.1f}  {'; '.join(entry['roots_on_box_edge']) or '-'}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
