"""The synthesis's first stage: design frequencies, templates and bounds, the
nominal-stability check, the starts of the loop-shaping NLP.

Takes: Problem and SynthOptions.  Returns: Prepared, BoundStage, starts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..analysis.certificate import Report
from ..analysis.closedloop import (
    SPEC_KEY,
)
from ..model.problem import ControllerStructure, Problem
from ..qft.bounds import Bounds
from ..qft.bounds import bounds as compute_bounds
from ..qft.templates import Templates, plant_samples
from ..qft.templates import templates as compute_templates
from .bands import tightened
from .globalstage import (
    GlobalOptions,
    GlobalResult,
    NominalCheck,
    global_stage,
    refine_seeds,
)
from .loopshape import Candidate, LoopShapeOptions
from .options import SynthOptions
from .parametrization import Parametrization
from .structure import controller_signs, larger_structures, stability_poly

__all__ = ["design_frequencies", "Prepared", "BoundStage", "prepare", "roll_off", "nominal_check",
           "global_start", "refine_warm", "hand_starts", "seed_candidate", "hop_budget"]


def design_frequencies(problem: Problem, per_decade: float, *, above_decades: float = 0.0,
                       with_reasons: bool = False):
    """The spec's design frequencies plus a log-spaced set over the check range
    (and, with ``above_decades``, beyond it).

    Bounds at the spec's few frequencies leave the loop free in between, and
    the dense check then fails there round after round; starting from a few
    frequencies per decade over the whole check grid saves those rounds. Above
    the check grid, 3 per decade up to ``above_decades`` above the top of the
    controller root box bound the crossover region of any loop in that box.

    Returns the frequencies [rad/s], and with ``with_reasons`` also a dict from
    why a frequency was added to the list of those added for it.
    """
    measured = problem.plant.measured_omega()
    if measured is not None:
        return _measured_design_frequencies(problem, measured, per_decade, with_reasons)
    # from the lowest spec frequency (below it the loop gain only grows, and the
    # narrow low-frequency templates make phase-sharp bounds) to the top of the check grid
    given = problem.design_omega
    lo, hi = given.min(), problem.check_omega.max()
    out = given.copy()
    added: dict[str, list[float]] = {}
    if per_decade > 0 and hi > lo:
        decades = math.log10(hi / lo)
        extra = np.logspace(math.log10(lo), math.log10(hi),
                            max(2, int(round(decades * per_decade)) + 1))
        # drop extras that nearly coincide with a spec frequency
        extra = [x for x in extra if np.min(np.abs(np.log(given / x))) > 0.1]
        added[f"{per_decade:g} per decade over the check range"] = [float(x) for x in extra]
        out = np.union1d(out, extra)
    if above_decades > 0:
        top = problem.root_range[1] * 10.0 ** above_decades
        start = max(out.max(), hi)
        if top > start * 1.5:
            n = max(2, int(round(3 * math.log10(top / start))) + 1)
            above = np.logspace(math.log10(start), math.log10(top), n)[1:]
            added["above the check range, to a decade over the root box "
                  "(crossover and roll-off)"] = [float(x) for x in above]
            out = np.union1d(out, above)
    return (out, added) if with_reasons else out


def _measured_design_frequencies(problem: Problem, measured: np.ndarray, per_decade: float,
                                 with_reasons: bool):
    """:func:`design_frequencies` of a measured plant: the spec's design frequencies
    plus the measured frequencies nearest to ``per_decade`` log-spaced ones over the
    whole check grid (measured frequencies). From its bottom, not from the lowest
    design frequency: a measured plant has no Routh conditions that would keep the
    family's closed loops stable where no bound constrains the loop, so the bounds
    (stability among them) cover every measured frequency. Nothing above the data
    (nothing is known there: the Nyquist verdict asks |L| < 1 at the top instead)."""
    given = problem.design_omega
    lo, hi = problem.check_omega.min(), problem.check_omega.max()
    out = given.copy()
    added: dict[str, list[float]] = {}
    if per_decade > 0 and hi > lo:
        target = np.logspace(math.log10(lo), math.log10(hi),
                             max(2, int(round(math.log10(hi / lo) * per_decade)) + 1))
        inside = measured[(measured >= lo) & (measured <= hi)]
        if inside.size:
            near = inside[np.abs(np.log(inside)[None, :] - np.log(target)[:, None])
                          .argmin(axis=1)]
            extra = [float(x) for x in np.unique(near)
                     if np.min(np.abs(np.log(given / x))) > 0.1]
            added[f"the measured frequencies nearest to {per_decade:g} per decade over the "
                  "check range"] = extra
            out = np.union1d(out, extra)
    return (out, added) if with_reasons else out


@dataclass(frozen=True)
class Prepared:
    """Stage 0: the design frequencies (and why each was added), templates and
    bounds there, the controller signs to search and the structures to try."""

    omega: np.ndarray
    omega_added: dict[str, list[float]]
    values: np.ndarray
    sampling: str
    templates: Templates
    bounds: Bounds
    shaping: Problem
    signs: list[int]
    structures: list[ControllerStructure]
    hopeless: bool  # the specs as given forbid every loop at some frequency


@dataclass
class BoundStage:
    """Stage 2 (bound rounds): the best G of the loop-shaping NLP on the QFT
    bounds, refined by the dense check, with the sampled sets it ended on.

    ``early`` is a design the polish certified straight from a bound round
    (design, report, Polished); ``failures`` what the best G still fails."""

    structure: ControllerStructure
    best: Candidate | None
    report: Report | None
    failures: list
    templates: Templates
    bounds: Bounds
    unstable_rows: list[np.ndarray]
    rounds: list[dict]
    early: tuple | None = None
    globals: list[GlobalResult] = field(default_factory=list)
    diagnosis: list[str] = field(default_factory=list)

    @property
    def certified(self) -> bool:
        return self.best is not None and not self.failures


def prepare(problem: Problem, opts: SynthOptions, timings: dict, say) -> Prepared:
    """Templates and bounds at the design frequencies; signs and structures."""
    values, _, how = plant_samples(problem)
    omega, added = design_frequencies(problem, opts.frequencies_per_decade,
                                      above_decades=opts.frequencies_above_decades,
                                      with_reasons=True)
    t0 = time.perf_counter()
    tpl = compute_templates(problem, omega, values=values, n_jobs=opts.n_jobs)
    timings["templates"] = time.perf_counter() - t0
    given = problem.design_omega.size
    say(f"templates: {tpl.n_plants} plants × {omega.size} frequencies ({how}; {given} given, "
        + "; ".join(f"added {k}: {len(v)}" for k, v in added.items() if v) + ")")
    t0 = time.perf_counter()
    shaping = tightened(problem, opts.tracking_margin_db)
    bnd = compute_bounds(shaping, tpl, n_phase=opts.n_phase, n_jobs=opts.n_jobs)
    timings["bounds"] = time.perf_counter() - t0
    say(f"bounds: {len(problem.specs)} specs at {omega.size} frequencies "
        f"({timings['bounds']:.1f} s)")
    for inf in bnd.infeasible:
        say(f"  infeasible: {inf.spec} at ω = {inf.omega:g}: {inf.reason}")
    structures = larger_structures(problem.controller)
    signs, why = controller_signs(problem, structures[0])
    if why:
        say(f"controller {why}")
    # bounds that forbid every loop at some frequency (of the specs as given, not a
    # narrowed band) rule out every controller: no search, straight to the diagnosis
    hopeless = bool(bnd.infeasible) and opts.tracking_margin_db <= 0.0
    if hopeless:
        say("no controller can meet the specs at the frequencies above: no search")
    return Prepared(omega, added, values, how, tpl, bnd, shaping, signs, structures, hopeless)


def roll_off(bnd: Bounds, problem: Problem, structure: ControllerStructure,
              signs: list[int]) -> Bounds:
    """Bounds above the controller root box, where the loop must roll off.

    Above every controller root the loop follows its asymptote L ≈ khf·P(jω)/(jω)^r
    towards the phase φ∞ = ∠P − 90°·r (+180° for a negative G), its magnitude
    falling. Where the bound at such a frequency has a closed contour across
    φ∞ (a stability or sensitivity bound around −180°), a loop above the
    contour must cross it later on the way down: it fails at a higher
    frequency, and a refinement that adds that frequency only moves the
    crossing up (the runaway seen on open-loop unstable plants). So at these
    frequencies the region above each closed contour is forbidden too: the
    loop crosses over below the root box's top. Frequencies in or below the
    root box are left as they are.
    """
    top = problem.root_range[1]
    rows = np.flatnonzero(bnd.omega > top)
    if rows.size == 0:
        return bnd
    r = structure.n_poles - structure.n_zeros
    forb = bnd.forbidden.copy()
    n_phase = bnd.phase_deg.size
    step = 360.0 / n_phase
    changed = False
    fine = list(bnd.fine)
    for j in rows:
        closed = np.any(np.isfinite(forb[j, :, :, 1]), axis=1)  # (n_phase,)
        for sign in signs:
            phi = np.rad2deg(np.angle(bnd.nominal_response[j])) - 90.0 * r + \
                (180.0 if sign < 0 else 0.0)
            i0 = int(round((np.mod(phi, 360.0) - 360.0 - bnd.phase_deg[0]) / step)) % n_phase
            if not closed[i0]:
                continue
            # the contour's phase span around φ∞ (a run of phase nodes, circular)
            run = [i0]
            for direction in (1, -1):
                i = (i0 + direction) % n_phase
                while closed[i] and i != i0 and len(run) < n_phase:
                    run.append(i)
                    i = (i + direction) % n_phase
            # (a contour closed all round the chart is met from both directions: each
            # phase node once)
            for i in dict.fromkeys(run):
                iv = forb[j, i]
                finite = np.flatnonzero(np.isfinite(iv[:, 1]))
                if finite.size == 0:  # already open upwards (the other sign's pass)
                    continue
                k = int(finite[0])
                iv[k, 1] = np.inf  # the lowest closed interval, open upwards
                iv[k + 1:] = np.nan
            changed = True
            if bnd.fine:
                fine[j] = None  # (above the root box: the coarse grid decides)
    return replace(bnd, forbidden=forb, fine=tuple(fine)) if changed else bnd


# the nominal closed loop's dense check in the global stage: at most this many of the
# check grid's frequencies
_NOMINAL_CHECK_POINTS = 1000


def nominal_check(problem: Problem) -> NominalCheck:
    """The specs other than tracking on the nominal plant's closed loop, over the
    check grid (every k-th point, at most _NOMINAL_CHECK_POINTS) and the design
    frequencies: what the global stage requires of every seed."""
    w = problem.check_omega
    w = np.union1d(w[::max(1, int(math.ceil(w.size / _NOMINAL_CHECK_POINTS)))],
                   problem.design_omega)
    resp = problem.plant.response(problem.plant.nominal_values()[None, :], w)
    p0 = (resp.num / resp.den)[0]
    limits = tuple((SPEC_KEY[sp.kind], np.asarray(sp.upper_mag(w), float), sp.active(w))
                   for sp in problem.specs if sp.kind != "tracking" and not sp.is_general)
    nominal = problem.plant.nominal_values()[None, :]
    general = tuple((tuple(t[0] for t in sp.terms.at(problem.plant, nominal, w, p0[None, :])),
                     np.asarray(sp.upper_mag(w), float), sp.active(w))
                    for sp in problem.specs if sp.is_general)
    return NominalCheck(w, p0, limits, general)


def global_start(problem: Problem, structure: ControllerStructure, signs: list[int], bnd: Bounds,
            opts: SynthOptions, say, margin_db: float | None = None) -> GlobalResult:
    plant = stability_poly(problem, problem.plant.nominal_values(), structure)
    return global_stage(structure, signs, bnd, plant, problem.root_range,
                        GlobalOptions(n_points=opts.global_points, n_seeds=opts.global_seeds,
                                      margin_db=opts.margin_db if margin_db is None
                                      else margin_db, seed=opts.seed),
                        zeta=LoopShapeOptions().zeta,
                        shift=opts.stability_shift * float(problem.design_omega.min()),
                        progress=say, nominal=nominal_check(problem))


def hop_budget(hops: int, structure: ControllerStructure) -> int:
    """Basin-hopping rounds where the screen found fewer than two basins: ``hops``
    per two root coordinates (at least ``hops``). There the NLP's hops are the
    search, and the basins grow in number with the dimension: toolbox example 10
    (9 root coordinates, an open-loop unstable plant whose stabilizing root sets
    are too thin a sliver of the box for any of the screen's 8,192 to meet the
    bounds) reaches its best basin from 4 hops for 3 of seeds 0 to 5, from 16 for
    all 6 (``python benchmarks/bench_hops.py``). The same count is the hops'
    patience (``LoopShapeOptions.hop_patience``): which basin 16 hops reach also
    depends on the start's last bits (11 of 18 seed and rounding variants;
    ``bench_hops.py --perturb 3``)."""
    dim = Parametrization(structure, 1).n - 1
    return hops * max(1, dim // 2)


def hand_starts(problem: Problem, structure: ControllerStructure, signs: list[int]
                 ) -> list[tuple[int, np.ndarray]]:
    """(sign, x) of the spec's hand designs whose controller has exactly this
    structure and an allowed sign, its roots moved into the root box."""
    lo, hi = Parametrization(structure, 1).bounds(*problem.root_range,
                                                  LoopShapeOptions().zeta)
    out = []
    for h in problem.hand_designs:
        v = Parametrization.vector_of(structure, h.controller)
        if v is not None and v[0] in signs:
            out.append((v[0], np.clip(v[1], lo, hi)))
    return out


def refine_warm(problem: Problem, structure: ControllerStructure, bnd: Bounds,
                 warm: list[tuple[int, np.ndarray]], opts: SynthOptions,
                 margin_db: float) -> list:
    """The global stage's refinement from the warm starts' root sets on ``bnd``."""
    if not warm:
        return []
    plant = stability_poly(problem, problem.plant.nominal_values(), structure)
    return refine_seeds(structure, warm, bnd, plant, problem.root_range,
                        GlobalOptions(margin_db=margin_db, seed=opts.seed),
                        zeta=LoopShapeOptions().zeta,
                        shift=opts.stability_shift * float(problem.design_omega.min()),
                        nominal=nominal_check(problem))


def seed_candidate(structure: ControllerStructure, seed, k: int) -> Candidate:
    """A global-stage seed as a bound-round candidate (it meets the bounds at the
    design frequencies with the global stage's margin, and its gain stabilizes the
    nominal loop)."""
    zpk = Parametrization(structure, seed.sign).to_zpk(np.asarray(seed.x, float))
    return Candidate(zpk=zpk, x=np.asarray(seed.x, float), sign=seed.sign,
                     log10_khf=float(seed.log10_khf), status="global stage seed",
                     min_margin_db=0.0, nominal_stable=True, iterations=0, seconds=0.0,
                     start=k)
