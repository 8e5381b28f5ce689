"""Synthesis on every corpus problem, against the best known khf of its structure.

    nice -n 10 python benchmarks/bench_corpus.py [--only NAME ...] [--jobs 1]
                                                [--time-limit 300] [--seed 0] [--dir DIR]

The first lines state the environment: Python and the versions of the packages
that change results (those pinned in ``benchmarks/constraints.txt``, the ones
the README's figures are measured with), each that differs from its pin marked.

Runs :func:`qftsynth.run_synthesis` on each spec file of
``benchmarks/corpus/`` (``--only``: file stems), one problem at a time, each in
a child process (``--dir``: the spec files of another folder, with its own
``reference.json`` if it has one, e.g. ``benchmarks/unseen/``): ``--time-limit``
is passed to the synthesizer
(``SynthOptions.time_limit``; 0: none) and the child is stopped when it overruns
that by half plus two minutes. ``--jobs`` is the synthesizer's ``n_jobs``.

One row per problem: the controller structure, whether the result is
certified, khf (dB), the root box [ω_min/100, 100·ω_max] of the design
frequencies (marked * when no controller of the structure met the bounds there
and the synthesizer searched a box a decade wider at each end), the roots on its
edge, the wall time, the best known khf for the same structure and the box the
synthesizer searched -- the ``benchmarks/corpus/reference.json`` entry of that
box (``benchmarks/corpus_reference.py``; a widened box's under ``"widened"``,
from ``--widen-decades``; not when its gain sits at the floor of the search's
gain box, where the specs do not bound khf from below) and every hand design of
the file that has the structure and keeps its roots in the box -- and the gap
(khf − best known, dB), then the proven lower bound on khf of the structure and
box (design.json's ``khf_lower_bound_db``, the synthesizer's default time; ``+``
when its search did not finish) and how far the certified design is above it,
with their median over the continuous problems. A design counts as best known only when it holds
strictly, the project's rule: every worst excess <= 0 dB over the verification
set, box search included (``qftsynth.verify`` on the problem with
``tolerance_db`` = 0; verify itself certifies within the tolerance, and so did
the reference search). A reference entry that holds only within the tolerance,
or fails, counts through its ``"strict"`` repair
(``benchmarks/strict_reference.py``) where that holds, labelled "reference,
strict". A widened row with no
reference of its box has no best known. Then the median wall time and the counts:
certified, and certified within 0.5 dB of the best known. A problem that does
not certify gets a line with the synthesizer's diagnosis (or the error).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "benchmarks" / "corpus"
REFERENCE = CORPUS / "reference.json"
CONSTRAINTS = ROOT / "benchmarks" / "constraints.txt"
# packages that change results beside the pinned ones (stated when installed)
ALSO_STATED = ("ecos",)
EDGE_DECADES = 0.01     # a root this close to an end of the box "sits on the edge"
WITHIN_DB = 0.5


# ---------------------------------------------------------------------------
# the environment
# ---------------------------------------------------------------------------

def pinned_versions(path: Path = CONSTRAINTS) -> dict[str, str]:
    """``benchmarks/constraints.txt`` as {package: version} (its ``name==version``
    lines; comments and blank lines skipped)."""
    out = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        if not sep:
            raise ValueError(f"{path}: {line!r} is not a 'name==version' pin")
        out[name.strip().lower()] = version.strip()
    return out


def environment_lines() -> list[str]:
    """The environment a benchmark runs in: Python, the platform, and the version of
    every package pinned in constraints.txt (and ALSO_STATED), each that differs
    from its pin said so."""
    pins = pinned_versions()
    parts, off = [], []
    for name in [*pins, *ALSO_STATED]:
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            have = None
        if have is None:
            if name in pins:
                off.append(f"{name} not installed (pinned {pins[name]})")
            continue
        parts.append(f"{name} {have}")
        if name in pins and have != pins[name]:
            off.append(f"{name} {have} (pinned {pins[name]})")
    lines = [f"environment: Python {platform.python_version()} ({platform.system()} "
             f"{platform.machine()}, {os.cpu_count()} CPUs); " + ", ".join(parts)]
    lines.append("  as pinned in benchmarks/constraints.txt" if not off else
                 "  differs from benchmarks/constraints.txt (the figures' versions): "
                 + "; ".join(off))
    return lines


# ---------------------------------------------------------------------------
# structures and the root box
# ---------------------------------------------------------------------------

def root_box(problem) -> tuple[float, float]:
    """The synthesizer's default root box (``Problem.root_range``); for a sampled
    problem in ν = (2/T)·tan(ωT/2), where its roots are searched (the w-plane)."""
    if problem.digital is None:
        return problem.root_range
    from qftsynth.model.problem import ROOT_DECADES
    from qftsynth.model.wplane import nu_of

    w = nu_of(np.minimum(problem.design_omega, problem.digital.nyquist * (1 - 1e-4)),
              problem.digital.period)
    return (float(w.min()) / 10 ** ROOT_DECADES, float(w.max()) * 10 ** ROOT_DECADES)


def as_searched(zpk, problem):
    """A controller as the synthesizer searched it: a z-plane design in w (roots
    at z = −1 dropped: they are the fold, w = ∞)."""
    if problem.digital is None:
        return zpk
    from qftsynth.model.wplane import zpk_z_to_w

    return zpk_z_to_w(zpk, problem.digital.period)


def khf_db_of(zpk, problem) -> float:
    """khf in dB: |G(−1)| for a z-plane design."""
    if problem.digital is None:
        return 20 * math.log10(abs(zpk.gain))
    from qftsynth.model.wplane import nyquist_gain

    return 20 * math.log10(nyquist_gain(zpk))


def structure_of(zpk, digital: bool = False) -> dict:
    """Counts of a controller's roots in the [controller] table's terms (integrators:
    poles at s = 0, or at z = 1 for a z-plane design)."""
    def split(roots):
        r = np.asarray(roots, complex)
        pair = np.abs(r.imag) > 1e-9 * np.maximum(1.0, np.abs(r))
        return r[~pair], r[pair]

    zr, zc = split(zpk.zeros)
    pr, pc = split(zpk.poles)
    origin = np.abs(pr - (1.0 if digital else 0.0)) < 1e-12
    return {"integrators": int(origin.sum()), "real_zeros": int(zr.size),
            "real_poles": int((~origin).sum()), "complex_zeros": int(zc.size) // 2,
            "complex_poles": int(pc.size) // 2}


def wanted_structure(problem) -> dict:
    c = problem.controller
    return {"integrators": c.integrators, "real_zeros": c.real_zeros,
            "real_poles": c.real_poles, "complex_zeros": c.complex_zeros,
            "complex_poles": c.complex_poles}


def edge_roots(zpk, box: tuple[float, float]) -> list[str]:
    """Roots of G (not integrators) whose magnitude lies within EDGE_DECADES of an
    end of the box, or outside it."""
    lo, hi = math.log10(box[0]), math.log10(box[1])
    out = []
    seen = set()
    for kind, roots in (("zero", zpk.zeros), ("pole", zpk.poles)):
        for r in roots:
            m = abs(r)
            if m < 1e-12 or (kind, round(m, 9)) in seen:
                continue
            seen.add((kind, round(m, 9)))
            v = math.log10(m)
            if v >= hi - EDGE_DECADES:
                out.append(f"{kind} {m:.4g} (top)")
            elif v <= lo + EDGE_DECADES:
                out.append(f"{kind} {m:.4g} (bottom)")
    return out


def in_box(zpk, box: tuple[float, float]) -> bool:
    mags = [abs(r) for r in list(zpk.zeros) + list(zpk.poles) if abs(r) >= 1e-12]
    return all(box[0] * (1 - 1e-9) <= m <= box[1] * (1 + 1e-9) for m in mags)


# ---------------------------------------------------------------------------
# best known: the reference search and the hand designs
# ---------------------------------------------------------------------------

def holds_strictly(problem, g, f, name: str) -> bool:
    """The project's rule: every spec's worst excess <= 0 dB over the verification
    set, box search included (:func:`qftsynth.verify` on the problem with
    ``tolerance_db`` = 0; verify itself certifies within the tolerance)."""
    from dataclasses import replace

    import qftsynth as qs

    strict = replace(problem, verification=replace(problem.verification, tolerance_db=0.0))
    digital = problem.digital is not None
    report = qs.verify(strict, qs.Design(
        g, f, problem=problem.name, name=name,
        sampling_period=problem.digital.period if digital else None), time_domain=False)
    return bool(report.certified)


def _zpk_of(d: dict):
    from qftsynth.lti.tf import ZPK

    return ZPK(d["gain"], np.array([complex(*z) for z in d["zeros"]], complex),
               np.array([complex(*p) for p in d["poles"]], complex))


def _stored_excess_ok(excess: dict) -> bool:
    return all(v <= 0.0 for v in excess.values())


def reference_khf(problem, ref: dict) -> tuple[float | None, str]:
    """(khf dB, "reference" or "reference, strict") of a reference entry that holds
    strictly: the search's own result when it does (certified, every stored worst
    excess <= 0, and :func:`holds_strictly`), else its ``"strict"`` repair
    (``benchmarks/strict_reference.py``) when that does; (None, "") otherwise."""
    if ref.get("certified") and ref.get("n_unstable", 0) == 0 and \
            _stored_excess_ok(ref.get("worst_excess_db", {})) and \
            holds_strictly(problem, _zpk_of(ref["controller"]),
                           _zpk_of(ref["prefilter"]) if ref.get("prefilter") else None,
                           "reference"):
        return float(ref["khf_db"]), "reference"
    rep = ref.get("strict")
    if rep and rep.get("holds") and _stored_excess_ok(rep.get("worst_excess_db", {})) and \
            holds_strictly(problem, _zpk_of(rep["controller"]),
                           _zpk_of(rep["prefilter"]) if rep.get("prefilter") else None,
                           "reference, strict"):
        return float(rep["khf_db"]), "reference, strict"
    return None, ""


def best_known(stem: str, problem, reference: dict, run: dict | None = None
               ) -> tuple[float | None, str]:
    """(khf dB, where from) of the lowest design that holds strictly (every worst
    excess <= 0 dB, :func:`holds_strictly`) with the problem's structure inside
    the root box the synthesizer searched: the default box, or the wider one of
    a ``run`` (:func:`child`'s dict) whose box it widened.

    ``reference`` is reference.json as read: the default box's entries under
    ``"problems"``, a widened box's under ``"widened"`` (file stem, then the
    decades widened); an entry counts only where its ``root_box`` is the box,
    with its own khf when it holds strictly, else its ``"strict"`` repair's
    (:func:`reference_khf`). Hand designs are judged by the same rule.
    """
    wide = run is not None and widened(problem, run)
    if wide:
        box = tuple(run["root_box"])
        refs = list(reference.get("widened", {}).get(stem, {}).values())
        where = ", widened box"
    else:
        box = root_box(problem)
        refs = [reference.get("problems", {}).get(stem)]
        where = ""
    wanted = wanted_structure(problem)
    candidates = []
    for ref in refs:
        # a reference at the floor of its gain box says the specs do not bound khf
        # from below: no best known then
        if ref and ref.get("structure") == problem.controller.describe() \
                and np.allclose(ref.get("root_box", [0, 0]), box, rtol=1e-9) \
                and not ref.get("gain_at_floor"):
            khf, source = reference_khf(problem, ref)
            if khf is not None:
                candidates.append((khf, source + where))
    digital = problem.digital is not None
    for hand in problem.hand_designs:
        g = hand.controller
        if structure_of(g, digital) != wanted or not in_box(as_searched(g, problem), box) or \
                (problem.controller.sign != "auto" and
                 int(np.sign(g.gain)) != int(problem.controller.sign)):
            continue
        if holds_strictly(problem, g, hand.prefilter, hand.name):
            candidates.append((khf_db_of(g, problem), f"hand:{hand.name}{where}"))
    if not candidates:
        return None, ""
    return min(candidates)


# ---------------------------------------------------------------------------
# one problem, in a child process
# ---------------------------------------------------------------------------

def child(stem: str, jobs: int, time_limit: float, seed: int, folder: Path = CORPUS,
          design_out: Path | None = None) -> dict:
    """One synthesis (``time_limit`` <= 0: none) and its row's figures;
    ``design_out``: write its design.json there too."""
    import dataclasses

    import qftsynth as qs
    from qftsynth.synthesis.options import SynthOptions
    from qftsynth.synthesis.run import run_synthesis

    problem = qs.load_spec(folder / f"{stem}.toml")
    fields = {f.name for f in dataclasses.fields(SynthOptions)}
    kwargs = {"seed": seed, "n_jobs": jobs}
    if "lower_bound" in fields:  # the CLI's default time for the proven lower bound
        from qftsynth.synthesis.lowerbound import LOWER_BOUND_SECONDS

        kwargs["lower_bound"] = LOWER_BOUND_SECONDS
    if "time_limit" in fields:
        kwargs["time_limit"] = time_limit if time_limit > 0 else None
    t0 = time.perf_counter()
    res = run_synthesis(problem, options=SynthOptions(**kwargs))
    wall = time.perf_counter() - t0
    if design_out is not None:
        design_out.mkdir(parents=True, exist_ok=True)
        res.design.save(design_out / "design.json", res.report)
    g = res.design.controller_zpk
    extra = res.design.extra
    # the box searched last (a decade wider at each end when the default held no
    # controller of the structure)
    box = extra.get("root_range") or (extra.get("w_plane") or {}).get("root_range_w") or \
        root_box(problem)
    return {"certified": bool(res.certified), "khf_db": float(res.design.khf_db),
            "structure": res.structure.describe(),
            "root_box": [float(b) for b in box],
            "edge": edge_roots(as_searched(g, problem), tuple(box)),
            "controller": g.describe(), "wall_s": wall,
            "worst_db": max((c.worst_excess_db for c in res.report.checks), default=math.nan),
            "lower_bound_db": extra.get("khf_lower_bound_db"),
            "lower_bound": {k: v for k, v in (extra.get("khf_lower_bound") or {}).items()
                            if k in ("finished", "seconds", "boxes_explored", "note")},
            "diagnosis": list(res.diagnosis), "timings": {k: float(v) for k, v in
                                                          res.timings.items()}}


def run_child(stem: str, args, design_out: Path | None = None) -> dict:
    """Run one problem in a child process (its own process group), stopped when it
    overruns the time limit by half plus two minutes (``args``: ``jobs``,
    ``time_limit``, ``seed``, ``dir``); ``design_out``: the child writes its
    design.json there."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", stem,
           "--jobs", str(args.jobs), "--time-limit", str(args.time_limit),
           "--seed", str(args.seed), "--dir", str(args.dir)] + \
        (["--design-out", str(design_out)] if design_out is not None else [])
    cap = 1.5 * args.time_limit + 120.0 if args.time_limit > 0 else None
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=cap)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)   # the child's own group, started here
        proc.communicate()
        return {"error": f"stopped after {time.perf_counter() - t0:.0f} s (cap {cap:.0f} s)",
                "wall_s": time.perf_counter() - t0}
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (err.strip().splitlines() or ["no output"])[-1]
        return {"error": f"exit {proc.returncode}: {tail}", "wall_s": time.perf_counter() - t0}
    return json.loads(lines[-1])


# ---------------------------------------------------------------------------
# the table
# ---------------------------------------------------------------------------

def widened(problem, r: dict) -> bool:
    """The synthesizer searched a wider box than the default (none of the structure
    met the bounds in it): its khf compares with that box's best known only."""
    return "root_box" in r and not np.allclose(r["root_box"], root_box(problem), rtol=1e-9)


def row_text(stem: str, problem, r: dict, best: float | None, source: str) -> str:
    box = r.get("root_box", root_box(problem))
    wide = widened(problem, r)
    # (a box the synthesizer widened is marked *: the best known is of that box)
    box_txt = f"[{box[0]:.3g}, {box[1]:.3g}]" + ("*" if wide else "")
    best_txt = f"{best:.2f} ({source})" if best is not None else "-"
    if "error" in r:
        return (f"{stem:36} {problem.controller.describe():58} {'error':>9} {'':>8} "
                f"{box_txt:>20} {'':24} {r['wall_s']:7.1f} {best_txt:>22} {'':>7}")
    gap = f"{r['khf_db'] - best:+7.2f}" if best is not None else f"{'-':>7}"
    lb = r.get("lower_bound_db")
    lb_txt = f"{lb:8.2f}" + ("" if r.get("lower_bound", {}).get("finished") else "+") \
        if lb is not None else f"{'-':>9}"
    lb_gap = f"{r['khf_db'] - lb:+8.2f}" if lb is not None and r["certified"] else f"{'-':>8}"
    return (f"{stem:36} {r['structure']:58} {'yes' if r['certified'] else 'no':>9} "
            f"{r['khf_db']:8.2f} {box_txt:>20} {'; '.join(r['edge']) or '-':24} "
            f"{r['wall_s']:7.1f} {best_txt:>22} {gap} {lb_txt:>9} {lb_gap}")


def problem_stems(folder: Path, only: list[str] | None) -> list[str]:
    """The spec files' stems in ``folder`` (sorted), or those of ``only`` among them."""
    stems = sorted(f.stem for f in folder.glob("*.toml"))
    if only:
        unknown = set(only) - set(stems)
        if unknown:
            raise SystemExit(f"--only: no spec file {', '.join(sorted(unknown))} in {folder}")
        stems = [s for s in stems if s in only]
    return stems


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None, help="corpus file stems")
    ap.add_argument("--jobs", type=int, default=1, help="the synthesizer's n_jobs")
    ap.add_argument("--time-limit", type=float, default=300.0,
                    help="seconds per problem (SynthOptions.time_limit; 0: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", type=Path, default=CORPUS,
                    help="the folder of spec files (default benchmarks/corpus)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--design-out", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.dir = args.dir.resolve()
    if args.child:
        print(json.dumps(child(args.child, args.jobs, args.time_limit, args.seed, args.dir,
                               args.design_out)), flush=True)
        return 0

    import qftsynth as qs

    stems = problem_stems(args.dir, args.only)
    ref_file = args.dir / REFERENCE.name
    reference = json.loads(ref_file.read_text()) if ref_file.exists() else {}
    print("command: python benchmarks/bench_corpus.py " + " ".join(sys.argv[1:]))
    for line in environment_lines():
        print(line)
    print(f"{'problem':36} {'structure':58} {'certified':>9} {'khf dB':>8} "
          f"{'root box rad/s':>20} {'roots on box edge':24} {'wall s':>7} "
          f"{'best known dB':>22} {'gap dB':>7} {'bound dB':>9} {'above dB':>8}")
    walls, n_cert, n_close = [], 0, 0
    above = {}  # certified khf − proven lower bound, per problem
    notes = []
    stages: dict[str, dict] = {}
    for stem in stems:
        problem = qs.load_spec(args.dir / f"{stem}.toml")
        r = run_child(stem, args)
        best, source = best_known(stem, problem, reference, r)
        print(row_text(stem, problem, r, best, source), flush=True)
        walls.append(r["wall_s"])
        stages[stem] = r.get("timings", {})
        if "error" in r:
            notes.append(f"{stem}: {r['error']}")
            continue
        if r["certified"] and r.get("lower_bound_db") is not None:
            above[stem] = r["khf_db"] - r["lower_bound_db"]
        if r["certified"]:
            n_cert += 1
            if best is not None and r["khf_db"] - best <= WITHIN_DB:
                n_close += 1
        else:
            notes.append(f"{stem}: worst excess {r['worst_db']:+.4g} dB; "
                         + (" | ".join(r["diagnosis"]) or "no diagnosis"))
    print(f"\nmedian wall time {float(np.median(walls)):.1f} s over {len(walls)} problems; "
          f"certified {n_cert} of {len(stems)}; certified within {WITHIN_DB} dB of the best "
          f"known {n_close}")
    if above:
        cont = [v for k, v in above.items() if qs.load_spec(args.dir / f"{k}.toml").digital
                is None]
        print(f"certified khf above the proven lower bound: median {np.median(cont):.2f} dB "
              f"over {len(cont)} continuous problems with a bound (at most 1 dB: "
              f"{sum(v <= 1.0 for v in cont)})" if cont else "")
    for line in notes:
        print(f"  {line}")
    print_stages(stages)
    return 0


def print_stages(stages: dict[str, dict]) -> None:
    """Where each problem's time went: the synthesizer's own stage timings [s]
    (``Synthesis.timings``; the rest of the wall time is what no stage counts),
    and each stage's median over the problems."""
    seen = [k for t in stages.values() for k in t if k != "total"]
    # the stages most problems have; the rest (a widened box's second search, the
    # w-plane's own) summed as "other"
    names = [k for k in dict.fromkeys(seen) if 2 * seen.count(k) >= len(stages)]
    if not names:
        return
    stages = {stem: {**{n: t.get(n, 0.0) for n in names},
                     "other": sum(v for k, v in t.items() if k not in names and k != "total"),
                     "total": t.get("total", math.nan)} for stem, t in stages.items()}
    names.append("other")
    print("\nstages [s] (Synthesis.timings)")
    print(f"{'problem':36} {'total':>7} " + " ".join(f"{n[:12]:>12}" for n in names))
    for stem, t in stages.items():
        print(f"{stem:36} {t.get('total', math.nan):7.1f} "
              + " ".join(f"{t.get(n, 0.0):12.1f}" for n in names))
    med = {n: float(np.median([t.get(n, 0.0) for t in stages.values()])) for n in names}
    total = float(np.median([t.get("total", math.nan) for t in stages.values()]))
    print(f"{'median':36} {total:7.1f} " + " ".join(f"{med[n]:12.1f}" for n in names))


if __name__ == "__main__":
    raise SystemExit(main())
