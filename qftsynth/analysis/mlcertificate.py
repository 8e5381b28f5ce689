"""The multi-loop certificate's result types: one row per constrained entry of a
spec (a :class:`~qftsynth.analysis.certificate.SpecCheck` each, named
``<spec> <entry>``), the multi-loop closed loop's stability, the step responses
of every output to every reference and disturbance, and the report itself.

Takes nothing; holds what :func:`qftsynth.analysis.multiloop.verify_multiloop`
computed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .certificate import BoxSearch, SpecCheck, finite_or_none, fmt_db, step_figure_text

__all__ = ["EntryRef", "LoopStability", "StepMatrix", "LoopCurves", "MultiLoopReport"]


@dataclass(frozen=True)
class EntryRef:
    """Which spec and entry a check row is.

    spec : int — index in ``MultiLoopProblem.specs``; label : str — ``s12``, ``outer``…;
    entry : (i, j) zero-based, or None (a cascade's scalar quantity).
    """

    spec: int
    label: str
    entry: tuple[int, int] | None


@dataclass(frozen=True)
class LoopStability:
    """Closed-loop stability of every verified plant, from the eigenvalues of the
    multi-loop closed loop's state matrix.

    Attributes
    ----------
    max_pole_real : ndarray, shape (n_plants,) [1/s]
        Largest real part of each closed loop's eigenvalues (raised to 0 within the
        stability tolerance of the imaginary axis; inf for an ill-posed loop).
    unstable_indices : ndarray of int
    n_states : ndarray of int, shape (n_plants,)
        States of each closed loop (minimal plant realization + controllers).
    note : str
        How the poles were computed.
    """

    max_pole_real: np.ndarray = field(repr=False)
    unstable_indices: np.ndarray = field(repr=False)
    n_states: np.ndarray = field(repr=False)
    note: str = ""

    @property
    def n_unstable(self) -> int:
        return int(self.unstable_indices.size)

    @property
    def stable(self) -> bool:
        return self.n_unstable == 0


@dataclass(frozen=True)
class StepMatrix:
    """Unit-step responses of the multi-loop closed loop, every output to every input.

    Attributes
    ----------
    t : ndarray, shape (n_t,) [s]
    inputs, outputs : tuple of str
        The closed loop's inputs (references through F, output and input
        disturbances) and outputs (plant outputs, controller outputs).
    curves : ndarray, shape (n_kept, n_outputs, n_inputs, n_t)
        The responses of the kept plants (the nominal first when it is stable).
    plant_rows : ndarray of int, shape (n_kept,)
        Their rows of ``MultiLoopReport.parameters``.
    groups : tuple of str
        The kind of each input: ``"r"`` (a reference), ``"d_out"`` (added to a plant
        output) or ``"d_in"`` (added to a plant input).
    """

    t: np.ndarray = field(repr=False)
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    curves: np.ndarray = field(repr=False)
    plant_rows: np.ndarray = field(repr=False)
    groups: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        shape = (self.plant_rows.size, len(self.outputs), len(self.inputs), self.t.size)
        if self.curves.shape != shape:
            raise ValueError(f"StepMatrix: curves of shape {self.curves.shape}, expected "
                             f"{shape}")


@dataclass(frozen=True)
class LoopCurves:
    """Each loop's L_i(jω) with the other loops closed, for the kept plants.

    loops : ndarray, shape (n_kept, n_freq, n_loops), complex
    plant_rows : ndarray of int, shape (n_kept,) — the nominal plant first
    """

    loops: np.ndarray = field(repr=False)
    plant_rows: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class MultiLoopReport:
    """Verification of one multi-loop design on the multi-loop closed loop itself.

    Attributes
    ----------
    problem, design : str
    certified : bool
        Every entry row held on the dense grid (and over the parameter box when
        searched) and every verified closed loop is stable.
    checks : tuple of SpecCheck
        One per constrained entry of each spec, named ``<spec> <entry>``.
    refs : tuple of EntryRef
        Which spec and entry each row is (the same order).
    omega : ndarray, shape (n_freq,) [rad/s]
    parameters : ndarray, shape (n_plants, n_parameters)
    names : tuple of str
    nominal_index : int
    sampling : str
    stability : LoopStability
    envelopes : dict
        Per row name: ``max``/``min`` of the entry's magnitude over the plants,
        ``bound`` (and ``lower``) and ``active`` per frequency (for the figures).
    curves : dict
        Per row name: the magnitude of the kept plants, shape (n_kept, n_freq).
    curve_rows : ndarray of int
    loops : LoopCurves
    steps : StepMatrix or None
    khf_db : tuple of float
        Each loop's high-frequency gain [dB].
    loop_labels : tuple of str
    box : BoxSearch or None
    notes : tuple of str
    matrix_envelopes : dict
        Per closed-loop quantity the specs read (``S``, ``T``, …; a cascade's
        ``S``, ``T:outer``, …): (max, min) of every entry's magnitude over the
        plants, each shape (n_freq, rows, columns).
    disturbance_steps : StepMatrix or None
        The step responses over the longer window of the disturbances (their slow
        rejection), when it differs from the references' window of ``steps``.
    step_checks : tuple of SpecCheck
        One row per step target of a tracking spec and tracked entry
        (:mod:`qftsynth.analysis.mlsteps`): part of ``certified``.
    """

    problem: str
    design: str
    certified: bool
    checks: tuple[SpecCheck, ...]
    refs: tuple[EntryRef, ...]
    omega: np.ndarray = field(repr=False)
    parameters: np.ndarray = field(repr=False)
    names: tuple[str, ...]
    nominal_index: int
    sampling: str
    stability: LoopStability
    envelopes: dict = field(repr=False)
    curves: dict = field(repr=False)
    curve_rows: np.ndarray = field(repr=False)
    loops: LoopCurves
    steps: StepMatrix | None
    khf_db: tuple[float, ...]
    loop_labels: tuple[str, ...]
    box: BoxSearch | None = None
    notes: tuple[str, ...] = ()
    matrix_envelopes: dict = field(default_factory=dict, repr=False)
    disturbance_steps: StepMatrix | None = None
    step_checks: tuple[SpecCheck, ...] = ()

    # -- the SISO Report's face (design.json, the command line) -------------------
    @property
    def certified_on_samples(self) -> bool:
        return all(c.passed for c in self.checks if c.counts) and self.stability.stable \
            and all(c.passed for c in self.step_checks)

    @property
    def n_plants(self) -> int:
        return self.parameters.shape[0]

    @property
    def n_unstable(self) -> int:
        return self.stability.n_unstable

    def check(self, name: str) -> SpecCheck:
        for c in self.checks:
            if c.spec == name:
                return c
        raise KeyError(name)

    def parameters_at(self, index: int) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self.names, self.parameters[index], strict=True)}

    def stability_dict(self) -> dict:
        mr = self.stability.max_pole_real
        worst = int(np.argmax(mr)) if mr.size else 0
        return {
            "plants": self.n_plants,
            "unstable": self.n_unstable,
            "nominal_stable": bool(self.nominal_index not in
                                   set(self.stability.unstable_indices.tolist())),
            "max_pole_real_part": finite_or_none(float(mr.max())) if mr.size else None,
            "at_parameters": self.parameters_at(worst),
            "method": self.stability.note,
        }

    def sampling_dict(self) -> dict:
        return {"plants": self.n_plants, "sampling": self.sampling,
                "frequencies": int(self.omega.size),
                "omega_min": float(self.omega.min()), "omega_max": float(self.omega.max())}

    def to_dict(self) -> dict:
        """The certificate's keys of design.json (CONTRACT §2 and §8)."""
        out = {"certified": bool(self.certified),
               "checks": [dict(c.to_dict(), entry=r.label,
                               spec_name=c.spec[:-len(r.label) - 1] if r.entry else c.spec)
                          for c, r in zip(self.checks, self.refs, strict=True)]
               + [dict(c.to_dict(), value=finite_or_none(c.value), target=c.target)
                  for c in self.step_checks],
               "family_stability": self.stability_dict(),
               "verification": self.sampling_dict()}
        if self.box is not None:
            out["certified_on_samples"] = bool(self.certified_on_samples)
            out["box_worst_case"] = [c.to_dict() for c in self.box.specs]
            out["box_search"] = self.box.to_dict()
        return out

    def table(self) -> str:
        """Plain-text table: one row per spec entry (worst excess, where, held), and the
        closed loop's stability."""
        rows = [("spec", "entry", "type", "worst excess dB", "at ω rad/s", "held")]
        for c, r in zip(self.checks, self.refs, strict=True):
            name = c.spec[:-len(r.label) - 1] if c.spec.endswith(" " + r.label) else c.spec
            held = "yes" if c.passed else "NO"
            rows.append((name + (" (derived band)" if c.informational else ""), r.label,
                         c.kind, fmt_db(c.worst_excess_db), _fmt(c.at_frequency),
                         f"{held.lower()}, for information" if c.informational else held))
        for c in self.step_checks:
            name, _, what = c.spec.rpartition(": ")
            rows.append((f"{name}: {what}", "", c.kind, fmt_db(c.worst_excess_db),
                         f"{step_figure_text(c.kind, c.value)} (≤ "
                         f"{step_figure_text(c.kind, c.target)})",
                         "yes" if c.passed else "NO"))
        st = self.stability
        rows.append(("closed loop", "", "multi-loop stability",
                     f"{st.n_unstable} of {self.n_plants} unstable",
                     "", "yes" if st.stable else "NO"))
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        lines = []
        for k, r in enumerate(rows):
            lines.append("  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)).rstrip())
            if k == 0:
                lines.append("  ".join("-" * w for w in widths))
        return "\n".join(lines)


def _fmt(x: float) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.4g}"
