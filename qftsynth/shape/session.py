"""One loop-shaping session: the problem, its bounds (computed once), the design's
whole history (undo, redo), the live margins, and the autosave file.

Every change goes through :class:`ShapeSession` under one lock and bumps a
version counter, so two browser tabs on one session cannot interleave a change
half-way; a change made on a stale version is refused (409) instead of undoing
the other tab's. Each change is written to the session file at once (through a
temporary file and a rename), so a crash of the server or the browser loses
nothing; starting again on the same file resumes it (CONTRACT §9).

Takes: a Problem (single loop), an output folder, a session file, a start
design.  Returns: JSON-ready dicts (the ``/api`` answers of CONTRACT §9).
"""

from __future__ import annotations

import copy
import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..analysis.verify import verify
from ..errors import SpecError
from ..lti.tf import ZPK
from ..model.design import DESIGN_FORMAT, Design, jsonable, zpk_from_json
from ..model.problem import Problem
from ..qft.bounds import bounds as compute_bounds
from ..qft.templates import templates as compute_templates
from .elements import PARAMETERS, check_elements, elements_to_zpk, zpk_to_elements
from .export import atomic_write, db_list, finite_or_none

__all__ = ["SESSION_FORMAT", "ShapeSession", "Conflict", "chart_grid"]

SESSION_FORMAT = "qftsynth.shape-session/1"


class Conflict(Exception):
    """A change made on a stale version, or while a job runs (HTTP 409)."""


def _edge(values: np.ndarray) -> list:
    """A bound edge for JSON: None for NaN (no interval), ±inf as ±1000 dB."""
    return [None if np.isnan(v) else float(np.clip(v, -1000.0, 1000.0)) for v in values]


def chart_grid(problem: Problem, n: int = 500) -> np.ndarray:
    """The loop's frequencies on the chart [rad/s]: log-spaced over the check grid (up
    to π/T for a sampled problem), the design frequencies included."""
    w = np.asarray(problem.check_omega, float)
    lo, hi = float(w.min()), float(w.max())
    grid = np.logspace(math.log10(lo), math.log10(hi), n)
    return np.union1d(grid, problem.design_omega)


class ShapeSession:
    """The state behind ``qftsynth shape`` (single-loop problems).

    Parameters
    ----------
    problem : Problem
    out_dir : Path
        Where saved designs go (the session's output folder).
    session_path : Path
        The autosave file; resumed when it exists and is of this problem.
    start : Design, optional
        The first design of a new session (default: G = 1).
    say : callable(str), optional
        Progress lines while the session is set up.
    """

    def __init__(self, problem: Problem, out_dir: Path, session_path: Path,
                 start: Design | None = None, say=None) -> None:
        say = say or (lambda s: None)
        self.problem = problem
        self.out_dir = Path(out_dir)
        self.session_path = Path(session_path)
        digital = getattr(problem, "digital", None)  # (a multi-loop problem: continuous)
        self.period = digital.period if digital is not None else None
        self.lock = threading.RLock()
        self.history: list[dict] = []
        self.position = -1
        self.version = 0
        self.job = None  # set by the server's Jobs
        self.last_check: dict | None = None
        self.last_report = None
        self.band: dict | None = None
        self.saved: dict | None = None
        self.last_job: dict | None = None
        self.view_version = 0
        if not self._resume(say):
            first = start or Design(ZPK(1.0), problem=problem.name, name="G = 1",
                                    sampling_period=self.period)
            self._push(self._snapshot_of(first, "start: " + (first.name or "design")))
        self._view(problem, say)

    def _view(self, loop_problem: Problem, say) -> None:
        """What the chart shows for ``loop_problem`` (the problem itself, or one loop
        of a multi-loop problem with the others closed): its templates and bounds,
        computed here once, and the nominal plant on the loop's grid."""
        t0 = time.perf_counter()
        tpl = compute_templates(loop_problem)
        bounds = compute_bounds(loop_problem, tpl)
        say(f"templates and bounds: {tpl.n_plants} plants, {bounds.omega.size} "
            f"frequencies ({time.perf_counter() - t0:.1f} s)")
        omega = chart_grid(loop_problem)
        nominal = loop_problem.plant.nominal_values()[None, :]
        p0 = loop_problem.loop_plant.response(nominal, omega).value[0]
        self.loop_problem, self.bounds, self.omega, self.p0 = loop_problem, bounds, omega, p0
        self.view_version += 1

    # -- history ------------------------------------------------------------
    def _snapshot_of(self, design: Design, label: str) -> dict:
        if (design.sampling_period is None) != (self.period is None) or (
                self.period is not None and
                abs(design.sampling_period - self.period) > 1e-12 * self.period):
            raise SpecError(f"the design's sampling_period is {design.sampling_period}, the "
                            f"problem's {self.period}", key="sampling_period")
        return {"label": label,
                "controller": zpk_to_elements(design.controller_zpk, self.period),
                "prefilter": None if design.prefilter_zpk is None
                else zpk_to_elements(design.prefilter_zpk, self.period)}

    def _push(self, snapshot: dict) -> None:
        del self.history[self.position + 1:]
        self.history.append(snapshot)
        self.position = len(self.history) - 1
        self._changed()

    def _changed(self) -> None:
        self.version += 1
        self.autosave()

    @property
    def current(self) -> dict:
        return self.history[self.position]

    def design(self, snapshot: dict | None = None) -> Design:
        """The current design (or a snapshot's) as a Design."""
        snap = snapshot or self.current
        g = elements_to_zpk(snap["controller"], self.period)
        f = None if snap["prefilter"] is None else elements_to_zpk(snap["prefilter"],
                                                                   self.period)
        return Design(g, f, problem=self.problem.name, name="shape",
                      sampling_period=self.period)

    # -- autosave -----------------------------------------------------------
    def autosave(self) -> None:
        data = {"format": SESSION_FORMAT, "problem": self.problem.name,
                "spec": str(self.problem.source or ""), "sampling_period": self.period,
                "history": self.history, "position": self.position,
                "version": self.version, "saved": self.saved, **self.session_extra()}
        atomic_write(self.session_path, json.dumps(jsonable(data), indent=1) + "\n")

    def _resume(self, say) -> bool:
        if not self.session_path.exists():
            return False
        where = str(self.session_path)
        try:
            data = json.loads(self.session_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SpecError(f"cannot resume the session: {exc}", file=where) from None
        if not isinstance(data, dict) or data.get("format") != SESSION_FORMAT:
            raise SpecError(f"not a shape session (format {SESSION_FORMAT!r} expected)",
                            file=where, key="format")
        if data.get("problem") != self.problem.name:
            raise SpecError(f"the session is of problem {data.get('problem')!r}, the spec is "
                            f"{self.problem.name!r}: give another --session", file=where,
                            key="problem")
        hist = data.get("history")
        if not isinstance(hist, list) or not hist:
            raise SpecError("expected a non-empty list", file=where, key="history")
        try:
            history = [self._check_snapshot(h, f"history[{i}]") for i, h in enumerate(hist)]
        except SpecError as exc:
            raise exc.located(file=where) from None
        pos = data.get("position")
        if not isinstance(pos, int) or not 0 <= pos < len(history):
            raise SpecError(f"expected an index into history (0 … {len(history) - 1})",
                            file=where, key="position")
        self.history, self.position = history, pos
        self.version = int(data.get("version") or 0)
        self.saved = data.get("saved")
        self.resume_extra(data)
        say(f"resumed {where}: step {pos + 1} of {len(history)}")
        return True

    def session_extra(self) -> dict:
        """More keys of the session file (a multi-loop session's loop on the chart)."""
        return {}

    def resume_extra(self, data: dict) -> None:
        """Read :meth:`session_extra`'s keys back (what is not valid is ignored)."""

    def _check_snapshot(self, h: Any, key: str) -> dict:
        if not isinstance(h, dict):
            raise SpecError("expected an object {label, controller, prefilter}", key=key)
        digital = self.period is not None
        g = check_elements(h.get("controller"), f"{key}.controller", digital)
        f = h.get("prefilter")
        f = None if f is None else check_elements(f, f"{key}.prefilter", digital)
        return {"label": str(h.get("label", "")), "controller": g, "prefilter": f}

    # -- changes --------------------------------------------------------------
    def _expect(self, version: Any) -> None:
        if version is None:
            return
        if isinstance(version, bool) or not isinstance(version, int):
            raise SpecError(f"expected the integer version the change was made on, got "
                            f"{version!r}", key="version")
        if version != self.version:
            raise Conflict(f"the session changed (version {self.version}, the change was "
                           f"made on {version}): reload")

    def put_design(self, payload: Any) -> dict:
        """PUT /api/design: a design in the design.json form (CONTRACT §2) or as
        ``{"elements": {"controller": [...], "prefilter": [...] | null}}``; optional
        ``version`` (the version it was made on) and ``label``. A design.json's
        other keys (certificate, timings, …) are read past. Returns the state.

        Raises
        ------
        SpecError
            A malformed design (the key named); nothing changes.
        Conflict
            ``version`` is not the current one.
        """
        snap = self.parse_design(payload)
        with self.lock:
            self._expect(payload.get("version"))
            if snap["controller"] == self.current["controller"] and \
                    snap["prefilter"] == self.current["prefilter"]:
                return self.state()
            self._push(snap)
            return self.state()

    def parse_design(self, payload: Any) -> dict:
        """A PUT body as a history snapshot (validated; raises SpecError naming the
        key)."""
        if not isinstance(payload, dict):
            raise SpecError("expected a JSON object (a design in the design.json form)")
        label = payload.get("label", "edit")
        if not isinstance(label, str) or len(label) > 200:
            raise SpecError("expected a short string", key="label")
        digital = self.period is not None
        if "elements" in payload:
            els = payload["elements"]
            if not isinstance(els, dict) or "controller" not in els:
                raise SpecError("expected {controller: [...], prefilter: [...] or null}",
                                key="elements")
            unknown = set(els) - {"controller", "prefilter"}
            if unknown:
                raise SpecError(f"unknown key(s) {', '.join(sorted(unknown))}",
                                key="elements")
            g = check_elements(els["controller"], "elements.controller", digital)
            f = els.get("prefilter")
            f = None if f is None else check_elements(f, "elements.prefilter", digital)
            snap = {"label": label, "controller": g, "prefilter": f}
            self.buildable(snap, "elements")
            return snap
        # a design.json's other keys (its certificate, timings, root box, …) are results
        # of that design, not part of it: read past them (CONTRACT §2: more keys welcome)
        if "controllers" in payload and "controller" not in payload:
            raise SpecError("a multi-loop design ('controllers'); this problem has one loop "
                            "and needs 'controller'", key="controllers")
        fmt = payload.get("format", DESIGN_FORMAT)
        if fmt != DESIGN_FORMAT:
            raise SpecError(f"unknown design format {fmt!r} (expected '{DESIGN_FORMAT}')",
                            key="format")
        if "controller" not in payload:
            raise SpecError("missing required key", key="controller")
        g = zpk_from_json(payload["controller"], "", "controller")
        f = payload.get("prefilter")
        f = None if f is None else zpk_from_json(f, "", "prefilter")
        period = payload.get("sampling_period", self.period)
        if period is not None and (isinstance(period, bool) or
                                   not isinstance(period, int | float)):
            raise SpecError(f"expected a number of seconds or null, got {period!r}",
                            key="sampling_period")
        design = Design(g, f, problem=self.problem.name, sampling_period=period)
        return self._snapshot_of(design, label)

    def buildable(self, snap: dict, key: str) -> None:
        """SpecError (naming ``key``) unless ``snap`` makes finite transfer functions
        that the chart's frequencies can be evaluated at; an unstable or improper G is
        a design (the margins and the check judge it), an overflow is not."""
        try:
            self.design(snap)
            self.loop_design(snap).controller_response(self.bounds.omega)
        except SpecError:
            raise
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            raise SpecError(f"the elements make no transfer function: {exc}",
                            key=key) from None

    def undo(self, version: Any = None) -> dict:
        with self.lock:
            self._expect(version)
            if self.position > 0:
                self.position -= 1
                self._changed()
            return self.state()

    def redo(self, version: Any = None) -> dict:
        with self.lock:
            self._expect(version)
            if self.position < len(self.history) - 1:
                self.position += 1
                self._changed()
            return self.state()

    def push_design(self, design: Design, label: str) -> None:
        """A job's result (synthesize, fit the prefilter) as the next step."""
        with self.lock:
            snap = self._snapshot_of(design, label)
            if snap["controller"] != self.current["controller"] or \
                    snap["prefilter"] != self.current["prefilter"]:
                self._push(snap)

    # -- what the page shows ---------------------------------------------------
    def margins(self, design: Design) -> dict:
        """The nominal loop's signed distance [dB] from each spec's bound at each design
        frequency (negative: inside the forbidden region; None where the spec is
        inactive, "inf" where it forbids nothing)."""
        b = self.bounds
        loop = design.controller_response(b.omega) * b.nominal_response
        with np.errstate(divide="ignore", invalid="ignore"):
            mag = 20.0 * np.log10(np.abs(loop))
        ph = np.degrees(np.angle(loop))
        specs: dict[str, list] = {}
        worst = math.inf
        for s, name in enumerate(b.spec_names):
            row = []
            for j in range(b.omega.size):
                if not b.spec_active[s, j] or not np.isfinite(mag[j]):
                    row.append(None)
                    continue
                m = float(b.margin_db(j, mag[j], ph[j], spec=name, by_index=True))
                worst = min(worst, m)
                row.append(m)
            specs[name] = row
        return jsonable({"omega": b.omega, "specs": specs, "worst_db": worst})

    def nominal_stability(self, design: Design) -> dict:
        """The nominal plant's closed loop with G: stable or not (the check's own rule)."""
        values = self.loop_problem.plant.nominal_values()[None, :]
        try:
            rep = verify(self.loop_problem, design, values=values, omega=self.bounds.omega,
                         time_domain=False, box_search=False)
        except (ValueError, np.linalg.LinAlgError) as exc:
            return {"stable": None, "note": str(exc)}
        st = rep.stability_dict()
        return {"stable": bool(st["nominal_stable"]),
                "max_pole_real_part": st["max_pole_real_part"]}

    def state(self) -> dict:
        """GET /api/state (CONTRACT §9) and what the page needs beside it."""
        with self.lock:
            # what follows from the design alone, once per version and chart (the page
            # polls the state; a poll then costs no margins and no stability check)
            key = (self.version, self.view_version)
            if getattr(self, "_derived_key", None) != key:
                design, loop = self.design(), self.loop_design()
                self._derived = {"design": jsonable(design.to_dict()),
                                 "margins": self.margins(loop),
                                 "khf_db": finite_or_none(loop.khf_db),
                                 "nominal_stability": self.nominal_stability(loop)}
                self._derived_key = key
            d = self._derived
            out = {
                "problem": self.problem_dict(),
                "design": copy.deepcopy(d["design"]),
                "margins": copy.deepcopy(d["margins"]),
                "busy": None if self.job is None else self.job.describe(),
                "version": self.version,
                "elements": copy.deepcopy(self.loop_elements()),  # (not the history's own)
                "khf_db": d["khf_db"],
                "nominal_stability": d["nominal_stability"],
                "view": self.view_version,
                "history": {"position": self.position, "length": len(self.history),
                            "labels": [h["label"] for h in self.history]},
                "check": copy.deepcopy(self.last_check),
                "band": copy.deepcopy(self.band),
                "last_job": self.last_job,
                "saved": self.saved,
            }
            return out

    def loop_design(self, snapshot: dict | None = None) -> Design:
        """The design of the loop on the chart (here: the design)."""
        return self.design(snapshot)

    def preview(self, payload: Any) -> dict:
        """POST /api/preview: the margins, nominal stability and khf of a design (as
        PUT /api/design takes it) without making it a step: what the page shows live
        while a point is dragged or a slider moved."""
        snap = self.parse_design(payload)
        with self.lock:
            loop = self.loop_design(snap)
            return {"margins": self.margins(loop), "khf_db": finite_or_none(loop.khf_db),
                    "nominal_stability": self.nominal_stability(loop)}

    def loop_elements(self) -> dict:
        """The elements of the loop on the chart: {controller, prefilter}."""
        return {"controller": self.current["controller"],
                "prefilter": self.current["prefilter"]}

    def problem_dict(self) -> dict:
        p = self.problem
        return {"name": p.name, "description": p.description,
                "sampling_period": self.period,
                "design_omega": p.design_omega.tolist(),
                "specs": [{"name": s.name, "type": s.kind, "meaning": s.meaning}
                          for s in p.specs],
                "has_tracking": p.has_tracking,
                "element_parameters": {k: list(v) for k, v in PARAMETERS.items()},
                "out_dir": str(self.out_dir), "session": str(self.session_path)}

    def chart(self) -> dict:
        """GET /api/chart: what does not change in a session: the bounds (per design
        frequency, each forbidden interval's lower and upper edge [dB] over the phase
        grid: None where there is no interval, ±1000 for an unbounded side), the
        nominal plant on the loop's grid, and the tracking spec's band."""
        b = self.bounds
        bounds = []
        for j, w in enumerate(b.omega):
            table = b.forbidden[j]  # (n_phase, k, 2)
            edges = []
            for k in range(table.shape[1]):
                lo, hi = table[:, k, 0], table[:, k, 1]
                if np.isnan(lo).all():
                    continue
                edges.append({"lo": _edge(lo), "hi": _edge(hi)})
            bounds.append({"omega": float(w), "edges": edges})
        track = self.loop_problem.tracking_spec
        tracking = None
        if track is not None:
            w = self.omega[track.active(self.omega)]
            tracking = {"omega": w.tolist(), "upper_db": db_list(track.upper_mag(w)),
                        "lower_db": db_list(track.lower_mag(w))}
        return {"phase_deg": b.phase_deg.tolist(), "bounds": bounds,
                "infeasible": [{"spec": i.spec, "omega": i.omega, "reason": i.reason}
                               for i in b.infeasible],
                "omega": self.omega.tolist(),
                "plant_re": self.p0.real.tolist(), "plant_im": self.p0.imag.tolist(),
                "tracking": tracking}
