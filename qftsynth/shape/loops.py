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

Takes: a MultiLoopProblem (diagonal controller, no cascade, no precompensator).
Returns: the JSON answers of :class:`~qftsynth.shape.session.ShapeSession`, with
``design`` in the form of CONTRACT §8 and ``loops`` (the loop on the chart).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import SpecError
from ..lti.tf import ZPK
from ..model.design import Design, MultiDesign, zpk_from_json
from ..model.multiloop import MultiLoopProblem
from ..synthesis.multiloop import stage_problem
from .elements import check_elements, elements_to_zpk, zpk_to_elements
from .session import ShapeSession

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
        if problem.cascade is not None:
            raise SpecError("shape of a cascade is not available yet; check its hand "
                            f"designs with: qftsynth check {problem.source} --hand NAME",
                            file=problem.source)
        if problem.precompensator is not None:
            raise SpecError("shape of a problem with a precompensator is not available yet",
                            file=problem.source, table="loops", key="precompensator")
        if start is None and problem.hand_designs:
            h = problem.hand_designs[0]
            start = MultiDesign(h.controllers, h.prefilters, problem=problem.name,
                                name=h.name)
        self.active = 0
        self._start = start or MultiDesign(tuple(ZPK(1.0) for _ in range(problem.n_loops)),
                                           problem=problem.name, name="g = 1")
        self._view_of: tuple | None = None
        super().__init__(problem, out_dir, session_path, start=self._start, say=say)

    # -- the loop on the chart ------------------------------------------------
    def _view(self, loop_problem, say) -> None:
        """(At set-up) the active loop's stage problem with the start's other loops."""
        self._say = say
        # (as the history will hold them: through the elements)
        controllers = tuple(elements_to_zpk(zpk_to_elements(g)) for g in self._start.controllers)
        super()._view(self._stage(self.active, controllers), say)
        self._view_of = (self.active, self._others(controllers))

    def _stage(self, k: int, controllers: tuple[ZPK, ...]):
        designed = {j: controllers[j] for j in range(self.problem.n_loops) if j != k}
        return stage_problem(self.problem, k, designed, ())[0]

    def _others(self, controllers: tuple[ZPK, ...]) -> tuple:
        """The other loops' controllers, as a key: the chart's loop is theirs."""
        return tuple((j, repr(g.to_dict())) for j, g in enumerate(controllers)
                     if j != self.active)

    def refresh_view(self) -> None:
        """Rebuild the chart's loop when the loop or the other loops' controllers changed."""
        controllers = self.controllers()
        key = (self.active, self._others(controllers))
        if key != self._view_of:
            ShapeSession._view(self, self._stage(self.active, controllers), self._say)
            self._view_of = key

    def select_loop(self, loop: Any) -> dict:
        """POST /api/loop {"loop": k} (1-based): put loop k on the chart."""
        n = self.problem.n_loops
        if isinstance(loop, bool) or not isinstance(loop, int) or not 1 <= loop <= n:
            raise SpecError(f"expected a loop number 1 … {n}, got {loop!r}", key="loop")
        with self.lock:
            self.active = loop - 1
            self.refresh_view()
            return self.state()

    # -- designs and snapshots -------------------------------------------------
    def controllers(self, snapshot: dict | None = None) -> tuple[ZPK, ...]:
        snap = snapshot or self.current
        return tuple(elements_to_zpk(e) for e in snap["controllers"])

    def design(self, snapshot: dict | None = None) -> MultiDesign:
        snap = snapshot or self.current
        f = None if snap["prefilters"] is None else \
            tuple(elements_to_zpk(e) for e in snap["prefilters"])
        return MultiDesign(self.controllers(snap), f, problem=self.problem.name, name="shape")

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
        return {"label": label,
                "controllers": [zpk_to_elements(g) for g in design.controllers],
                "prefilters": None if design.prefilters is None
                else [zpk_to_elements(f) for f in design.prefilters]}

    def _check_snapshot(self, h: Any, key: str) -> dict:
        if not isinstance(h, dict):
            raise SpecError("expected an object {label, controllers, prefilters}", key=key)
        gs = h.get("controllers")
        if not isinstance(gs, list) or len(gs) != self.problem.n_loops:
            raise SpecError(f"expected {self.problem.n_loops} element lists",
                            key=f"{key}.controllers")
        fs = h.get("prefilters")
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
        """A PUT body: the §8 form (``controllers``, ``prefilters``), or
        ``{"elements": {"controller": [...]}}`` for the loop on the chart, or
        ``{"elements": {"controllers": [[...], ...]}}`` for every loop."""
        if not isinstance(payload, dict):
            raise SpecError("expected a JSON object (a design in the design.json form)")
        label = payload.get("label", "edit")
        if not isinstance(label, str) or len(label) > 200:
            raise SpecError("expected a short string", key="label")
        cur = self.current
        if "elements" in payload:
            els = payload["elements"]
            if not isinstance(els, dict):
                raise SpecError("expected {controller: [...]} or {controllers: [[...], …]}",
                                key="elements")
            unknown = set(els) - {"controller", "prefilter", "controllers", "prefilters"}
            if unknown:
                raise SpecError(f"unknown key(s) {', '.join(sorted(unknown))}",
                                key="elements")
            gs = [list(g) for g in cur["controllers"]]
            if "controllers" in els:
                snap = self._check_snapshot({"label": label, "controllers": els["controllers"],
                                             "prefilters": els.get("prefilters",
                                                                   cur["prefilters"])},
                                            "elements")
            elif "controller" in els:
                gs[self.active] = check_elements(els["controller"], "elements.controller",
                                                 False)
                snap = {"label": label, "controllers": gs, "prefilters": cur["prefilters"]}
            else:
                raise SpecError("missing 'controller' (the loop on the chart) or "
                                "'controllers'", key="elements")
            self.design(snap)
            return snap
        if "controller" in payload and "controllers" not in payload:
            raise SpecError("a single-loop design ('controller'); this problem has "
                            f"{self.problem.n_loops} loops and needs 'controllers'",
                            key="controller")
        raw = payload.get("controllers")
        if not isinstance(raw, list) or len(raw) != self.problem.n_loops:
            raise SpecError(f"expected a list of {self.problem.n_loops} {{gain, zeros, "
                            "poles}} objects", key="controllers")
        gs = tuple(zpk_from_json(x, "", f"controllers[{i}]") for i, x in enumerate(raw))
        fraw = payload.get("prefilters")
        fs = None if fraw is None else tuple(
            zpk_from_json(x, "", f"prefilters[{i}]") for i, x in enumerate(fraw)) \
            if isinstance(fraw, list) else None
        if fraw is not None and not isinstance(fraw, list):
            raise SpecError("expected a list or null", key="prefilters")
        if payload.get("sampling_period") is not None:
            raise SpecError("multi-loop designs are continuous: sampling_period must be "
                            "null", key="sampling_period")
        return self._snapshot_of(MultiDesign(gs, fs, problem=self.problem.name), label)

    # -- what the page shows ---------------------------------------------------
    def state(self) -> dict:
        with self.lock:
            self.refresh_view()
            out = super().state()
            out["loops"] = {"active": self.active + 1, "labels": list(self.problem.loop_labels),
                            "chart": self.loop_problem.name}
            out["khf_db_per_loop"] = list(self.design().khf_db)
            return out

    def problem_dict(self) -> dict:
        p = self.problem
        return {"name": p.name, "description": p.description, "sampling_period": None,
                "design_omega": p.design_omega.tolist(),
                "specs": [{"name": s.name, "type": s.kind} for s in p.specs],
                "has_tracking": False, "n_loops": p.n_loops,
                "out_dir": str(self.out_dir), "session": str(self.session_path)}
