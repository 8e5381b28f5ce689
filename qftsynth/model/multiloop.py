"""Multi-loop QFT problems (CONTRACT §8): a plant matrix with a diagonal controller,
or a cascade of an inner and an outer loop on one actuator.

* MIMO: an n × n plant (2 ≤ n ≤ 4), G = diag(g_1 … g_n), F = diag(f_1 … f_n);
  loop i feeds output i back to input i. Each :class:`LoopSpec` constrains
  selected entries of one closed-loop matrix: T = P·G·(I + P·G)⁻¹
  (``stability``), S = (I + P·G)⁻¹ (``output_disturbance``), S·P
  (``input_disturbance``), G·S (``control_effort``), T·F (``tracking`` on the
  diagonal, ``coupling`` off it).
* Cascade: one input, two outputs (the inner and the outer measurement); g1
  closes the outer output and drives the inner loop's reference, g2 closes the
  inner output. ``stability`` names its loop (``inner`` | ``outer``, the other
  loop closed); the other kinds are about the outer output and the outer
  reference.

Loops are numbered from 0 here (1 in files): MIMO loop i is output i; a
cascade's loop 0 is the outer controller g1, loop 1 the inner g2.

Takes: a plant matrix, specs, frequencies.  Returns: :class:`MultiLoopProblem`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import SpecError
from ..lti.tf import ZPK
from .mimo import MAX_LOOPS, MatrixPlant
from .problem import (
    ControllerStructure,
    PrefilterStructure,
    Sampling,
    Spec,
    VerificationSampling,
    as_zpk,
    frequency_grid,
)

__all__ = ["LoopSpec", "Cascade", "MultiHandDesign", "MultiLoopProblem",
           "MULTI_SPEC_TYPES", "ENTRY_SELECTIONS", "CASCADE_LOOPS", "OTHER_LOOP", "MATRIX_OF",
           "select_entries", "entry_label"]

#: the spec types of a multi-loop problem
MULTI_SPEC_TYPES = ("stability", "tracking", "output_disturbance", "input_disturbance",
                    "control_effort", "coupling")
#: the named entry selections (or a list of 1-based (i, j) pairs)
ENTRY_SELECTIONS = ("diagonal", "off_diagonal", "all")
#: a cascade's loops, in the order of its controllers [g1, g2]
CASCADE_LOOPS = ("outer", "inner")
#: a cascade stability spec's other loop: closed (CONTRACT §8) or open (the QFT
#: Toolbox's inner margin, T2 = P2·G2/(1 + P2·G2), examples 7 and 8)
OTHER_LOOP = ("closed", "open")
#: the closed-loop matrix each kind constrains (MIMO), by the letters of CONTRACT §8
MATRIX_OF = {"stability": "T", "output_disturbance": "S", "input_disturbance": "SP",
             "control_effort": "GS", "tracking": "TF", "coupling": "TF"}
_MEANING = {"T": "T = P·G·(I + P·G)^-1", "S": "S = (I + P·G)^-1", "SP": "S·P",
            "GS": "G·S", "TF": "T·F"}
_CASCADE_MEANING = {
    "stability:outer": "|L1/(1 + L1)|, L1 = g1·g2·p_outer/(1 + g2·p_inner) (inner loop closed)",
    "stability:inner": "|L2/(1 + L2)|, L2 = g2·p_inner/(1 + g1·g2·p_outer) (outer loop closed)",
    "stability:outer:open": "|L1/(1 + L1)|, L1 = g1·g2·p_outer (inner loop open)",
    "stability:inner:open": "|L2/(1 + L2)|, L2 = g2·p_inner (outer loop open)",
    "output_disturbance": "|y_outer/d| = |(1 + g2·p_inner)/(1 + g2·p_inner + g1·g2·p_outer)|",
    "input_disturbance": "|y_outer/d_in| = |p_outer/(1 + g2·p_inner + g1·g2·p_outer)|",
    "control_effort": "|u/r| = |g1·g2/(1 + g2·p_inner + g1·g2·p_outer)|",
    "tracking": "|y_outer/r| = |F·g1·g2·p_outer/(1 + g2·p_inner + g1·g2·p_outer)|",
}


def select_entries(selection: str | list, n: int, kind: str) -> tuple[tuple[int, int], ...]:
    """The zero-based (i, j) entries of an n × n matrix that ``selection`` names:
    ``"diagonal"``, ``"off_diagonal"``, ``"all"`` or a list of 1-based [i, j] pairs.
    SpecError (key ``entries``) for an unknown name, a malformed pair, an index out
    of range, a repeated entry, or an entry the kind does not allow (tracking: the
    diagonal; coupling: off it)."""
    if isinstance(selection, str):
        if selection not in ENTRY_SELECTIONS:
            raise SpecError(f"unknown entry selection {selection!r}; use "
                            f"{', '.join(ENTRY_SELECTIONS)} or a list of [i, j] pairs "
                            "(1-based)", key="entries")
        out = tuple((i, j) for i in range(n) for j in range(n)
                    if selection == "all" or (i == j) == (selection == "diagonal"))
    else:
        if not isinstance(selection, list | tuple) or not selection:
            raise SpecError("expected \"diagonal\", \"off_diagonal\", \"all\" or a non-empty "
                            "list of [i, j] pairs (1-based)", key="entries")
        pairs = []
        for k, pair in enumerate(selection):
            if not (isinstance(pair, list | tuple) and len(pair) == 2 and
                    all(isinstance(x, int) and not isinstance(x, bool) for x in pair)):
                raise SpecError(f"entry #{k + 1} must be a pair [i, j] of whole numbers "
                                f"(1-based), got {pair!r}", key="entries")
            i, j = pair
            if not (1 <= i <= n and 1 <= j <= n):
                raise SpecError(f"entry [{i}, {j}] is outside the {n}×{n} plant (indices "
                                f"run from 1 to {n})", key="entries")
            if (i - 1, j - 1) in pairs:
                raise SpecError(f"entry [{i}, {j}] is listed twice", key="entries")
            pairs.append((i - 1, j - 1))
        out = tuple(pairs)
    if kind == "tracking" and any(i != j for i, j in out):
        raise SpecError("tracking applies to diagonal entries of T·F (each output to its "
                        "own reference); bound the others with a 'coupling' spec",
                        key="entries")
    if kind == "coupling" and any(i == j for i, j in out):
        raise SpecError("coupling applies to off-diagonal entries of T·F (output i to "
                        "reference j ≠ i); a diagonal entry is a 'tracking' spec",
                        key="entries")
    return out


def entry_label(kind: str, entry: tuple[int, int] | None, loop: str | None = None) -> str:
    """How a table names one constrained entry: ``s12`` (1-based, the matrix's letter),
    ``tf21``, or a cascade's ``outer``/``inner``/``outer output``."""
    if entry is None:
        return loop if loop is not None else "outer output"
    letter = {"T": "t", "S": "s", "SP": "sp", "GS": "gs", "TF": "tf"}[MATRIX_OF[kind]]
    return f"{letter}{entry[0] + 1}{entry[1] + 1}"


@dataclass(frozen=True)
class LoopSpec:
    """One spec of a multi-loop problem.

    Attributes
    ----------
    kind : str
        One of :data:`MULTI_SPEC_TYPES`.
    spec : Spec
        The weight(s), band, name and step targets, as a SISO spec holds them
        (``spec.kind`` is the SISO kind it reads like; a coupling or off-diagonal
        entry reads like |X| ≤ |W|).
    entries : tuple of (int, int)
        MIMO: the constrained entries, zero-based (i, j); empty for a cascade.
    loop : str or None
        Cascade ``stability``: ``"outer"`` or ``"inner"``.
    other : str
        Cascade ``stability``: the other loop ``"closed"`` (CONTRACT §8, default) or
        ``"open"`` (the QFT Toolbox's margin of a loop designed first).
    """

    kind: str
    spec: Spec
    entries: tuple[tuple[int, int], ...] = ()
    loop: str | None = None
    other: str = "closed"

    def __post_init__(self) -> None:
        if self.kind not in MULTI_SPEC_TYPES:
            raise SpecError(f"unknown multi-loop spec type '{self.kind}'; use one of "
                            f"{', '.join(MULTI_SPEC_TYPES)}")
        if not isinstance(self.spec, Spec):
            raise SpecError("LoopSpec.spec must be a Spec")
        if self.loop is not None and self.loop not in CASCADE_LOOPS:
            raise SpecError(f"loop must be \"outer\" or \"inner\", got {self.loop!r}",
                            key="loop")
        object.__setattr__(self, "entries", tuple((int(i), int(j)) for i, j in self.entries))
        if self.other not in OTHER_LOOP:
            raise SpecError(f"other_loop must be \"closed\" or \"open\", got {self.other!r}",
                            key="other_loop")
        if self.other == "open" and self.loop is None:
            raise SpecError("other_loop is for a cascade's stability specs (the loop named "
                            "by 'loop')", key="other_loop")

    @classmethod
    def make(cls, kind: str, bound: object = None, *, lower: object = None,
             band=(0.0, math.inf), name: str = "", entries: str | list | None = None,
             loop: str | None = None, n: int | None = None, step=None,
             other: str = "closed") -> LoopSpec:
        """A spec from its parts: ``entries`` (a selection for an n × n plant, default
        diagonal; coupling: off-diagonal) for MIMO (``n`` given), ``loop`` for a
        cascade's stability spec (``n`` None)."""
        if kind not in MULTI_SPEC_TYPES:
            raise SpecError(f"unknown multi-loop spec type '{kind}'; use one of "
                            f"{', '.join(MULTI_SPEC_TYPES)}", key="type")
        selected: tuple[tuple[int, int], ...] = ()
        if n is not None:
            if loop is not None:
                raise SpecError("'loop' names a cascade's loop; a MIMO spec selects its "
                                "entries with 'entries'", key="loop")
            default = "off_diagonal" if kind == "coupling" else "diagonal"
            selected = select_entries(entries if entries is not None else default, n, kind)
        else:
            if entries is not None:
                raise SpecError("a cascade has no matrix entries: its specs are about the "
                                "outer output (stability: the loop named by 'loop')",
                                key="entries")
            if kind == "coupling":
                raise SpecError("a cascade has one reference: coupling is for plant "
                                "matrices", key="type")
            if kind == "stability" and loop is None:
                raise SpecError("a cascade's stability spec names its loop: loop = "
                                "\"inner\" or \"outer\"", key="loop")
            if kind != "stability" and loop is not None:
                raise SpecError(f"'loop' is for stability specs; a cascade's {kind} is "
                                "about the outer output", key="loop")
        siso = _siso_kind(kind, selected)
        if siso == "tracking":
            spec = Spec("tracking", as_zpk(bound), as_zpk(lower), band=tuple(band),
                        name=name or kind, step=step)
        else:
            spec = Spec(siso, as_zpk(bound), band=tuple(band), name=name or kind)
        return cls(kind, spec, selected, loop, other)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def band(self) -> tuple[float, float]:
        """[rad/s], the spec's band."""
        return self.spec.band

    @property
    def matrix(self) -> str:
        """The closed-loop quantity: ``T``, ``S``, ``SP``, ``GS``, ``TF`` (MIMO), or a
        cascade's ``T:outer`` / ``T:inner`` for its stability specs."""
        if self.loop is not None:
            return f"T:{self.loop}" + (":open" if self.other == "open" else "")
        return MATRIX_OF[self.kind]

    @property
    def meaning(self) -> str:
        if not self.entries:
            return _CASCADE_MEANING[self.matrix.replace("T:", "stability:") if self.loop
                                    else self.kind]
        bound = "lower <= |entry| <= upper" if self.kind == "tracking" else "|entry| <= |W|"
        return f"{bound}, entries of {_MEANING[MATRIX_OF[self.kind]]}"

    def rows(self) -> list[tuple[str, tuple[int, int] | None]]:
        """(label, entry) of each constrained entry (a cascade spec: one row)."""
        if not self.entries:
            label = entry_label(self.kind, None, self.loop)
            if self.other == "open":
                label += f" ({CASCADE_LOOPS[self.loop == 'outer']} open)"
            return [(label, None)]
        return [(entry_label(self.kind, e), e) for e in self.entries]


def _siso_kind(kind: str, entries: tuple[tuple[int, int], ...]) -> str:
    """The SISO kind a spec's entries read like: stability keeps its checks (|T| -> 1
    where the gain is high) on the diagonal only; an off-diagonal T or T·F entry is a
    plain |X| <= |W| (carried as an output_disturbance spec)."""
    if kind == "coupling":
        return "output_disturbance"
    if kind == "stability" and any(i != j for i, j in entries):
        return "output_disturbance"
    return kind


@dataclass(frozen=True)
class Cascade:
    """A cascade (CONTRACT §8): ``inner`` is the plant row of the inner measurement
    (zero-based); the other row is the outer output."""

    inner: int = 0

    def __post_init__(self) -> None:
        if self.inner not in (0, 1):
            raise SpecError(f"inner must be row 1 or 2 of the plant column, got "
                            f"{self.inner + 1}", table="cascade", key="inner")

    @property
    def outer(self) -> int:
        return 1 - self.inner


@dataclass(frozen=True)
class MultiHandDesign:
    """Given controllers (one per loop; a cascade: [g1 outer, g2 inner]) and prefilters."""

    name: str
    controllers: tuple[ZPK, ...]
    prefilters: tuple[ZPK, ...] | None = None


@dataclass(frozen=True)
class MultiLoopProblem:
    """A multi-loop QFT design problem (CONTRACT §8).

    Attributes
    ----------
    name : str
    plant : MatrixPlant
        n × n (MIMO, 2 ≤ n ≤ 4) or 2 × 1 (cascade).
    specs : tuple of LoopSpec
    design_omega, check_omega : ndarray [rad/s]
        As :class:`~qftsynth.Problem` (the same default check grid).
    sampling, verification : as :class:`~qftsynth.Problem`
    controllers : tuple of ControllerStructure
        One per loop (default: a static gain each).
    prefilters : tuple of PrefilterStructure or None
        One per loop with a tracking spec (MIMO: loop i, tracking of t_ii; a
        cascade: the outer reference's), None without tracking.
    loop_order : tuple of int or None
        The order in which loops are designed (zero-based), None: the tool chooses.
    cascade : Cascade or None
    hand_designs : tuple of MultiHandDesign
    precompensator : n × n tuple of ZPK, or None
        Gα of a non-diagonal controller G = Gα·diag(g) (``[loops] precompensator``;
        :mod:`qftsynth.model.precompensator`); the hand designs' and the
        synthesized controllers are then diag(g). None: G = diag(g).
    precompensator_note : str
        Where Gα came from, for reports.
    """

    name: str
    plant: MatrixPlant
    specs: tuple[LoopSpec, ...]
    design_omega: np.ndarray
    check_omega: np.ndarray | None = None
    sampling: Sampling = field(default_factory=Sampling)
    verification: VerificationSampling = field(default_factory=VerificationSampling)
    controllers: tuple[ControllerStructure, ...] = ()
    prefilters: tuple[PrefilterStructure, ...] | None = None
    loop_order: tuple[int, ...] | None = None
    cascade: Cascade | None = None
    hand_designs: tuple[MultiHandDesign, ...] = ()
    description: str = ""
    source: str | None = None
    precompensator: tuple[tuple[ZPK, ...], ...] | None = None
    precompensator_note: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise SpecError("problem name must be a non-empty string", key="name")
        if not isinstance(self.plant, MatrixPlant):
            raise SpecError("plant must be a MatrixPlant (TransferMatrixPlant or "
                            "StateSpaceMatrixPlant)")
        self._check_shape()
        n = self.n_loops
        specs = tuple(self.specs)
        if not specs:
            raise SpecError("at least one spec is needed", table="specs")
        for sp in specs:
            if not isinstance(sp, LoopSpec):
                raise SpecError(f"specs must be LoopSpec objects, got {type(sp).__name__}")
            if self.cascade is None and not sp.entries:
                raise SpecError(f"spec '{sp.name}' selects no entry of the plant matrix")
            if any(not (0 <= i < n and 0 <= j < n) for i, j in sp.entries):
                raise SpecError(f"spec '{sp.name}' names an entry outside the {n}×{n} plant",
                                table="specs", key="entries")
        object.__setattr__(self, "specs", _unique_names(specs))
        design = frequency_grid(self.design_omega, "design")
        object.__setattr__(self, "design_omega", design)
        if self.check_omega is None:
            check = np.logspace(np.log10(design[0]) - 1, np.log10(design[-1]) + 1, 2000)
        else:
            check = frequency_grid(self.check_omega, "check")
        object.__setattr__(self, "check_omega", check)
        controllers = tuple(self.controllers) or tuple(ControllerStructure()
                                                       for _ in range(n))
        if len(controllers) != n:
            raise SpecError(f"{len(controllers)} [[controller]] tables for {n} loops: give "
                            "one per loop" + (" (g1 outer, then g2 inner)" if self.cascade
                                              else ", loop 1 first"), table="controller")
        object.__setattr__(self, "controllers", controllers)
        if self.loop_order is not None:
            order = tuple(int(i) for i in self.loop_order)
            if sorted(order) != list(range(n)):
                raise SpecError(f"order must list every loop once (1 … {n}), got "
                                f"{[i + 1 for i in order]}", table="loops", key="order")
            object.__setattr__(self, "loop_order", order)
        if self.prefilters is None and self.has_tracking:
            object.__setattr__(self, "prefilters", tuple(
                PrefilterStructure(given=False) for _ in self.tracking_loops))
        for hand in self.hand_designs:
            self._check_hand(hand)
        object.__setattr__(self, "hand_designs", tuple(self.hand_designs))
        if self.precompensator is not None:
            self._check_precompensator()

    def _check_precompensator(self) -> None:
        where = {"table": "loops", "key": "precompensator"}
        if self.cascade is not None:
            raise SpecError("a cascade has one actuator: no pre-compensator", **where)
        n = self.n_loops
        alpha = tuple(tuple(row) for row in self.precompensator)
        if len(alpha) != n or any(len(row) != n for row in alpha):
            raise SpecError(f"the pre-compensator must be {n}×{n} (one row and one column "
                            "per loop)", **where)
        object.__setattr__(self, "precompensator", alpha)
        bad = [sp.name for sp in self.specs if sp.matrix not in ("S", "T", "TF")]
        if bad:
            raise SpecError(f"spec(s) {', '.join(repr(b) for b in bad)} are on S·P or G·S, "
                            "which a pre-compensator changes (the extended plant P·Gα has "
                            "other ones): remove them or the pre-compensator", **where)

    def _check_shape(self) -> None:
        n_out, n_in = self.plant.shape
        if self.cascade is not None:
            if (n_out, n_in) != (2, 1):
                raise SpecError(f"a cascade plant is a column of two (one input, the inner "
                                f"and the outer output), got {n_out}×{n_in}", table="plant")
            return
        if n_out != n_in:
            raise SpecError(f"the plant matrix must be square (a diagonal controller pairs "
                            f"output i with input i), got {n_out}×{n_in}", table="plant")
        if not 2 <= n_out <= MAX_LOOPS:
            raise SpecError(f"a plant matrix has 2 to {MAX_LOOPS} loops, got {n_out}×{n_in}",
                            table="plant")

    def _check_hand(self, hand: MultiHandDesign) -> None:
        n = self.n_loops
        if len(hand.controllers) != n:
            raise SpecError(f"hand design '{hand.name}' has {len(hand.controllers)} "
                            f"controllers for {n} loops", table="hand_designs",
                            key="controllers")
        if hand.prefilters is not None and len(hand.prefilters) != len(self.tracking_loops):
            raise SpecError(f"hand design '{hand.name}' has {len(hand.prefilters)} "
                            f"prefilters; the problem tracks {len(self.tracking_loops)} "
                            "loop(s)", table="hand_designs", key="prefilters")

    # -- the loops ---------------------------------------------------------------
    @property
    def n_loops(self) -> int:
        return 2 if self.cascade is not None else self.plant.shape[0]

    @property
    def loop_labels(self) -> tuple[str, ...]:
        """``loop 1`` … ``loop n``; a cascade's ``outer`` (g1) and ``inner`` (g2)."""
        if self.cascade is not None:
            return CASCADE_LOOPS
        return tuple(f"loop {i + 1}" for i in range(self.n_loops))

    @property
    def has_tracking(self) -> bool:
        return any(sp.kind == "tracking" for sp in self.specs)

    @property
    def tracking_loops(self) -> tuple[int, ...]:
        """The references with a tracking spec (MIMO: the outputs i of its t_ii; a
        cascade: (0,), the outer reference), ascending: one prefilter each."""
        loops = set()
        for sp in self.specs:
            if sp.kind == "tracking":
                loops |= {i for i, _ in sp.entries} if sp.entries else {0}
        return tuple(sorted(loops))

    @property
    def tracking_specs(self) -> tuple[LoopSpec, ...]:
        return tuple(sp for sp in self.specs if sp.kind == "tracking")

    def hand_design(self, name: str) -> MultiHandDesign:
        for h in self.hand_designs:
            if h.name == name:
                return h
        known = ", ".join(h.name for h in self.hand_designs) or "none"
        raise SpecError(f"no hand design named '{name}' (known: {known})",
                        file=self.source, table="hand_designs")


def _unique_names(specs: tuple[LoopSpec, ...]) -> tuple[LoopSpec, ...]:
    """Repeated spec names numbered as :class:`~qftsynth.Problem` numbers them (#1, #2)."""
    counts: dict[str, int] = {}
    for sp in specs:
        counts[sp.name] = counts.get(sp.name, 0) + 1
    seen: dict[str, int] = {}
    out = []
    for sp in specs:
        if counts[sp.name] > 1:
            seen[sp.name] = seen.get(sp.name, 0) + 1
            sp = replace(sp, spec=replace(sp.spec, name=f"{sp.name}#{seen[sp.name]}"))
        out.append(sp)
    return tuple(out)
