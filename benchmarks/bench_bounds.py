"""Speed and memory of the QFT bound kernels (quadratic-inequality method).

Template: the QFT Toolbox example-1 plant family k/((s+a)(s+b))
(examples/toolbox_1.toml) on a seeded uniform random sample of the parameter
box (2,000 plants + the nominal), 20 log-spaced frequencies 0.1…100 rad/s,
720 phases. Measured in one run, on one core (BLAS/OpenMP threads set to 1
before numpy is imported, CPU affinity pinned to one core where the OS allows):

* stability bound |L/(1+L)| <= 1.2: plant·phase evaluations per second of
  ``qftsynth.qft.bounds.spec_bound`` on the full size, per-plant quadratic kernel
  (``method="quadratic"``), and the default nearest-point search for comparison;
* tracking pair bound (toolbox-2 weights, every ordered pair, i.e.
  ``pairs="all"``): pair·phase evaluations per second. The full size would be
  4·10⁶ pairs × 720 phases × 20 frequencies (≈ 6·10¹⁰ evaluations), so a
  subset of frequencies and phases is timed and the table says so;
* the same two bounds computed by plain-loop references written here: a
  pure-Python loop (``math``) over phases and plants (pairs) with a
  sort-and-merge union, and a per-plant (per-pair) Python loop vectorized over
  the phases with numpy; both are timed on a subset and reported as rates,
  and checked against the fast kernel on that subset;
* peak memory of the (default) stability bound for 10⁶ plants (one frequency,
  720 phases), measured in a subprocess (``ru_maxrss`` and tracemalloc).

Two more sections (``--sections``):

* ``scaling``: the tracking bound against the template size, n = 100, 300,
  1,000, 3,000 and 10,000 plants. Template: the flywheel-pendulum family of
  examples/fip_paper.toml on a seeded uniform random sample of its 5-parameter
  box (plus the nominal), at 10, 100 and 500 rad/s (tracking band 0.2, 3.3 and
  8.8 dB wide), 360 phases, its own tracking spec. Both the spread search
  (the default) and the pair method (``method="quadratic"``, only up to
  ``--pair-max`` plants: it is O(n²)); the fitted log-log slope of each, and
  the largest edge difference between them where both ran.
* ``fip``: ``qftsynth.qft.bounds`` on examples/fip_paper.toml with the design
  frequencies ``qftsynth.synthesis.prepare.design_frequencies(problem, 8.0)`` gives, all
  specs, 360 and 720 phases (the synthesizer's grid), for the file's own
  ``[templates]`` (4 per parameter, 1,024 plants) and for the default grid
  (``Sampling()``: 5 per parameter, 3,125 plants), per spec and in all.
  ``--fip-old`` also times the old default (pair method on the template
  boundary, ``pairs="boundary"``) once.

``--baseline REV`` also times ``qftsynth/bounds.py`` as of git revision REV
(loaded from ``git show``) in the same run, for before/after figures.

Wall times are the best of ``--repeat`` runs (other processes on the machine
inflate single runs).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
             "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import cmath  # noqa: E402
import dataclasses  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import qftsynth as qs  # noqa: E402
from qftsynth.qft.boundary import template_boundary  # noqa: E402
from qftsynth.qft.raysearch import hull_vertices  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

STABILITY_W = 1.2
# toolbox-2 tracking weights (examples/toolbox_2.toml)
TRACKING = qs.Spec.tracking((np.array([0.6584, 19.752]), np.array([1, 4, 19.752])),
                         (np.array([120.0]), np.array([1, 17, 82, 120])))


def _pin_one_core() -> str:
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (AttributeError, OSError):
        return "not pinned (no sched_setaffinity)"


def _best(fn, repeat: int) -> tuple[float, object]:
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def make_template(n_plants: int, n_freq: int, seed: int = 0) -> qs.Templates:
    problem = qs.load_spec(ROOT / "examples" / "toolbox_1.toml")
    rng = np.random.default_rng(seed)
    lo = np.array([p.min for p in problem.plant.parameters])
    hi = np.array([p.max for p in problem.plant.parameters])
    values = lo + (hi - lo) * rng.random((n_plants, lo.size))
    omega = np.logspace(-1, 2, n_freq)
    return qs.templates(problem, omega, values=values)


# ---------------------------------------------------------------------------
# plain-loop references (the same quadratic method, no blocking, no tricks)
# ---------------------------------------------------------------------------

def _merge(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[list[float]] = []
    for lo, hi in sorted(intervals):
        if out and lo <= out[-1][1]:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return [(a, b) for a, b in out]


def _convex_roots(a: float, b: float, c: float):
    """a > 0: forbidden (lo, hi) of a l² + 2 b l + c < 0 for l > 0, or None."""
    disc = b * b - a * c
    if disc <= 0.0:
        return None
    sq = math.sqrt(disc)
    r1, r2 = (-b - sq) / a, (-b + sq) / a
    if r2 <= 0.0:
        return None
    return max(r1, 0.0), r2


def ref_stability_python(rel: np.ndarray, w: float, psi: np.ndarray) -> list:
    """Pure Python: for each phase, for each plant, roots; union by sort-and-merge."""
    w2 = w * w
    pts = [(abs(t), cmath.phase(t)) for t in rel.tolist()]
    out = []
    for p in psi.tolist():
        ivs = []
        for tau, th in pts:
            r = _convex_roots(tau * tau * (w2 - 1.0), w2 * tau * math.cos(p + th), w2)
            if r is not None:
                ivs.append(r)
        out.append(_merge(ivs))
    return out


def ref_tracking_python(rel: np.ndarray, delta: float, psi: np.ndarray) -> list:
    """Pure Python over phases and ordered pairs i != k (δ > 1: a > 0)."""
    d2 = delta * delta
    pts = [(abs(t), cmath.phase(t)) for t in rel.tolist()]
    out = []
    for p in psi.tolist():
        cos = [math.cos(p + th) for _, th in pts]
        ivs = []
        for i, (ti, _) in enumerate(pts):
            for k, (tk, _) in enumerate(pts):
                if i == k:
                    continue
                r = _convex_roots(ti * ti * tk * tk * (d2 - 1.0),
                                  ti * tk * (d2 * tk * cos[i] - ti * cos[k]),
                                  d2 * tk * tk - ti * ti)
                if r is not None:
                    ivs.append(r)
        out.append(_merge(ivs))
    return out


def _numpy_union_per_phase(lo: np.ndarray, hi: np.ndarray) -> list:
    """lo, hi: (n_items, n_phase), empty = NaN. Sort-and-merge per phase (Python)."""
    out = []
    for j in range(lo.shape[1]):
        ok = ~np.isnan(lo[:, j])
        out.append(_merge(list(zip(lo[ok, j].tolist(), hi[ok, j].tolist(), strict=True))))
    return out


def ref_stability_numpy_loop(rel: np.ndarray, w: float, psi: np.ndarray) -> list:
    """Per-plant Python loop, each plant vectorized over the phases."""
    w2 = w * w
    lo = np.full((rel.size, psi.size), np.nan)
    hi = np.full((rel.size, psi.size), np.nan)
    for i, t in enumerate(rel):
        tau, th = abs(t), cmath.phase(t)
        a = tau * tau * (w2 - 1.0)
        b = w2 * tau * np.cos(psi + th)
        disc = b * b - a * w2
        sq = np.sqrt(np.maximum(disc, 0.0))
        r1, r2 = (-b - sq) / a, (-b + sq) / a
        ok = (disc > 0) & (r2 > 0)
        lo[i, ok] = np.maximum(r1[ok], 0.0)
        hi[i, ok] = r2[ok]
    return _numpy_union_per_phase(lo, hi)


def ref_tracking_numpy_loop(rel: np.ndarray, delta: float, psi: np.ndarray) -> list:
    """Per-pair Python loop, each pair vectorized over the phases."""
    d2 = delta * delta
    tau, th = np.abs(rel), np.angle(rel)
    n = rel.size
    lo = np.full((n * (n - 1), psi.size), np.nan)
    hi = np.full((n * (n - 1), psi.size), np.nan)
    cos = np.cos(psi[None, :] + th[:, None])
    row = 0
    for i in range(n):
        for k in range(n):
            if i == k:
                continue
            ti, tk = tau[i], tau[k]
            a = ti * ti * tk * tk * (d2 - 1.0)
            b = ti * tk * (d2 * tk * cos[i] - ti * cos[k])
            c = d2 * tk * tk - ti * ti
            disc = b * b - a * c
            sq = np.sqrt(np.maximum(disc, 0.0))
            r1, r2 = (-b - sq) / a, (-b + sq) / a
            ok = (disc > 0) & (r2 > 0)
            lo[row, ok] = np.maximum(r1[ok], 0.0)
            hi[row, ok] = r2[ok]
            row += 1
    return _numpy_union_per_phase(lo, hi)


def _agree(ref: list, fast_db: np.ndarray, k_max: int) -> float:
    """Largest edge difference [dB] between a reference union (linear) and a fast table,
    on the phases whose union has at most k_max pieces (no gap filling)."""
    worst = 0.0
    for j, pieces in enumerate(ref):
        if len(pieces) > k_max:
            continue
        fast = fast_db[j][~np.isnan(fast_db[j, :, 0])]
        if fast.shape[0] != len(pieces):
            return math.inf
        with np.errstate(divide="ignore"):
            r = 20.0 * np.log10(np.array(pieces, dtype=float).reshape(-1, 2))
        finite = np.isfinite(r) & np.isfinite(fast)
        if np.any(np.isfinite(r) != np.isfinite(fast)):
            return math.inf
        if finite.any():
            worst = max(worst, float(np.max(np.abs(r[finite] - fast[finite]))))
    return worst


# ---------------------------------------------------------------------------
# runs
# ---------------------------------------------------------------------------

def _rows_phases(n_phase: int) -> np.ndarray:
    return -360.0 + 360.0 * np.arange(n_phase) / n_phase


def time_stability(mod, tpl: qs.Templates, phase: np.ndarray, repeat: int, **kw) -> float:
    rel = tpl.relative()
    p_abs = np.abs(tpl.response)
    p0 = np.abs(tpl.nominal)
    spec = qs.Spec.stability(STABILITY_W)

    def run():
        for j in range(tpl.omega.size):
            mod.spec_bound(spec, rel[:, j], p_abs[:, j], float(p0[j]), float(tpl.omega[j]),
                           phase, **kw)
    t, _ = _best(run, repeat)
    return t


def _pair_kwargs(mod) -> dict:
    """spec_bound keywords that select the quadratic (pair) kernels (older revisions had
    no choice)."""
    import inspect

    return {"method": "quadratic"} if "method" in inspect.signature(mod.spec_bound).parameters \
        else {}


def time_tracking(mod, tpl: qs.Templates, freq_idx, phase: np.ndarray, repeat: int,
                  pair_rows=None) -> float:
    """The pair method (all pairs, or the rows ``pair_rows(rel)`` picks)."""
    rel = tpl.relative()
    p_abs = np.abs(tpl.response)
    p0 = np.abs(tpl.nominal)
    kw = _pair_kwargs(mod)

    def run():
        for j in freq_idx:
            rows = pair_rows(rel[:, j]) if callable(pair_rows) else None
            mod.spec_bound(TRACKING, rel[:, j], p_abs[:, j], float(p0[j]), float(tpl.omega[j]),
                           phase, pair_rows=rows, **kw)
    t, _ = _best(run, repeat)
    return t


def _memory_child(n_plants: int, n_phase: int) -> None:
    import resource
    import tracemalloc

    from qftsynth.qft.bounds import spec_bound

    rng = np.random.default_rng(1)
    rel = 10 ** rng.uniform(-1, 1, n_plants) * np.exp(1j * rng.uniform(-1.5, 1.5, n_plants))
    phase = _rows_phases(n_phase)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    t0 = time.perf_counter()
    spec_bound(qs.Spec.stability(STABILITY_W), rel, np.abs(rel), 1.0, 1.0, phase)
    elapsed = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"rss_before_kb": before, "rss_after_kb": after,
                      "tracemalloc_peak_b": peak, "seconds": elapsed}))


def measure_memory(n_plants: int, n_phase: int) -> dict:
    import resource

    cmd = [sys.executable, __file__, "--memory-child", str(n_plants), str(n_phase)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    info = json.loads(out.strip().splitlines()[-1])
    info["children_maxrss_kb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return info


def load_baseline(rev: str):
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:qftsynth/bounds.py"],
                         check=True, capture_output=True, text=True).stdout
    tmp = Path(tempfile.mkdtemp()) / "bounds_baseline.py"
    tmp.write_text(src)
    spec = importlib.util.spec_from_file_location("qftsynth._bounds_baseline", tmp)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, default=2000)
    ap.add_argument("--freqs", type=int, default=20)
    ap.add_argument("--phases", type=int, default=720)
    ap.add_argument("--pair-freqs", type=int, default=1,
                    help="frequencies timed for the all-pairs tracking bound")
    ap.add_argument("--pair-phase-step", type=int, default=10,
                    help="time every N-th phase for the all-pairs tracking bound")
    ap.add_argument("--boundary-freqs", type=int, default=2,
                    help="frequencies timed for the boundary-pairs tracking bound")
    ap.add_argument("--memory-plants", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline", metavar="REV", help="also time qftsynth/bounds.py at REV")
    ap.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS),
                    help="which parts to run (default: all)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000, 3000, 10_000],
                    help="template sizes of the scaling section")
    ap.add_argument("--pair-max", type=int, default=1000,
                    help="scaling section: largest template timed with the pair method")
    ap.add_argument("--fip-old", action="store_true",
                    help="fip section: also time the old default, pairs='boundary' (slow)")
    ap.add_argument("--memory-child", nargs=2, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.memory_child:
        _memory_child(*args.memory_child)
        return

    pinned = _pin_one_core()
    print(f"command (from {ROOT}): " + shlex.join(
        [sys.executable, str(Path(__file__).resolve().relative_to(ROOT)), *sys.argv[1:]]))
    print(f"numpy {np.__version__}, threads=1, {pinned}")
    mod = importlib.import_module("qftsynth.qft.bounds")
    base = load_baseline(args.baseline) if args.baseline else None
    if "kernels" in args.sections:
        run_kernels(args, mod, base)
    if "scaling" in args.sections:
        run_scaling(args, mod)
    if "fip" in args.sections:
        run_fip(args, mod, base)


def run_kernels(args: argparse.Namespace, mod, base) -> None:
    """Rates of the stability and pair kernels against plain-loop references, and the
    memory of a 10⁶-plant stability bound."""
    tpl = make_template(args.plants, args.freqs)
    n, nf = tpl.n_plants, tpl.omega.size
    phase = _rows_phases(args.phases)
    psi = np.deg2rad(phase)
    print(f"template: toolbox-1 family, {n} plants (seeded random sample + nominal), "
          f"{nf} frequencies 0.1..100 rad/s, {args.phases} phases\n")

    rows = []  # (label, evaluations, seconds, note)

    # stability: fast, full size (the per-plant quadratic kernel, and the default search)
    ev = n * args.phases * nf
    t = time_stability(mod, tpl, phase, args.repeat, **_pair_kwargs(mod))
    rows.append(("stability  fast (spec_bound, per-plant)", ev, t, "full size"))
    fast_stab_rate = ev / t
    if _pair_kwargs(mod):
        t = time_stability(mod, tpl, phase, args.repeat)
        rows.append(("stability  search (spec_bound default)", ev, t,
                     "full size; rate = plant-phase equivalents"))
    if base is not None:
        tb = time_stability(base, tpl, phase, args.repeat)
        rows.append((f"stability  baseline {args.baseline}", ev, tb, "full size"))
    # stability references on a subset: 1 frequency, 72 phases (python), 720 (numpy loop)
    j = nf // 2
    rel_j = tpl.relative()[:, j]
    sub_phase = phase[::10]
    t_py, ref = _best(lambda: ref_stability_python(rel_j, STABILITY_W, np.deg2rad(sub_phase)),
                      1)
    fast_sub = mod.spec_bound(qs.Spec.stability(STABILITY_W), rel_j, np.abs(rel_j), 1.0, 1.0,
                              sub_phase, k_max=64, **_pair_kwargs(mod))
    err_py = _agree(ref, fast_sub, 64)
    rows.append(("stability  pure-Python loop", n * sub_phase.size, t_py,
                 f"1 freq x {sub_phase.size} phases; max edge diff {err_py:.1e} dB"))
    t_np, ref = _best(lambda: ref_stability_numpy_loop(rel_j, STABILITY_W, psi), 1)
    fast_sub = mod.spec_bound(qs.Spec.stability(STABILITY_W), rel_j, np.abs(rel_j), 1.0, 1.0,
                              phase, k_max=64, **_pair_kwargs(mod))
    err_np = _agree(ref, fast_sub, 64)
    rows.append(("stability  per-plant numpy loop", n * args.phases, t_np,
                 f"1 freq x {args.phases} phases; max edge diff {err_np:.1e} dB"))

    # tracking, all ordered pairs: fast on a subset
    pair_freqs = [int(i) for i in np.linspace(0, min(12, nf - 1), args.pair_freqs).round()]
    pair_phase = phase[::args.pair_phase_step]
    ev = n * (n - 1) * pair_phase.size * len(pair_freqs)
    t = time_tracking(mod, tpl, pair_freqs, pair_phase, 1)
    subset = f"{len(pair_freqs)} freq x {pair_phase.size} phases (full size: " \
             f"{n * (n - 1) * args.phases * nf:.1e} evals)"
    rows.append(("tracking   fast, pairs='all'", ev, t, subset))
    fast_pair_rate = ev / t
    if base is not None:
        tb = time_tracking(base, tpl, pair_freqs, pair_phase, 1)
        rows.append((f"tracking   baseline {args.baseline}", ev, tb, subset))
    # tracking references: 150 plants (a pair-count subset), 1 frequency
    rel_p = tpl.relative()[:150, pair_freqs[0]]
    delta = float(TRACKING.upper_mag(tpl.omega[pair_freqs[0]]) /
                  TRACKING.lower_mag(tpl.omega[pair_freqs[0]]))
    p_sub = phase[::40]
    t_py, ref = _best(lambda: ref_tracking_python(rel_p, delta, np.deg2rad(p_sub)), 1)
    fast_sub = mod._spec_bound_linear(TRACKING, rel_p, np.abs(rel_p), 1.0,
                                      float(tpl.omega[pair_freqs[0]]), p_sub, 64, None,
                                      **_pair_kwargs(mod))
    with np.errstate(divide="ignore"):
        err = _agree(ref, 20 * np.log10(fast_sub), 64)
    rows.append(("tracking   pure-Python loop", 150 * 149 * p_sub.size, t_py,
                 f"150 plants, 1 freq x {p_sub.size} phases; max edge diff {err:.1e} dB"))
    p_sub = phase[::10]
    t_np, ref = _best(lambda: ref_tracking_numpy_loop(rel_p, delta, np.deg2rad(p_sub)), 1)
    fast_sub = mod._spec_bound_linear(TRACKING, rel_p, np.abs(rel_p), 1.0,
                                      float(tpl.omega[pair_freqs[0]]), p_sub, 64, None,
                                      **_pair_kwargs(mod))
    with np.errstate(divide="ignore"):
        err = _agree(ref, 20 * np.log10(fast_sub), 64)
    rows.append(("tracking   per-pair numpy loop", 150 * 149 * p_sub.size, t_np,
                 f"150 plants, 1 freq x {p_sub.size} phases; max edge diff {err:.1e} dB"))

    # tracking as bounds() runs it by default on a template this large: boundary pairs
    b_freqs = [int(i) for i in np.linspace(0, nf - 1, args.boundary_freqs).round()]
    t0 = time.perf_counter()
    n_b = [template_boundary(tpl.relative()[:, j]).size for j in b_freqs]
    t_b = time.perf_counter() - t0
    t = time_tracking(mod, tpl, b_freqs, phase, 1, pair_rows=template_boundary)
    ev_b = sum(m * (m - 1) for m in n_b) * args.phases
    rows.append(("tracking   fast, pairs='boundary'", ev_b, t,
                 f"{len(b_freqs)} freq x {args.phases} phases, {min(n_b)}..{max(n_b)} boundary "
                 f"points (boundary search {t_b:.2f} s incl.)"))

    width = max(len(r[0]) for r in rows)
    print(f"{'kernel':<{width}}  {'evaluations':>12}  {'time [s]':>9}  {'rate [1/s]':>10}  note")
    for label, ev, t, note in rows:
        print(f"{label:<{width}}  {ev:>12.3e}  {t:>9.3f}  {ev / t:>10.3e}  {note}")
    rates = {label: ev / t for label, ev, t, _ in rows}
    print()
    print(f"stability: fast {fast_stab_rate:.2e}/s = "
          f"{fast_stab_rate / rates['stability  pure-Python loop']:.0f}x pure Python, "
          f"{fast_stab_rate / rates['stability  per-plant numpy loop']:.0f}x per-plant numpy "
          f"loop (target >= 2e7/s: {'met' if fast_stab_rate >= 2e7 else 'NOT met'})")
    print(f"tracking pairs: fast {fast_pair_rate:.2e}/s = "
          f"{fast_pair_rate / rates['tracking   pure-Python loop']:.0f}x pure Python, "
          f"{fast_pair_rate / rates['tracking   per-pair numpy loop']:.0f}x per-pair numpy loop")
    if base is not None:
        for kind in ("stability", "tracking "):
            new = [v for k, v in rates.items() if k.startswith(kind) and "fast" in k][0]
            old = [v for k, v in rates.items() if k.startswith(kind) and "baseline" in k][0]
            print(f"{kind.strip()}: {new / old:.2f}x the baseline {args.baseline}")

    if args.memory_plants:
        info = measure_memory(args.memory_plants, args.phases)
        print()
        print(f"memory, stability bound, {args.memory_plants:.0e} plants x {args.phases} phases "
              f"x 1 frequency (subprocess, {info['seconds']:.1f} s, "
              f"{args.memory_plants * args.phases / info['seconds']:.2e} evals/s):")
        print(f"  peak RSS {info['rss_after_kb'] / 1024:.0f} MB (before the call "
              f"{info['rss_before_kb'] / 1024:.0f} MB; RUSAGE_CHILDREN maxrss "
              f"{info['children_maxrss_kb'] / 1024:.0f} MB), tracemalloc peak during the call "
              f"{info['tracemalloc_peak_b'] / 2**20:.0f} MB (target <= 4 GB: "
              f"{'met' if info['children_maxrss_kb'] <= 4 * 2**20 else 'NOT met'})")


# ---------------------------------------------------------------------------
# tracking bound against the template size; the flagship example end to end
# ---------------------------------------------------------------------------

SECTIONS = ("kernels", "scaling", "fip")
SCALING_OMEGA = np.array([10.0, 100.0, 500.0])  # rad/s, inside fip_paper's tracking band


def fip_sample(n_plants: int, omega: np.ndarray, seed: int = 0
               ) -> tuple[qs.Problem, qs.Templates]:
    """examples/fip_paper.toml and a seeded uniform random sample of its parameter box
    (n_plants − 1 samples plus the nominal)."""
    problem = qs.load_spec(ROOT / "examples" / "fip_paper.toml")
    rng = np.random.default_rng(seed)
    lo = np.array([p.min for p in problem.plant.parameters])
    hi = np.array([p.max for p in problem.plant.parameters])
    values = lo + (hi - lo) * rng.random((n_plants - 1, lo.size))
    return problem, qs.templates(problem, omega, values=values)


def _slope(n: list[int], t: list[float]) -> float:
    """Least-squares slope of log t against log n."""
    return float(np.polyfit(np.log(n), np.log(t), 1)[0]) if len(n) >= 2 else math.nan


def _edge_diff_db(a: np.ndarray, b: np.ndarray) -> float:
    """Largest finite edge difference [dB] of two tables of one shape and NaN pattern
    (inf if the patterns or infinities differ)."""
    if not np.array_equal(np.isnan(a), np.isnan(b)) or \
            not np.array_equal(np.isinf(a), np.isinf(b)):
        return math.inf
    fin = np.isfinite(a)
    return float(np.max(np.abs(a[fin] - b[fin]))) if fin.any() else 0.0


def run_scaling(args: argparse.Namespace, mod) -> None:
    phase = _rows_phases(360)
    print(f"\ntracking bound against the template size: fip_paper family, seeded random "
          f"samples of its parameter box + nominal, {SCALING_OMEGA.size} frequencies "
          f"({', '.join(f'{w:g}' for w in SCALING_OMEGA)} rad/s), 360 phases, k_max = 16; "
          f"best of {args.repeat} (pairs: 1 run)")
    print(f"{'plants':>7}  {'search [s]':>10}  {'pairs [s]':>10}  {'pairs/search':>12}  "
          f"{'hull':>9}  {'max edge diff [dB]':>18}")
    sizes, t_new, t_pair, n_pair = [], [], [], []
    # one untimed call first: imports and first-touch costs are not the template's
    problem, tpl = fip_sample(50, SCALING_OMEGA)
    mod.bounds(problem, tpl, n_phase=360)
    for n in args.sizes:
        problem, tpl = fip_sample(n, SCALING_OMEGA)
        spec = [s for s in problem.specs if s.kind == "tracking"][0]
        rel = tpl.relative()
        p_abs = np.abs(tpl.response)
        p0 = np.abs(tpl.nominal)

        def run(method: str, rel=rel, p_abs=p_abs, p0=p0, spec=spec, tpl=tpl):
            return [mod.spec_bound(spec, rel[:, j], p_abs[:, j], float(p0[j]),
                                   float(tpl.omega[j]), phase, k_max=16, method=method)
                    for j in range(tpl.omega.size)]

        t_s, fast = _best(lambda run=run: run("search"), args.repeat)
        hull = [hull_vertices(np.column_stack([(1 / rel[:, j]).real,
                                                (1 / rel[:, j]).imag])).size
                for j in range(tpl.omega.size)]
        sizes.append(tpl.n_plants)
        t_new.append(t_s)
        line = f"{tpl.n_plants:>7}  {t_s:>10.3f}  "
        if tpl.n_plants <= args.pair_max:
            t_p, ref = _best(lambda run=run: run("quadratic"), 1)
            n_pair.append(tpl.n_plants)
            t_pair.append(t_p)
            diff = max(_edge_diff_db(a, b) for a, b in zip(fast, ref, strict=True))
            line += f"{t_p:>10.2f}  {t_p / t_s:>12.0f}  {min(hull):>4}-{max(hull):<4}  " \
                    f"{diff:>18.1e}"
        else:
            line += f"{'-':>10}  {'-':>12}  {min(hull):>4}-{max(hull):<4}  {'-':>18}"
        print(line)
    print(f"growth exponent (log-log slope): search {_slope(sizes, t_new):.2f} over "
          f"{sizes[0]}..{sizes[-1]} plants (last step {_slope(sizes[-2:], t_new[-2:]):.2f}; "
          f"target <= 1.1), pairs {_slope(n_pair, t_pair):.2f} over "
          f"{n_pair[0] if n_pair else '-'}..{n_pair[-1] if n_pair else '-'}")


def run_fip(args: argparse.Namespace, mod, base) -> None:
    from qftsynth.synthesis.prepare import design_frequencies

    problem = qs.load_spec(ROOT / "examples" / "fip_paper.toml")
    omega = design_frequencies(problem, 8.0)
    print(f"\nqftsynth.bounds(fip_paper): {omega.size} design frequencies "
          f"(design_frequencies(problem, 8.0), {omega[0]:g}..{omega[-1]:g} rad/s), all specs "
          f"({', '.join(s.kind for s in problem.specs)}); best of {args.repeat}")
    print(f"{'templates':<48}  {'phases':>6}  {'total [s]':>9}  per spec [s]")
    for label, sampling in (("file's [templates], 4 per parameter", None),
                            ("default grid Sampling(), 5 per parameter", qs.Sampling())):
        tpl = qs.templates(problem, omega, sampling=sampling)
        label = f"{label} ({tpl.n_plants})"
        for n_phase in (360, 720):
            t_all, _ = _best(lambda tpl=tpl, n_phase=n_phase: mod.bounds(problem, tpl,
                                                                       n_phase=n_phase),
                             args.repeat)
            per = []
            for spec in problem.specs:
                one = dataclasses.replace(problem, specs=(spec,))
                t1, _ = _best(lambda one=one, tpl=tpl, n_phase=n_phase: mod.bounds(
                    one, tpl, n_phase=n_phase), args.repeat)
                per.append(f"{spec.kind} {t1:.2f}")
            print(f"{label:<48}  {n_phase:>6}  {t_all:>9.2f}  {', '.join(per)}")
            if n_phase == 360 and (args.fip_old or base is not None):
                if args.fip_old:
                    t_old, _ = _best(lambda tpl=tpl: mod.bounds(problem, tpl,
                                                                pairs="boundary"), 1)
                    print(f"{'':<48}  {n_phase:>6}  {t_old:>9.2f}  old default: "
                          f"pairs='boundary' ({t_old / t_all:.0f}x)")
                if base is not None:
                    t_b, _ = _best(lambda tpl=tpl: base.bounds(problem, tpl), 1)
                    print(f"{'':<48}  {n_phase:>6}  {t_b:>9.2f}  baseline {args.baseline} "
                          f"({t_b / t_all:.0f}x)")


if __name__ == "__main__":
    main()
