"""The polish: khf minimized with every spec imposed on the sampled closed loops.

The loop-shaping NLP (:mod:`~qftsynth.synthesis.loopshape`) meets the bounds,
an image of the specs on the Nichols chart, discretized in phase and smoothed;
its optimum sits inside the true feasible set. The polish starts there and
imposes each spec on the closed loops themselves, at every (frequency,
template-boundary plant) point, with the Routh conditions hard and an elastic
slack per constraint group. IPOPT solves it by constraint generation: on the
points near their limits first, adding the points its solution breaks.

Takes: Problem, ControllerStructure, a start (a Parametrization vector),
Templates, the stability plants.  Returns: :class:`Polished`.

References
----------
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT).
Wächter, A., Biegler, L. T. (2006). On the implementation of an interior-point
filter line-search algorithm for large-scale nonlinear programming. Math.
Program. 106(1), 25-57.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from ..lti.tf import ZPK
from ..model.problem import ControllerStructure
from .parametrization import Parametrization
from .stability import entry_hint, entry_stable, routh_sx

__all__ = ["PolishOptions", "Polished", "polish_on_samples"]


# MUMPS (IPOPT's linear solver) settings for the polish. IPOPT's default workspace
# of 10x MUMPS's own estimate (1000 %) is allocated at every factorization (MUMPS
# enlarges a short one itself): python benchmarks/bench_polish.py, toolbox_1,
# 16,787 points, 4.76 s -> 2.03 s. Ordering: AMD (0). QAMD (6) was chosen when G's
# parameters were dense columns across every row; with G's response lifted to
# per-frequency variables a row touches a few columns, and AMD solves the same
# programs to the same optima faster (python benchmarks/bench_polish.py
# --synthesis --orderings 0 6 --example toolbox_2: 6.5 against 8.1 s;
# docs/synthesis.md, Speed).
_MUMPS = {"ipopt.mumps_pivot_order": 0, "ipopt.mumps_mem_percent": 50}

_POLISH_PENALTY = 1000.0  # log10 khf per dB of slack: far above every multiplier seen
# a sampled point joins the polish's working set within this of its limit [dB]
_WORKING_DB = 0.5
_WORKING_PER_GROUP = 24
_WORKING_SHARE = 0.4  # a working set above this share of the points: all of them
_GENERATIONS = 12  # then every point
_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_HELD_DB = 1e-7  # a solution's excess within IPOPT's constraint tolerance [dB]


@dataclass(frozen=True)
class PolishOptions:
    """Settings of :func:`polish_on_samples`.

    margin_db : margin below every spec bound [dB].
    tracking_margin_db : room μ kept inside the tracking band on each side [dB],
        at most 5 % of the band's width (the room left to fit a prefilter of
        fixed structure afterwards).
    stability_shift : the closed-loop poles must lie left of −``stability_shift``
        [rad/s] (Routh on the shifted polynomial).
    max_iter, max_iter_total : IPOPT iterations per solve, and over all the solves
        of the constraint generation (None: no total); the work budget, the same
        on any machine.
    max_seconds : wall-time cap [s] (the user's time limit only: a result that
        depends on it depends on the machine's load).
    prune_db, prune_far_db : a sampled point is dropped when, at the start, it lies
        more than ``prune_db`` below its (spec, frequency) group's worst point or
        more than ``prune_far_db`` below its limit, in every group it belongs to
        (the nominal and the ``always`` rows are kept). ``inf`` keeps every point.
    n_jobs : joblib workers for the template boundaries not computed before.
    """

    margin_db: float = 0.01
    tracking_margin_db: float = 0.05
    stability_shift: float = 0.0
    max_iter: int = 300
    max_iter_total: int | None = None
    max_seconds: float = math.inf
    prune_db: float = 3.0
    prune_far_db: float = 6.0
    n_jobs: int = 1


@dataclass(frozen=True)
class Polished:
    """Result of :func:`polish_on_samples`.

    Attributes
    ----------
    zpk : ZPK
        Controller G.
    x : ndarray, shape (n,)
        Its parameter vector.
    log10_khf : float
    status : str
        IPOPT's return status.
    iterations : int
        IPOPT iterations.
    seconds : float
    max_violation_db : float
        Largest elastic slack at the solution [dB] (0: every sampled constraint
        met with its margin).
    n_points : int
        (frequency, plant) points sampled.
    nominal_stable : bool
        Exact check of every stability plant's closed loop.
    prefilter, x_prefilter : ZPK and its DCParametrization vector, when F was
        shaped together with G (else None).
    """

    zpk: ZPK
    x: np.ndarray
    log10_khf: float
    status: str
    iterations: int
    seconds: float
    max_violation_db: float
    n_points: int
    nominal_stable: bool
    prefilter: ZPK | None = None
    x_prefilter: np.ndarray | None = None
    n_working: int = 0  # the sampled points in the last program (constraint generation)
    # the largest excess in units of its row's scale (a tracking band narrower
    # than 1 dB: the band's width; else dB), less 1 % of the row's margin
    max_violation_scaled: float = 0.0

    @property
    def feasible(self) -> bool:
        return self.nominal_stable and self.max_violation_scaled <= 1e-6

    @property
    def converged(self) -> bool:
        """IPOPT ended at a (possibly acceptable) local solution, not stopped short
        (its iteration limit, a failed restoration, the time limit)."""
        return self.status in _SOLVED


def polish_on_samples(problem, structure: ControllerStructure, sign: int, x0: np.ndarray,
                      templates, stability_polys: list[tuple[np.ndarray, np.ndarray, int]],
                      lbx: np.ndarray, ubx: np.ndarray, options: PolishOptions | None = None,
                      *, shape_prefilter: tuple | None = None,
                      always: np.ndarray | None = None,
                      boundary_rows: int | None = None) -> Polished:
    """Minimize khf with every spec imposed on the sampled closed loops themselves.

    The bounds are an image of the specs on the Nichols chart, discretized in
    phase and smoothed for the NLP, so the bound-constrained optimum sits
    inside the true feasible set. Here each spec is imposed directly at every
    (frequency, template-boundary plant) point: with L = P_i·G and u = 1/|L|,
    |T|² = 1/(1 + 2u cos∠L + u²), |S| = u|T|, |PS| = |P||S|, |GS| = |G||S|
    (in dB, smooth in G's log-scaled roots); by the maximum principle the
    extremes over a template lie on its boundary. Tracking is imposed as the
    spread condition with a free prefilter magnitude f_j per frequency:
    lower + μ ≤ f_j + |T_i| ≤ upper − μ [dB] for every plant, μ =
    ``options.tracking_margin_db`` but at most 5 % of the band's width (the
    room left to fit a prefilter of fixed structure afterwards). With
    ``shape_prefilter`` the f_j are instead |F(jω_j)| of a prefilter whose
    parameters are variables too, so that tracking itself is imposed. Every
    constraint group (one spec at one frequency) has an elastic slack (exact
    penalty); the Routh conditions stay hard. A start that does not meet a
    margin keeps the margin it has, down to a fifth of it.

    The steps: the sampled points (:func:`_sample_points`), the program's
    symbols and spec rows (:class:`_Program`), the start, the points that can
    bind (:func:`_pruned`), the margins the start keeps (:func:`_relaxed`),
    IPOPT by constraint generation (:func:`_generate`), the result.

    Parameters
    ----------
    problem : Problem
    structure : ControllerStructure
    sign : int, ±1
    x0 : ndarray, shape (n,)
        Start (a :class:`Parametrization` vector, e.g. a bound-constrained solution).
    templates : Templates
        Plant responses at the frequencies to constrain.
    stability_polys : list of (num, den, cancel)
        Plants whose closed loop must be stable (Routh, hard).
    lbx, ubx : ndarray, shape (n,)
    options : PolishOptions, optional
        Margins, the stability shift, the iteration and time budgets, the
        pruning and the workers.
    shape_prefilter : (DCParametrization, xf0, lbf, ubf), optional
        Shape F of this parametrization together with G, from ``xf0`` within
        [lbf, ubf] (the result's ``prefilter``).
    always : ndarray of int, optional
        Template rows sampled at every frequency, on the boundary or not (the
        plants a dense check found: the sampled boundary is a polygon through
        template points, and a worst plant just inside it would stay unsampled).
    boundary_rows : int, optional
        The template's boundary is taken over its first ``boundary_rows`` rows (the
        grid), and every later row (plants a dense check added) is sampled at every
        frequency: the boundary of the grid is then the same from round to round,
        and remembered (a row added to the template changed every frequency's
        boundary, 15 ms each, a second of toolbox-1's polish rounds).

    Returns
    -------
    Polished
    """
    opts = PolishOptions() if options is None else options
    t_start = time.perf_counter()
    param = Parametrization(structure, int(sign))
    samples = _sample_points(templates, always, boundary_rows, opts.n_jobs)
    prog = _Program(problem, param, templates, shape_prefilter, opts)
    rows = prog.rows(samples)
    routh = prog.routh(stability_polys, x0, opts.stability_shift)
    start = prog.start(rows, samples, x0, lbx, ubx)
    samples, rows = _pruned(prog, samples, rows, start, opts)
    rows = _relaxed(prog, rows, start)
    x, f, status, iterations, working = _generate(prog, samples, rows, routh, start, opts,
                                                  t_start)
    e_end = prog.excess(rows, x, f)
    viol = _group_max(rows, e_end)
    # feasible: every row within 10⁻⁶ of its limit (in its scale), or within 1 % of
    # its margin (IPOPT stops with constraint violations up to its tolerance, which
    # on a 10⁻⁵ dB band's rows exceeds 10⁻⁶; the margin still holds the spec)
    viol_scaled = _group_max(rows, e_end / rows.scale - np.maximum(
        0.0, 0.01 * rows.margin / rows.scale - 1e-6))
    zpk = param.to_zpk(x)
    stable = all(entry_stable(zpk, e) for e in stability_polys)
    shaped = prog.shape_prefilter
    return Polished(zpk=zpk, x=x, log10_khf=float(x[0]), status=status,
                    prefilter=shaped[0].to_zpk(f) if shaped else None,
                    x_prefilter=f if shaped else None,
                    iterations=iterations, seconds=time.perf_counter() - t_start,
                    max_violation_db=float(max(0.0, viol.max())) if viol.size else 0.0,
                    n_points=samples.size, nominal_stable=stable,
                    n_working=int(working.sum()),
                    max_violation_scaled=float(max(0.0, viol_scaled.max())) if viol.size
                    else 0.0)


@dataclass(frozen=True)
class _Samples:
    """The sampled points, each entry shape (n_points,): the frequency's index
    ``cols`` into the templates' ω, the plant's response ``p_db`` [dB] and
    ``p_rad`` [rad], its template row ``rows``, and ``pinned``: kept by every
    program however far inside the bounds it starts (the nominal, the ``always``
    rows)."""

    cols: np.ndarray
    p_db: np.ndarray
    p_rad: np.ndarray
    rows: np.ndarray
    pinned: np.ndarray

    @property
    def size(self) -> int:
        return int(self.cols.size)

    def subset(self, keep: np.ndarray) -> _Samples:
        """The points ``keep`` selects (a mask or indices)."""
        return _Samples(self.cols[keep], self.p_db[keep], self.p_rad[keep], self.rows[keep],
                        self.pinned[keep])


def _sample_points(templates, always: np.ndarray | None, boundary_rows: int | None,
                   n_jobs: int) -> _Samples:
    """Template-boundary plants (and the nominal, the ``always`` rows and the rows
    past ``boundary_rows``) at every frequency."""
    omega = templates.omega
    n_w = omega.size
    cols, p_db, p_rad, pinned, plant_rows = [], [], [], [], []
    # rows every program keeps, however far inside the bounds they start
    pinned_rows = np.append(np.zeros(0, int) if always is None else np.asarray(always, int),
                            templates.nominal_index)
    n_rows = templates.response.shape[0]
    later = np.zeros(0, int) if boundary_rows is None else \
        np.arange(min(boundary_rows, n_rows), n_rows)
    edge = _boundaries([templates.response[:, j] if boundary_rows is None
                        else templates.response[:boundary_rows, j] for j in range(n_w)], n_jobs)
    for j in range(n_w):
        resp = templates.response[:, j]
        idx = np.union1d(np.union1d(edge[j], later), [templates.nominal_index])
        if always is not None and len(always):
            idx = np.union1d(idx, np.asarray(always, int))
        cols.append(np.full(idx.size, j))
        plant_rows.append(idx)
        p_db.append(20.0 * np.log10(np.abs(resp[idx])))
        p_rad.append(np.angle(resp[idx]))
        pinned.append(np.isin(idx, pinned_rows))
    return _Samples(np.concatenate(cols), np.concatenate(p_db), np.concatenate(p_rad),
                    np.concatenate(plant_rows), np.concatenate(pinned))


@dataclass(frozen=True)
class _Rows:
    """The spec rows at a set of sampled points, one a (spec side, point), each
    array shape (n_rows,): the excess expression ``expr`` (casadi, in G's lifted
    response and the prefilter's variables), each row's ``limit`` [dB], ``group``
    (one spec side at one frequency, ``n_groups`` of them), ``margin`` [dB],
    ``point`` (its index into the points) and ``scale`` (its unit: a tracking
    band narrower than 1 dB, the band's width; else 1 dB). ``excess_fun``
    evaluates ``expr``, ``t_fun`` |T| [dB] at every point."""

    expr: object
    limit: np.ndarray
    group: np.ndarray
    margin: np.ndarray
    point: np.ndarray
    n_groups: int
    excess_fun: object
    t_fun: object
    scale: np.ndarray


@dataclass(frozen=True)
class _Start:
    """Where the program starts and its box: G's parameters ``x`` in [lbx, ubx], the
    prefilter's (F's parameters, or the free magnitudes [dB]) ``f`` in [f_lo, f_hi]."""

    x: np.ndarray
    f: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    f_lo: np.ndarray
    f_hi: np.ndarray


def _group_max(rows: _Rows, e: np.ndarray) -> np.ndarray:
    """Each group's largest entry of ``e`` (one a row), at least 0."""
    out = np.zeros(rows.n_groups)
    np.maximum.at(out, rows.group, e)
    return out


class _Program:
    """The symbols of one polish and its spec rows at any set of points.

    ``x``: G's parameters; ``f``: F's parameters (``shape_prefilter``) or the free
    prefilter magnitude [dB] of each tracking frequency, ``f_mag`` the magnitudes
    either way; ``gdb_w``, ``gdeg_w``: G's magnitude [dB] and phase [deg] at each
    frequency, variables of their own tied to x by equality constraints (lifting:
    a point's rows then touch only its frequency's two, and IPOPT's KKT system
    stays block-sparse; G's parameters would otherwise be dense columns across
    every row). ``g_fun``: x → G's response at every frequency.
    """

    def __init__(self, problem, param: Parametrization, templates,
                 shape_prefilter: tuple | None, opts: PolishOptions):
        import casadi as ca

        self.problem, self.param, self.opts = problem, param, opts
        n = param.n
        omega = self.omega = templates.omega
        n_w = self.n_w = omega.size
        xs = ca.SX.sym("x", n)
        g_db, g_deg = param.loop_sx(xs, omega, np.zeros(n_w), np.zeros(n_w))
        self.g_fun = ca.Function("g", [xs], [ca.vertcat(*g_db), ca.vertcat(*g_deg)])
        # general and margins specs: (A, B, C, D) of every template plant (the sampled
        # points are the boundary of the template in P: for terms that depend on the
        # parameters otherwise, a heuristic the dense check corrects)
        self.general_terms = {sp.name: sp.terms.at(problem.plant, templates.parameters, omega,
                                                   templates.response)
                              for sp in problem.specs if sp.is_general}
        tracking = problem.tracking_spec
        self.track_w = tracking.active(omega) if tracking is not None else np.zeros(n_w, bool)
        # frequency → its free prefilter magnitude
        self.track_index = np.cumsum(self.track_w) - 1
        n_f = self.n_f = int(self.track_w.sum())
        self.x = ca.MX.sym("x", n)
        if shape_prefilter is not None and n_f:
            f_param = shape_prefilter[0]
            xfs = ca.SX.sym("xf", f_param.n)
            f_fun = ca.Function("fdb", [xfs],
                                [ca.vertcat(*f_param.mag_db_sx(xfs, omega[self.track_w]))])
            self.f = ca.MX.sym("xf", f_param.n)
            self.f_mag = f_fun(self.f)
        else:
            shape_prefilter = None
            self.f = ca.MX.sym("f", n_f)  # free prefilter magnitude per tracking frequency [dB]
            self.f_mag = self.f
        self.shape_prefilter = shape_prefilter
        self.gdb_w, self.gdeg_w = ca.MX.sym("gdb", n_w), ca.MX.sym("gdeg", n_w)

    def rows(self, samples: _Samples) -> _Rows:
        """Every spec's excess expression at the points, each row's limit, group (one
        spec side at one frequency), margin, point and scale."""
        import casadi as ca

        problem, omega, n_w, n_f = self.problem, self.omega, self.n_w, self.n_f
        margin_db = self.opts.margin_db
        cols, p_db, p_rad, prow = samples.cols, samples.p_db, samples.p_rad, samples.rows
        n_points = cols.size
        to_points = ca.DM(ca.Sparsity.triplet(n_points, n_w, list(range(n_points)),
                                              cols.tolist()), 1.0)
        gdb_pt = ca.mtimes(to_points, self.gdb_w)
        m = gdb_pt + ca.DM(p_db)
        th = ca.mtimes(to_points, self.gdeg_w) * (math.pi / 180.0) + ca.DM(p_rad)
        u = 10.0 ** (-m / 20.0)
        t_db = -10.0 * ca.log10(1.0 + 2.0 * u * ca.cos(th) + u * u)  # |T| at every point
        exprs, limits, groups, margins, points, scales = [], [], [], [], [], []
        n_groups = 0
        for spec in problem.specs:
            act = spec.active(omega)
            if spec.kind == "tracking":
                sel = np.flatnonzero(act[cols])
                f_pt = ca.mtimes(ca.DM(ca.Sparsity.triplet(
                    sel.size, max(n_f, 1), list(range(sel.size)),
                    self.track_index[cols[sel]].tolist()), 1.0), self.f_mag) if n_f else 0.0
                t_sel = t_db[sel.tolist()]
                up_db = 20.0 * np.log10(spec.upper_mag(omega))
                lo_db = 20.0 * np.log10(spec.lower_mag(omega))
                # the room never takes more than 10 % of the band (it closes at DC)
                room = np.minimum(self.opts.tracking_margin_db,
                                  0.05 * np.maximum(up_db - lo_db, 0.0))
                # (a start without the room keeps the room it has, like any margin)
                # a band narrower than 1 dB: its rows in units of its width (IPOPT's
                # tolerances and the slack's price are per unit; 10⁻⁵ dB bands far
                # below crossover would otherwise sit inside them)
                width = np.clip(up_db - lo_db, 1e-9, 1.0)
                sides = ((t_sel + f_pt, up_db - room, room, width),
                         (-(t_sel + f_pt), -lo_db - room, room, width))
            elif spec.is_general:
                sel = np.flatnonzero(act[cols])
                e = _general_db(ca, self.general_terms[spec.name], prow[sel], cols[sel],
                                gdb_pt[sel.tolist()], th[sel.tolist()] - ca.DM(p_rad[sel]))
                sides = ((e, 20.0 * np.log10(spec.upper_mag(omega)) - margin_db,
                          np.full(n_w, margin_db), np.ones(n_w)),)
            else:
                sel = np.flatnonzero(act[cols])
                e = {"stability": t_db, "output_disturbance": t_db - m,
                     "input_disturbance": t_db - m + ca.DM(p_db),
                     "control_effort": t_db - m + gdb_pt}[spec.kind]
                sides = ((e[sel.tolist()], 20.0 * np.log10(spec.upper_mag(omega)) - margin_db,
                          np.full(n_w, margin_db), np.ones(n_w)),)
            group_of_freq = np.cumsum(act) - 1
            for e, limit_w, margin_w, scale_w in sides:
                exprs.append(e)
                limits.append(limit_w[cols[sel]])
                scales.append(scale_w[cols[sel]])
                margins.append(np.broadcast_to(margin_w, (n_w,))[cols[sel]])
                groups.append(group_of_freq[cols[sel]] + n_groups)
                points.append(sel)
                n_groups += int(act.sum())

        def cat(parts, kind=float):
            return np.concatenate(parts).astype(kind) if parts else np.zeros(0, kind)

        expr = ca.vertcat(*exprs)
        return _Rows(expr, cat(limits), cat(groups, int), cat(margins), cat(points, int),
                     n_groups, ca.Function("excess", [self.gdb_w, self.gdeg_w, self.f], [expr]),
                     ca.Function("t", [self.gdb_w, self.gdeg_w], [t_db]), cat(scales))

    def routh(self, stability_polys: list, x0: np.ndarray, shift: float):
        """The Routh rows of every stability plant's closed loop (each > 0, hard), in
        ``x``; each plant's rows scaled at the start ``x0``."""
        import casadi as ca

        param = self.param
        hint = [entry_hint(param.to_zpk(x0), e) for e in stability_polys]
        xs_r = ca.SX.sym("xr", param.n)
        rows = routh_sx(param, xs_r, float(param.sign), stability_polys, shift, hint)
        return ca.Function("routh", [xs_r], [ca.vertcat(*rows) if rows
                                             else ca.SX(0, 1)])(self.x)

    def excess(self, rows: _Rows, x: np.ndarray, f: np.ndarray) -> np.ndarray:
        """Each row's excess over its limit at (x, f) [its scale's dB]."""
        return np.asarray(rows.excess_fun(*self.g_fun(x), f)).reshape(-1) - rows.limit

    def start(self, rows: _Rows, samples: _Samples, x0: np.ndarray, lbx: np.ndarray,
              ubx: np.ndarray) -> _Start:
        """x0 just inside its box, and the prefilter's start: F's given one, or each
        free magnitude in the middle of its admissible interval at x0."""
        # a start on a bound (a zero at the top of its range, ζ at its least) moves just
        # inside: the barrier's pull off a bound it sits on would throw the iterate out
        # of the start's basin
        inset = 1e-4 * (np.asarray(ubx, float) - np.asarray(lbx, float))
        x_cur = np.clip(np.asarray(x0, float), lbx + inset, ubx - inset)
        f_cur = np.zeros(self.n_f)
        f_lo, f_hi = np.full(self.n_f, -400.0), np.full(self.n_f, 400.0)
        if self.shape_prefilter is not None:
            _, xf0, lbf, ubf = self.shape_prefilter
            f_cur, f_lo, f_hi = np.asarray(xf0, float), np.asarray(lbf, float), \
                np.asarray(ubf, float)
        elif self.n_f:
            # start each prefilter magnitude in the middle of its admissible interval
            tracking = self.problem.tracking_spec
            t0 = np.asarray(rows.t_fun(*self.g_fun(x_cur))).reshape(-1)
            w_t = np.flatnonzero(self.track_w)
            up = 20.0 * np.log10(tracking.upper_mag(self.omega[w_t]))
            lo = 20.0 * np.log10(tracking.lower_mag(self.omega[w_t]))
            for k, j in enumerate(w_t):
                tj = t0[samples.cols == j]
                f_cur[k] = 0.5 * ((up[k] - tj.max()) + (lo[k] - tj.min()))
        return _Start(x_cur, f_cur, lbx, ubx, f_lo, f_hi)

    def f_free(self, start: _Start) -> bool:
        """F's parameters are free (lbf = ubf fixes F: the program is then G's alone)."""
        return self.shape_prefilter is not None and bool(np.any(start.f_lo < start.f_hi))


def _pruned(prog: _Program, samples: _Samples, rows: _Rows, start: _Start,
            opts: PolishOptions) -> tuple[_Samples, _Rows]:
    """The points that can bind, and their rows.

    Kept: within ``prune_db`` of their group's worst and at most ``prune_far_db``
    below the limit at the start, and the pinned ones (the nominal, the plants a
    dense check found). The dense refinement samples again whatever binds later.
    (A template boundary of 1,000 plants has some 500 points per frequency; most
    lie far inside every bound.)"""
    e0 = prog.excess(rows, start.x, start.f)
    worst = np.full(rows.n_groups, -np.inf)
    np.maximum.at(worst, rows.group, e0)
    near = e0 >= np.maximum(worst[rows.group] - opts.prune_db, -opts.prune_far_db)
    keep = samples.pinned.copy()
    keep[rows.point[near]] = True
    if keep.all():
        return samples, rows
    samples = samples.subset(keep)
    return samples, prog.rows(samples)


def _relaxed(prog: _Program, rows: _Rows, start: _Start) -> _Rows:
    """The rows with the limits the start keeps.

    A group the start violates keeps only the margin the start leaves it, but at
    least a fifth of its margin: the start is then (nearly) feasible, which keeps
    IPOPT's small-barrier warm start in its basin, and a solution on the relaxed
    limit (within IPOPT's constraint tolerance) still holds the spec strictly."""
    give_group = np.clip(_group_max(rows, prog.excess(rows, start.x, start.f)), 0.0, None)
    give = np.minimum(give_group[rows.group], 0.8 * rows.margin)
    return replace(rows, limit=rows.limit + give)


def _ipopt_options(max_iter: int, f_free: bool) -> dict:
    """IPOPT's settings for the polish: a warm start kept in its basin."""
    return {
        "ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
        "ipopt.max_iter": max_iter,
        # quasi-Newton (with F) converges slowly at the end: stop at 1e-4 in
        # log10 khf (0.002 dB), far below what the dense refinement then moves
        "ipopt.tol": 1e-6 if f_free else 1e-8,
        "ipopt.acceptable_tol": 1e-4 if f_free else 1e-6,
        # 15 iterations within the acceptable tolerance before IPOPT stops there
        # (with 5, the joint G and F polish of horowitz_sidi_dcmotor stopped at
        # 91.87 dB for seed 2 while seeds 0 and 1 went on to 91.43 dB; with 15
        # seed 2 reaches 91.43 dB too)
        "ipopt.acceptable_iter": 15,
        # a warm start: a small fixed barrier keeps IPOPT in the start's basin
        # (the adaptive barrier first pushes the iterate away from the active
        # constraints and often lands in a worse local optimum)
        "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-5,
        # keep the start where it is (IPOPT's default push off the bounds moves
        # a root at its range limit by 1 %, which can break a margin at once)
        "ipopt.bound_push": 1e-9, "ipopt.bound_frac": 1e-9,
        # with F's roots in the program the exact Hessian is far from convex
        # and IPOPT regularizes it into tiny steps; quasi-Newton does not stall
        "ipopt.hessian_approximation": "limited-memory" if f_free else "exact",
        **_MUMPS}


def _first_working(prog: _Program, samples: _Samples, rows: _Rows, start: _Start
                   ) -> np.ndarray:
    """The points of the first program (a mask): each group's worst points (at most
    _WORKING_PER_GROUP) within _WORKING_DB of their limit or of the group's worst at
    the start, and the pinned ones; every point when that is most of them."""
    e0 = prog.excess(rows, start.x, start.f)
    worst = _group_max(rows, e0)[rows.group]
    near = (e0 >= -_WORKING_DB) | (e0 >= worst - _WORKING_DB)
    # at most _WORKING_PER_GROUP of each group's, its worst first: where the
    # template's responses lie within _WORKING_DB of each other (|T| ≈ 1 below
    # crossover) or along a full band, every point is near and most are redundant
    working = samples.pinned.copy()
    working[rows.point[near & (_rank_in_group(e0, rows.group) < _WORKING_PER_GROUP)]] = True
    if working.sum() > _WORKING_SHARE * samples.size:
        working[:] = True  # most points bind: one program on them all
    return working


def _generate(prog: _Program, samples: _Samples, rows: _Rows, routh, start: _Start,
              opts: PolishOptions, t_start: float
              ) -> tuple[np.ndarray, np.ndarray, str, int, np.ndarray]:
    """Constraint generation: (x, f, IPOPT's last status, iterations in all, the last
    working set).

    IPOPT's time goes into factorizing its KKT system, whose size grows with the
    rows (the function evaluations are a small part of an iteration), and most
    points never bind. The program is solved on the working set
    (:func:`_first_working`); while its solution breaks points left out, each
    group's worst of those within _WORKING_DB join (at most _WORKING_PER_GROUP)
    and it goes on from there, until the solution holds on every sampled point
    (bench_polish.py --synthesis). A solve that does not converge, or
    _GENERATIONS of them, start again from the start on every point."""
    import casadi as ca

    slack = ca.MX.sym("slack", rows.n_groups)
    ipopt = _ipopt_options(opts.max_iter, prog.f_free(start))
    working = _first_working(prog, samples, rows, start)
    iterations, status, generation = 0, "unknown", 0
    x_try, f_try = start.x, start.f
    # a row is (group, point): its key, to find a working row's limit
    row_key = rows.group.astype(np.int64) * samples.size + rows.point
    row_order = np.argsort(row_key)
    while True:
        sub = np.flatnonzero(working)
        w_rows = prog.rows(samples.subset(sub))
        # the rows of the working points, in their own order: their limits
        w_key = w_rows.group.astype(np.int64) * samples.size + sub[w_rows.point]
        picked = row_order[np.searchsorted(row_key, w_key, sorter=row_order)]
        iter_left = opts.max_iter if opts.max_iter_total is None else \
            max(1, min(opts.max_iter, opts.max_iter_total - iterations))
        x_try, f_try, iters, status = _solve(
            prog, rows, w_rows, picked, routh, slack, start, x_try, f_try,
            {**ipopt, "ipopt.max_iter": iter_left},
            lambda: opts.max_seconds - (time.perf_counter() - t_start))
        iterations += iters
        e = prog.excess(rows, x_try, f_try)
        out = ~working[rows.point]
        # (a solution that holds on every point is optimal on them all: the points
        # left out do not bind)
        if not np.any(out & (e > _HELD_DB * rows.scale)) or \
                time.perf_counter() - t_start > opts.max_seconds or \
                (opts.max_iter_total is not None and iterations >= opts.max_iter_total):
            return x_try, f_try, status, iterations, working
        generation += 1
        if status not in _SOLVED or generation >= _GENERATIONS:
            # the points left out let the iterates wander off where IPOPT does not
            # converge: the program on every point, from the start
            working[:] = True
            x_try, f_try = start.x, start.f
            continue
        # each group's worst points left out join (at most _WORKING_PER_GROUP), and
        # the program goes on from its solution
        ej = np.where(out, e, -np.inf)
        join = out & (e >= -_WORKING_DB) & \
            (_rank_in_group(ej, rows.group) < _WORKING_PER_GROUP)
        working[rows.point[join]] = True


def _solve(prog: _Program, rows: _Rows, w_rows: _Rows, picked: np.ndarray, routh, slack,
           start: _Start, x_try: np.ndarray, f_try: np.ndarray, ipopt: dict,
           seconds_left: Callable[[], float]) -> tuple[np.ndarray, np.ndarray, int, str]:
    """One IPOPT solve of the program on the working points (their rows ``w_rows``,
    ``picked``: their indices among ``rows``) from (x_try, f_try), within the
    ``seconds_left()`` when it is finite: (x, f, iterations, status)."""
    import casadi as ca

    x, f, n_w, n = prog.x, prog.f, prog.n_w, prog.param.n
    pick = ca.DM(ca.Sparsity.triplet(picked.size, rows.n_groups, list(range(picked.size)),
                                     w_rows.group.tolist()), 1.0)
    g_db_x, g_deg_x = prog.g_fun(x)
    n_routh = routh.shape[0]
    g_all = ca.vertcat(w_rows.expr * ca.DM(1.0 / rows.scale[picked]) - ca.mtimes(pick, slack),
                       routh, prog.gdb_w - g_db_x, prog.gdeg_w - g_deg_x)
    ubg = np.concatenate([rows.limit[picked] / rows.scale[picked], np.full(n_routh, np.inf),
                          np.zeros(2 * n_w)])
    lbg = np.concatenate([np.full(picked.size, -np.inf), np.zeros(n_routh + 2 * n_w)])
    nlp = {"x": ca.vertcat(x, prog.gdb_w, prog.gdeg_w, f, slack),
           "f": x[0] + _POLISH_PENALTY * ca.sum1(slack), "g": g_all}
    left = seconds_left()
    solver = ca.nlpsol("polish", "ipopt", nlp, {
        **ipopt, **({"ipopt.max_wall_time": max(1.0, float(left))} if math.isfinite(left) else {})})
    # slacks start at each group's violation (a feasible start for IPOPT)
    s0 = _group_max(rows, prog.excess(rows, x_try, f_try) / rows.scale) + 1e-4
    y0 = np.concatenate([np.asarray(v).reshape(-1) for v in prog.g_fun(x_try)])
    free = np.full(2 * n_w, np.inf)
    res = solver(x0=np.concatenate([x_try, y0, f_try, s0]),
                 lbx=np.concatenate([start.lbx, -free, start.f_lo, np.zeros(rows.n_groups)]),
                 ubx=np.concatenate([start.ubx, free, start.f_hi,
                                     np.full(rows.n_groups, np.inf)]),
                 lbg=lbg, ubg=ubg)
    stats = solver.stats()
    sol = np.asarray(res["x"]).reshape(-1)
    x_new = np.clip(sol[:n], start.lbx, start.ubx)
    f_new = np.clip(sol[n + 2 * n_w:n + 2 * n_w + start.f.size], start.f_lo, start.f_hi)
    return x_new, f_new, int(stats.get("iter_count", 0)), \
        str(stats.get("return_status", "unknown"))



_BOUNDARY_CACHE: dict[bytes, np.ndarray] = {}


def _general_db(ca, terms: tuple[np.ndarray, ...], rows: np.ndarray, cols: np.ndarray,
                g_db, g_rad):
    """20·log10 |(A + B·G)/(C + D·G)| at sampled points as a casadi expression: the
    terms (each (n_plants, n_freq) complex) at (rows, cols), G of magnitude ``g_db``
    [dB] and phase ``g_rad`` [rad] (casadi column vectors, one entry a point)."""
    g = 10.0 ** (g_db / 20.0)
    g_re, g_im = g * ca.cos(g_rad), g * ca.sin(g_rad)
    a_, b_, c_, d_ = (t[rows, cols] for t in terms)

    def abs2(x, y):
        re = ca.DM(x.real) + ca.DM(y.real) * g_re - ca.DM(y.imag) * g_im
        im = ca.DM(x.imag) + ca.DM(y.real) * g_im + ca.DM(y.imag) * g_re
        return re * re + im * im + 1e-300  # (a zero numerator: -3000 dB, not -inf)

    return 10.0 * ca.log10(abs2(a_, b_)) - 10.0 * ca.log10(abs2(c_, d_))


def _boundaries(columns: list[np.ndarray], n_jobs: int = 1) -> list[np.ndarray]:
    """:func:`~qftsynth.qft.boundary.template_boundary` of each frequency's responses, remembered by
    their digest: the polish's rounds sample the same frequencies again (6 ms each
    on toolbox-1's 1,000-plant templates, 110 frequencies in its first round). The
    ones not remembered are computed on ``n_jobs`` joblib workers when there are
    more than _PARALLEL_BOUNDARIES of them."""
    import hashlib

    from joblib import Parallel, delayed

    from ..qft.boundary import template_boundary

    keys = [hashlib.blake2b(np.ascontiguousarray(c).tobytes(), digest_size=16).digest()
            for c in columns]
    missing = [k for k, key in enumerate(keys) if key not in _BOUNDARY_CACHE]
    if len(_BOUNDARY_CACHE) + len(missing) > 20000:
        _BOUNDARY_CACHE.clear()
        missing = list(range(len(columns)))
    if n_jobs != 1 and len(missing) > _PARALLEL_BOUNDARIES:
        found = Parallel(n_jobs=n_jobs)(delayed(template_boundary)(columns[k])
                                        for k in missing)
    else:
        found = [template_boundary(columns[k]) for k in missing]
    for k, b in zip(missing, found, strict=True):
        _BOUNDARY_CACHE[keys[k]] = b
    return [_BOUNDARY_CACHE[key] for key in keys]


# more boundaries to compute than this go to the joblib workers
_PARALLEL_BOUNDARIES = 16


def _rank_in_group(values: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Each entry's rank within its group, the largest value first (0)."""
    order = np.lexsort((-values, group))
    starts = np.r_[0, np.flatnonzero(np.diff(group[order])) + 1]
    rank = np.empty(order.size, int)
    rank[order] = np.arange(order.size) - np.repeat(starts, np.diff(np.r_[starts, order.size]))
    return rank
