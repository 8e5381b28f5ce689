"""The long work of a multi-loop shape session (CONTRACT §8) that differs from a
single loop's: the check's figures per entry, the tracking band the loops leave
for each tracked reference's prefilter, and F_i fitted in it.

With a diagonal F, entry (i, i) of T·F is t_ii·f_i, so the band of f_i is
[lower/min|t_ii|, upper/max|t_ii|] over the verified family, t_ii from the
multi-loop closed loop itself (:func:`qftsynth.analysis.multiloop.verify_multiloop`
with F = I); a cascade's outer reference the same with the cascade's T. F_i is
fitted in it by the SISO prefilter fit on the problem of the tracked loop with
every other loop closed (:func:`qftsynth.shape.stages.tracking_problem`), whose
tracking spec is the entry's.

Takes: a MultiLoopProblem, a MultiDesign (and a MultiLoopReport).  Returns:
JSON-ready dicts for the page, the fitted prefilter.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..analysis.mlcertificate import MultiLoopReport
from ..analysis.multiloop import verify_multiloop
from ..lti.tf import ZPK
from ..model.design import MultiDesign, jsonable
from ..model.multiloop import MultiLoopProblem
from ..synthesis.prefilter import PrefilterFit, fit_prefilter_grown
from .export import db_list
from .stages import prefilter_labels, tracking_problem

__all__ = ["multiloop_summary", "multiloop_band", "fit_multiloop_prefilter", "KEEP_CURVES"]

KEEP_CURVES = 12  # closed-loop and step curves of this many plants go to the page
_POINTS = 600  # frequencies and times of the page's figures (the peaks kept)


def _thin(n: int, keep: np.ndarray | list = ()) -> np.ndarray:
    """At most about :data:`_POINTS` indices of 0 … n−1, evenly spread, ``keep`` among
    them (each curve's peak, so a resonance is not thinned away)."""
    if n <= _POINTS:
        return np.arange(n)
    idx = np.linspace(0, n - 1, _POINTS).round().astype(int)
    return np.union1d(idx, np.asarray(keep, dtype=int))


def multiloop_summary(report: MultiLoopReport, version: int) -> dict:
    """A multi-loop check for the page: the design.json checks, the table, the
    stability, and per entry row the family's closed-loop magnitude (its envelope, a
    few plants, the bound) and the step responses of every output to every reference
    (without a reference: to every output disturbance)."""
    peaks = [int(np.nanargmax(np.where(np.isfinite(e["max"]), e["max"], -np.inf)))
             for e in report.envelopes.values() if np.size(e["max"])]
    w_idx = _thin(report.omega.size, peaks)
    closed = {}
    for name, env in report.envelopes.items():
        active = np.asarray(env["active"], bool)[w_idx]
        entry = {"max_db": db_list(env["max"][w_idx]), "min_db": db_list(env["min"][w_idx]),
                 "bound_db": db_list(np.where(active, env["bound"][w_idx], np.nan))}
        if env.get("lower") is not None:
            entry["lower_db"] = db_list(np.where(active, env["lower"][w_idx], np.nan))
        curves = report.curves.get(name)
        if curves is not None and len(curves):
            entry["curves_db"] = [db_list(c[w_idx]) for c in curves[:KEEP_CURVES]]
        closed[name] = entry
    return jsonable({"version": version, "certified": bool(report.certified),
                     "checks": report.to_dict()["checks"],
                     "table": report.table() + ("\n" + report.box.table()
                                                if report.box is not None else ""),
                     "family_stability": report.stability_dict(),
                     "notes": list(report.notes), "omega": report.omega[w_idx],
                     "closed_loop": closed, "steps": _steps(report)})


def _steps(report: MultiLoopReport) -> dict | None:
    st = report.steps
    if st is None or st.plant_rows.size == 0:
        return None
    groups = st.groups or tuple("r" for _ in st.inputs)
    wanted = "r" if "r" in groups else "d_out"
    t_idx = _thin(st.t.size)
    entries = []
    for o, out in enumerate(st.outputs):
        if not out.startswith("y"):
            continue  # (the controller outputs u)
        for j, inp in enumerate(st.inputs):
            if groups[j] != wanted:
                continue
            entries.append({"label": f"{out} ← {inp}",
                            "y": [c[o, j, t_idx].tolist()
                                  for c in st.curves[:KEEP_CURVES]]})
    if not entries:
        return None
    return {"t": st.t[t_idx].tolist(), "y": entries[0]["y"], "entries": entries,
            "of": "references" if wanted == "r" else "output disturbances"}


def _tracked_rows(problem: MultiLoopProblem, report: MultiLoopReport):
    """(prefilter index, envelope) of every tracking row of the report."""
    for ref, name in zip(report.refs, report.envelopes, strict=True):
        if problem.specs[ref.spec].kind != "tracking":
            continue
        i = 0 if ref.entry is None else problem.tracking_loops.index(ref.entry[0])
        yield i, report.envelopes[name]


def multiloop_band(problem: MultiLoopProblem, design: MultiDesign
                   ) -> tuple[dict, np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """The band the loops leave for each prefilter (JSON: ``entries``, one per tracked
    reference, each its ``omega``, ``lo_db``, ``hi_db``), and the check's frequencies
    with (max|t|, min|t|) per prefilter, for the fit."""
    g_only = replace(design, prefilters=None)
    report = verify_multiloop(problem, g_only, time_domain=False, box_search=False)
    omega = report.omega
    n = len(problem.tracking_loops)
    lo = [np.full(omega.size, -np.inf) for _ in range(n)]
    hi = [np.full(omega.size, np.inf) for _ in range(n)]
    active = [np.zeros(omega.size, bool) for _ in range(n)]
    spread = [(np.zeros(omega.size), np.full(omega.size, np.inf)) for _ in range(n)]
    for i, env in _tracked_rows(problem, report):
        act = np.asarray(env["active"], bool)
        with np.errstate(divide="ignore", invalid="ignore"):
            if env.get("lower") is not None:
                lo[i] = np.maximum(lo[i], np.where(act, 20 * np.log10(env["lower"] / env["min"]),
                                                   -np.inf))
            hi[i] = np.minimum(hi[i], np.where(act, 20 * np.log10(env["bound"] / env["max"]),
                                               np.inf))
        active[i] |= act
        spread[i] = (np.maximum(spread[i][0], env["max"]), np.minimum(spread[i][1], env["min"]))
    labels = prefilter_labels(problem)
    entries = []
    for i in range(n):
        w = omega[active[i]]
        a = np.where(np.isfinite(lo[i]), lo[i], np.nan)[active[i]]
        b = np.where(np.isfinite(hi[i]), hi[i], np.nan)[active[i]]
        keep = _narrowest(a, b)
        entries.append({"label": labels[i], "omega": w[keep], "lo_db": a[keep],
                        "hi_db": b[keep]})
    return jsonable({"entries": entries}), omega, spread


def _narrowest(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """At most about :data:`_POINTS` indices of a band for the page: in each of as many
    blocks, where its floor is highest and its ceiling lowest (the narrowest points
    stay drawn)."""
    n = lo.size
    if n <= _POINTS:
        return np.arange(n)
    keep = []
    for block in np.array_split(np.arange(n), _POINTS // 2):
        with np.errstate(invalid="ignore"):
            keep += [block[int(np.nanargmax(lo[block]))] if np.isfinite(lo[block]).any()
                     else block[0],
                     block[int(np.nanargmin(hi[block]))] if np.isfinite(hi[block]).any()
                     else block[-1]]
    return np.unique(keep)


def fit_multiloop_prefilter(problem: MultiLoopProblem, design: MultiDesign, i: int,
                            omega: np.ndarray, spread: tuple[np.ndarray, np.ndarray], *,
                            seed: int = 0, diagonal: MultiLoopProblem | None = None
                            ) -> tuple[MultiDesign, PrefilterFit]:
    """``design`` with prefilter ``i`` fitted in the band of ``spread`` = (max|t|,
    min|t|) on ``omega`` (:func:`multiloop_band`); the other prefilters kept (1 where
    there were none)."""
    siso = tracking_problem(problem, i, design.controllers, diagonal)
    if siso.tracking_spec is None:
        raise ValueError(f"{prefilter_labels(problem)[i]}: the tracked loop's problem has no "
                         "tracking spec")
    structure = problem.prefilters[i] if problem.prefilters is not None else None
    fit = fit_prefilter_grown(siso, omega, spread[0], spread[1], structure, seed=seed)
    n = len(problem.tracking_loops)
    fs = list(design.prefilters) if design.prefilters is not None else \
        [ZPK.constant(1.0)] * n
    fs[i] = fit.zpk
    return replace(design, prefilters=tuple(fs)), fit
