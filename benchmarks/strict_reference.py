"""A strict repair of reference entries that hold only within the tolerance, or miss by little.

    nice -n 10 python benchmarks/strict_reference.py --only NAME [NAME ...]
                                                    [--widen-decades D] [--time-limit 300]
                                                    [--max-excess 0.1] [--out FILE]

The project's rule is that a spec is held when its worst excess is <= 0 dB, but
:func:`qftsynth.verify` certifies within ``problem.verification.tolerance_db``
(0.001 dB by default), and ``benchmarks/corpus_reference.py`` records
``certified`` as verify says. For each entry of ``benchmarks/corpus/reference.json``
named (a widened box's with ``--widen-decades``) whose worst excess is > 0 and
at most ``--max-excess`` dB, this script looks for the lowest-khf controller
near the entry's G that holds every spec strictly: :func:`qftsynth.verify` (box
search included) on the problem with ``tolerance_db`` = 0 must certify it.

Brute force and independent of the synthesizer's NLP and polish. Every
candidate G gets F refitted by the project's prefilter fit
(:func:`qftsynth.synthesis.prefilter.fit_prefilter`, structure of the entry's F) into the
band [lower/min|T|, upper/max|T|] over the verification plant set on the dense
grid, as the reference search fits it; verify then judges G and F together.

1. G's gain alone, raised by 0.01, 0.02, 0.05, 0.1, ... 10 dB until it holds
   (when no step holds, 8 more between the step that came closest and the
   next), then bisected between the last rise that failed and the first that
   held (to 0.005 dB).
2. Nelder-Mead over the log-scaled parameters the search uses
   (:class:`qftsynth.synthesis.parametrization.Parametrization`, inside the entry's root box)
   on log10 khf where the design holds, and 100 + log10(worst excess [dB] +
   ``--margin-db``) where it fails (above any that holds, whatever its khf),
   from the best
   point that held (else the gain step that came closest), until
   ``--time-limit`` is spent.

The lowest khf that held strictly goes to the entry's ``"strict"`` field (khf,
G, F, the worst excess per spec over the samples and the box, the command, wall
time); the search's own result in the entry is never changed. When nothing
held, ``"strict"`` records the closest candidate with ``holds`` false.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

import qftsynth as qs
from qftsynth.lti.tf import ZPK
from qftsynth.model.problem import PrefilterStructure, Problem
from qftsynth.synthesis.parametrization import Parametrization
from qftsynth.synthesis.prefilter import fit_prefilter

sys.path.insert(0, str(Path(__file__).resolve().parent))
import corpus_reference as cr  # noqa: E402

GAIN_STEPS_DB = (0.0, 0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0)
BISECT_DB = 0.005       # resolution of the gain bisection
FINE_STEPS = 8          # when no step holds: this many between the closest and the next
UNSTABLE_DB = 10.0      # the "excess" of a design with an unstable closed loop
NM_STEP = 0.01          # Nelder-Mead's initial simplex: this far along each log parameter
# a design that fails costs more than any that holds (log10 khf <= 14, the search's
# gain box), whatever its khf: FAIL_COST + log10(excess + margin) [dB], to bring
# excesses from 1e-2 down to 1e-11 dB alike. A penalty weighed against khf instead
# slid along excesses of 1e-10 dB towards a khf 3-5 dB lower that never held.
FAIL_COST = 100.0
# near DC a band from 0 closes like ω² (T(0) = upper(0) = lower(0) = 1): at 1e-6
# rad/s its width is rounding (1e-15 dB); only a band narrower than this is taken
# as empty without asking the fit and verify
BAND_NOISE_DB = 1e-9


def strict(problem: Problem) -> Problem:
    """The problem judged by the project's rule: held when the worst excess is <= 0."""
    return replace(problem, verification=replace(problem.verification, tolerance_db=0.0))


@dataclass
class Trial:
    """One candidate G, its refitted F and the strict verdict."""

    x: np.ndarray
    g: ZPK
    f: ZPK | None
    worst_db: float
    excess_db: dict
    n_unstable: int
    holds: bool

    @property
    def khf_db(self) -> float:
        return 20 * math.log10(abs(self.g.gain))


class Judge:
    """F refitted for G (when the band G leaves has room for one), then verify on the
    strict problem; counts its calls."""

    def __init__(self, problem: Problem, param: Parametrization,
                 f_structure: PrefilterStructure | None, seed: int = 0) -> None:
        self.problem = problem
        self.strict = strict(problem)
        self.param = param
        self.f_structure = f_structure
        self.seed = seed
        self.calls = 0

    def __call__(self, x: np.ndarray) -> Trial:
        self.calls += 1
        g = self.param.to_zpk(x)
        f, gap = None, -math.inf
        if self.problem.has_tracking:
            w, lo, hi, t_max, t_min = cr.admissible_band(self.problem, g)
            width = hi - lo
            if not np.all(np.isfinite(width)):
                return Trial(x.copy(), g, None, UNSTABLE_DB, {}, -1, False)
            # no F fits a band of negative width: every F leaves it by at least half
            # that, so the fit is skipped and the other specs are verified with F = 1;
            # where the fit is tried, a failing design's worst is at least that too,
            # which leads the local search towards a band with room for F
            gap = float(-0.5 * width.min())
            if gap <= 0.5 * BAND_NOISE_DB:
                f = fit_prefilter(self.strict, w, t_max, t_min, self.f_structure,
                                  seed=self.seed).zpk
        report = qs.verify(self.strict, qs.Design(g, f, problem=self.problem.name,
                                                  name="strict"), time_domain=False)
        no_f = self.problem.has_tracking and f is None
        excess = {c.spec: float(c.worst_excess_db) for c in report.checks
                  if not (no_f and c.kind == "tracking")}
        if report.box is not None:
            for b in report.box.specs:
                if not (no_f and b.kind in ("tracking", "tracking_spread")):
                    excess[b.spec] = max(excess.get(b.spec, -math.inf), float(b.excess_db))
        if no_f:
            excess["tracking (band)"] = gap
        worst = max(excess.values(), default=-math.inf)
        unstable = report.n_unstable > 0 or (report.box is not None and
                                             report.box.poles is not None and
                                             not report.box.poles.stable)
        if unstable or not np.isfinite(worst):
            worst = UNSTABLE_DB
        holds = bool(report.certified) and not no_f
        if not holds:
            worst = max(worst, gap)
        return Trial(x.copy(), g, f, float(worst), excess, int(report.n_unstable), holds)


def raise_gain(judge: Judge, x0: np.ndarray, say) -> tuple[Trial | None, list[Trial]]:
    """Step 1: the smallest rise of G's gain (dB, to BISECT_DB) at which it holds."""
    tried = []

    def at(d_db: float) -> Trial:
        x = x0.copy()
        x[0] += d_db / 20.0
        t = judge(x)
        tried.append(t)
        say(f"    gain {d_db:+.4f} dB: khf {t.khf_db:.3f} dB, worst {t.worst_db:+.3g} dB, "
            f"holds {t.holds}")
        return t

    lo_db, held = None, None
    for d in GAIN_STEPS_DB:
        t = at(d)
        if t.holds:
            held = (d, t)
            break
        lo_db = d
    if held is None:
        # one excess falls with the gain as another rises past its bound between two
        # steps: scan that interval finely, after the step that came closest
        k = int(np.argmin([t.worst_db for t in tried]))
        if k + 1 < len(GAIN_STEPS_DB):
            lo_db = GAIN_STEPS_DB[k]
            for d in np.linspace(lo_db, GAIN_STEPS_DB[k + 1], FINE_STEPS + 2)[1:-1]:
                t = at(float(d))
                if t.holds:
                    held = (float(d), t)
                    break
                lo_db = float(d)
    if held is None:
        return None, tried
    hi_db, best = held
    while lo_db is not None and hi_db - lo_db > BISECT_DB:
        mid = 0.5 * (lo_db + hi_db)
        t = at(mid)
        if t.holds:
            hi_db, best = mid, t
        else:
            lo_db = mid
    return best, tried


class _OutOfTime(Exception):
    pass


def local_search(judge: Judge, x0: np.ndarray, bounds: list[tuple[float, float]],
                 margin_db: float, deadline: float, say) -> list[Trial]:
    """Step 2: Nelder-Mead from ``x0`` on log10 khf where the design holds, else on
    FAIL_COST + log10(worst + margin) (worst excess in dB)."""
    tried: list[Trial] = []
    best = [math.inf]

    def cost(x: np.ndarray) -> float:
        if time.perf_counter() > deadline:
            raise _OutOfTime
        t = judge(x)
        tried.append(t)
        c = float(x[0]) if t.holds else \
            FAIL_COST + math.log10(max(t.worst_db, 0.0) + margin_db)
        if judge.calls % 25 == 0:
            say(f"    local search, call {judge.calls}: khf {t.khf_db:.3f} dB, "
                f"worst {t.worst_db:+.3g} dB")
        if t.holds and t.khf_db < best[0]:
            best[0] = t.khf_db
            say(f"    local search, call {judge.calls}: khf {t.khf_db:.3f} dB holds "
                f"(worst {t.worst_db:+.3g} dB)")
        return c

    lo, hi = np.array(bounds).T
    simplex = np.vstack([x0] + [x0 + NM_STEP * np.eye(x0.size)[i] * (1 if x0[i] + NM_STEP
                                                                      <= hi[i] else -1)
                                for i in range(x0.size)])
    try:
        minimize(cost, x0, method="Nelder-Mead", bounds=bounds,
                 options={"initial_simplex": np.clip(simplex, lo, hi), "maxfev": 100000,
                          "xatol": 1e-5, "fatol": 1e-6})
    except _OutOfTime:
        say("    local search: time limit reached")
    return tried


def repair(entry: dict, stem: str, widen_decades: float, seconds: float, margin_db: float,
           say) -> dict:
    problem = qs.load_spec(cr.CORPUS / f"{stem}.toml")
    g0 = cr._zpk_of(entry["controller"])
    f0 = cr._zpk_of(entry["prefilter"]) if entry.get("prefilter") else None
    found = Parametrization.vector_of(problem.controller, g0)
    if found is None:
        raise SystemExit(f"{stem}: the entry's controller {entry['controller_text']} does "
                         f"not have the structure {problem.controller.describe()}")
    sign, x0 = found
    param = Parametrization(problem.controller, sign)
    box = cr.RootBox.of(problem, widen_decades)
    if not np.allclose([box.w_lo, box.w_hi], entry["root_box"], rtol=1e-9):
        raise SystemExit(f"{stem}: entry's root box {entry['root_box']} is not "
                         f"[{box.w_lo:g}, {box.w_hi:g}] (check --widen-decades)")
    bounds = box.bounds(param)
    judge = Judge(problem, param, PrefilterStructure.of(f0) if f0 is not None else None)
    t0 = time.perf_counter()
    deadline = t0 + seconds
    best, tried = raise_gain(judge, x0, say)
    # from the lowest khf that held, else from the gain step that came closest
    start = best.x if best is not None else min(tried, key=lambda t: t.worst_db).x
    tried += local_search(judge, start, bounds, margin_db, deadline, say)
    wall = time.perf_counter() - t0
    holding = [t for t in tried if t.holds]
    if holding:
        pick = min(holding, key=lambda t: t.khf_db)
    else:
        pick = min(tried, key=lambda t: t.worst_db)
    return {
        "holds": pick.holds,
        "khf_db": pick.khf_db,
        "khf_over_entry_db": pick.khf_db - entry["khf_db"],
        "worst_excess_db": pick.excess_db,
        "n_unstable": pick.n_unstable,
        "controller": pick.g.to_dict(),
        "controller_text": pick.g.describe(),
        "prefilter": None if pick.f is None else pick.f.to_dict(),
        "prefilter_text": None if pick.f is None else pick.f.describe(),
        "gain_raise_db": None if best is None else best.khf_db - entry["khf_db"],
        "gain_raise_khf_db": None if best is None else best.khf_db,
        "held_candidates": len(holding),
        "evaluations": judge.calls,
        "margin_db": margin_db,
        "time_limit_s": seconds,
        "wall_s": wall,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", required=True, help="corpus file stems")
    ap.add_argument("--widen-decades", type=float, default=0.0,
                    help="repair the entry of the box widened this much (under \"widened\")")
    ap.add_argument("--time-limit", type=float, default=300.0,
                    help="seconds per entry; the local search stops there")
    ap.add_argument("--max-excess", type=float, default=0.1,
                    help="repair only entries whose worst excess is at most this [dB]")
    ap.add_argument("--margin-db", type=float, default=1e-12,
                    help="a failing design costs FAIL_COST + log10(its worst excess + this) [dB]: "
                    "the floor of the log where the excess is 0 and the design still fails "
                    "(an unstable loop, a strict rounding)")
    ap.add_argument("--out", type=Path, default=cr.CORPUS / "reference.json")
    args = ap.parse_args()
    data = json.loads(args.out.read_text())
    command = cr.command_line().replace("corpus_reference.py", "strict_reference.py")
    print(f"command: {command}", flush=True)

    def say(msg: str) -> None:
        print(msg, flush=True)

    d = args.widen_decades
    for stem in args.only:
        entry = (data.get("widened", {}).get(stem, {}).get(f"{d:g}") if d > 0
                 else data["problems"].get(stem))
        if entry is None:
            raise SystemExit(f"{stem}: no reference entry" + (f" widened {d:g}" if d else ""))
        worst = max(entry["worst_excess_db"].values(), default=0.0)
        if entry["n_unstable"] or not 0.0 < worst <= args.max_excess:
            say(f"  {stem}: worst excess {worst:+.3g} dB, unstable {entry['n_unstable']}: "
                f"not a small miss (0 < worst <= {args.max_excess:g}); skipped")
            continue
        say(f"  {stem}: entry khf {entry['khf_db']:.3f} dB, worst excess {worst:+.3g} dB")
        result = repair(entry, stem, d, args.time_limit, args.margin_db, say)
        result["command"] = command
        entry["strict"] = result
        args.out.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
        say(f"  {stem}: strict khf {result['khf_db']:.3f} dB "
            f"({result['khf_over_entry_db']:+.3f} dB), holds {result['holds']}, worst "
            f"{max(result['worst_excess_db'].values(), default=math.nan):+.3g} dB, "
            f"{result['evaluations']} verifications, {result['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
