"""Every spec entry of a multi-loop problem as a bound on the loop being designed.

A stage of the sequential design designs loop k with the loops in ``designed``
closed (their controllers fixed) and the loops in ``pending`` not designed yet.
Each selected entry (i, j) of each spec becomes one or more SISO specs on loop k's
:class:`~qftsynth.synthesis.mlequivalent.EquivalentPlant` (the designed loops
closed, the others open), in the general form |(A + B·g)/(C + D·g)| ≤ |W| with
sampled terms (:mod:`qftsynth.synthesis.mlequivalent`), or as the native SISO kind
where the entry is loop k's own closed loop on that plant:

* **The last loop** (nothing pending): every entry exactly, A and B of the entry
  with C = 1 and D = the plant; (k, k) of T, S, S·P, G·S, T·F is the SISO stability,
  output disturbance, input disturbance, control effort or tracking spec.
* **A loop designed before others**: the entries of its own row k (the other rows
  are the pending loops' to meet, and the last loop meets every entry exactly).
  Entries of S and S·P, and of G·S through S, follow from the pending rows by
  Horowitz's identity, x_kj = q_∞·(c_kj − Σ_l π_kl·x_lj)/(1 + q_∞·g): where every
  pending row's entry (l, j) has a spec, the bound is
  |q_∞|·(|c_kj| + Σ_l |π_kl|·|W_lj|)/|1 + q_∞·g| ≤ |W_kj| — enough whatever the
  pending loops become, as long as they meet their own specs (the QFT Toolbox's
  example 15 writes its loop-1 bounds this way). Elsewhere (a pending entry with no
  spec there, T and T·F entries) the entry is bracketed, as the toolbox brackets
  its loop-1 margins: imposed both with the pending loops open (g = 0) and at
  infinite gain (g = ∞). Tracking, which is no general spec, is imposed with the
  pending loops open only. ``margin_db`` tightens these bounds (more margin for
  the loops designed later).

Takes: MultiLoopProblem, the stage.  Returns: :class:`StageSpecs`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..lti.tf import ZPK
from ..model.general import FamilyTF, GeneralTerms
from ..model.multiloop import LoopSpec, MultiLoopProblem, entry_label
from ..model.problem import Spec
from .mlequivalent import Chunk, LoopContext, TermFunction

__all__ = ["StageSpecs", "stage_specs", "NATIVE_KIND", "scaled"]

#: the SISO kind of loop k's own entry (k, k) of each closed-loop matrix
NATIVE_KIND = {"T": "stability", "S": "output_disturbance", "SP": "input_disturbance",
               "GS": "control_effort", "TF": "tracking"}
# the matrix whose pending rows bound an entry through Horowitz's identity
_IDENTITY = {"S": "S", "SP": "SP", "GS": "S"}


@dataclass(frozen=True)
class StageSpecs:
    """The SISO specs of one stage, the sampled terms they read, and one line per
    MIMO entry saying what it became."""

    specs: tuple[Spec, ...]
    terms: dict[str, TermFunction] = field(default_factory=dict)
    lines: tuple[str, ...] = ()

    @property
    def has_tracking(self) -> bool:
        return any(sp.kind == "tracking" for sp in self.specs)


def scaled(w: ZPK, db: float) -> ZPK:
    """The weight lowered by ``db`` decibels (a tighter bound for db > 0)."""
    if not db:
        return w
    return ZPK(w.gain * 10.0 ** (-db / 20.0), w.zeros, w.poles)


def stage_specs(problem: MultiLoopProblem, k: int, designed: tuple[int, ...],
                pending: tuple[int, ...], *, margin_db: float = 0.0,
                tighten: dict | None = None) -> StageSpecs:
    """The SISO specs of loop k's stage (module docstring).

    Parameters
    ----------
    problem : MultiLoopProblem (MIMO)
    k : int
        The loop designed, zero-based.
    designed, pending : tuple of int
        The loops designed before it (closed) and after it.
    margin_db : float
        Lower the bounds of a loop designed before others by this much [dB].
    tighten : dict (spec index, entry) -> dB, optional
        Lower single entries' bounds by this much (entries the multi-loop check
        found failing).
    """
    build = _Builder(problem, k, tuple(sorted(designed)), tuple(pending), margin_db,
                     tighten or {})
    for si, sp in enumerate(problem.specs):
        for entry in sp.entries:
            build.entry(si, sp, entry)
    return StageSpecs(tuple(build.specs), build.terms, tuple(build.lines))


class _Builder:
    def __init__(self, problem: MultiLoopProblem, k: int, designed: tuple[int, ...],
                 pending: tuple[int, ...], margin_db: float, tighten: dict) -> None:
        self.problem, self.k, self.designed, self.pending = problem, k, designed, pending
        self.margin_db, self.tighten = margin_db, tighten
        self.exact = LoopContext(k, designed)
        self.at_inf = LoopContext(k, designed, pending)
        self.specs: list[Spec] = []
        self.terms: dict[str, TermFunction] = {}
        self.lines: list[str] = []

    # -- one entry -------------------------------------------------------------------
    def entry(self, si: int, sp: LoopSpec, entry: tuple[int, int]) -> None:
        i, j = entry
        label = entry_label(sp.kind, entry)
        name = f"{sp.name} {label}"
        db = self.tighten.get((si, entry), 0.0)
        matrix = sp.matrix
        if not self.pending:
            self._exact(sp, name, matrix, i, j, db)
            return
        if i != self.k:
            self.lines.append(f"{name}: left to loop {i + 1} (its row)")
            return
        db += self.margin_db
        band = [sp.band]
        if matrix in _IDENTITY and j not in self.designed:
            rows = [self._weights(_IDENTITY[matrix], l, j) for l in self.pending]
            avail = band
            for r in rows:
                avail = _intersect(avail, _union([s.band for s in r]))
            for lo, hi in avail:
                self._identity(sp, name, matrix, j, rows, db, (lo, hi))
            band = _subtract(band, avail)
            if avail:
                self.lines.append(f"{name}: Horowitz's identity on "
                                  f"{_bands_text(avail)} rad/s (rows "
                                  f"{', '.join(str(l + 1) for l in self.pending)} bounded "
                                  "by their own specs)" + (f", {db:.3g} dB tighter" if db
                                                           else ""))
        for lo, hi in band:
            self._bracket(sp, name, matrix, i, j, db, (lo, hi))
        if band:
            self.lines.append(f"{name}: bracketed on {_bands_text(band)} rad/s with loop(s) "
                              f"{', '.join(str(l + 1) for l in self.pending)} open and at "
                              "infinite gain" + (" (open only: tracking)" if matrix == "TF"
                                                 and i == j else "")
                              + (f", {db:.3g} dB tighter" if db else ""))

    def _exact(self, sp: LoopSpec, name: str, matrix: str, i: int, j: int, db: float
               ) -> None:
        k = self.k
        if (i, j) == (k, k) and not (db and matrix == "T"):
            self.specs.append(self._native(sp, name, db, sp.band))
            self.lines.append(f"{name}: loop {k + 1}'s own {NATIVE_KIND[matrix]} on its "
                              "equivalent plant (exact)")
            return
        a, b = self._entry_terms(name, self.exact, matrix, i, j)
        self.specs.append(self._general(sp, name, db, sp.band, a, b, FamilyTF.the_plant()))
        self.lines.append(f"{name}: exact, |(A + B·g)/(1 + q·g)| with q loop {k + 1}'s "
                          "equivalent plant")

    def _bracket(self, sp: LoopSpec, name: str, matrix: str, i: int, j: int, db: float,
                 band: tuple[float, float]) -> None:
        k = self.k
        suffix = _band_suffix(band, sp.band)
        if (i, j) == (k, k):
            self.specs.append(self._native(sp, f"{name} (open){suffix}", db, band))
        else:
            a, b = self._entry_terms(f"{name} (open){suffix}", self.exact, matrix, i, j)
            self.specs.append(self._general(sp, f"{name} (open){suffix}", db, band, a, b,
                                            FamilyTF.the_plant()))
        if matrix == "TF" and i == j:
            return
        tag = f"{name} (at inf){suffix}"
        a, b = self._entry_terms(tag, self.at_inf, matrix, i, j)
        d = self._term(f"q {tag}", lambda c, ctx=self.at_inf: c.terms(ctx).q)
        self.specs.append(self._general(sp, tag, db, band, a, b, d))

    def _identity(self, sp: LoopSpec, name: str, matrix: str, j: int, rows, db: float,
                  band: tuple[float, float]) -> None:
        k, designed, pending = self.k, self.designed, self.pending
        tag = f"{name} (identity){_band_suffix(band, sp.band)}"

        def magnitude(c: Chunk) -> np.ndarray:
            q_inf, pi = c.inverse(k, designed)
            # |c_kj|: c = Π for S (and G·S), I for S·P
            total = np.abs(pi[j]) if matrix != "SP" else np.full(q_inf.shape, float(j == k))
            for l, weights in zip(pending, rows, strict=True):
                # (π_kl = 0, a decoupled pair, adds nothing even where x_lj is unbounded)
                pik = np.abs(pi[l])
                with np.errstate(invalid="ignore"):
                    total = total + np.where(pik == 0.0, 0.0,
                                             pik * _min_weight(weights, c.omega))
            return np.abs(q_inf) * total

        term = self._term(f"|N| {tag}", magnitude)
        zero = FamilyTF(gain=0.0)
        a, b = (zero, term) if matrix == "GS" else (term, zero)
        d = self._term(f"q_inf {tag}", lambda c: c.inverse(k, designed)[0])
        self.specs.append(self._general(sp, tag, db, band, a, b, d))

    # -- helpers ---------------------------------------------------------------------
    def _weights(self, matrix: str, l: int, j: int) -> list[Spec]:
        """The specs that bound entry (l, j) of ``matrix`` (weights only, not tracking)."""
        return [sp.spec for sp in self.problem.specs
                if sp.matrix == matrix and (l, j) in sp.entries and sp.kind != "tracking"]

    def _term(self, name: str, fn: TermFunction) -> FamilyTF:
        self.terms[name] = fn
        return FamilyTF(sampled=name)

    def _entry_terms(self, tag: str, ctx: LoopContext, matrix: str, i: int, j: int
                     ) -> tuple[FamilyTF, FamilyTF]:
        def part(index: int):
            def fn(c: Chunk) -> np.ndarray:
                return c.terms(ctx).entry(matrix, i, j, c.prefilters.get(j))[index]
            return fn

        return self._term(f"A {tag}", part(0)), self._term(f"B {tag}", part(1))

    def _native(self, sp: LoopSpec, name: str, db: float, band) -> Spec:
        kind = NATIVE_KIND[sp.matrix]
        if kind == "tracking":
            return Spec("tracking", sp.spec.bound, sp.spec.lower, band=tuple(band), name=name,
                        step=sp.spec.step)
        bound = scaled(sp.spec.bound, db)
        if kind == "stability" and bound.relative_degree == 0 and bound.zeros.size == 0 \
                and bound.gain < 1.0:
            bound = ZPK.constant(1.0)
        return Spec(kind, bound, band=tuple(band), name=name)

    def _general(self, sp: LoopSpec, name: str, db: float, band, a: FamilyTF, b: FamilyTF,
                 d: FamilyTF) -> Spec:
        return Spec("general", scaled(sp.spec.bound, db), band=tuple(band), name=name,
                    terms=GeneralTerms(a, b, FamilyTF(gain=1.0), d))


def _min_weight(specs: list[Spec], omega: np.ndarray) -> np.ndarray:
    """min |W(jω)| over the specs active at each ω (inf where none is)."""
    w = np.asarray(omega, float)
    out = np.full(w.shape, np.inf)
    flat = w.reshape(-1)
    for sp in specs:
        mag = np.where(sp.active(flat), sp.upper_mag(flat), np.inf).reshape(w.shape)
        out = np.minimum(out, mag)
    return out


# -- intervals of frequency [rad/s] -------------------------------------------------

def _union(bands) -> list[tuple[float, float]]:
    out: list[list[float]] = []
    for lo, hi in sorted(bands):
        if out and lo <= out[-1][1]:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return [(a, b) for a, b in out]


def _intersect(a, b) -> list[tuple[float, float]]:
    out = []
    for lo1, hi1 in a:
        for lo2, hi2 in b:
            lo, hi = max(lo1, lo2), min(hi1, hi2)
            if lo < hi:
                out.append((lo, hi))
    return _union(out)


def _subtract(a, b) -> list[tuple[float, float]]:
    """a minus the interiors of b (closed intervals: both keep the shared ends)."""
    out = list(a)
    for lo2, hi2 in b:
        nxt = []
        for lo1, hi1 in out:
            if hi2 <= lo1 or lo2 >= hi1:
                nxt.append((lo1, hi1))
                continue
            if lo1 < lo2:
                nxt.append((lo1, lo2))
            if hi2 < hi1:
                nxt.append((hi2, hi1))
        out = nxt
    return out


def _bands_text(bands) -> str:
    return ", ".join(f"[{lo:g}, {'∞' if math.isinf(hi) else f'{hi:g}'}]" for lo, hi in bands)


def _band_suffix(band, whole) -> str:
    return "" if tuple(band) == tuple(whole) else f" {_bands_text([band])}"
