"""The multi-loop certificate (CONTRACT §8): a design checked on the multi-loop
closed loop itself, never on the equivalent plants a sequential design uses.

* every selected entry of every spec's closed-loop matrix (S, T, S·P, G·S, T·F,
  or a cascade's outer-output quantities and per-loop |L/(1 + L)|) against its
  bound, on the dense check grid for the dense plant set (the SISO check's
  samples), with the worst excess [dB], where and at which plant;
* closed-loop stability of every verified plant from the eigenvalues of the
  multi-loop closed-loop state matrix (:mod:`qftsynth.analysis.mimoloop`);
* each loop's L_i with the other loops closed and the step responses of every
  output to every reference and disturbance, for the report's figures;
* the search over the parameter box (:mod:`qftsynth.analysis.mlworstcase`).

Takes: MultiLoopProblem and MultiDesign.  Returns: :class:`MultiLoopReport`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..errors import SpecError
from ..lti.steps import step_batch_ss
from ..model.design import MultiDesign
from ..model.multiloop import LoopSpec, MultiLoopProblem
from ..model.precompensator import precompensated, precompensator_note
from .certificate import BoxSearchOptions, SpecCheck
from .check import check_plants, resonance_frequencies
from .mimoloop import (
    closed_loop_matrices,
    closed_loop_poles,
    closed_loops,
    controller_responses,
    entry_ratio,
    loop_transfers,
    multiloop_stability,
    prefilter_responses,
    prefilter_system,
    signal_names,
    spec_matrices,
    with_prefilter,
)
from .mlcertificate import EntryRef, LoopCurves, MultiLoopReport, StepMatrix
from .mlsteps import multiloop_step_checks
from .mlworstcase import search_multiloop_box

__all__ = ["verify_multiloop", "with_time_responses", "check_design", "multiloop_steps",
           "step_window"]

# plant-frequency pairs per chunk of the sweep (each pair an n × n solve)
_PAIRS = 200_000


def verify_multiloop(problem: MultiLoopProblem, design: MultiDesign, *,
                     omega: np.ndarray | None = None, values: np.ndarray | None = None,
                     time_domain: bool = True, keep_curves: int = 40,
                     box_search: bool | None = None,
                     box_options: BoxSearchOptions | None = None) -> MultiLoopReport:
    """Verify a multi-loop design on the dense grid, the dense plant set and (by
    default) the parameter box.

    Parameters
    ----------
    problem : MultiLoopProblem
    design : MultiDesign
        One proper controller per loop; prefilters (one per tracked loop) optional:
        tracking is then checked with F = 1.
    omega : ndarray, optional
        Check frequencies [rad/s]; default ``problem.check_omega`` ∪ the design
        frequencies.
    values : ndarray, shape (n, n_parameters), optional
        Plant parameter rows; default the SISO check's verification samples (a
        grid, seeded random samples and the nominal).
    time_domain : bool
        Simulate the step responses for the figures (not part of ``certified``).
    keep_curves : int
        Plants whose curves are kept for the figures.
    box_search : bool, optional
        Search the parameter box for the worst case of every row and of
        stability (default: True unless ``values`` is given).
    box_options : BoxSearchOptions, optional

    Returns
    -------
    MultiLoopReport
    """
    problem, design = precompensated(problem, design)
    check_design(problem, design)
    if box_search is None:
        box_search = values is None
    values, nominal_index, sampling = check_plants(problem, values)
    notes = [precompensator_note(problem)] if precompensator_note(problem) else []
    if design.prefilters is None and problem.has_tracking:
        notes.append("no prefilter given: tracking checked with F = 1")
    poles = closed_loop_poles(problem, design, values)
    stability = multiloop_stability(problem, design, values, poles)
    if omega is None:
        omega = np.union1d(problem.check_omega, problem.design_omega)
        extra = resonance_frequencies(poles[0], omega.max())
        if extra.size:
            omega = np.union1d(omega, extra)
            notes.append(f"{extra.size} frequencies above the check grid added at lightly "
                         "damped closed-loop poles (their resonance peaks)")
    omega = np.asarray(omega, dtype=float)
    sweep = _Sweep(problem, design, values, nominal_index, omega, keep_curves)
    checks = tuple(_entry_check(problem, sweep, k, values, omega)
                   for k in range(len(sweep.refs)))
    steps, slow = _time_responses(problem, design, values, stability.unstable_indices,
                                  sweep.curve_rows) if time_domain else (None, None)
    step_checks, step_notes = multiloop_step_checks(
        problem, design, values, box_search=bool(box_search),
        tolerance_db=problem.verification.tolerance_db)
    notes += step_notes
    certified = all(c.passed for c in (*checks, *step_checks) if c.counts) and \
        stability.stable
    report = MultiLoopReport(
        problem=problem.name, design=design.name, certified=certified, checks=checks,
        refs=tuple(sweep.refs), omega=omega, parameters=values, names=problem.plant.names,
        nominal_index=nominal_index, sampling=sampling, stability=stability,
        envelopes=sweep.envelopes(problem, omega), curves=sweep.curve_dict(),
        curve_rows=np.asarray(sweep.curve_rows), loops=sweep.loop_curves(),
        steps=steps, khf_db=tuple(design.khf_db), loop_labels=problem.loop_labels,
        notes=tuple(notes), matrix_envelopes=sweep.matrix_envelopes(),
        disturbance_steps=slow, step_checks=step_checks)
    if not box_search:
        return report
    box = search_multiloop_box(problem, design, report, options=box_options)
    return replace(report, box=box, certified=report.certified and box.held)


def with_time_responses(problem: MultiLoopProblem, design: MultiDesign,
                        report: MultiLoopReport) -> MultiLoopReport:
    """``report`` (of :func:`verify_multiloop` with ``time_domain=False``) with the step
    responses for the figures added, as ``time_domain=True`` would have simulated them:
    the verdict is the same, and nothing else is computed again."""
    if report.steps is not None:
        return report
    problem, design = precompensated(problem, design)
    steps, slow = _time_responses(problem, design, report.parameters,
                                  report.stability.unstable_indices, report.curve_rows)
    return replace(report, steps=steps, disturbance_steps=slow)


def _time_responses(problem: MultiLoopProblem, design: MultiDesign, values: np.ndarray,
                    unstable_indices: np.ndarray, curve_rows) -> tuple:
    """(steps, slow steps or None) of the kept stable plants."""
    unstable = set(np.asarray(unstable_indices).tolist())
    stable = np.array([r for r in curve_rows if r not in unstable], dtype=int)
    fast, long = step_window(problem, design, values[stable]) if stable.size else (0, 0)
    steps = multiloop_steps(problem, design, values, stable, fast)
    slow = multiloop_steps(problem, design, values, stable, long) if long > fast * 1.5 \
        else None
    return steps, slow


def check_design(problem: MultiLoopProblem, design: MultiDesign) -> None:
    """SpecError unless ``design`` fits ``problem``: a proper controller per loop and a
    prefilter per tracked loop (or none)."""
    n = problem.n_loops
    if not isinstance(design, MultiDesign):
        raise SpecError(f"problem '{problem.name}' is multi-loop: its design lists "
                        f"'controllers' ({n}), not one 'controller'", key="controllers")
    if len(design.controllers) != n:
        raise SpecError(f"design '{design.name}' has {len(design.controllers)} controllers, "
                        f"the problem has {n} loops", key="controllers")
    for i, g in enumerate(design.controllers):
        if not g.is_proper:
            raise SpecError(f"controller {i + 1} of '{design.name}' is improper (more zeros "
                            "than poles): the multi-loop closed loop is formed in state "
                            "space", key="controllers")
    tracked = problem.tracking_loops
    if design.prefilters is not None and len(design.prefilters) != len(tracked):
        raise SpecError(f"design '{design.name}' has {len(design.prefilters)} prefilters, the "
                        f"problem tracks {len(tracked)} reference(s)", key="prefilters")


class _Sweep:
    """One pass over the plants in chunks: per entry row, the worst excess [dB] per
    frequency and its plant, the magnitude's envelope and the kept plants' curves;
    the loops L_i of the kept plants."""

    def __init__(self, problem: MultiLoopProblem, design: MultiDesign, values: np.ndarray,
                 nominal_index: int, omega: np.ndarray, keep: int) -> None:
        n = values.shape[0]
        rng = np.random.default_rng(0)
        kept = rng.choice(n, size=min(n, keep), replace=False)
        self.curve_rows = [nominal_index] + sorted(set(kept.tolist()) - {nominal_index})
        self.refs = [EntryRef(k, label, entry) for k, sp in enumerate(problem.specs)
                     for label, entry in sp.rows()]
        self.specs = problem.specs
        n_rows, n_f = len(self.refs), omega.size
        self.worst = np.full((n_rows, n_f), -np.inf)
        self.worst_idx = np.zeros((n_rows, n_f), dtype=int)
        self.env_max = np.full((n_rows, n_f), -np.inf)
        self.env_min = np.full((n_rows, n_f), np.inf)
        curves = np.zeros((n_rows, len(self.curve_rows), n_f))
        loops = np.zeros((len(self.curve_rows), n_f, problem.n_loops), complex)
        g = controller_responses(design, omega)
        f = prefilter_responses(problem, design, omega)
        keys = spec_matrices(problem)
        n_out, n_in = problem.plant.shape
        step = max(1, _PAIRS // max(1, n_f * n_out * n_in))
        position = {r: k for k, r in enumerate(self.curve_rows)}
        self.matrix_max: dict[str, np.ndarray] = {}
        self.matrix_min: dict[str, np.ndarray] = {}
        for start in range(0, n, step):
            rows = np.arange(start, min(n, start + step))
            p = problem.plant.response(values[rows], omega)
            mats = closed_loop_matrices(problem, p, g, f, keys)
            for key, x in mats.items():
                mag = np.abs(x)
                hi, lo = mag.max(axis=0), mag.min(axis=0)
                self.matrix_max[key] = np.fmax(self.matrix_max.get(key, hi), hi)
                self.matrix_min[key] = np.fmin(self.matrix_min.get(key, lo), lo)
            local = [k for k, r in enumerate(rows) if r in position]
            if local:
                where = [position[int(rows[k])] for k in local]
                loops[where] = loop_transfers(problem, p[local], g,
                                              None if problem.cascade else mats["S"][local])
            for k, ref in enumerate(self.refs):
                mag, ratio = entry_ratio(problem, self.specs[ref.spec], ref.entry, mats, f,
                                         omega)
                idx = np.argmax(ratio, axis=0)
                with np.errstate(divide="ignore"):
                    val = 20.0 * np.log10(ratio[idx, np.arange(n_f)])
                better = val > self.worst[k]
                self.worst[k] = np.where(better, val, self.worst[k])
                self.worst_idx[k] = np.where(better, idx + start, self.worst_idx[k])
                self.env_max[k] = np.fmax(self.env_max[k], mag.max(axis=0))
                self.env_min[k] = np.fmin(self.env_min[k], mag.min(axis=0))
                if local:
                    curves[k, where] = mag[local]
        self._curves = curves
        self._loops = loops

    def matrix_envelopes(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return {k: (self.matrix_max[k], self.matrix_min[k]) for k in self.matrix_max}

    def curve_dict(self) -> dict[str, np.ndarray]:
        return {_row_name(self.specs, r): self._curves[k] for k, r in enumerate(self.refs)}

    def loop_curves(self) -> LoopCurves:
        return LoopCurves(self._loops, np.asarray(self.curve_rows))

    def envelopes(self, problem: MultiLoopProblem, omega: np.ndarray) -> dict:
        out = {}
        for k, ref in enumerate(self.refs):
            sp = self.specs[ref.spec].spec
            out[_row_name(self.specs, ref)] = {
                "max": self.env_max[k], "min": self.env_min[k], "bound": sp.upper_mag(omega),
                "lower": sp.lower_mag(omega) if sp.lower is not None else None,
                "active": sp.active(omega)}
        return out


def _row_name(specs: tuple[LoopSpec, ...], ref: EntryRef) -> str:
    sp = specs[ref.spec]
    return f"{sp.name} {ref.label}" if ref.entry is not None else \
        (f"{sp.name} {ref.label}" if sp.loop is not None else sp.name)


def _entry_check(problem: MultiLoopProblem, sweep: _Sweep, k: int, values: np.ndarray,
                 omega: np.ndarray) -> SpecCheck:
    ref = sweep.refs[k]
    sp = problem.specs[ref.spec]
    active = sp.spec.active(omega)
    exc = np.where(active, sweep.worst[k], -np.inf)
    if np.any(active):
        j = int(np.argmax(exc))
        w_db, at = float(exc[j]), float(omega[j])
        params = {n: float(v) for n, v in zip(problem.plant.names,
                                               values[sweep.worst_idx[k][j]], strict=True)}
    else:
        w_db, at, params = -math.inf, math.nan, {}
    passed = bool(w_db <= problem.verification.tolerance_db) and not math.isnan(w_db)
    return SpecCheck(_row_name(problem.specs, ref), sp.kind, passed, w_db, at, params, exc,
                     sweep.worst_idx[k], informational=sp.spec.derived_band)


# -- the closed loop in state space -----------------------------------------------------

def step_window(problem: MultiLoopProblem, design: MultiDesign, values: np.ndarray
                ) -> tuple[float, float]:
    """The step responses' windows [s] for the first row of ``values``: 40/ω_c, ω_c the
    slowest loop's gain crossover (the last 0 dB crossing of |L_i| with the other loops
    closed), some six periods of the slowest loop, for the references; and for the
    disturbances, which integrators reject at the pace of the slowest closed-loop
    eigenvalue σ, 6/|σ|, at least the first and at most 25 times it."""
    omega = np.logspace(np.log10(problem.design_omega.min()) - 2,
                        np.log10(problem.design_omega.max()) + 2, 400)
    p = problem.plant.response(values[:1], omega)
    loops = loop_transfers(problem, p, controller_responses(design, omega))[0]
    crossings = []
    for i in range(loops.shape[1]):
        above = np.abs(loops[:, i]) >= 1.0
        k = np.flatnonzero(above[:-1] & ~above[1:])
        if k.size:
            crossings.append(omega[k[-1]])
    wc = min(crossings) if crossings else float(problem.design_omega.min())
    fast = 40.0 / wc
    poles = closed_loop_poles(problem, design, values[:1])[0][0]
    sigma = -poles.real[np.isfinite(poles) & (poles.real < 0)]
    slow = 6.0 / sigma.min() if sigma.size else fast
    return fast, float(np.clip(slow, fast, 25.0 * fast))


def multiloop_steps(problem: MultiLoopProblem, design: MultiDesign, values: np.ndarray,
                    rows: np.ndarray, t_end: float, n_t: int = 1500) -> StepMatrix | None:
    """Step responses over 0 … ``t_end`` [s] of every output (plant outputs, controller
    outputs) to every input (references through F, output and input disturbances)
    for the stable plant rows ``rows`` (the first of them first); None without any."""
    rows = np.asarray(rows, dtype=int)
    if rows.size == 0:
        return None
    ins, outs, groups = signal_names(problem)
    pre = prefilter_system(problem, design)
    n_r = 1 if problem.cascade is not None else problem.n_loops
    curves = np.zeros((rows.size, len(outs), len(ins), n_t))
    t = np.linspace(0.0, t_end, n_t)
    for group, closed, _ in closed_loops(problem, design, values[rows]):
        sys = with_prefilter(closed, pre, n_r)
        for o in range(len(outs)):
            for i in range(len(ins)):
                ch = sys.channel(o, i)
                r = step_batch_ss(ch.a, ch.b, ch.c, ch.d, t_end, n_t, keep=group.size)
                curves[group, o, i] = r.curves
                t = r.t
    return StepMatrix(t, tuple(ins), tuple(outs), curves, rows, tuple(groups))
