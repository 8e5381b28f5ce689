"""Loop shaping as a nonlinear program: the controller G(s).

Decision variables are log-scaled: log10 |gain|, log10 of each real root's
magnitude, log10 ωn and ζ of each complex pair; integrators are fixed. At
every design frequency the nominal loop L0(jω) = P0(jω)·G(jω) must sit at
least ``margin_db`` outside the forbidden region of the intersected bounds.
The forbidden region enters as a smooth field: the signed magnitude distance
to the forbidden set at each phase node (exact from the bound intervals, made
conservative by taking the worst value over neighbouring phase nodes), fitted
by casadi's 2-D B-spline. Nominal closed-loop stability is enforced with the
Routh conditions of the (frequency-scaled) characteristic polynomial and
re-checked exactly on the roots afterwards; plants found unstable during
verification get Routh conditions of their own. A measured plant (no
polynomials) has no Routh conditions: its closed loop is checked afterwards
by the Nyquist criterion on its measured frequencies
(:class:`~qftsynth.lti.nyquist.NyquistPlant`), and starts are picked among
Nyquist-stable gains. The objective is the
high-frequency gain log10 |khf| (the zpk gain). IPOPT solves from several
starts (heuristic and seeded random), in parallel with joblib, then hops
between basins from the best (monotonic basin hopping). The coordinates are
:mod:`~qftsynth.synthesis.parametrization`'s, the Routh conditions
:mod:`~qftsynth.synthesis.stability`'s; the polish on the sampled closed loops
that follows is :mod:`~qftsynth.synthesis.polish`.

Takes: Bounds, ControllerStructure, the stability plants.  Returns: candidate
controllers.

References
----------
Chait, Y., Chen, Q., Hollot, C. V. (1999). Automatic loop-shaping of QFT
controllers via linear programming. J. Dyn. Sys. Meas. Control 121(3).
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from ..lti.tf import ZPK
from ..model.problem import ROOT_DECADES, ControllerStructure
from ..qft.bounds import Bounds
from .parametrization import Parametrization
from .stability import entry_hint, entry_stable, routh_sx, stable_gains

__all__ = [
    "LoopShapeOptions",
    "Candidate",
    "BoundField",
    "bound_fields",
    "shape_loop",
]

_FIELD_PENALTY = 20.0  # objective units (log10 khf) per dB of bound violation
_CLIFF_NODES = 2        # phase nodes each side taken at a contour cliff (see bound_fields)


@dataclass(frozen=True)
class LoopShapeOptions:
    """Settings of the loop-shaping NLP.

    margin_db : clearance of the nominal loop from the forbidden set at each
        design frequency [dB].
    n_starts : starts per controller sign (one heuristic, the rest random).
    root_decades : roots range over [ω_min, ω_max] of the design frequencies
        widened by this many decades on each side.
    zeta : bounds on the damping of complex pairs.
    max_iter : IPOPT iterations per start.
    first_iter : IPOPT iterations per start in a first pass; only when no start
        is feasible after it do the unfinished starts go on, up to ``max_iter``
        in all (starts that have not converged by then rarely become the best,
        and most of the stage's time went into them: over the corpus and the
        shipped examples every feasible solution of round 0 took at most 306
        iterations, and no start continued past the first pass became feasible;
        400 was tried and lost toolbox_ex5_acc 19 dB: its starts all reach
        −73.64 dB, the one that ran 700 iterations ends a little lower, and the
        polish from the others' point stops at −54.33 dB; 350 was tried again
        with the polish going on from its iteration limit and the low-frequency
        failures bounded at once: the corpus kept its khf with seed 0, but
        toolbox_ex5_acc with seed 1 ended at −63.62 dB instead of −73.63 dB).
        Within the first pass a start still 40 dB above a controller known to meet
        the bounds after 300 iterations is given up (``shape_loop``'s
        ``reference_log10``, _HOPELESS_AFTER): it goes on with the unfinished
        ones when no start is feasible.
    n_jobs : joblib workers; starts are split into one chunk per worker.
    stability_shift : closed-loop poles must lie left of −shift·ω_min (Routh on
        the shifted polynomial).
    hops : basin-hopping rounds after the starts (split over the workers).
    hop_patience : 0, or the search goes on past ``hops`` rounds until this many
        solved hops in a row (hops whose root set has a stabilizing gain, each an
        NLP solve) have found no lower basin, up to _HOP_CAP × ``hops`` rounds in
        all. Where the hops are the search (no screened basin) a fixed count
        decides by itself which basin is reached: on toolbox example 10 the basin
        16 rounds reach from the hand design's depends on the seed and on the last
        bits of the start (within 0.5 dB of the best for 11 of 18 seed and rounding
        variants, 17 of 18 with a patience of 16; ``python
        benchmarks/bench_hops.py --perturb 3``). Counted in solves, never in time.
    hop_swap : slot swaps, for structures with real and complex roots of one kind
        (zeros or poles). The parametrization gives each root a slot, and two
        basins that hold much the same roots in other slots lie far apart in x,
        beyond the hop's random step (example 10's 10.22 dB basin has a real zero
        at the box top and a zero pair at 63 rad/s; its −13.30 dB one, the pair's
        ωn at the top and real zeros at 4.7 and 23 rad/s). With ``hop_swap`` > 0
        every new incumbent's swaps (a real root's log-magnitude exchanged with a
        complex pair's log ωn) are hop starts first, each once, the newest
        incumbent's before those left of earlier ones; then each random hop swaps
        with this probability, and moves a third as far (example 10: 18 of 18
        variants within 0.5 dB with the patience, and 6 of 6 seeds without the
        hand design instead of 3, ``bench_hops.py --perturb 3``, ``--no-hand``).
    """

    margin_db: float = 0.05
    n_starts: int = 8
    seed: int = 0
    root_decades: float = ROOT_DECADES
    zeta: tuple[float, float] = (0.1, 1.5)
    max_iter: int = 1500
    first_iter: int = 700
    n_jobs: int = 1
    stability_shift: float = 0.01
    hops: int = 16
    hop_patience: int = 0
    hop_swap: float = 0.0


@dataclass(frozen=True)
class Candidate:
    """One NLP solution."""

    zpk: ZPK
    x: np.ndarray
    sign: int
    log10_khf: float
    status: str
    min_margin_db: float
    nominal_stable: bool
    iterations: int
    seconds: float
    start: int

    @property
    def feasible(self) -> bool:
        return self.nominal_stable and self.min_margin_db >= -1e-3


# ---------------------------------------------------------------------------
# the bound field
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class BoundField:
    """Signed magnitude distance to the forbidden set at one frequency, on a grid.

    values[i, j] at phase_deg[i], mag_db[j]: positive = allowed by that many dB
    (capped), negative = forbidden. ``up``/``down`` say per phase whether the
    region above / below the grid is allowed (+1) or forbidden (−1).
    """

    omega: float
    phase_deg: np.ndarray
    mag_db: np.ndarray
    values: np.ndarray
    up: np.ndarray
    down: np.ndarray

    @cached_property
    def _bilinear(self):
        from scipy.interpolate import RegularGridInterpolator

        return RegularGridInterpolator((self.phase_deg, self.mag_db), self.values)

    def evaluate(self, phase_deg: np.ndarray, mag_db: np.ndarray) -> np.ndarray:
        """numpy evaluation (bilinear) of the same field, for start selection."""
        ph = np.mod(np.asarray(phase_deg, float), 360.0) - 360.0
        m = np.asarray(mag_db, float)
        mc = np.clip(m, self.mag_db[0], self.mag_db[-1])
        base = self._bilinear(np.stack([ph, mc], axis=-1))
        up = np.interp(ph, self.phase_deg, self.up)
        down = np.interp(ph, self.phase_deg, self.down)
        return base + up * np.maximum(m - self.mag_db[-1], 0) + \
            down * np.maximum(self.mag_db[0] - m, 0)


def bound_fields(bounds: Bounds, *, phase_step_deg: float = 2.0, mag_step_db: float = 0.5,
                 dilation_deg: float = 3.0, cap_db: float = 40.0) -> list[BoundField]:
    """One :class:`BoundField` per bound frequency.

    The distance at a phase node is the minimum over the bound's phase nodes
    within ±``dilation_deg`` (never fewer than one node each side: conservative
    between nodes), and over a wider window at contour cliffs.
    """
    out = []
    n_phase = bounds.phase_deg.size
    node_step = 360.0 / n_phase
    half = max(1, int(round(dilation_deg / node_step)))
    grid_phase = np.linspace(-360.0, 0.0, int(round(360.0 / phase_step_deg)) + 1)
    for j, w in enumerate(bounds.omega):
        table = bounds.forbidden[j]  # (n_phase, k, 2)
        finite = table[np.isfinite(table)]
        if finite.size:
            lo = math.floor(float(finite.min()) - 30.0)
            hi = math.ceil(float(finite.max()) + 30.0)
        else:
            lo, hi = -60.0, 60.0
        mags = np.arange(lo, hi + mag_step_db / 2, mag_step_db)
        # vertical signed distance at every bound node
        lo_e = table[..., 0]
        hi_e = table[..., 1]
        with np.errstate(invalid="ignore"):
            d = np.maximum(lo_e[:, None, :] - mags[None, :, None],
                           mags[None, :, None] - hi_e[:, None, :])
        d = np.where(np.isnan(d), np.inf, d).min(axis=-1)  # (n_phase, n_mag)
        d = np.clip(d, -cap_db, cap_db)
        # conservative in phase: worst over the neighbourhood; where the field
        # jumps (the near-vertical side of a closed stability contour) over a
        # wider one, because the smoothing spline would otherwise round the
        # cliff into the forbidden side
        near = np.stack([np.roll(d, s, axis=0) for s in range(-half, half + 1)])
        wide = np.stack([np.roll(d, s, axis=0) for s in range(-_CLIFF_NODES * half,
                                                              _CLIFF_NODES * half + 1)])
        cliff = (wide.max(axis=0) - wide.min(axis=0)) > 6.0
        d = np.where(cliff, wide.min(axis=0), near.min(axis=0))
        # resample to the coarser phase grid (worst over each cell)
        node_phase = bounds.phase_deg
        idx = np.round((np.mod(grid_phase, 360.0) - 360.0 - node_phase[0]) / node_step
                       ).astype(int) % n_phase
        vals = d[idx]
        top = np.where(np.isnan(hi_e), -np.inf, hi_e).max(axis=1) == np.inf
        bottom = np.where(np.isnan(lo_e), np.inf, lo_e).min(axis=1) == -np.inf
        up = np.where(top[idx], -1.0, 1.0)
        down = np.where(bottom[idx], -1.0, 1.0)
        out.append(BoundField(float(w), grid_phase, mags, vals, up, down))
    return out


# ---------------------------------------------------------------------------
# solving
# ---------------------------------------------------------------------------

@dataclass
class _NLPData:
    """Plain data (picklable) from which a worker builds the NLP.

    ``param.sign`` is ignored: the sign is an NLP parameter set per start.
    """

    param: Parametrization
    omega: np.ndarray
    p0_db: np.ndarray
    p0_deg: np.ndarray
    fields: list[BoundField]
    stability_polys: list[tuple[np.ndarray, np.ndarray, int]]
    lbx: np.ndarray
    ubx: np.ndarray
    margin_db: float
    max_iter: int
    scale_hint: list[float] = field(default_factory=list)
    stability_shift: float = 0.0
    # log10 khf of a controller known to meet the bounds (the global stage's best
    # seed in a fresh round; a batch's feasible starts add their own as they end):
    # a start still far above it late is given up
    reference_log10: float | None = None
    give_up: bool = True  # False: no start is given up (the unfinished ones' second pass)


def _periodic_bspline(fld: BoundField) -> tuple[list[list[float]], np.ndarray]:
    """Knots and control points of a cubic B-spline quasi-interpolant of a field
    (control points = grid values).

    No linear solve: it reproduces the field exactly where it is linear in
    magnitude (next to every bound edge) and rounds its kinks; periodic in
    phase by wrapping three nodes at each end. The control points are column-
    major (phase fastest), as ``casadi.bspline`` takes them.
    """
    ph = fld.phase_deg
    h1 = ph[1] - ph[0]
    core = fld.values[:-1]  # drop the duplicated 0° node
    wrap = 3
    vals = np.concatenate([core[-wrap:], core, core[:wrap + 1]], axis=0)
    g1 = ph[0] + h1 * np.arange(-wrap, core.shape[0] + wrap + 1)
    g2 = fld.mag_db
    h2 = g2[1] - g2[0]
    k1 = np.concatenate([[g1[0] - 2 * h1, g1[0] - h1], g1, [g1[-1] + h1, g1[-1] + 2 * h1]])
    k2 = np.concatenate([[g2[0] - 2 * h2, g2[0] - h2], g2, [g2[-1] + h2, g2[-1] + 2 * h2]])
    return [k1.tolist(), k2.tolist()], vals.ravel(order="F")


# A start whose objective (log10 khf plus the slacks' penalty) is still more than
# _HOPELESS_LOG10 (40 dB) above the best known controller after _HOPELESS_AFTER
# iterations is given up ("User_Requested_Stop"; it goes on with the unfinished
# starts when no start is feasible). On toolbox_2, 4 of its 8 starts ran their 700
# iterations 40-60 dB above the best seed and ended infeasible: 85 % of the stage's
# CPU time; its two starts that reach the optimum were 12 dB above the seed at
# iteration 200 (one had been far above it at 150). Over the corpus no khf changed.
_HOPELESS_AFTER = 300
_HOPELESS_LOG10 = 2.0


def _hopeless_callback(n_x: int, n_g: int, state: dict):
    """A casadi iteration callback that stops IPOPT when the iterate is hopeless:
    ``state["on"]``, ``state["reference"]`` (log10 khf) set, at least
    _HOPELESS_AFTER iterations (``state["iter"]``, reset by the caller per solve),
    and the objective above the reference by more than _HOPELESS_LOG10."""
    import casadi as ca

    class Hopeless(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("hopeless", {})

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "ret"

        def get_sparsity_in(self, i):
            name = ca.nlpsol_out(i)
            if name == "f":
                return ca.Sparsity.scalar()
            if name in ("x", "lam_x"):
                return ca.Sparsity.dense(n_x)
            if name in ("g", "lam_g"):
                return ca.Sparsity.dense(n_g)
            return ca.Sparsity(0, 0)

        def eval(self, arg):
            state["iter"] += 1
            ref = state.get("reference")
            stop = state["on"] and ref is not None and state["iter"] >= _HOPELESS_AFTER and \
                float(arg[1]) > ref + _HOPELESS_LOG10
            return [1 if stop else 0]

    return Hopeless()


def _build_solver(data: _NLPData):
    import casadi as ca

    n = data.param.n
    xs = ca.SX.sym("x", n)
    sg = ca.SX.sym("sign")
    mags, phases = data.param.loop_sx(xs, data.omega, data.p0_db, data.p0_deg, sign=sg)
    routh = routh_sx(data.param, xs, sg, data.stability_polys, data.stability_shift,
                      data.scale_hint)
    loop_f = ca.Function("loop", [xs, sg], [ca.vertcat(*mags), ca.vertcat(*phases),
                                            ca.vertcat(*routh) if routh else ca.SX(0, 1)])
    x = ca.MX.sym("x", n)
    sign = ca.MX.sym("sign")
    m_mx, p_mx, r_mx = loop_f(x, sign)
    g = []
    for k, fld in enumerate(data.fields):
        knots, coeffs = _periodic_bspline(fld)
        lut = ca.Function.bspline(f"field{k}", knots, coeffs.tolist(), [3, 3], 1, {})
        up = ca.interpolant(f"up{k}", "linear", [fld.phase_deg], fld.up)
        down = ca.interpolant(f"down{k}", "linear", [fld.phase_deg], fld.down)
        ph = p_mx[k] - 360.0 * ca.floor(p_mx[k] / 360.0) - 360.0
        m = m_mx[k]
        mc = ca.fmin(ca.fmax(m, fld.mag_db[1]), fld.mag_db[-2])
        val = lut(ca.vertcat(ph, mc)) + up(ph) * ca.fmax(m - fld.mag_db[-2], 0.0) + \
            down(ph) * ca.fmax(fld.mag_db[1] - m, 0.0)
        g.append(val)
    n_field = len(g)
    n_routh = r_mx.shape[0]
    # Elastic (exact-penalty) form: every constraint gets a slack that costs
    # ρ per unit in the objective, so every start converges somewhere and a
    # start that can be made feasible ends with zero slacks at the constrained
    # optimum (ρ above the multipliers: ~0.1 log10-gain per dB here).
    # Routh conditions stay hard: starts are nominally stable (see _best_gain) and
    # the interior-point iterates keep them so.
    slack = ca.MX.sym("slack", n_field)
    g_all = ca.vertcat(ca.vertcat(*g) + slack, r_mx)
    lbg = np.concatenate([np.full(n_field, data.margin_db), np.zeros(n_routh)])
    nlp = {"x": ca.vertcat(x, slack), "p": sign,
           "f": x[0] + _FIELD_PENALTY * ca.sum1(slack), "g": g_all}
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
            "ipopt.max_iter": data.max_iter, "ipopt.tol": 1e-7,
            "ipopt.acceptable_tol": 1e-5,
            "ipopt.mu_strategy": "adaptive", "ipopt.mu_max": 1e-2,
            # quasi-Newton: building casadi's exact Hessian of the B-spline fields
            # was most of the solver's build (the solve itself is fast); the
            # examples reached the same optima (one-off runs, docs/synthesis.md)
            "ipopt.hessian_approximation": "limited-memory"}
    state = {"iter": 0, "reference": data.reference_log10, "on": data.give_up}
    callback = _hopeless_callback(n + n_field, n_field + n_routh, state)
    opts["iteration_callback"] = callback
    solver = ca.nlpsol("loopshape", "ipopt", nlp, opts)
    margins = ca.Function("margins", [x, sign], [ca.vertcat(*g, r_mx)])
    # (the callback object must outlive the solver: it is returned with it)
    return solver, lbg, margins, n_field, (callback, state)


def _solve_batch(data: _NLPData, starts: list[tuple[int, int, np.ndarray]], hops: int = 0,
                 seed: int = 0, patience: int = 0, swap: float = 0.0) -> list[Candidate]:
    """Solve from each start, then ``hops`` rounds of monotonic basin hopping: perturb
    the incumbent's roots (±0.3 decade, ζ ±0.2), re-pick a stabilizing gain, re-solve,
    keep it if it is feasible and lower. With ``patience`` the hops go on until that
    many solved hops in a row found nothing lower (at most _HOP_CAP × ``hops`` rounds);
    with ``swap`` > 0 each incumbent's slot swaps come first, then random hops swap
    with that probability (``LoopShapeOptions.hop_swap``)."""
    solver, lbg, margins, n_field, (_callback, hopeless) = _build_solver(data)
    n = data.param.n
    lbx = np.concatenate([data.lbx, np.zeros(n_field)])
    ubx = np.concatenate([data.ubx, np.full(n_field, np.inf)])

    def solve(k: int, sign: int, x0: np.ndarray) -> Candidate:
        t0 = time.perf_counter()
        x0 = np.clip(x0, data.lbx, data.ubx)
        g0 = np.asarray(margins(x0, float(sign))).reshape(-1)[:n_field]
        s0 = np.maximum(0.0, lbg[:n_field] - g0) + 1e-3
        s0 = np.where(np.isfinite(s0), s0, 1e3)
        hopeless["iter"] = 0
        try:
            res = solver(x0=np.concatenate([x0, s0]), p=float(sign), lbx=lbx, ubx=ubx,
                         lbg=lbg, ubg=np.inf)
            stats = solver.stats()
            x = np.asarray(res["x"]).reshape(-1)[:n]
            status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", 0))
        except RuntimeError as exc:  # evaluation failure inside IPOPT
            x, status, iters = x0, f"error: {exc}", 0
        x = np.clip(x, data.lbx, data.ubx)
        mar = np.asarray(margins(x, float(sign))).reshape(-1)[:n_field] - data.margin_db
        param = Parametrization(data.param.structure, int(sign))
        zpk = param.to_zpk(x)
        stable = all(entry_stable(zpk, e) for e in data.stability_polys)
        return Candidate(zpk=zpk, x=x, sign=int(sign), log10_khf=float(x[0]), status=status,
                         min_margin_db=float(mar.min()) if mar.size else 0.0,
                         nominal_stable=stable, iterations=iters,
                         seconds=time.perf_counter() - t0, start=k)

    out = []
    for k, sign, x0 in starts:
        out.append(solve(k, sign, x0))
        if out[-1].feasible:
            # a feasible start of this batch is a reference too
            ref = hopeless.get("reference")
            hopeless["reference"] = out[-1].log10_khf if ref is None else \
                min(ref, out[-1].log10_khf)
    if not (hops and out):
        return out
    rng = np.random.default_rng(seed)
    # (the swaps draw from a stream of their own: without them the hops draw what
    # they always drew)
    swap_rng = np.random.default_rng([seed, 1])
    slots = _swap_slots(data.param) if swap > 0 else []
    sl = data.param.slices()
    zeta_idx = np.concatenate([np.arange(sl[nm].start, sl[nm].stop)[1::2]
                               for nm in ("cz", "cp")]).astype(int)
    best = min((c.log10_khf for c in out if c.feasible), default=math.inf)
    cap = _HOP_CAP * hops if patience else hops
    h = since = 0  # hop rounds drawn; solved hops since the last lower basin
    swapped: set[int] = set()  # the incumbents (by start number) whose swaps are queued
    queue: list[tuple[Candidate, int, int]] = []  # slot swaps not tried yet
    while h < cap and (h < hops or since < patience):
        feas = [c for c in out if c.feasible]
        inc = min(feas, key=lambda c: c.log10_khf) if feas else \
            min(out, key=lambda c: -c.min_margin_db)
        if slots and inc.start not in swapped:
            # a new incumbent: its every slot swap first, each once, before those
            # left of the incumbents before it
            swapped.add(inc.start)
            queue[:0] = [(inc, int(i), int(j)) for real, wn in slots for i in real
                         for j in wn]
        if queue:
            inc, i, j = queue.pop(0)
            x = inc.x.copy()
            x[i], x[j] = inc.x[j], inc.x[i]
        else:
            x = inc.x.copy()
            step = 1.0
            if slots and swap_rng.random() < swap:
                real, wn = slots[swap_rng.integers(len(slots))]
                i, j = real[swap_rng.integers(real.size)], wn[swap_rng.integers(wn.size)]
                x[i], x[j] = inc.x[j], inc.x[i]
                step = _SWAP_STEP
            x[1:] += step * rng.normal(0.0, 0.3, size=n - 1)
            x[zeta_idx] = inc.x[zeta_idx] + step * rng.normal(0.0, 0.2, size=zeta_idx.size)
        x = np.clip(x, data.lbx, data.ubx)
        param = Parametrization(data.param.structure, inc.sign)
        lk = _best_gain(param, x, data.fields, data.p0_db, data.p0_deg, data.margin_db,
                        data.stability_polys[0] if data.stability_polys else None)
        h += 1
        if lk is None:
            continue  # (no NLP solve: a gain scan only)
        x[0] = lk
        out.append(solve(10_000 + h - 1, inc.sign, x))
        since += 1
        if out[-1].feasible and out[-1].log10_khf < best - _HOP_LOWER:
            best, since = out[-1].log10_khf, 0
    return out


# with a hop patience, at most this many times ``hops`` hop rounds are drawn
_HOP_CAP = 4
# a hop's solution counts as a lower basin when it is this much lower [log10] (0.01 dB)
_HOP_LOWER = 0.0005
# a random hop that swaps slots moves the swapped root set by this share of the usual
# step: the swap is the move, and a root set near the incumbent's roots keeps a
# stabilizing gain more often
_SWAP_STEP = 1.0 / 3.0


def _swap_slots(param: Parametrization) -> list[tuple[np.ndarray, np.ndarray]]:
    """(indices of the real roots' log-magnitudes, of the complex pairs' log ωn) in x,
    for zeros and for poles where the structure has both."""
    sl = param.slices()
    out = []
    for real, pair in (("rz", "cz"), ("rp", "cp")):
        r = np.arange(sl[real].start, sl[real].stop)
        w = np.arange(sl[pair].start, sl[pair].stop)[0::2]
        if r.size and w.size:
            out.append((r, w))
    return out


def shape_loop(structure: ControllerStructure, signs: list[int], fields: list[BoundField],
               p0: np.ndarray, stability_polys: list[tuple[np.ndarray, np.ndarray, int]],
               options: LoopShapeOptions, *, warm: list[tuple[int, np.ndarray]] = (),
               w_range: tuple[float, float] | None = None,
               root_range: tuple[float, float] | None = None,
               reference_log10: float | None = None,
               progress=None) -> list[Candidate]:
    """Solve the loop-shaping NLP from several starts.

    Parameters
    ----------
    structure : ControllerStructure
    signs : controller signs to try (±1).
    fields : one BoundField per design frequency (same order as ``p0``).
    p0 : ndarray of complex, shape (n_freq,)
        Nominal plant response at the field frequencies.
    stability_polys : (num, den, cancel) of plants whose closed loop must be
        stable (the nominal first); ``cancel`` is the count of s factors
        cancelled in L.
    warm : (sign, x) warm starts, tried first.
    w_range : (ω_lo, ω_hi) of the design frequencies: widened by
        ``options.root_decades`` for the roots (unless ``root_range`` is given).
    root_range : (ω_lo, ω_hi), the box of every root magnitude [rad/s].
    reference_log10 : log10 khf of a controller known to meet the bounds, optional:
        a start still far above it late in its first pass is given up
        (_HOPELESS_AFTER); a feasible start's result is a reference for the
        starts after it in its worker.
    progress : callable(str), optional

    Returns
    -------
    list of Candidate, every start's result.
    """
    omega = np.array([f.omega for f in fields])
    p0_db = 20 * np.log10(np.abs(p0))
    p0_deg = np.rad2deg(np.unwrap(np.angle(p0)))
    if root_range is not None:
        w_lo, w_hi = root_range
    else:
        w_lo = (w_range[0] if w_range else omega.min()) / 10 ** options.root_decades
        w_hi = (w_range[1] if w_range else omega.max()) * 10 ** options.root_decades
    rng = np.random.default_rng(options.seed)
    base = Parametrization(structure, 1)
    lbx, ubx = base.bounds(w_lo, w_hi, options.zeta)
    starts: list[tuple[int, int, np.ndarray]] = []
    for sign, x in warm:
        starts.append((len(starts), int(sign), np.asarray(x, float)))
    band = (math.log10(w_range[0]) if w_range else math.log10(omega.min()),
            math.log10(w_range[1]) if w_range else math.log10(omega.max()))
    for sign in (signs if options.n_starts > 0 else []):  # (0: the warm starts only)
        param = Parametrization(structure, sign)
        for x in _starts(param, fields, p0_db, p0_deg, lbx, ubx, options.n_starts, rng,
                         options.margin_db, band,
                         stability_polys[0] if stability_polys else None):
            starts.append((len(starts), sign, x))
    if not starts:
        if progress:
            progress("  no start stabilizes the nominal loop")
        return []
    hint = [entry_hint(base.to_zpk(starts[0][2]), e) for e in stability_polys]
    first = min(options.first_iter, options.max_iter)
    data = _NLPData(base, omega, p0_db, p0_deg, fields, stability_polys, lbx, ubx,
                    options.margin_db, first, hint,
                    options.stability_shift * float(w_range[0] if w_range else omega.min()),
                    reference_log10)
    workers = options.n_jobs if options.n_jobs > 0 else 2
    # a worker builds its own solver and (the first time) starts a process: below
    # three starts a worker that costs more than its starts take
    workers = max(1, min(workers, (len(starts) + options.hops) // 3))
    out = _solve_parallel(data, starts, workers, options.hops, options.seed,
                          options.hop_patience, options.hop_swap)
    unfinished = [i for i, c in enumerate(out) if c.status in _UNFINISHED]
    if first < options.max_iter and unfinished and not any(c.feasible for c in out):
        if progress:
            progress(f"  no start feasible after {first} iterations: {len(unfinished)} "
                     f"unfinished ones go on (up to {options.max_iter} in all)")
        more = _solve_parallel(replace(data, max_iter=options.max_iter - first,
                                       reference_log10=None, give_up=False),
                               [(i, out[i].sign, out[i].x) for i in unfinished], workers, 0,
                               options.seed)
        for c in more:  # (each keeps its start's number and the iterations of both)
            out[c.start] = replace(c, start=out[c.start].start,
                                   iterations=c.iterations + out[c.start].iterations)
    if progress:
        best = _best([out])
        progress(f"  {len(out)} starts solved"
                 + (f", best khf {10 ** best.log10_khf:.6g}" if best else ", none feasible"))
    return out


# statuses of a start that stopped before converging (at its iteration limit, or
# given up as hopeless)
_UNFINISHED = ("Maximum_Iterations_Exceeded", "User_Requested_Stop")


def _solve_parallel(data: _NLPData, starts: list[tuple[int, int, np.ndarray]], workers: int,
                    hops: int, seed: int, patience: int = 0, swap: float = 0.0
                    ) -> list[Candidate]:
    """Every start solved, split into one chunk per worker (joblib), then ``hops``
    basin-hopping rounds in all (and the ``patience``), split over the chunks."""
    n_chunks = max(1, min(len(starts), workers))
    chunks = [starts[c::n_chunks] for c in range(n_chunks)]
    if n_chunks == 1:
        return _solve_batch(data, chunks[0], hops, seed, patience, swap)
    from joblib import Parallel, delayed

    per_chunk = max(0, hops // n_chunks) if hops else 0
    patience_chunk = max(1, patience // n_chunks) if patience else 0
    results = Parallel(n_jobs=n_chunks)(
        delayed(_solve_batch)(data, c, per_chunk, seed + 7919 * i, patience_chunk, swap)
        for i, c in enumerate(chunks))
    return [c for r in results for c in r]


def _best(results: list[list[Candidate]]) -> Candidate | None:
    feas = [c for r in results for c in r if c.feasible]
    return min(feas, key=lambda c: c.log10_khf) if feas else None


def _starts(param: Parametrization, fields: list[BoundField], p0_db: np.ndarray,
            p0_deg: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, n_starts: int,
            rng: np.random.Generator, margin_db: float = 0.05,
            band: tuple[float, float] | None = None,
            plant: tuple[np.ndarray, np.ndarray, int] | None = None,
            screen: int = 8) -> list[np.ndarray]:
    """A heuristic start (roots spread log-evenly across the design band) and the
    best random ones: ``screen``·n random root sets are drawn, each gets its lowest
    stabilizing gain that clears every bound (else its best one), and the sets with
    the best worst-case bound margin are kept. The screen is cheap (no NLP) and
    matters for open-loop unstable plants, where most random sets cannot be
    stabilized by any gain."""
    omega = np.array([f.omega for f in fields])
    sl = param.slices()
    w_min, w_max = band if band else (math.log10(omega.min()), math.log10(omega.max()))
    first = np.zeros(param.n)
    nz = sl["rz"].stop - sl["rz"].start
    npl = sl["rp"].stop - sl["rp"].start
    first[sl["rz"]] = np.linspace(w_min, (w_min + w_max) / 2, nz) if nz else []
    first[sl["rp"]] = np.linspace((w_min + w_max) / 2 + 0.5, w_max + 1.0, npl) if npl else []
    for name, base in (("cz", w_min + 0.3 * (w_max - w_min)), ("cp", w_max + 0.5)):
        idx = np.arange(sl[name].start, sl[name].stop)
        first[idx[0::2]] = base
        first[idx[1::2]] = 0.7
    pool: list[tuple[float, int, np.ndarray]] = []
    heuristic = None
    n_draw = max(1, n_starts) * max(1, screen)
    for k in range(n_draw + 1):
        if k == 0:
            x = first.copy()
        else:
            x = np.zeros(param.n)
            x[1:] = rng.uniform(w_min - 1.0, w_max + 1.0, size=param.n - 1)
            if k % 2 and nz + npl:
                # lead-type draw: the lower real roots become the zeros (phase lead
                # below crossover, as stabilizing an unstable or integrating plant needs)
                real = np.sort(rng.uniform(w_min - 2.0, w_max + 1.5, size=nz + npl))
                x[sl["rz"]] = real[:nz]
                x[sl["rp"]] = real[nz:]
            for name in ("cz", "cp"):
                idx = np.arange(sl[name].start, sl[name].stop)
                x[idx[1::2]] = rng.uniform(0.2, 1.0, size=idx[1::2].size)
        x = np.clip(x, lbx, ubx)
        found = _best_gain(param, x, fields, p0_db, p0_deg, margin_db, plant, with_score=True)
        if found is None:
            continue
        x[0], score = found
        x = np.clip(x, lbx, ubx)
        if k == 0:
            heuristic = x
        else:
            pool.append((score, k, x))
    pool.sort(key=lambda t: (-t[0], t[1]))
    starts = [heuristic] if heuristic is not None else []
    starts += [x for _, _, x in pool[: max(0, n_starts - len(starts))]]
    return starts


def _best_gain(param: Parametrization, x: np.ndarray, fields: list[BoundField],
               p0_db: np.ndarray, p0_deg: np.ndarray, margin_db: float = 0.05,
               plant: tuple[np.ndarray, np.ndarray, int] | None = None,
               with_score: bool = False):
    """log10 k for a start: among gains whose nominal closed loop is stable, the
    lowest that clears every bound, else the one with the best worst margin.
    None if no scanned gain stabilizes the nominal loop."""
    x = x.copy()
    x[0] = 0.0
    g = param.to_zpk(x)
    omega = np.array([f.omega for f in fields])
    gl = g.freqresp(omega)
    mag0 = p0_db + 20 * np.log10(np.abs(gl))
    ph = p0_deg + np.rad2deg(np.unwrap(np.angle(gl)))
    gains = np.arange(-10.0, 16.0, 0.05)
    worst = np.full(gains.size, np.inf)
    for i, f in enumerate(fields):
        worst = np.minimum(worst, f.evaluate(np.full(gains.size, ph[i]), mag0[i] + 20 * gains))
    if plant is not None:
        stable = stable_gains(g, plant, gains)
        worst = np.where(stable, worst, -np.inf)
        if not stable.any():
            return None
    ok = np.flatnonzero(worst >= margin_db)
    i = int(ok[0]) if ok.size else int(np.argmax(worst))
    if with_score:
        return float(gains[i]), float(worst[i])
    return float(gains[i])

