"""Multi-loop spec files (CONTRACT §8) → :class:`~qftsynth.model.multiloop.MultiLoopProblem`.

:func:`qftsynth.io.spec.loads_spec` hands a file here when it describes a
multi-loop problem (:func:`is_multiloop`: a plant matrix, a ``[cascade]`` or
``[loops]`` table, ``[[controller]]`` tables, or hand designs with
``controllers``), with its own loader, whose checks (tables and keys with the
nearest valid key, numbers, transfer functions, parameters, frequencies,
templates, verification, controller structures, step targets) are used
unchanged; every error names the file, the table (an entry of an array of
tables counted from 1: ``[[specs]] #3``) and the key, and says what was
expected. This module never imports the SISO loader (it is given it).

Takes: the parsed TOML and the SISO loader.  Returns: :class:`MultiLoopProblem`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from ..errors import SpecError
from ..model.mimo import MAX_LOOPS, MatrixPlant, StateSpaceMatrixPlant, TransferMatrixPlant
from ..model.multiloop import (
    CASCADE_LOOPS,
    MULTI_SPEC_TYPES,
    OTHER_LOOP,
    Cascade,
    LoopSpec,
    MultiHandDesign,
    MultiLoopProblem,
)
from ..model.precompensator import dc_inverse
from ..model.problem import ControllerStructure, PrefilterStructure

__all__ = ["is_multiloop", "multiloop_problem", "MULTI_TOP_KEYS", "MULTI_SPEC_KEYS",
           "LOOPS_KEYS", "CASCADE_KEYS", "MULTI_HAND_KEYS"]

MULTI_TOP_KEYS = {"name", "description", "plant", "templates", "frequencies", "specs",
                  "controller", "prefilter", "hand_designs", "verification", "loops",
                  "cascade"}
_COMMON = {"type", "band", "name"}
MULTI_SPEC_KEYS = {
    "stability": _COMMON | {"bound", "entries", "loop", "other_loop"},
    "tracking": _COMMON | {"upper", "lower", "step", "entries"},
    "output_disturbance": _COMMON | {"bound", "entries"},
    "input_disturbance": _COMMON | {"bound", "entries"},
    "control_effort": _COMMON | {"bound", "entries"},
    "coupling": _COMMON | {"bound", "entries"},
}
LOOPS_KEYS = {"order", "precompensator"}
CASCADE_KEYS = {"inner"}
MULTI_HAND_KEYS = {"name", "controllers", "prefilters"}


def is_multiloop(data: Any) -> bool:
    """Whether parsed TOML describes a multi-loop problem: a ``[cascade]`` or ``[loops]``
    table, ``[[controller]]`` tables, a plant matrix (``num`` a matrix of coefficient
    lists, or ``B`` with several columns and ``C`` with several rows), or a hand design
    with ``controllers``. Nothing a SISO spec may hold answers True."""
    if not isinstance(data, Mapping):
        return False
    if "cascade" in data or "loops" in data or isinstance(data.get("controller"), list):
        return True
    plant = data.get("plant")
    if isinstance(plant, Mapping):
        num = plant.get("num")
        if isinstance(num, list) and num and isinstance(num[0], list):
            return True
        b, c = plant.get("B"), plant.get("C")
        if _rows_of(b) and _rows_of(c) and len(c) >= 2 and \
                all(len(r) >= 2 for r in b):
            return True
    hands = data.get("hand_designs")
    return isinstance(hands, list) and any(isinstance(h, Mapping) and "controllers" in h
                                           for h in hands)


def _rows_of(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(r, list) for r in value)


def multiloop_problem(loader: Any, data: Mapping[str, Any]) -> MultiLoopProblem:
    """The multi-loop problem of parsed TOML ``data``, read with ``loader`` (the SISO
    loader of :mod:`qftsynth.io.spec`, for its checks and its file name)."""
    return _MultiLoader(loader).problem(data)


class _MultiLoader:
    def __init__(self, loader: Any) -> None:
        self.base = loader
        self.file = loader.file

    def err(self, message: str, table: str | None = None, key: str | None = None
            ) -> SpecError:
        return self.base.err(message, table, key)

    def problem(self, data: Mapping[str, Any]) -> MultiLoopProblem:
        base = self.base
        base.table(data, None, MULTI_TOP_KEYS, ("name", "plant", "frequencies", "specs"))
        name = base.string(data["name"], None, "name").strip()
        if not name:
            raise self.err("must not be empty", None, "name")
        if any(c in name for c in "/\\\0") or name in (".", ".."):
            raise self.err("must be a short id without path separators", None, "name")
        description = base.string(data.get("description", ""), None, "description")
        cascade = self.cascade(data["cascade"]) if "cascade" in data else None
        plant = self.plant(data["plant"], cascade)
        n = 2 if cascade is not None else plant.shape[0]
        sampling = base.sampling(data.get("templates", {}))
        design, check = base.frequencies(data["frequencies"])
        verification = base.verification(data.get("verification", {}))
        specs = self.specs(data["specs"], None if cascade is not None else n)
        controllers = self.controllers(data.get("controller"), n, cascade is not None)
        order = self.loop_order(data["loops"], n) if "loops" in data else None
        galpha, galpha_note = self.precompensator(data.get("loops", {}), plant, n)
        tracked = _tracked(specs)
        prefilters = self.prefilters(data["prefilter"], len(tracked)) \
            if "prefilter" in data else None
        if prefilters is not None and not tracked:
            raise self.err("a prefilter needs a tracking spec (no [[specs]] table has type "
                           "= \"tracking\")", "prefilter")
        hands = self.hand_designs(data.get("hand_designs", []), n, len(tracked),
                                  cascade is not None)
        try:
            problem = MultiLoopProblem(
                name=name, plant=plant, specs=tuple(specs), design_omega=design,
                check_omega=check, sampling=sampling, verification=verification,
                controllers=controllers, prefilters=prefilters, loop_order=order,
                cascade=cascade, hand_designs=tuple(hands), description=description,
                source=self.file, precompensator=galpha, precompensator_note=galpha_note)
        except SpecError as exc:
            raise exc.located(file=self.file) from None
        base.validate_plant(problem)
        return problem

    # -- the plant --------------------------------------------------------------
    def plant(self, value: Any, cascade: Cascade | None) -> MatrixPlant:
        base = self.base
        parameters = base.parameters(value)  # the [plant] keys, its form, its parameters
        base.lets(value)
        let = dict(value.get("let", {}))
        delay = value.get("delay", 0.0)
        self.delay_entries(delay)
        try:
            if "A" in value:
                plant = StateSpaceMatrixPlant(value["A"], value["B"], value["C"],
                                              value.get("D"), parameters, let=let,
                                              delay=delay)
            else:
                num, den = value["num"], value["den"]
                if cascade is not None:
                    num, den, delay = _as_column(num, den, delay)
                self.coefficients(num, "num", 3)
                self.coefficients(den, "den", 1 if _flat(den) else 3)
                plant = TransferMatrixPlant(num, den, parameters, let=let, delay=delay)
        except SpecError as exc:
            raise exc.located(file=self.file, table="plant") from None
        n_out, n_in = plant.shape
        if cascade is None and (n_out != n_in or not 2 <= n_out <= MAX_LOOPS):
            what = "square" if n_out != n_in else f"of 2 to {MAX_LOOPS} loops"
            raise self.err(f"the plant matrix is {n_out}×{n_in}: a diagonal controller needs "
                           f"a square matrix {what} (output i closed to input i)", "plant",
                           "A" if "A" in value else "num")
        if cascade is not None and (n_out, n_in) != (2, 1):
            raise self.err(f"a cascade plant is a column of two (one input; the inner and "
                           f"the outer output), got {n_out}×{n_in}", "plant",
                           "A" if "A" in value else "num")
        return plant

    def coefficients(self, value: Any, key: str, depth: int) -> None:
        """Every coefficient a number or an expression string, finite; ``depth`` 1 for a
        coefficient list, 3 for a matrix of them."""
        if depth == 1:
            if not isinstance(value, list) or not value:
                raise self.err("expected a non-empty list of coefficients (descending "
                               "powers of s)", "plant", key)
            for i, c in enumerate(value):
                if isinstance(c, bool) or not isinstance(c, int | float | str):
                    raise self.err(f"coefficient {i} must be a number or an expression "
                                   f"string, got {self.base.kind(c)}", "plant", key)
                if isinstance(c, float) and not math.isfinite(c):
                    raise self.err(f"coefficient {i} must be finite, got {c}", "plant", key)
            return
        if not isinstance(value, list) or not value:
            raise self.err("expected a matrix of coefficient lists, one row per output, e.g. "
                           '[[["a"], ["1"]], [["1"], ["8"]]]', "plant", key)
        for i, row in enumerate(value):
            if not isinstance(row, list) or not row:
                raise self.err(f"row {i + 1} must be a list of entries (each a list of "
                               f"coefficients), got {self.base.kind(row)}", "plant", key)
            for j, entry in enumerate(row):
                try:
                    self.coefficients(entry, key, 1)
                except SpecError as exc:
                    raise self.err(f"entry ({i + 1}, {j + 1}): {exc.message}", "plant",
                                   key) from None

    def delay_entries(self, delay: Any) -> None:
        items = [delay] if not isinstance(delay, list) else \
            [x for row in delay for x in (row if isinstance(row, list) else [row])]
        for x in items:
            if isinstance(x, bool) or not isinstance(x, int | float | str):
                raise self.err("expected a number, an expression string or a matrix of them, "
                               f"got {self.base.kind(x)}", "plant", "delay")
            if isinstance(x, int | float):
                self.base.number(x, "plant", "delay", minimum=0.0)

    def cascade(self, value: Any) -> Cascade:
        t = self.base.table(value, "cascade", CASCADE_KEYS, ("inner",))
        inner = t["inner"]
        if isinstance(inner, bool) or inner not in (1, 2):
            raise self.err(f"expected the row of the inner measurement in the plant column, "
                           f"1 or 2, got {self.base.kind(inner)}", "cascade", "inner")
        return Cascade(inner - 1)

    # -- specs ------------------------------------------------------------------
    def specs(self, value: Any, n: int | None) -> list[LoopSpec]:
        base = self.base
        if not isinstance(value, list) or not value:
            raise self.err("expected at least one [[specs]] table", None, "specs")
        out = []
        for i, item in enumerate(value):
            where = base.entry("specs", i)
            if not isinstance(item, Mapping):
                raise self.err(f"must be a table, got {base.kind(item)}", where)
            if "type" not in item:
                raise self.err("missing required key", where, "type")
            kind = item["type"]
            if kind in ("margins", "general"):
                raise self.err(f"{kind} specs are for single loops; a multi-loop problem "
                               f"takes {', '.join(MULTI_SPEC_TYPES)}", where, "type")
            if not isinstance(kind, str) or kind not in MULTI_SPEC_TYPES:
                hint = base.nearest(str(kind), list(MULTI_SPEC_TYPES))
                extra = f"; did you mean '{hint}'?" if hint else ""
                raise self.err(f"unknown spec type {kind!r}{extra} (a multi-loop problem "
                               f"takes {', '.join(MULTI_SPEC_TYPES)})", where, "type")
            where = f"{where} ({kind})"
            keys = MULTI_SPEC_KEYS[kind] - ({"entries"} if n is None else {"loop"})
            self.spec_keys(item, where, kind, keys, n)
            out.append(self.spec(item, where, kind, n))
        return out

    def spec_keys(self, item: Mapping[str, Any], where: str, kind: str, keys: set[str],
                  n: int | None) -> None:
        if n is not None and "loop" in item:
            raise self.err("'loop' names a cascade's loop (\"inner\" or \"outer\"); a MIMO "
                           "spec selects its entries with 'entries'", where, "loop")
        if n is not None and "other_loop" in item:
            raise self.err("'other_loop' is for a cascade's stability specs", where,
                           "other_loop")
        if n is None and "entries" in item:
            raise self.err("a cascade has no matrix entries: its specs are about the outer "
                           "output (stability: the loop named by 'loop')", where, "entries")
        required = ("bound",) if "bound" in keys else ()
        self.base.table(item, where, keys, required)

    def spec(self, item: Mapping[str, Any], where: str, kind: str, n: int | None) -> LoopSpec:
        base = self.base
        band = base.band(item["band"], where) if "band" in item else (0.0, math.inf)
        name = base.string(item["name"], where, "name") if "name" in item else ""
        step = None
        if kind == "tracking":
            bound, lower, step = self.tracking(item, where)
        else:
            bound, lower = base.tf(item["bound"], where, "bound"), None
        for w, label in ((bound, "upper" if kind == "tracking" else "bound"), (lower, "lower")):
            if w is not None and not w.is_proper and not math.isfinite(band[1]):
                raise self.err("weight is improper (more zeros than poles) and the band is "
                               "unbounded; give the spec a finite 'band' or use a proper "
                               "weight", where, label)
        loop = item.get("loop")
        if loop is not None and loop not in CASCADE_LOOPS:
            raise self.err(f"expected \"inner\" or \"outer\", got {base.kind(loop)}", where,
                           "loop")
        other = item.get("other_loop", "closed")
        if other not in OTHER_LOOP:
            raise self.err(f"expected \"closed\" (the default) or \"open\", got "
                           f"{base.kind(other)}", where, "other_loop")
        try:
            spec = LoopSpec.make(kind, bound, lower=lower, band=band, name=name,
                                 entries=item.get("entries"), loop=loop, n=n, step=step,
                                 other=other)
        except SpecError as exc:
            key = exc.key or ("bound" if kind != "tracking" else None)
            if "band" in exc.message:
                key = "band"
            raise SpecError(exc.message, file=self.file, table=where, key=key) from None
        if kind == "tracking":
            base.check_tracking_order(spec.spec, where)
        return spec

    def tracking(self, item: Mapping[str, Any], where: str):
        base = self.base
        if "step" in item:
            for key in ("upper", "lower"):
                if key in item:
                    raise self.err("give either 'step' (targets the tool turns into bounds) "
                                   "or 'upper' and 'lower', not both", where, key)
            step = base.step_targets(item["step"], where)
            models = base.tracking_models(step, where)
            return models.upper, models.lower, step
        for key in ("upper", "lower"):
            if key not in item:
                raise self.err("missing required key (or give 'step' targets instead of "
                               "'upper' and 'lower')", where, key)
        return base.tf(item["upper"], where, "upper"), base.tf(item["lower"], where,
                                                               "lower"), None

    # -- loops, controllers, prefilters, hand designs -----------------------------
    def controllers(self, value: Any, n: int, cascade: bool
                    ) -> tuple[ControllerStructure, ...]:
        who = "g1 (outer), then g2 (inner)" if cascade else "loop 1 first"
        if value is None:
            return ()
        if not isinstance(value, list):
            raise self.err(f"a multi-loop problem takes one [[controller]] table per loop "
                           f"({n}: {who}), got {self.base.kind(value)}", "controller")
        if len(value) != n:
            raise self.err(f"{len(value)} [[controller]] tables for {n} loops: give one per "
                           f"loop, {who}", "controller")
        out = []
        for i, item in enumerate(value):
            where = self.base.entry("controller", i)
            try:
                structure = self.base.controller(item)
            except SpecError as exc:
                table = where if exc.table in (None, "controller") else exc.table
                raise SpecError(exc.message, file=self.file, table=table,
                                key=exc.key) from None
            if structure.fixed is not None:
                raise self.err("fixed controller elements are for single loops yet", where,
                               "fixed")
            out.append(structure)
        return tuple(out)

    def prefilters(self, value: Any, n_tracked: int) -> tuple[PrefilterStructure, ...]:
        items = value if isinstance(value, list) else [value] * max(1, n_tracked)
        if isinstance(value, list) and len(value) != n_tracked:
            raise self.err(f"{len(value)} [[prefilter]] tables for {n_tracked} tracked "
                           "loop(s): give one per loop with a tracking spec, or one "
                           "[prefilter] table for all", "prefilter")
        out = []
        for i, item in enumerate(items):
            try:
                out.append(self.base.prefilter(item))
            except SpecError as exc:
                table = self.base.entry("prefilter", i) if isinstance(value, list) else \
                    "prefilter"
                raise SpecError(exc.message, file=self.file, table=table,
                                key=exc.key) from None
        return tuple(out)

    def loop_order(self, value: Any, n: int) -> tuple[int, ...]:
        t = self.base.table(value, "loops", LOOPS_KEYS)
        if "order" not in t:
            return None
        order = t["order"]
        if not isinstance(order, list) or any(isinstance(i, bool) or not isinstance(i, int)
                                              for i in order) \
                or sorted(order) != list(range(1, n + 1)):
            raise self.err(f"expected every loop once, e.g. {list(range(1, n + 1))} (1-based"
                           + ("; 1 is the outer loop g1, 2 the inner g2" if n == 2 else "")
                           + f"), got {order!r}", "loops", "order")
        return tuple(i - 1 for i in order)

    def precompensator(self, loops: Mapping[str, Any], plant, n: int) -> tuple:
        """``[loops] precompensator``: ``"dc_inverse"`` or an n × n matrix (a list of rows)
        of transfer functions; (Gα or None, where it came from)."""
        value = loops.get("precompensator") if isinstance(loops, Mapping) else None
        if value is None:
            return None, ""
        if value == "dc_inverse":
            try:
                return dc_inverse(plant), ("the nominal plant's DC inverse, its diagonal "
                                           "scaled to 1 (\"dc_inverse\")")
            except SpecError as exc:
                raise self.err(exc.message, "loops", "precompensator") from None
        if not isinstance(value, list) or len(value) != n or any(
                not isinstance(row, list) or len(row) != n for row in value):
            raise self.err(f"expected \"dc_inverse\" or a {n}×{n} matrix (a list of {n} rows "
                           "of transfer functions, e.g. [[1, {num = [-0.5], den = [1, 1]}], "
                           f"[0, 1]]), got {self.base.kind(value)}", "loops", "precompensator")
        rows = []
        for i, row in enumerate(value):
            out = []
            for j, item in enumerate(row):
                try:
                    tf = self.base.tf(item, "loops", "precompensator")
                except SpecError as exc:
                    raise self.err(f"entry ({i + 1}, {j + 1}): {exc.message}", "loops",
                                   "precompensator") from None
                if not tf.is_proper:
                    raise self.err(f"entry ({i + 1}, {j + 1}) is improper (more zeros than "
                                   "poles)", "loops", "precompensator")
                out.append(tf)
            rows.append(tuple(out))
        return tuple(rows), "given in [loops] precompensator"

    def hand_designs(self, value: Any, n: int, n_tracked: int, cascade: bool
                     ) -> list[MultiHandDesign]:
        base = self.base
        if not isinstance(value, list):
            raise self.err("expected [[hand_designs]] tables", None, "hand_designs")
        out: list[MultiHandDesign] = []
        for i, item in enumerate(value):
            where = base.entry("hand_designs", i)
            if isinstance(item, Mapping) and "controller" in item:
                raise self.err("a multi-loop hand design lists 'controllers' (one per loop"
                               + (": g1 outer, g2 inner" if cascade else "") + ")", where,
                               "controller")
            base.table(item, where, MULTI_HAND_KEYS, ("name", "controllers"))
            name = base.string(item["name"], where, "name")
            if any(h.name == name for h in out):
                raise self.err(f"duplicate hand design name '{name}'", where, "name")
            controllers = self.tf_list(item["controllers"], where, "controllers", n,
                                       "one per loop" + (" (g1 outer, g2 inner)"
                                                         if cascade else ""))
            prefilters = None
            if "prefilters" in item:
                prefilters = self.tf_list(item["prefilters"], where, "prefilters", n_tracked,
                                          "one per loop with a tracking spec")
            out.append(MultiHandDesign(name, controllers, prefilters))
        return out

    def tf_list(self, value: Any, where: str, key: str, count: int, what: str) -> tuple:
        if not isinstance(value, list):
            raise self.err(f"expected a list of transfer functions ({what}), got "
                           f"{self.base.kind(value)}", where, key)
        if len(value) != count:
            raise self.err(f"{len(value)} transfer functions, expected {count} ({what})",
                           where, key)
        out = []
        for k, item in enumerate(value):
            try:
                tf = self.base.tf(item, where, key)
            except SpecError as exc:
                raise self.err(f"#{k + 1}: {exc.message}", where, key) from None
            if not tf.is_proper:
                raise self.err(f"#{k + 1} is improper (more zeros than poles): the "
                               "multi-loop closed loop is formed in state space; add a "
                               "filter pole per extra zero", where, key)
            out.append(tf)
        return tuple(out)


def _flat(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and \
        all(not isinstance(v, list) for v in value)


def _as_column(num: Any, den: Any, delay: Any) -> tuple[Any, Any, Any]:
    """A cascade column written per output (``num = [["k"], ["k"]]``: one coefficient
    list per row) as the n × 1 matrix form (``[[["k"]], [["k"]]]``)."""
    def column(value: Any) -> Any:
        if isinstance(value, list) and value and all(_flat(r) for r in value):
            return [[r] for r in value]
        return value

    if isinstance(delay, list) and delay and not any(isinstance(x, list) for x in delay):
        delay = [[x] for x in delay]
    return column(num), den if _flat(den) else column(den), delay


def _tracked(specs: list[LoopSpec]) -> tuple[int, ...]:
    loops = set()
    for sp in specs:
        if sp.kind == "tracking":
            loops |= {i for i, _ in sp.entries} if sp.entries else {0}
    return tuple(sorted(loops))
