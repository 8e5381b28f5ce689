"""Why a loop of a multi-loop problem could not be designed: what every diagonal
controller would need, the entries that no controller of that loop can meet at a
frequency, and the interaction behind them.

**Every loop at once** (:func:`diagonal_limit`, a plant matrix): at a design
frequency, every spec entry of the multi-loop closed loop itself is read over the
template plants for every diagonal G(jω) = diag(g_1 … g_n) on a grid (refined by
Nelder-Mead). A least worst excess above 0 dB means no diagonal controller meets
the specs there, whatever its order and design sequence (a necessary condition;
stability is not asked). Otherwise each loop's gain range among the G(jω) that meet
every entry, from one frequency to a higher one, gives the roll-off any diagonal
controller would need (:func:`diagonal_verdict`).

**One loop's stage** (:func:`loop_conflicts`): a loop k that the sequential design
could not design (its SISO synthesis not certified on its bounds) had every
multi-loop entry as a SISO spec on its equivalent plant q_k
(:mod:`qftsynth.synthesis.mlspecs`): per plant sample and frequency,

    |x(g)| = |(A + B·g)/(C + D·g)| ≤ |W(jω)|,

with the native kinds written the same way (s_kk: A = 1, B = 0, C = 1, D = q;
t_kk: A = 0, B = D = q; (S·P)_kk: A = q; (G·S)_kk: B = 1). This module reads those
entries again, independently of the bound computation: at each design frequency,
each entry's worst ratio |x(g)|/|W| over the template plants on a grid of the
complex gain g = m·e^{jφ} (m over 16 decades around 1/|q_k0|, φ over the circle),
refined by a local search from the grid's best points. An entry whose least worst
ratio over every g is above 1 is unmeetable at ω by any gain and phase; if each
entry alone can be met, a pair that cannot both be met is named, with what each
needs of the loop gain |q_k0·g| (at least, at most). Tracking entries are read by
their spread, max |t|/min |t| over the plants against upper/lower (the prefilter
cannot narrow it).

Beside them: the relative gain λ_kk(jω) = p_kk·(P⁻¹)_kk of the nominal plant at
that frequency. It is the ratio of loop k's plant with the other loops open (p_kk)
to its plant with them at infinite gain (1/(P⁻¹)_kk): |λ_kk| far from 1 means that
what loop k sees changes by that factor as the other loops close (Bristol's
interaction measure), so that a diagonal controller suppresses the interaction only
with loop gain.

When no design frequency holds such a conflict, the loop failed between
frequencies: the largest loop gain an entry needs at one frequency against the
least an entry allows at a higher one gives the roll-off the loop would need.

Takes: MultiLoopProblem and the LoopDesign of the loops not designed.
Returns: the lines of the diagnosis (plain text).

References
----------
Bristol, E. H. (1966). On a new measure of interaction for multivariable process
control. IEEE Trans. Automatic Control 11(1), 133-134.
Horowitz, I. (1979). Quantitative synthesis of uncertain multiple input-output
feedback system. Int. J. Control 30(1), 81-106.
Skogestad, S., Postlethwaite, I. (2005). Multivariable Feedback Control, 2nd ed.,
Wiley: section 3.7 (the RGA and ill-conditioned plants, the distillation column).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from ..analysis.mimoloop import closed_loop_matrices
from ..model.multiloop import MultiLoopProblem, entry_label
from ..model.plant import sample_parameters
from ..model.problem import Problem, Spec
from ..qft.templates import templates

__all__ = ["EntryReading", "LoopConflict", "DiagonalLimit", "entry_readings",
           "loop_conflicts", "diagonal_limit", "diagonal_verdict", "relative_gain",
           "diagnose_loops"]

# the g grid: magnitudes over ±8 decades around 1/|q0| (10 per decade), phases 2° apart
_DECADES = 8.0
_PER_DECADE = 10
_PHASES = 180
# an entry is unmeetable when its least worst ratio is above 1 by more than this [dB]
_TOLERANCE_DB = 0.05
# at most this many template plants are read (every one when fewer)
_MAX_PLANTS = 400
# a roll-off steeper than this [dB/decade] between a gain needed and a gain allowed is
# named (a loop with a phase margin rolls off at about 20 to 40 dB/decade: Bode)
_STEEP_DB_PER_DECADE = 40.0


@dataclass(frozen=True)
class EntryReading:
    """One SISO spec of a loop's stage at one design frequency.

    spec : its name; omega [rad/s]; worst : the worst ratio over the template plants
    at each g of the grid, shape (n_mag, n_phase) (≤ 1: met); g_mag : the grid's
    |g|, shape (n_mag,); loop_db : the nominal loop gains |q0·g| [dB] there;
    least_db : the least worst ratio over every g [dB] (the grid refined);
    data : (A, B, C, D) over the plants, |W|, and the tracking spread (or None).
    """

    spec: str
    omega: float
    worst: np.ndarray
    g_mag: np.ndarray
    loop_db: np.ndarray
    least_db: float
    data: tuple = ()

    @property
    def meetable(self) -> bool:
        return self.least_db <= _TOLERANCE_DB

    def needs_db(self) -> float:
        """The least loop gain |q0·g| [dB] at which some phase meets it (−inf: any
        gain down to the grid's bottom)."""
        ok = np.any(self.worst <= 1.0, axis=1)
        if not ok.any():
            return math.inf
        first = int(np.argmax(ok))
        return -math.inf if first == 0 else float(self.loop_db[first])

    def allows_db(self) -> float:
        """The largest loop gain [dB] at which some phase meets it (+inf: any gain up
        to the grid's top)."""
        ok = np.any(self.worst <= 1.0, axis=1)
        if not ok.any():
            return -math.inf
        last = int(ok.size - 1 - np.argmax(ok[::-1]))
        return math.inf if last == ok.size - 1 else float(self.loop_db[last])

    def requirement(self) -> str:
        """What it asks of the loop gain, in words."""
        need, allow = self.needs_db(), self.allows_db()
        if math.isinf(need) and need > 0:
            return "met by no gain"
        parts = []
        if math.isfinite(need):
            parts.append(f"|L| ≥ {need:.1f} dB")
        if math.isfinite(allow):
            parts.append(f"|L| ≤ {allow:.1f} dB")
        return " and ".join(parts) if parts else "met at some phase for any gain"


@dataclass(frozen=True)
class LoopConflict:
    """Entries that no g of the loop meets together at one frequency: one entry
    (``second`` None) or a pair; ``least_db`` the least worst excess over every g."""

    omega: float
    first: EntryReading
    second: EntryReading | None
    least_db: float


# -- the entries at one frequency ---------------------------------------------------

def _terms(spec: Spec, siso: Problem, values: np.ndarray, omega: np.ndarray,
           q: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """(A, B, C, D), each (n, n_freq), of a spec on the loop plant q; None for kinds
    this reading does not cover."""
    one, zero = np.ones_like(q), np.zeros_like(q)
    kind = spec.kind
    if kind == "general":
        return tuple(np.asarray(t) for t in spec.terms.at(siso.plant, values, omega, q))
    if kind in ("stability", "tracking"):
        return zero, q, one, q
    if kind == "output_disturbance":
        return one, zero, one, q
    if kind == "input_disturbance":
        return q, zero, one, q
    if kind == "control_effort":
        return zero, one, one, q
    return None


def _ratio(data: tuple, g: np.ndarray) -> np.ndarray:
    """The worst ratio over the plants at each g (any shape): max |x(g)|/|W|, or for
    tracking the spread max|x|/min|x| over upper/lower."""
    abcd, w, spread = data
    a, b, c, d = (t.reshape((-1,) + (1,) * g.ndim) for t in abcd)
    with np.errstate(all="ignore"):
        x = np.abs(a + b * g) / np.abs(c + d * g)
    x = np.where(np.isnan(x), np.inf, x)
    if spread is not None:
        return (x.max(axis=0) / np.maximum(x.min(axis=0), 1e-300)) / spread
    return x.max(axis=0) / w


def _least(datas: list[tuple], worst: np.ndarray, g_mag: np.ndarray,
           phase: np.ndarray) -> float:
    """The least over g of the largest ratio of ``datas``: the grid's best three
    points refined by Nelder-Mead on (log10 |g|, φ) [a ratio]."""
    lo, hi = math.log10(g_mag[0]) - 4.0, math.log10(g_mag[-1]) + 4.0

    def f(z):
        g = np.array([10.0 ** float(np.clip(z[0], lo, hi)) * np.exp(1j * z[1])])
        return max(float(_ratio(d, g)[0]) for d in datas)

    out = float(worst.min())
    for flat in np.argsort(worst, axis=None)[:3]:
        i, j = np.unravel_index(flat, worst.shape)
        res = minimize(f, np.array([math.log10(g_mag[i]), phase[j]]), method="Nelder-Mead",
                       options={"xatol": 1e-4, "fatol": 1e-7, "maxiter": 400})
        out = min(out, float(res.fun))
    return out


def _db(ratio: float) -> float:
    return 20.0 * math.log10(max(ratio, 1e-300))


def entry_readings(siso: Problem, omega: float, *, max_plants: int = _MAX_PLANTS
                   ) -> list[EntryReading]:
    """Every active spec of a loop's SISO stage problem at ``omega`` [rad/s], read on
    the g grid over the template plants (module docstring)."""
    w_arr = np.array([float(omega)])
    tpl = templates(siso, w_arr)
    rows = np.arange(tpl.response.shape[0])
    if rows.size > max_plants:  # the nominal kept, the others evenly spread
        rows = np.unique(np.r_[np.linspace(0, rows.size - 1, max_plants - 1).astype(int),
                               tpl.nominal_index])
    q = tpl.response[rows]
    values = tpl.parameters[rows]
    q0 = complex(tpl.response[tpl.nominal_index, 0])
    centre = -math.log10(max(abs(q0), 1e-300))
    g_mag = 10.0 ** np.linspace(centre - _DECADES, centre + _DECADES,
                                int(2 * _DECADES * _PER_DECADE) + 1)
    phase = np.linspace(0.0, 2.0 * math.pi, _PHASES, endpoint=False)
    g = g_mag[:, None] * np.exp(1j * phase[None, :])
    loop_db = 20.0 * np.log10(g_mag * abs(q0))
    out = []
    for sp in siso.specs:
        if not sp.active(w_arr)[0]:
            continue
        abcd = _terms(sp, siso, values, w_arr, q)
        if abcd is None:
            continue
        abcd = tuple(np.asarray(t)[:, 0] for t in abcd)
        w, spread = float(sp.upper_mag(w_arr)[0]), None
        if sp.kind == "tracking":
            spread, w = w / float(sp.lower_mag(w_arr)[0]), 1.0
        data = (abcd, w, spread)
        worst = _ratio(data, g)
        least = _least([data], worst, g_mag, phase)
        out.append(EntryReading(sp.name, float(omega), worst, g_mag, loop_db, _db(least),
                                data))
    return out


def loop_conflicts(siso: Problem, omega: float) -> tuple[list[LoopConflict],
                                                         list[EntryReading]]:
    """The entries no g meets at ``omega``, worst first: each unmeetable entry alone;
    else each pair of (alone meetable) entries that cannot be met together. And
    every entry's reading."""
    readings = entry_readings(siso, omega)
    alone = [LoopConflict(r.omega, r, None, r.least_db) for r in readings
             if not r.meetable]
    if alone:
        return sorted(alone, key=lambda c: -c.least_db), readings
    phase = np.linspace(0.0, 2.0 * math.pi, _PHASES, endpoint=False)
    pairs = []
    for i, r1 in enumerate(readings):
        for r2 in readings[i + 1:]:
            both = np.maximum(r1.worst, r2.worst)
            if both.min() <= 1.0:
                continue
            least_db = _db(_least([r1.data, r2.data], both, r1.g_mag, phase))
            if least_db > _TOLERANCE_DB:
                pairs.append(LoopConflict(float(omega), r1, r2, least_db))
    return sorted(pairs, key=lambda c: -c.least_db), readings


# -- every loop at once: what no diagonal controller meets ---------------------------

@dataclass(frozen=True)
class DiagonalLimit:
    """The least worst excess [dB] over every diagonal G(jω) = diag(g_1 … g_n) at one
    frequency, over the template plants and every active spec entry; ``binding`` the
    entries at that excess (within 0.5 dB of it), ``gains`` the g_i there;
    ``gain_range_db`` per loop the least and largest |p_ii0·g_i| [dB] among the grid's
    diagonal G(jω) that meet every entry (NaN when none does); ``limited_by`` per loop
    the entries that fail one grid step below that range and one step above it (at
    the best G(jω) with that loop gain there; empty at the grid's ends)."""

    omega: float
    least_db: float
    binding: tuple[str, ...]
    gains: tuple[complex, ...]
    gain_range_db: tuple[tuple[float, float], ...] = ()
    limited_by: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = ()


def _joint_ratios(problem: MultiLoopProblem, p: np.ndarray, omega: float, g: np.ndarray
                  ) -> tuple[np.ndarray, list[str]]:
    """Every active entry's worst ratio over the plants ``p`` (m, n, n) at each set of
    loop gains ``g`` (n_loops, k): shape (n_entries, k), and the entries' names. A
    tracking entry is its spread over upper/lower; a coupling entry t_ij·f_j with the
    least |f_j| that meets loop j's tracking lower bound (|f_j| = 1 untracked)."""
    w = np.array([omega])
    pk = np.broadcast_to(p[:, None], (p.shape[0], g.shape[1]) + p.shape[1:])
    mats = closed_loop_matrices(problem, pk, g, np.ones((problem.n_loops, g.shape[1])),
                                ("S", "T", "SP", "GS"))
    mags = {k: np.abs(v) for k, v in mats.items()}
    mags["TF"] = mags["T"]
    f_least = np.ones((problem.n_loops, g.shape[1]))
    for sp in problem.specs:
        if sp.kind == "tracking" and sp.spec.active(w)[0]:
            lo = float(sp.spec.lower_mag(w)[0])
            for i, _ in sp.entries:
                with np.errstate(all="ignore"):
                    f_least[i] = lo / mags["T"][:, :, i, i].min(axis=0)
    rows, names = [], []
    for sp in problem.specs:
        if not sp.spec.active(w)[0]:
            continue
        up = float(sp.spec.upper_mag(w)[0])
        for i, j in sp.entries:
            x = mags[sp.matrix][:, :, i, j]
            with np.errstate(all="ignore"):
                if sp.kind == "tracking":
                    spread = up / float(sp.spec.lower_mag(w)[0])
                    r = x.max(axis=0) / x.min(axis=0) / spread
                elif sp.kind == "coupling":
                    r = x.max(axis=0) * f_least[j] / up
                else:
                    r = x.max(axis=0) / up
            rows.append(np.where(np.isnan(r), np.inf, r))
            names.append(f"{sp.name} {entry_label(sp.kind, (i, j))}")
    return np.array(rows).reshape(len(rows), g.shape[1]), names


def _joint_samples(problem: MultiLoopProblem, max_plants: int) -> np.ndarray:
    """The template parameter rows (the nominal first), at most ``max_plants``."""
    plant = problem.plant
    values = sample_parameters(plant.parameters, problem.sampling.method,
                               problem.sampling.points, problem.sampling.seed)
    values = np.vstack([plant.nominal_values()[None, :], values])
    if values.shape[0] > max_plants:
        values = values[np.unique(np.linspace(0, values.shape[0] - 1, max_plants
                                              ).astype(int))]
    return values


def _joint_grid(p0: np.ndarray, n: int, per_decade: float, phases: int, seed: int):
    """Per loop the log10 |g| and phase of each grid value, and the index sets of the
    combinations (n, k): every one, or 60,000 at random when there are more."""
    centre = -np.log10(np.maximum(np.abs(np.diagonal(p0)), 1e-300))
    steps = np.linspace(-_DECADES, _DECADES, int(2 * _DECADES * per_decade) + 1)
    ph = np.linspace(0.0, 2.0 * math.pi, phases, endpoint=False)
    logs = [np.repeat(c + steps, phases) for c in centre]
    angles = np.tile(ph, steps.size)
    per_loop = angles.size
    if per_loop ** n <= 300000:
        idx = np.array(np.meshgrid(*[np.arange(per_loop)] * n, indexing="ij")).reshape(n, -1)
    else:
        idx = np.random.default_rng(seed).integers(0, per_loop, size=(n, 300000))
    return centre, logs, angles, idx


def _failing_at_level(problem: MultiLoopProblem, p: np.ndarray, omega: float, grid,
                      k: int, level_db: float) -> tuple[str, ...]:
    """The entries failing at the best grid G(jω) whose loop-k gain is ``level_db``."""
    centre, logs, angles, idx = grid
    level = 20.0 * (logs[k][idx[k]] - centre[k])
    cols = idx[:, np.abs(level - level_db) < 1e-6]
    if cols.shape[1] == 0:
        return ()
    best, best_names = math.inf, ()
    for start in range(0, cols.shape[1], 4000):
        c = cols[:, start:start + 4000]
        g = np.stack([10.0 ** logs[i][c[i]] * np.exp(1j * angles[c[i]])
                      for i in range(len(logs))])
        ratios, names = _joint_ratios(problem, p, omega, g)
        worst = ratios.max(axis=0)
        j = int(np.argmin(worst))
        if worst[j] < best:
            best = float(worst[j])
            best_names = tuple(nm for nm, r in zip(names, ratios[:, j], strict=True)
                               if r > 1.0)
    return best_names


def diagonal_limit(problem: MultiLoopProblem, omega: float, *, per_decade: float = 2.0,
                   phases: int = 8, max_plants: int = _MAX_PLANTS, seed: int = 0
                   ) -> DiagonalLimit:
    """The least, over every diagonal controller value G(jω), of the worst excess of
    every spec entry at ``omega`` [rad/s] over the template plants: above 0 dB, no
    diagonal controller meets the specs there whatever its order or design sequence
    (a necessary condition; closed-loop stability is not asked). A grid of each
    g_i = m·e^{jφ} (m over 16 decades around 1/|p_ii0|; for more than two loops a
    random subset of the combinations), the best five refined by Nelder-Mead on
    (log10 m_i, φ_i). Also, per loop, the range of loop gains |p_ii0·g_i| [dB] of the
    grid's combinations that meet every entry (``gain_range_db``; NaN when none
    does). MIMO plants only (not a cascade)."""
    if problem.cascade is not None:
        raise ValueError("diagonal_limit is for a plant matrix, not a cascade")
    n = problem.n_loops
    p = problem.plant.response(_joint_samples(problem, max_plants),
                               np.array([float(omega)]))[:, 0]
    centre, logs, angles, idx = _joint_grid(p[0], n, per_decade, phases, seed)
    best_val, best_z = [], []
    lo_db, hi_db = np.full(n, np.inf), np.full(n, -np.inf)
    for start in range(0, idx.shape[1], 4000):
        cols = idx[:, start:start + 4000]
        g = np.stack([10.0 ** logs[i][cols[i]] * np.exp(1j * angles[cols[i]])
                      for i in range(n)])
        worst = _joint_ratios(problem, p, omega, g)[0].max(axis=0)
        ok = worst <= 1.0
        if ok.any():
            loop_db = 20.0 * (np.stack([logs[i][cols[i]] for i in range(n)])
                              - centre[:, None])
            lo_db = np.minimum(lo_db, loop_db[:, ok].min(axis=1))
            hi_db = np.maximum(hi_db, loop_db[:, ok].max(axis=1))
        for k in np.argsort(worst)[:5]:
            best_val.append(float(worst[k]))
            best_z.append(np.concatenate([[logs[i][cols[i, k]], angles[cols[i, k]]]
                                          for i in range(n)]))
    lo, hi = centre.min() - _DECADES - 4.0, centre.max() + _DECADES + 4.0

    def gains_of(z):
        zz = np.asarray(z).reshape(n, 2)
        return 10.0 ** np.clip(zz[:, 0], lo, hi) * np.exp(1j * zz[:, 1])

    def f(z):
        return float(_joint_ratios(problem, p, omega, gains_of(z)[:, None])[0].max())

    best = (math.inf, None)
    for k in np.argsort(best_val)[:5]:
        res = minimize(f, best_z[k], method="Nelder-Mead",
                       options={"xatol": 1e-5, "fatol": 1e-8, "maxiter": 2000 * n})
        cand = (float(res.fun), res.x) if res.fun < best_val[k] else (best_val[k], best_z[k])
        if cand[0] < best[0]:
            best = cand
    gains = gains_of(best[1])
    ratios, names = _joint_ratios(problem, p, omega, gains[:, None])
    least = _db(best[0])
    binding = tuple(nm for nm, r in zip(names, ratios[:, 0], strict=True)
                    if _db(float(r)) >= least - 0.5)
    found = np.isfinite(lo_db)
    ranges = tuple((float(a), float(b)) if ok else (math.nan, math.nan)
                   for a, b, ok in zip(lo_db, hi_db, found, strict=True))
    step = 20.0 / per_decade
    grid = (centre, logs, angles, idx)
    limited = tuple((_failing_at_level(problem, p, omega, grid, k, a - step),
                     _failing_at_level(problem, p, omega, grid, k, b + step)) if ok else
                    ((), ()) for k, (a, b, ok) in enumerate(zip(lo_db, hi_db, found,
                                                                 strict=True)))
    return DiagonalLimit(float(omega), least, binding, tuple(complex(x) for x in gains),
                         ranges, limited)


# -- the interaction ------------------------------------------------------------------

def relative_gain(problem: MultiLoopProblem, omega: float) -> tuple[np.ndarray, float]:
    """The relative gain array Λ = P ∘ (P⁻¹)ᵀ of the nominal plant at ``omega``
    [rad/s], shape (n, n) complex, and P's condition number σ_max/σ_min there."""
    p = problem.plant.response(problem.plant.nominal_values()[None, :],
                               np.array([float(omega)]))[0, 0]
    with np.errstate(all="ignore"):
        lam = p * np.linalg.inv(p).T
        sv = np.linalg.svd(p, compute_uv=False)
    return lam, float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf


def _rga_text(problem: MultiLoopProblem, k: int, omega: float) -> str:
    lam, cond = relative_gain(problem, omega)
    lkk = complex(lam[k, k])
    n = problem.n_loops
    others = "the other loop" if n == 2 else "the other loops"
    angle = math.degrees(math.atan2(lkk.imag, lkk.real))
    text = (f"the nominal plant's relative gain at {omega:.4g} rad/s is λ{k + 1}{k + 1} = "
            f"{abs(lkk):.3g}∠{0.0 if abs(angle) < 0.5 else angle:.0f}° "
            f"(condition number {cond:.3g})")
    if abs(lkk) > 2.0 or abs(lkk) < 0.5:
        text += (f": loop {k + 1}'s plant is {abs(lkk):.3g} times ({_db(abs(lkk)):+.1f} dB) "
                 f"what it is with {others} at high gain, so the interaction is strong and "
                 "a diagonal controller suppresses it only with loop gain")
    return text


# -- the diagnosis ------------------------------------------------------------------

def _conflict_text(label: str, c: LoopConflict) -> str:
    w = f"{c.omega:.4g} rad/s"
    names = [c.first.spec] + ([c.second.spec] if c.second is not None else [])
    if any(t in nm for nm in names for t in ("(identity)", "(open)", "(at inf)")):
        label += "'s bounds (a loop designed before others: sufficient, not necessary)"
    if c.second is None:
        return (f"{label} at ω = {w}: {c.first.spec} cannot be met by any gain and phase "
                f"of the loop for every plant (its least worst excess over every g is "
                f"{c.least_db:+.2f} dB)")
    return (f"{label} at ω = {w}: no gain and phase of the loop meets both "
            f"{c.first.spec} ({c.first.requirement()}) and {c.second.spec} "
            f"({c.second.requirement()}) for every plant (the least worst excess over "
            f"every g is {c.least_db:+.2f} dB)")


def _rolloff_text(label: str, readings: dict[float, list[EntryReading]]) -> str | None:
    """The steepest roll-off the entries ask between a gain needed at one frequency
    and a gain allowed at a higher one, when steeper than a loop with a margin keeps."""
    best = None
    ws = sorted(readings)
    for i, wa in enumerate(ws):
        for ra in readings[wa]:
            need = ra.needs_db()
            if not math.isfinite(need):
                continue
            for wb in ws[i + 1:]:
                for rb in readings[wb]:
                    allow = rb.allows_db()
                    if not math.isfinite(allow) or allow >= need:
                        continue
                    slope = (need - allow) / math.log10(wb / wa)
                    if best is None or slope > best[0]:
                        best = (slope, wa, ra, need, wb, rb, allow)
    if best is None or best[0] <= _STEEP_DB_PER_DECADE:
        return None
    slope, wa, ra, need, wb, rb, allow = best
    return (f"{label}: {ra.spec} needs |L| ≥ {need:.1f} dB at {wa:.4g} rad/s and {rb.spec} "
            f"allows |L| ≤ {allow:.1f} dB at {wb:.4g} rad/s: a roll-off of {slope:.0f} "
            f"dB/decade, steeper than a loop keeps with a phase margin (about "
            f"{_STEEP_DB_PER_DECADE:.0f} dB/decade)")


def _fail(names: tuple[str, ...]) -> str:
    if not names:
        return "some entry fails"
    return f"{', '.join(names)} {'fails' if len(names) == 1 else 'fail'}"


def diagonal_verdict(problem: MultiLoopProblem, limits: list[DiagonalLimit],
                     per_decade: float = 2.0) -> list[str]:
    """What every diagonal controller would need (:func:`diagonal_limit` at each design
    frequency): the frequencies no diagonal G(jω) meets, or the steepest roll-off of
    a loop's gain between a frequency where every diagonal G(jω) meeting the entries
    has that loop's gain above A and a higher one where every such G has it below B."""
    out = []
    bad = [lim for lim in limits if lim.least_db > _TOLERANCE_DB]
    for lim in bad:
        out.append(f"no diagonal controller meets the specs at ω = {lim.omega:.4g} rad/s: "
                   f"over every diag(g1(jω) … g{problem.n_loops}(jω)) the least worst "
                   f"excess is {lim.least_db:+.2f} dB ({', '.join(lim.binding)}); "
                   + _rga_text(problem, 0, lim.omega))
    if bad:
        return out
    step = 20.0 / per_decade
    best = None
    for k in range(problem.n_loops):
        for a, la in enumerate(limits):
            need = la.gain_range_db[k][0]
            if not math.isfinite(need) or need <= -_DECADES * 20.0 + step:
                continue
            for lb in limits[a + 1:]:
                allow = lb.gain_range_db[k][1]
                if not math.isfinite(allow) or allow >= need:
                    continue
                slope = (need - allow) / math.log10(lb.omega / la.omega)
                if best is None or slope > best[0]:
                    best = (slope, k, la, need, lb, allow)
    if best is None or best[0] <= _STEEP_DB_PER_DECADE:
        out.append("a diagonal G(jω) meets every entry at each design frequency (the "
                   "necessary test of every loop at once finds no frequency it fails and no "
                   "roll-off steeper than "
                   f"{_STEEP_DB_PER_DECADE:.0f} dB/decade): the failure is the sequential "
                   "design's (its bounds for the loops designed first are sufficient, not "
                   "necessary) or the structure's")
        return out
    slope, k, la, need, lb, allow = best
    below = la.limited_by[k][0] if la.limited_by else ()
    above = lb.limited_by[k][1] if lb.limited_by else ()
    out.append(f"no diagonal controller can meet these specs: every diagonal G(jω) that meets "
               f"every entry at {la.omega:.4g} rad/s has |p{k + 1}{k + 1}·g{k + 1}| ≥ "
               f"{need:.0f} dB (below it {_fail(below)}), and at {lb.omega:.4g} rad/s ≤ "
               f"{allow:.0f} dB (above it {_fail(above)}): loop "
               f"{k + 1}'s gain would fall {need - allow:.0f} dB in "
               f"{math.log10(lb.omega / la.omega):.2g} decades ({slope:.0f} dB/decade), "
               f"steeper than a loop with a phase margin falls (about "
               f"{_STEEP_DB_PER_DECADE:.0f} dB/decade; gains read on a {step:.0f} dB grid); "
               + _rga_text(problem, k, la.omega))
    return out


def diagnose_loops(problem: MultiLoopProblem, loops, *, per_decade: float = 2.0
                   ) -> list[str]:
    """Why the loops in ``loops`` (:class:`~qftsynth.synthesis.multiloop.LoopDesign`)
    that are not certified on their bounds could not be designed, one line each
    (empty when every loop was): for each, the entries its stage's bounds could not
    meet together at a design frequency (:func:`loop_conflicts`) with the relative
    gain there, or the steepest roll-off they ask; and first, for a plant matrix,
    what every diagonal controller would need (:func:`diagonal_limit` at each design
    frequency): a frequency where none meets the specs, or a loop gain that would
    have to fall faster than a loop can, or neither (then the sequential bounds or
    the structure failed, not the diagonal form)."""
    failed = [lp for lp in loops if not lp.certified]
    if not failed:
        return []
    out: list[str] = []
    for lp in failed:
        siso = lp.problem
        before = [q.label for q in loops[:loops.index(lp)] if not q.certified]
        label = lp.label + (f" (after {', '.join(before)}, not designed either)"
                            if before else "")
        readings: dict[float, list[EntryReading]] = {}
        conflicts: list[LoopConflict] = []
        for w in np.unique(np.asarray(siso.design_omega, float)):
            found, readings[float(w)] = loop_conflicts(siso, float(w))
            conflicts += found[:1]
        if conflicts:
            worst = max(conflicts, key=lambda c: c.least_db)
            out.append(_conflict_text(label, worst) + "; " +
                       _rga_text(problem, lp.loop, worst.omega))
            rest = sorted({c.omega for c in conflicts} - {worst.omega})
            if rest:
                out.append(f"{lp.label}: its bounds conflict also at "
                           f"{', '.join(f'{w:.4g}' for w in rest)} rad/s")
            continue
        text = _rolloff_text(label, readings)
        out.append(text if text is not None else
                   f"{lp.label}: every entry of its bounds can be met at each design "
                   "frequency alone and in pairs; the structure "
                   f"{problem.controllers[lp.loop].describe()} found no loop shape "
                   "between them")
    if problem.cascade is None:  # the verdict on the diagonal form first
        limits = [diagonal_limit(problem, float(w), per_decade=per_decade)
                  for w in np.unique(np.asarray(problem.design_omega, float))]
        out = diagonal_verdict(problem, limits, per_decade) + out
    return out
