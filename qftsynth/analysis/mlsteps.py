"""Step targets of a multi-loop tracking spec, checked on the multi-loop closed loop
itself: the user's overshoot, settling time, rise time and final value, never the
band derived from them (CONTRACT §6, read for every tracked loop).

For each tracked entry (i, i) (a cascade: the outer output from the outer
reference), the unit-step response of y_i to r_i through F is simulated exactly
(zero-order hold of the closed loop's state space, every other reference at 0
and every other loop closed) for every verified plant, then searched over the
parameter box from the worst plants (a compass search in the box scaled to the
unit cube: each step halved until 1/64 of the box, every evaluation a
simulation of one plant). One row per target and entry decides the certificate;
a family with an unstable closed loop fails every row.

Takes: MultiLoopProblem, MultiDesign, parameter rows.  Returns: SpecCheck rows and
notes.
"""

from __future__ import annotations

import math

import numpy as np

from ..lti.steps import step_batch_ss
from ..model.design import MultiDesign
from ..model.multiloop import MultiLoopProblem, entry_label
from ..model.steptargets import TARGET_KINDS, StepTargets, target_excess
from .certificate import SpecCheck
from .mimoloop import closed_loop_poles, closed_loops, prefilter_system, with_prefilter
from .simulate import tracking_horizon

__all__ = ["multiloop_step_checks", "STEP_ROWS"]

#: each target's row label, the kind of its figure
STEP_ROWS = (("overshoot", "step_overshoot"), ("settling time", "step_settling_time"),
             ("rise time", "step_rise_time"), ("final value", "step_final_value"))
_N_T = 2000
# the compass search: starts from this many of the worst plants, steps down to 1/64
_STARTS = 3
_SMALLEST_STEP = 1.0 / 64.0


def multiloop_step_checks(problem: MultiLoopProblem, design: MultiDesign,
                          values: np.ndarray, *, box_search: bool, tolerance_db: float
                          ) -> tuple[tuple[SpecCheck, ...], list[str]]:
    """One row per step target of every tracking spec with ``step`` targets and per
    tracked entry, over the plants ``values`` (and the box when ``box_search``)."""
    rows: list[SpecCheck] = []
    notes: list[str] = []
    for sp in problem.specs:
        if sp.kind != "tracking" or sp.spec.step is None:
            continue
        targets = sp.spec.step
        t_end = tracking_horizon(sp.spec, problem.design_omega)
        for out, inp, label in _channels(problem, sp):
            def figures(rows_: np.ndarray, out=out, inp=inp, targets=targets, t_end=t_end):
                return _figures(problem, design, rows_, out, inp, targets, t_end)

            found = figures(values)
            searched = 0
            if box_search:
                found, values_, searched = _search(problem, figures, found, values)
            else:
                values_ = values
            for text, kind in STEP_ROWS:
                if kind == "step_rise_time" and targets.rise_time is None:
                    continue
                target = _target(targets, kind)
                excess, value = found[kind]
                k = int(np.argmax(value))
                worst = float(value[k])
                db = 20.0 * math.log10(worst / target) if worst > 0 else -math.inf
                at = {n: float(v) for n, v in zip(problem.plant.names, values_[k],
                                                  strict=True)}
                rows.append(SpecCheck(f"{sp.name} {label}: {text}", kind,
                                      bool(db <= tolerance_db), db, math.nan, at,
                                      np.full(1, -np.inf), None, worst, target))
            notes.append(f"step targets of {sp.name} {label}: the step response of "
                         f"{_signal(problem, out)} to {_reference(problem, inp)} simulated "
                         f"over {t_end:.4g} s for {values.shape[0]} plants"
                         + (f", then searched over the parameter box ({searched} more "
                            "simulations)" if box_search else ""))
    return tuple(rows), notes


def _channels(problem: MultiLoopProblem, sp) -> list[tuple[int, int, str]]:
    """(output row, reference input, label) of each tracked entry of ``sp``."""
    if problem.cascade is not None:
        return [(problem.cascade.outer, 0, entry_label(sp.kind, None, "outer"))]
    return [(i, i, entry_label(sp.kind, (i, j))) for i, j in sp.entries if i == j]


def _signal(problem: MultiLoopProblem, out: int) -> str:
    return "the outer output" if problem.cascade is not None else f"y{out + 1}"


def _reference(problem: MultiLoopProblem, inp: int) -> str:
    return "the reference" if problem.cascade is not None else f"r{inp + 1}"


def _target(targets: StepTargets, kind: str) -> float:
    return {"step_overshoot": targets.overshoot, "step_settling_time": targets.settling_time,
            "step_rise_time": targets.rise_time,
            "step_final_value": targets.settling_band}[kind]


def _figures(problem: MultiLoopProblem, design: MultiDesign, rows: np.ndarray, out: int,
             inp: int, targets: StepTargets, t_end: float
             ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per target kind: (excess [dB] continuous in the response, the figure) of each
    row; +inf for a row whose closed loop is unstable or whose response is not
    finite."""
    rows = np.atleast_2d(rows)
    m = rows.shape[0]
    out_ = {k: (np.full(m, np.inf), np.full(m, np.inf)) for k in TARGET_KINDS}
    poles, _ = closed_loop_poles(problem, design, rows)
    stable = np.array([p.size == 0 or bool(np.all(p.real < 0)) for p in poles])
    pre = prefilter_system(problem, design)
    n_r = 1 if problem.cascade is not None else problem.n_loops
    stable_rows = np.flatnonzero(stable)
    if stable_rows.size == 0:
        return out_
    for group, closed, well in closed_loops(problem, design, rows[stable_rows]):
        ch = with_prefilter(closed, pre, n_r).channel(out, inp)
        r = step_batch_ss(ch.a, ch.b, ch.c, ch.d, t_end, _N_T, keep=group.size,
                          tol=targets.settling_band)
        excess = target_excess(r.t, r.curves, r.final, targets)
        figure = {"step_overshoot": r.overshoot_pct / 100.0,
                  "step_settling_time": r.settling_time, "step_rise_time": r.rise_time,
                  "step_final_value": np.abs(r.final - 1.0)}
        idx = stable_rows[group][well]
        for k in TARGET_KINDS:
            if k not in excess:
                continue
            val = np.asarray(figure[k], float)[well]
            out_[k][0][idx] = excess[k][well]
            out_[k][1][idx] = np.where(np.isfinite(val), val, np.inf)
    return out_


def _search(problem: MultiLoopProblem, figures, found: dict, values: np.ndarray
            ) -> tuple[dict, np.ndarray, int]:
    """The sampled figures extended by a compass search over the parameter box from
    the worst rows of each kind (maximizing the continuous excess): (figures of the
    sampled rows and the points found, those rows, simulations run)."""
    params = problem.plant.parameters
    lo = np.array([p.min for p in params], float)
    hi = np.array([p.max for p in params], float)
    free = np.flatnonzero(hi > lo)
    if free.size == 0:
        return found, values, 0
    starts = set()
    for excess, _ in found.values():
        order = np.argsort(-np.where(np.isfinite(excess), excess, 1e300))
        starts.update(int(i) for i in order[:_STARTS])
    points, count = [], 0
    for s in sorted(starts):
        x = values[s].copy()
        best = _score(figures(x[None]))
        count += 1
        step = 0.25
        while step >= _SMALLEST_STEP:
            moved = False
            for c in free:
                for sign in (1.0, -1.0):
                    y = x.copy()
                    y[c] = np.clip(y[c] + sign * step * (hi[c] - lo[c]), lo[c], hi[c])
                    if y[c] == x[c]:
                        continue
                    score = _score(figures(y[None]))
                    count += 1
                    if score > best:
                        x, best, moved = y, score, True
            if not moved:
                step /= 2.0
        points.append(x)
    extra = np.array(points)
    more = figures(extra)
    merged = {k: (np.concatenate([found[k][0], more[k][0]]),
                  np.concatenate([found[k][1], more[k][1]])) for k in found}
    return merged, np.concatenate([values, extra]), count


def _score(fig: dict) -> float:
    """The largest excess [dB] over the kinds of one row (what the search raises)."""
    vals = [float(e[0]) for e, _ in fig.values()]
    finite = [v for v in vals if math.isfinite(v)]
    if any(v == math.inf for v in vals):
        return math.inf
    return max(finite) if finite else -math.inf
