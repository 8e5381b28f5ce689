"""A shape session of a multi-loop problem (CONTRACT §8): one loop on the chart at
a time, the other loops fixed at their current controllers.

The loop on the chart is the SISO problem the sequential synthesis designs it
as (:func:`qftsynth.synthesis.multiloop.stage_problem`: the loop's equivalent
plant with every other loop closed, the multi-loop specs as that loop's
bounds), so its bounds depend on the other loops' controllers: they are
computed when a loop is put on the chart, and again when another loop's
controller has changed since (an undo, a change made in another tab). The
history, the undo/redo, the autosave, the check (on the multi-loop closed loop
itself) and the save are the session's, over all loops at once.

A cascade's two loops (outer g1, inner g2) and a problem with a pre-compensator
(diag(g) shaped on P·Gα, design.json with ``precompensator`` and
``controller_matrix``) are shaped the same way (:mod:`.stages`).

Takes: a MultiLoopProblem.
Returns: the JSON answers of :class:`~qftsynth.shape.session.ShapeSession`, with
``design`` in the form of CONTRACT §8 and ``loops`` (the loop on the chart).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SpecError
from ..lti.tf import ZPK
from ..model.design import DESIGN_FORMAT, Design, MultiDesign, zpk_from_json
from ..model.multiloop import MultiLoopProblem
from .elements import PARAMETERS, check_elements, elements_to_zpk, zpk_to_elements
from .export import db_list
from .session import Conflict, ShapeSession
from .stages import chart_problem, diagonal_problem, prefilter_labels

__all__ = ["MultiShapeSession"]


class MultiShapeSession(ShapeSession):
    """The state behind ``qftsynth shape`` of a multi-loop problem.

    Parameters
    ----------
    problem : MultiLoopProblem
    out_dir, session_path, say : as :class:`ShapeSession`
    start : MultiDesign, optional
        Default: the spec's first hand design, else every g_i = 1.
    """

    def __init__(self, problem: MultiLoopProblem, out_dir: Path, session_path: Path,
                 start: MultiDesign | None = None, say=None) -> None:
        if start is None and problem.hand_designs:
            h = problem.hand_designs[0]
            start = MultiDesign(h.controllers, h.prefilters, problem=problem.name,
                                name=h.name)
        # the loop designed first on the chart first (a cascade's inner loop, example 7)
        self.active = problem.loop_order[0] if problem.loop_order else 0
        self.diagonal = diagonal_problem(problem)  # (P·Gα with a pre-compensator)
        self._start = start or MultiDesign(tuple(ZPK(1.0) for _ in range(problem.n_loops)),
                                           problem=problem.name, name="g = 1")
        self._view_of: tuple | None = None
        super().__init__(problem, out_dir, session_path, start=self._start, say=say)

    # -- the loop on the chart ------------------------------------------------
    def _view(self, loop_problem, say) -> None:
        """(At set-up) the active loop's stage problem with the current design's other
        loops (the resumed session's, or the start's)."""
        self._say = say
        controllers, prefilters = self.controllers(), self.prefilter_zpks()
        super()._view(self._stage(self.active, controllers, prefilters), say)
        self._view_of = (self.active, self._others(controllers, prefilters))

    def _stage(self, k: int, controllers: tuple[ZPK, ...], prefilters):
        return chart_problem(self.problem, k, controllers, prefilters, self.diagonal)

    def _others(self, controllers: tuple[ZPK, ...], prefilters) -> tuple:
        """The other loops' controllers (and the prefilters), as a key: the chart's loop
        is theirs."""
        p = self.problem
        # the prefilters shape the chart only through coupling (T·F) terms, or a
        # cascade's tracking bound on its inner loop
        uses_f = any(sp.kind == "coupling" for sp in p.specs) or (
            p.cascade is not None and p.has_tracking and self.active == 1)
        return (tuple((j, repr(g.to_dict())) for j, g in enumerate(controllers)
                      if j != self.active),
                None if prefilters is None or not uses_f
                else tuple(repr(f.to_dict()) for f in prefilters))

    def prefilter_zpks(self, snapshot: dict | None = None) -> tuple[ZPK, ...] | None:
        snap = snapshot or self.current
        return None if snap["prefilters"] is None else \
            tuple(elements_to_zpk(e) for e in snap["prefilters"])

    def refresh_view(self) -> None:
        """Rebuild the chart's loop when the loop or the other loops' controllers changed."""
        controllers, prefilters = self.controllers(), self.prefilter_zpks()
        key = (self.active, self._others(controllers, prefilters))
        if key != self._view_of:
            ShapeSession._view(self, self._stage(self.active, controllers, prefilters),
                               self._say)
            self._view_of = key

    def select_loop(self, loop: Any) -> dict:
        """POST /api/loop {"loop": k} (1-based): put loop k on the chart."""
        n = self.problem.n_loops
        if isinstance(loop, bool) or not isinstance(loop, int) or not 1 <= loop <= n:
            raise SpecError(f"expected a loop number 1 … {n}, got {loop!r}", key="loop")
        with self.lock:
            if self.active != loop - 1:
                self.active = loop - 1
                self.refresh_view()
                self.autosave()
            return self.state()

    # -- designs and snapshots -------------------------------------------------
    def controllers(self, snapshot: dict | None = None) -> tuple[ZPK, ...]:
        snap = snapshot or self.current
        return tuple(elements_to_zpk(e) for e in snap["controllers"])

    def design(self, snapshot: dict | None = None) -> MultiDesign:
        snap = snapshot or self.current
        return MultiDesign(self.controllers(snap), self.prefilter_zpks(snap),
                           problem=self.problem.name, name="shape",
                           precompensator=self.problem.precompensator)

    def loop_design(self, snapshot: dict | None = None) -> Design:
        k = self.active
        g = elements_to_zpk((snapshot or self.current)["controllers"][k])
        return Design(g, None, problem=self.loop_problem.name, name=f"loop {k + 1}")

    def loop_elements(self) -> dict:
        return {"controller": self.current["controllers"][self.active], "prefilter": None,
                "controllers": self.current["controllers"],
                "prefilters": self.current["prefilters"]}

    def _snapshot_of(self, design, label: str) -> dict:
        if not isinstance(design, MultiDesign):
            raise SpecError("a single-loop design ('controller'); this problem has "
                            f"{self.problem.n_loops} loops and needs 'controllers'",
                            key="controller")
        if len(design.controllers) != self.problem.n_loops:
            raise SpecError(f"{len(design.controllers)} controllers for "
                            f"{self.problem.n_loops} loops", key="controllers")
        n_f = len(self.problem.tracking_loops)
        if design.prefilters is not None and len(design.prefilters) != n_f:
            raise SpecError(f"{len(design.prefilters)} prefilters; the problem tracks {n_f} "
                            "reference(s)" + (": none" if not n_f else ""), key="prefilters")
        alpha = self.problem.precompensator
        if design.precompensator is not None and (
                alpha is None or not self._same_matrix(alpha, design.precompensator)):
            raise SpecError("the design's pre-compensator is not the spec's [loops] "
                            "precompensator" if alpha is not None else
                            "a design with a pre-compensator; the spec has none",
                            key="precompensator")
        return {"label": label,
                "controllers": [zpk_to_elements(g) for g in design.controllers],
                "prefilters": None if design.prefilters is None
                else [zpk_to_elements(f) for f in design.prefilters]}

    def _same_matrix(self, a, b) -> bool:
        """Two pre-compensators alike at the design frequencies (to 1e-9)."""
        w = self.problem.design_omega
        return all(np.allclose(x.freqresp(w), y.freqresp(w), rtol=1e-9, atol=1e-12)
                   for ra, rb in zip(a, b, strict=True) for x, y in zip(ra, rb, strict=True))

    def _check_snapshot(self, h: Any, key: str) -> dict:
        if not isinstance(h, dict):
            raise SpecError("expected an object {label, controllers, prefilters}", key=key)
        gs = h.get("controllers")
        if not isinstance(gs, list) or len(gs) != self.problem.n_loops:
            raise SpecError(f"expected {self.problem.n_loops} element lists",
                            key=f"{key}.controllers")
        fs = h.get("prefilters")
        n_f = len(self.problem.tracking_loops)
        if fs is not None and (not isinstance(fs, list) or len(fs) != n_f or not n_f):
            raise SpecError(f"expected {n_f} element lists (one per tracked reference) or "
                            "null" if n_f else "expected null: the problem has no tracking "
                            "spec", key=f"{key}.prefilters")
        return {"label": str(h.get("label", "")),
                "controllers": [check_elements(g, f"{key}.controllers[{i}]", False)
                                for i, g in enumerate(gs)],
                "prefilters": None if fs is None else
                [check_elements(f, f"{key}.prefilters[{i}]", False) for i, f in enumerate(fs)]}

    def put_design(self, payload: Any) -> dict:
        snap = self.parse_design(payload)
        with self.lock:
            self._expect(payload.get("version"))
            if snap["controllers"] != self.current["controllers"] or \
                    snap["prefilters"] != self.current["prefilters"]:
                self._push(snap)
            return self.state()

    def push_design(self, design, label: str) -> None:
        with self.lock:
            snap = self._snapshot_of(design, label)
            if snap["controllers"] != self.current["controllers"] or \
                    snap["prefilters"] != self.current["prefilters"]:
                self._push(snap)

    def parse_design(self, payload: Any) -> dict:
        """A PUT body: the §8 form (``controllers``, ``prefilters``, optional
        ``precompensator``: the spec's), or ``{"elements": {"controller": [...],
        "loop": k}}`` for loop k (1-based; default the loop on the chart), or
        ``{"elements": {"controllers": [[...], ...]}}`` for every loop; either with
        ``"prefilters": [[...], ...] | null`` (one list per tracked reference)."""
        if not isinstance(payload, dict):
            raise SpecError("expected a JSON object (a design in the design.json form)")
        label = payload.get("label", "edit")
        if not isinstance(label, str) or len(label) > 200:
            raise SpecError("expected a short string", key="label")
        if "elements" in payload:
            snap = self._parse_elements(payload["elements"], label)
            self.buildable(snap, "elements")
            return snap
        if "controller" in payload and "controllers" not in payload:
            raise SpecError("a single-loop design ('controller'); this problem has "
                            f"{self.problem.n_loops} loops and needs 'controllers'",
                            key="controller")
        fmt = payload.get("format", DESIGN_FORMAT)
        if fmt != DESIGN_FORMAT:
            raise SpecError(f"unknown design format {fmt!r} (expected '{DESIGN_FORMAT}')",
                            key="format")
        raw = payload.get("controllers")
        if not isinstance(raw, list) or len(raw) != self.problem.n_loops:
            raise SpecError(f"expected a list of {self.problem.n_loops} {{gain, zeros, "
                            "poles}} objects", key="controllers")
        gs = tuple(zpk_from_json(x, "", f"controllers[{i}]") for i, x in enumerate(raw))
        fraw = payload.get("prefilters")
        if fraw is not None and not isinstance(fraw, list):
            raise SpecError("expected a list or null", key="prefilters")
        fs = None if fraw is None else tuple(
            zpk_from_json(x, "", f"prefilters[{i}]") for i, x in enumerate(fraw))
        if payload.get("sampling_period") is not None:
            raise SpecError("multi-loop designs are continuous: sampling_period must be "
                            "null", key="sampling_period")
        alpha = payload.get("precompensator")
        if alpha is not None:
            n = self.problem.n_loops
            if not (isinstance(alpha, list) and len(alpha) == n and
                    all(isinstance(row, list) and len(row) == n for row in alpha)):
                raise SpecError(f"expected an {n}×{n} matrix (a list of rows) of {{gain, "
                                "zeros, poles}} objects or null", key="precompensator")
            alpha = tuple(tuple(zpk_from_json(x, "", f"precompensator[{i}][{j}]")
                                for j, x in enumerate(row)) for i, row in enumerate(alpha))
        return self._snapshot_of(MultiDesign(gs, fs, problem=self.problem.name,
                                             precompensator=alpha), label)

    def _parse_elements(self, els: Any, label: str) -> dict:
        cur = self.current
        if not isinstance(els, dict):
            raise SpecError("expected {controller: [...]} or {controllers: [[...], …]}",
                            key="elements")
        unknown = set(els) - {"controller", "prefilter", "controllers", "prefilters", "loop"}
        if unknown:
            raise SpecError(f"unknown key(s) {', '.join(sorted(unknown))}", key="elements")
        if els.get("prefilter") is not None:
            raise SpecError("a multi-loop design has 'prefilters' (one element list per "
                            "tracked reference), not 'prefilter'", key="elements.prefilter")
        prefilters = els["prefilters"] if "prefilters" in els else cur["prefilters"]
        if "controllers" in els:
            return self._check_snapshot({"label": label, "controllers": els["controllers"],
                                         "prefilters": prefilters}, "elements")
        if "controller" not in els:
            raise SpecError("missing 'controller' (the loop on the chart) or "
                            "'controllers'", key="elements")
        n = self.problem.n_loops
        loop = els.get("loop", self.active + 1)
        if isinstance(loop, bool) or not isinstance(loop, int) or not 1 <= loop <= n:
            raise SpecError(f"expected a loop number 1 … {n}, got {loop!r}",
                            key="elements.loop")
        gs = [list(g) for g in cur["controllers"]]
        gs[loop - 1] = els["controller"]
        try:
            return self._check_snapshot({"label": label, "controllers": gs,
                                         "prefilters": prefilters}, "elements")
        except SpecError as exc:  # (the key as the request named it)
            if exc.key and exc.key.startswith(f"elements.controllers[{loop - 1}]"):
                exc = SpecError(exc.message, key="elements.controller"
                                + exc.key[len(f"elements.controllers[{loop - 1}]"):])
            raise exc from None

    # -- what the page shows ---------------------------------------------------
    def preview(self, payload: Any) -> dict:
        """POST /api/preview of the loop on the chart (a change of another loop: 409,
        its bounds are not on the chart)."""
        els = payload.get("elements") if isinstance(payload, dict) else None
        if isinstance(els, dict) and els.get("loop", self.active + 1) != self.active + 1:
            raise Conflict(f"loop {els.get('loop')!r} is not on the chart (loop "
                           f"{self.active + 1} is, put there from another tab?): reload")
        return super().preview(payload)

    def state(self) -> dict:
        with self.lock:
            self.refresh_view()
            out = super().state()
            out["loops"] = {"active": self.active + 1, "labels": list(self.problem.loop_labels),
                            "chart": self.loop_problem.name,
                            "plant": self.loop_problem.description,
                            "cascade": self.problem.cascade is not None}
            out["khf_db_per_loop"] = list(self.design().khf_db)
            return out

    def problem_dict(self) -> dict:
        p = self.problem
        return {"name": p.name, "description": p.description, "sampling_period": None,
                "design_omega": p.design_omega.tolist(),
                "specs": [{"name": s.name, "type": s.kind} for s in p.specs],
                "has_tracking": p.has_tracking, "n_loops": p.n_loops,
                "loop_labels": list(p.loop_labels),
                "prefilter_labels": prefilter_labels(p) if p.has_tracking else [],
                "cascade": p.cascade is not None,
                "precompensator": None if p.precompensator is None else
                [[g.to_dict() for g in row] for row in p.precompensator],
                "element_parameters": {k: list(v) for k, v in PARAMETERS.items()},
                "out_dir": str(self.out_dir), "session": str(self.session_path)}

    def chart(self) -> dict:
        """GET /api/chart, and each tracked reference's tracking bounds [dB]
        (``prefilter_tracking``: the prefilter page's frequencies)."""
        out = super().chart()
        p = self.problem
        rows = []
        for k in p.tracking_loops:
            sp = next(s for s in p.tracking_specs
                      if p.cascade is not None or (k, k) in s.entries)
            w = self.omega[sp.spec.active(self.omega)]
            rows.append({"omega": w.tolist(), "upper_db": db_list(sp.spec.upper_mag(w)),
                         "lower_db": db_list(sp.spec.lower_mag(w))})
        out["prefilter_tracking"] = rows
        return out

    def session_extra(self) -> dict:
        return {"active_loop": self.active + 1}

    def resume_extra(self, data: dict) -> None:
        loop = data.get("active_loop")
        if isinstance(loop, int) and not isinstance(loop, bool) and \
                1 <= loop <= self.problem.n_loops:
            self.active = loop - 1
