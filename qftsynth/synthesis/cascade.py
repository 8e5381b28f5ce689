"""Cascade loops (CONTRACT §8) designed loop by loop by the SISO synthesizer, inner
loop first (the QFT Toolbox's example 7), and certified on the cascade itself.

The plant is a column [p_inner; p_outer] on one actuator u; u = g2·(g1·(r − y_o) −
y_i), F on the outer reference. Loop 1 of the design is the inner loop g2 on the
plant p_inner, loop 2 the outer loop g1 on the plant the inner loop leaves,

    q = g2·p_outer/(1 + g2·p_inner)     (P1·T2 in the toolbox's words),

and every spec of the cascade is a bound on the loop being designed (with x =
1/(1 + g2·p_inner)):

=====================  ===================================  =======================
spec                   inner loop (g1 not designed: open)   outer loop (g2 fixed)
=====================  ===================================  =======================
stability inner, open  |g2·p_i/(1 + g2·p_i)| (native)       met already
stability inner        the same (g1 = 0)                    A = g2·p_i·x, D = q
stability outer        —                                    |g1·q/(1 + g1·q)| (native)
stability outer, open  —                                    B = D = g2·p_o
output_disturbance     — (1 with g1 = 0)                    |1/(1 + g1·q)| (native)
input_disturbance      |p_o/(1 + g2·p_i)| (outer open)      A = p_o·x, D = q
control_effort         —                                    B = g2·x, D = q
tracking               —                                    native (F on q)
=====================  ===================================  =======================

(the general form |(A + B·g)/(C + D·g)| ≤ |W|, C = 1, B = 0 unless written). The
inner loop alone is asked to reject the actuator disturbance as the toolbox's
example 7 does; when the outer loop cannot then be designed, the inner loop is
redesigned with that bound relaxed (more of the rejection left to the outer loop)
and the notes say so. The result is verified on the cascade itself
(:func:`qftsynth.analysis.multiloop.verify_multiloop`).

Takes: MultiLoopProblem with ``cascade``.  Returns: MultiSynthesis.

References
----------
Borghesani, C., Chait, Y., Yaniv, O. (2003). The QFT Frequency Domain Control
Design Toolbox for use with MATLAB, user's guide, examples 7 and 8 (cascade).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import replace

import numpy as np

from ..analysis.closedloop import PADE_ORDER
from ..analysis.mimoloop import feedback
from ..analysis.multiloop import verify_multiloop, with_time_responses
from ..lti.tf import ZPK
from ..model.design import MultiDesign
from ..model.general import FamilyTF, GeneralTerms, known_names, plant_env
from ..model.multiloop import LoopSpec, MultiLoopProblem
from ..model.plant import PlantFamily, PlantResponse
from ..model.problem import HandDesign, Problem, Spec
from ..model.statespace import BatchSS, realize_zpk
from .mlequivalent import padded_minimal
from .mlspecs import NATIVE_KIND, scaled
from .multiloop import (
    LoopDesign,
    MultiSynthesis,
    cut_short_extra,
    cut_short_notes,
    loop_options,
    overrun,
    siso_synthesis,
)
from .options import SynthOptions

__all__ = ["CascadeLoopPlant", "run_cascade", "inner_problem", "outer_problem",
           "outer_at_inf_problem", "inner_with_outer_problem", "INNER_MARGINS", "OUTER_MARGINS_DB",
           "MODES", "outer_band", "tighter_stability"]

#: inner first, attempt by attempt: the inner loop's input-disturbance bound tightened
#: [dB], and its sensitivity bound up to the outer loop's band (None: none)
INNER_MARGINS = ((0.0, None), (0.0, 0.5), (6.0, 0.25))
#: outer first, attempt by attempt: the tightening [dB] of the outer loop's bounds with
#: the inner loop at infinite gain (room for the finite inner loop designed after it)
OUTER_MARGINS_DB = (1.0, 3.0)


class _Chunk:
    """p_inner, p_outer and the other loop's controller g at some rows and frequencies
    (grid (m, n_freq), or (m, 1) at points); x = 1/(1 + g·p_inner)."""

    def __init__(self, pi: np.ndarray, po: np.ndarray, g: np.ndarray | None,
                 omega: np.ndarray) -> None:
        self.pi, self.po, self.g, self.omega = pi, po, g, omega
        with np.errstate(all="ignore"):
            self.x = None if g is None else 1.0 / (1.0 + g * pi)


#: the SISO plants a cascade's loops are designed on (CascadeLoopPlant modes)
MODES = {"inner": "p_inner", "outer": "g2·p_outer/(1 + g2·p_inner)",
         "outer at inf": "p_outer/p_inner (the inner loop at infinite gain)",
         "inner with outer": "p_inner + g1·p_outer"}


class CascadeLoopPlant(PlantFamily):
    """One loop of a cascade as a SISO family (``mode`` one of :data:`MODES`): the inner
    loop's plant p_inner; the outer loop's q = g2·p_o/(1 + g2·p_i) with the inner loop
    closed by ``other`` = g2; the outer loop's p_o/p_i with the inner loop at infinite
    gain (the QFT Toolbox's example 8 designs its outer loop so); the inner loop's
    p_i + g1·p_o with the outer controller ``other`` = g1 in place.

    Responses from the column's entries (exact delays); the state space from the
    column's minimal realization (closed by g2, or in parallel with g1), reduced to
    the channel's minimal realization (p_o/p_i: polynomials); sampled general-spec
    terms from ``terms`` (name -> callable of the chunk's p_i, p_o, g, x).
    """

    def __init__(self, problem: MultiLoopProblem, mode: str, other: ZPK | None = None,
                 terms: Mapping[str, Callable[[_Chunk], np.ndarray]] | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown cascade loop plant {mode!r}")
        self.column = problem.plant
        self.rows = (problem.cascade.inner, problem.cascade.outer)
        self.mode = mode
        self.other = other
        self.terms = dict(terms or {})
        self.parameters = self.column.parameters
        first = self.column.entries[0][0]
        self._known = known_names(first)
        self._first = first
        self._cache: OrderedDict = OrderedDict()

    def _env(self, values: np.ndarray) -> dict[str, np.ndarray]:
        return plant_env(self._first, values, grid=False)

    def chunk(self, values: np.ndarray, omega: np.ndarray, grid: bool = True) -> _Chunk:
        values = np.atleast_2d(np.asarray(values, dtype=float))
        omega = np.asarray(omega, dtype=float).reshape(-1)
        key = (grid, values.shape, values.tobytes(), omega.tobytes())
        if key in self._cache:
            return self._cache[key]
        if grid:
            p = self.column.response(values, omega)[..., 0]
            w = omega[None, :]
        else:
            p = np.empty((values.shape[0], 1, 2), complex)
            for start in range(0, values.shape[0], 64):
                sl = slice(start, start + 64)
                u, inv = np.unique(omega[sl], return_inverse=True)
                full = self.column.response(values[sl], u)[..., 0]
                p[sl, 0] = full[np.arange(inv.size), inv.reshape(-1)]
            w = omega[:, None]
        g = None if self.other is None else \
            self.other.freqresp(w.reshape(-1)).reshape(w.shape)
        out = _Chunk(p[..., self.rows[0]], p[..., self.rows[1]], g, w)
        self._cache[key] = out
        while len(self._cache) > 3:
            self._cache.popitem(last=False)
        return out

    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int = 1
                 ) -> PlantResponse:
        c = self.chunk(values, omega)
        with np.errstate(all="ignore"):
            q = {"inner": lambda: c.pi, "outer": lambda: c.g * c.po * c.x,
                 "outer at inf": lambda: c.po / c.pi,
                 "inner with outer": lambda: c.pi + c.g * c.po}[self.mode]()
        return PlantResponse(np.array(q, complex), np.ones(q.shape, complex))

    def sampled_term(self, name: str, values: np.ndarray, omega: np.ndarray,
                     grid: bool) -> np.ndarray:
        c = self.chunk(values, omega, grid)
        out = np.broadcast_to(self.terms[name](c), c.pi.shape)
        return out if grid else out[:, 0]

    def polynomials(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        if self.mode != "outer at inf":
            return None
        from ..lti.tf import polymul_rows

        inner, outer = (self.column.entry(r, 0) for r in self.rows)
        ni, di = inner.polynomials(values)
        no, do = outer.polynomials(values)
        return polymul_rows(no, di), polymul_rows(do, ni)

    def delays(self, values: np.ndarray) -> np.ndarray:
        if self.mode == "outer at inf":
            inner, outer = (self.column.entry(r, 0) for r in self.rows)
            return np.maximum(outer.delays(values) - inner.delays(values), 0.0)
        return np.zeros(np.atleast_2d(values).shape[0])

    def validate(self, values: np.ndarray) -> None:
        self.column.validate(values)

    def state_space(self, values: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        if self.mode == "outer at inf":
            return None
        values = np.atleast_2d(np.asarray(values, dtype=float))
        inner, outer = self.rows
        found = []
        for rows, plant in self.column.realization(values, PADE_ORDER):
            if self.mode == "inner":  # u -> y_inner
                ch = plant.channel(inner, 0)
            elif self.mode == "outer":  # the inner reference v -> y_outer, u = g2 (v − y_i)
                closed, _ = feedback(plant, _inner_controller(self.other, inner), 1)
                ch = closed.channel(outer, 0)
            else:  # u -> y_inner + g1·y_outer
                ch = _parallel(plant, self.other, inner, outer)
            found.append((rows, ch))
        return padded_minimal(found, values.shape[0])

    def lti(self, values: np.ndarray):
        import control

        mats = self.state_space(np.atleast_2d(values)[:1])
        if mats is None:
            num, den = self.polynomials(np.atleast_2d(values)[:1])
            return control.tf(num[0], den[0])
        a, b, c, d = mats
        return control.ss(a[0], b[0], c[0], d[0])


def _parallel(plant: BatchSS, g1: ZPK, inner: int, outer: int) -> BatchSS:
    """u -> y_inner + g1·y_outer of a column's realization (g1's states after the
    plant's)."""
    s = realize_zpk(g1)
    n, nx, m = plant.n, plant.n_states, s.n_states
    co, do = plant.c[:, outer:outer + 1], plant.d[:, outer:outer + 1]
    a = np.zeros((n, nx + m, nx + m))
    a[:, :nx, :nx] = plant.a
    a[:, nx:, :nx] = s.b[0] @ co
    a[:, nx:, nx:] = s.a[0]
    b = np.concatenate([plant.b, s.b[0] @ do], axis=1)
    c = np.concatenate([plant.c[:, inner:inner + 1] + s.d[0, 0, 0] * co,
                        np.broadcast_to(s.c[0], (n, 1, m))], axis=2)
    d = plant.d[:, inner:inner + 1] + s.d[0, 0, 0] * do
    return BatchSS(a, b, c, d)


def _inner_controller(g2: ZPK, inner: int) -> BatchSS:
    """u = g2·(v − y_inner) with inputs [v; y_row0; y_row1] and output u."""
    s = realize_zpk(g2)
    nx = s.n_states
    b = np.zeros((1, nx, 3))
    d = np.zeros((1, 1, 3))
    b[0, :, 0] = s.b[0, :, 0]
    b[0, :, 1 + inner] = -s.b[0, :, 0]
    d[0, 0, 0] = s.d[0, 0, 0]
    d[0, 0, 1 + inner] = -s.d[0, 0, 0]
    return BatchSS(s.a, b, s.c, d)


# -- the stages ----------------------------------------------------------------------

_ONE, _ZERO, _PLANT = FamilyTF(gain=1.0), FamilyTF(gain=0.0), FamilyTF.the_plant()


class _Stage:
    """The specs, terms and lines of one cascade stage being built."""

    def __init__(self) -> None:
        self.specs: list[Spec] = []
        self.terms: dict = {}
        self.lines: list[str] = []

    def term(self, name: str, fn) -> FamilyTF:
        self.terms[name] = fn
        return FamilyTF(sampled=name)

    def native(self, sp: LoopSpec, label: str, kind: str, text: str, db: float = 0.0,
               upper_only: bool = False) -> None:
        if kind == "tracking":
            self.specs.append(Spec("tracking", sp.spec.bound, sp.spec.lower, band=sp.band,
                                   name=label, step=sp.spec.step))
        else:
            w = tighter_stability(sp.spec.bound, db) if kind == "stability" else \
                scaled(sp.spec.bound, db)
            self.specs.append(Spec(kind, w, band=sp.band, name=label))
        self.lines.append(f"{label}: {text}" + (f", {db:g} dB tighter" if db else ""))

    def general(self, sp: LoopSpec, label: str, a: FamilyTF, b: FamilyTF, d: FamilyTF,
                text: str, db: float = 0.0) -> None:
        w = tighter_stability(sp.spec.bound, db) if sp.kind == "stability" else \
            scaled(sp.spec.bound, db)
        self.specs.append(Spec("general", w, band=sp.band, name=label,
                               terms=GeneralTerms(a, b, _ONE, d)))
        self.lines.append(f"{label}: {text}" + (f", {db:g} dB tighter" if db else ""))

    def skip(self, label: str, text: str) -> None:
        self.lines.append(f"{label}: {text}")


def tighter_stability(w: ZPK, db: float) -> ZPK:
    """A stability weight |T| ≤ M tightened by ``db``: a constant M > 1 moves towards 1,
    M' = 1 + (M − 1)·10^(−db/20) (|T| → 1 wherever the loop gain is high, so M < 1
    could never be met); another weight is scaled down, as far as 1 at its least."""
    if not db:
        return w
    if w.zeros.size == 0 and w.poles.size == 0:
        return ZPK.constant(1.0 + (abs(w.gain) - 1.0) * 10.0 ** (-db / 20.0)) \
            if abs(w.gain) > 1.0 else w
    return scaled(w, db)


def _siso(problem: MultiLoopProblem, which: str, plant: CascadeLoopPlant, st: _Stage,
          hands: tuple[HandDesign, ...] = ()) -> Problem:
    """The SISO problem of g1 (``which`` = outer) or g2 (inner) with ``st``'s specs."""
    index = 0 if which == "outer" else 1
    prefilter = None
    if problem.prefilters is not None and any(sp.kind == "tracking" for sp in st.specs):
        prefilter = problem.prefilters[0]
    own = tuple(HandDesign(h.name, h.controllers[index],
                           h.prefilters[0] if h.prefilters and prefilter else None)
                for h in problem.hand_designs)
    return Problem(f"{problem.name} {which}", plant, tuple(st.specs), problem.design_omega,
                   check_omega=problem.check_omega, sampling=problem.sampling,
                   verification=problem.verification, controller=problem.controllers[index],
                   prefilter=prefilter, hand_designs=(*hands, *own),
                   description=f"the {which} loop of {problem.name} on "
                               f"{MODES[plant.mode]}", source=problem.source)


def inner_problem(problem: MultiLoopProblem, margin_db: float = 0.0,
                  sensitivity: float | None = None) -> tuple[Problem, list[str]]:
    """Inner first, its first stage: g2 on p_inner, the outer loop open (the module
    docstring's middle column). More margin for the outer loop: ``margin_db``
    tightens the input-disturbance bound, and ``sensitivity`` asks |1/(1 + g2·p_i)|
    ≤ it up to the outer loop's band (:func:`outer_band`): the outer loop then sees
    q = (p_o/p_i)·g2·p_i/(1 + g2·p_i) near p_o/p_i where it must act."""
    st = _Stage()
    if sensitivity is not None:
        top = outer_band(problem)
        st.specs.append(Spec("output_disturbance", ZPK.constant(sensitivity),
                             band=(0.0, top), name="inner sensitivity"))
        st.lines.append(f"inner sensitivity: |1/(1 + g2·p_i)| ≤ {sensitivity:g} up to "
                        f"{top:g} rad/s, the outer loop's band (more margin for it: q near "
                        "p_o/p_i there)")
    for sp in problem.specs:
        label = _label(sp)
        if sp.kind == "stability" and sp.loop == "inner":
            st.native(sp, label, "stability", "the inner loop's own |T| (native)"
                      + ("" if sp.other == "open" else ", the outer loop open"))
        elif sp.kind == "input_disturbance":
            po = st.term(f"p_outer {label}", lambda c: c.po)
            st.general(sp, f"{label} (outer open)", po, _ZERO, _PLANT,
                       "|p_outer/(1 + g2·p_inner)| with the outer loop open"
                       + (f", {margin_db:g} dB tighter" if margin_db else ""), margin_db)
        else:
            st.skip(label, "left to the outer loop")
    plant = CascadeLoopPlant(problem, "inner", None, st.terms)
    return _siso(problem, "inner", plant, st), st.lines


def outer_band(problem: MultiLoopProblem) -> float:
    """The top of the outer loop's band [rad/s]: the highest finite band end of the
    specs on the outer output, else the highest design frequency over 10."""
    tops = [sp.band[1] for sp in problem.specs
            if sp.loop is None and np.isfinite(sp.band[1])]
    return float(max(tops)) if tops else float(problem.design_omega.max()) / 10.0


def outer_problem(problem: MultiLoopProblem, g2: ZPK, start: HandDesign | None = None
                  ) -> tuple[Problem, list[str]]:
    """g1 on q = g2·p_o/(1 + g2·p_i), g2 fixed, every spec exact (the module
    docstring's last column); ``start`` a design of g1 to start from."""
    st = _Stage()
    for sp in problem.specs:
        label = _label(sp)
        if sp.kind == "stability" and sp.loop == "inner" and sp.other == "open":
            st.skip(label, "the inner loop's alone, met by g2")
        elif sp.kind == "stability" and sp.loop == "inner":
            st.general(sp, label, st.term(f"T_inner {label}", lambda c: c.g * c.pi * c.x),
                       _ZERO, _PLANT, "exact, g2·p_i/(1 + g2·p_i)/(1 + g1·q)")
        elif sp.kind == "stability" and sp.other == "open":
            l1 = st.term(f"g2 p_outer {label}", lambda c: c.g * c.po)
            st.general(sp, label, _ZERO, l1, l1, "exact, g1·g2·p_o/(1 + g1·g2·p_o)")
        elif sp.kind == "input_disturbance":
            st.general(sp, label, st.term(f"p_outer x {label}", lambda c: c.po * c.x),
                       _ZERO, _PLANT, "exact, p_o/(1 + g2·p_i)/(1 + g1·q)")
        elif sp.kind == "control_effort":
            st.general(sp, label, _ZERO, st.term(f"g2 x {label}", lambda c: c.g * c.x),
                       _PLANT, "exact, g2/(1 + g2·p_i)·g1/(1 + g1·q)")
        else:
            kind = NATIVE_KIND["T" if sp.kind == "stability" else _matrix(sp.kind)]
            st.native(sp, label, kind, f"the outer loop's own {kind} on q (exact)")
    plant = CascadeLoopPlant(problem, "outer", g2, st.terms)
    return _siso(problem, "outer", plant, st, () if start is None else (start,)), st.lines


def outer_at_inf_problem(problem: MultiLoopProblem, margin_db: float = 0.0
                         ) -> tuple[Problem, list[str]]:
    """Outer first, its first stage: g1 on p_o/p_i, the inner loop at infinite gain
    (the QFT Toolbox's example 8 designs its nominal outer loop so), its bounds
    ``margin_db`` tighter (room for the finite g2 that follows)."""
    st = _Stage()
    db = margin_db
    for sp in problem.specs:
        label = _label(sp)
        if sp.kind == "stability" and sp.loop == "outer" and sp.other != "open":
            st.native(sp, label, "stability", "the outer loop's own |T| on p_o/p_i", db)
        elif sp.kind == "stability" and sp.loop == "inner" and sp.other != "open":
            st.general(sp, label, _ONE, _ZERO, _PLANT,
                       "with g2 = ∞, |T_inner| = |1/(1 + g1·p_o/p_i)|", db)
        elif sp.kind in ("output_disturbance", "tracking"):
            kind = NATIVE_KIND[_matrix(sp.kind)]
            st.native(sp, label, kind, f"the outer loop's own {kind} on p_o/p_i",
                      0.0 if kind == "tracking" else db)
        elif sp.kind == "control_effort":
            st.general(sp, label, _ZERO, st.term(f"1/p_inner {label}", lambda c: 1.0 / c.pi),
                       _PLANT, "with g2 = ∞, |(g1/p_i)/(1 + g1·p_o/p_i)|", db)
        else:
            st.skip(label, "left to the inner loop (it vanishes or is the inner loop's "
                    "alone with g2 = ∞)")
    plant = CascadeLoopPlant(problem, "outer at inf", None, st.terms)
    return _siso(problem, "outer", plant, st), st.lines


def inner_with_outer_problem(problem: MultiLoopProblem, g1: ZPK, f: ZPK | None
                             ) -> tuple[Problem, list[str]]:
    """Outer first, its second stage: g2 with g1 fixed on p_i + g1·p_o (Δ = 1 + g2·(p_i +
    g1·p_o)), every spec exact; tracking by its upper bound (F the first stage's)."""
    st = _Stage()
    for sp in problem.specs:
        label = _label(sp)
        if sp.kind == "stability" and sp.loop == "inner":
            pi = st.term(f"p_inner {label}", lambda c: c.pi)
            st.general(sp, label, _ZERO, pi, pi if sp.other == "open" else _PLANT,
                       "exact, " + ("g2·p_i/(1 + g2·p_i)" if sp.other == "open" else
                                    "g2·p_i/Δ"))
        elif sp.kind == "stability":
            l1 = st.term(f"g1 p_outer {label}", lambda c: c.g * c.po)
            st.general(sp, label, _ZERO, l1, l1 if sp.other == "open" else _PLANT,
                       "exact, " + ("g1·g2·p_o/(1 + g1·g2·p_o)" if sp.other == "open" else
                                    "g1·g2·p_o/Δ"))
        elif sp.kind == "output_disturbance":
            st.general(sp, label, _ONE, st.term(f"p_inner {label}", lambda c: c.pi), _PLANT,
                       "exact, (1 + g2·p_i)/Δ")
        elif sp.kind == "input_disturbance":
            st.general(sp, label, st.term(f"p_outer {label}", lambda c: c.po), _ZERO,
                       _PLANT, "exact, p_o/Δ")
        elif sp.kind == "control_effort":
            st.general(sp, label, _ZERO, st.term(f"g1 {label}", lambda c: c.g), _PLANT,
                       "exact, g1·g2/Δ")
        else:  # tracking: its upper bound with F of the first stage
            fr = f if f is not None else ZPK.constant(1.0)
            upper = replace(sp, spec=Spec("output_disturbance", sp.spec.bound, band=sp.band,
                                          name=sp.name))
            st.general(upper, f"{label} (upper)", _ZERO,
                       st.term(f"f g1 p_outer {label}", lambda c, fr=fr: fr.freqresp(
                           c.omega.reshape(-1)).reshape(c.omega.shape) * c.g * c.po), _PLANT,
                       "its upper bound, |F·g1·g2·p_o/Δ| (F of the outer loop's first "
                       "design; F is refitted when g1 is redesigned on q)")
    plant = CascadeLoopPlant(problem, "inner with outer", g1, st.terms)
    return _siso(problem, "inner", plant, st), st.lines


def _matrix(kind: str) -> str:
    return {"output_disturbance": "S", "input_disturbance": "SP", "control_effort": "GS",
            "tracking": "TF"}[kind]


def _label(sp: LoopSpec) -> str:
    """The spec's name, with its loop for a stability spec (``stability inner``)."""
    if sp.loop is None or sp.loop in sp.name:
        return sp.name
    return f"{sp.name} {sp.loop}"


# -- the synthesis -------------------------------------------------------------------

class _Run:
    """What a cascade synthesis carries from stage to stage."""

    def __init__(self, problem: MultiLoopProblem, opts: SynthOptions, say) -> None:
        self.problem, self.opts, self.say = problem, opts, say
        self.t0 = time.perf_counter()
        self.deadline = None if opts.time_limit is None else self.t0 + opts.time_limit
        self.notes: list[str] = []

    def out_of_time(self) -> bool:
        return self.deadline is not None and time.perf_counter() > self.deadline

    def design(self, label: str, which: str, siso: Problem, lines, stages_left: int,
               attempt_db: float = 0.0) -> LoopDesign:
        say = _prefixed(self.say, f"{label}: ")
        res = siso_synthesis(siso, loop_options(self.opts, self.deadline, stages_left), say)
        loop = LoopDesign(0 if which == "outer" else 1, which, res, siso, tuple(lines),
                          attempt_db)
        say(f"khf {loop.khf_db:.2f} dB, " + ("certified on its bounds" if loop.certified
                                             else "NOT certified on its bounds"))
        return loop

    def check(self, inner: LoopDesign, outer: LoopDesign):
        design = _design(self.problem, inner, outer)
        self.say(f"cascade check of (g1, g2) on the cascade itself (khf "
                 f"{design.khf_db[0]:.2f} + {design.khf_db[1]:.2f} dB) …")
        report = verify_multiloop(self.problem, design, time_domain=False)
        self.say(f"  {'CERTIFIED' if report.certified else 'NOT CERTIFIED'}")
        return [inner, outer], design, report


def _rank(result) -> tuple:
    """Certified first, by the khf sum; the others by their worst excess [dB]."""
    report = result[2]
    if report.certified:
        return (0, sum(result[1].khf_db))
    worst = max([c.worst_excess_db for c in report.checks] + [0.0])
    return (1, (0.0 if report.stability.stable else 1e6) + worst)


def _inner_first(run: _Run, spare: int):
    """g2 on p_inner, then g1 on q; again with the inner loop's bounds tightened by
    :data:`INNER_MARGINS` while the outer loop cannot be designed after it."""
    best = None
    for attempt, (margin, sens) in enumerate(INNER_MARGINS):
        siso, lines = inner_problem(run.problem, margin, sens)
        inner = run.design("inner first, inner", "inner", siso, lines, 2 + spare, margin)
        siso, lines = outer_problem(run.problem, inner.controller)
        outer = run.design("inner first, outer", "outer", siso, lines, 1 + spare)
        result = run.check(inner, outer)
        if best is None or _rank(result) < _rank(best):
            best = result
        if result[2].certified or attempt == len(INNER_MARGINS) - 1 or run.out_of_time():
            break
        db, sens = INNER_MARGINS[attempt + 1]
        run.notes.append(("the outer loop could not be designed" if not outer.certified else
                          "the cascade check failed") + " after the inner loop: the inner "
                         "loop redesigned with more margin for it (|1/(1 + g2·p_i)| ≤ "
                         f"{sens:g} up to {outer_band(run.problem):g} rad/s"
                         + (f", its input-disturbance bound {db:g} dB tighter" if db else "")
                         + ")")
        run.say(run.notes[-1])
    return best


def _outer_first(run: _Run, spare: int):
    """g1 on p_o/p_i (g2 = ∞) with its bounds :data:`OUTER_MARGINS_DB` tighter, then g2
    with g1 fixed (again with more margin while g2 cannot be designed), then g1 again
    on q with g2 fixed (from the first g1; F fitted there) when time allows."""
    best = None
    for attempt, margin in enumerate(OUTER_MARGINS_DB):
        siso, lines = outer_at_inf_problem(run.problem, margin)
        outer = run.design("outer first, outer (g2 = ∞)", "outer", siso, lines, 3 + spare,
                           margin)
        f = outer.synthesis.design.prefilter_zpk
        siso, lines = inner_with_outer_problem(run.problem, outer.controller, f)
        inner = run.design("outer first, inner", "inner", siso, lines, 2 + spare)
        result = run.check(inner, outer)
        if best is None or _rank(result) < _rank(best):
            best = result
        if inner.certified or attempt == len(OUTER_MARGINS_DB) - 1 or run.out_of_time():
            break
        run.notes.append(f"outer first: the inner loop could not be designed after the "
                         f"outer one: the outer loop redesigned with its bounds "
                         f"{OUTER_MARGINS_DB[attempt + 1]:g} dB tighter")
        run.say(run.notes[-1])
    if run.out_of_time():
        return best
    (inner, outer), _, _ = best
    start = HandDesign("outer first", outer.controller, outer.synthesis.design.prefilter_zpk)
    siso, lines = outer_problem(run.problem, inner.controller, start)
    again = run.design("outer first, outer again on q", "outer", siso, lines, 1 + spare)
    result = run.check(inner, again)
    if _rank(result) < _rank(best):
        run.notes.append("outer first: g1 redesigned on q = g2·p_o/(1 + g2·p_i) with g2 "
                         f"fixed, {outer.khf_db:.2f} -> {again.khf_db:.2f} dB")
        return result
    return best


def run_cascade(problem: MultiLoopProblem, options: SynthOptions | None = None,
                progress: Callable[[str], None] | None = None) -> MultiSynthesis:
    """The cascade loop by loop (module docstring): inner first (the toolbox's example
    7) or, with ``[loops] order = [1, 2]``, outer first (its example 8); when the
    first method does not certify, the other; then the certificate on the cascade."""
    opts = options or SynthOptions()
    say = progress or (lambda s: None)
    run = _Run(problem, opts, say)
    if problem.loop_order == (0, 1):
        methods = ("outer first", "inner first")
        reason = "as given in [loops] order: the outer loop first (the toolbox's example 8)"
    elif problem.loop_order is not None:
        methods = ("inner first", "outer first")
        reason = "as given in [loops] order: the inner loop first (the toolbox's example 7)"
    else:
        methods = ("inner first", "outer first")
        reason = ("chosen: the inner loop first (the toolbox's example 7): the fast loop "
                  "closes first, and the outer loop is designed on g2·p_o/(1 + g2·p_i)")
    say(f"loop order {methods[0]}: {reason}")
    best, method = None, methods[0]
    for k, name in enumerate(methods):
        spare = 3 if k == 0 else 0  # stages the other method may still need
        result = _inner_first(run, spare) if name == "inner first" else \
            _outer_first(run, spare)
        if best is None or _rank(result) < _rank(best):
            best, method = result, name
        if best[2].certified or run.out_of_time() or k == len(methods) - 1:
            break
        run.notes.append(f"{name} did not certify: the cascade designed {methods[1]} as "
                         "well")
        say(run.notes[-1])
    loops, design, report = best
    order = (1, 0) if method == "inner first" else (0, 1)
    report = with_time_responses(problem, design, report)  # (for the figures)
    run.notes += cut_short_notes(loops)
    late, late_extra = overrun(run.opts, run.t0)
    run.notes += late
    diagnosis = [] if report.certified else [
        f"{lp.label}: not certified on its bounds" for lp in loops if not lp.certified] + [
        "the cascade check fails: " + ", ".join(
            f"{c.spec} {c.worst_excess_db:+.2f} dB" for c in report.checks if not c.passed)]
    design = MultiDesign(design.controllers, design.prefilters, order, problem=problem.name,
                         name="synth", extra={**design.extra, **cut_short_extra(loops),
                                              **late_extra,
                                              "certified": bool(report.certified),
                                              "method": method, "notes": run.notes,
                                              "diagnosis": diagnosis,
                                              "loop_order_reason": reason,
                                              "khf_db_sum": float(sum(design.khf_db))})
    loops = sorted(loops, key=lambda lp: order.index(lp.loop))
    return MultiSynthesis(design, report, loops, order, reason, run.notes, diagnosis,
                          {"total": time.perf_counter() - run.t0}, method=method)


def _design(problem: MultiLoopProblem, inner: LoopDesign, outer: LoopDesign) -> MultiDesign:
    pre = None
    if problem.has_tracking:
        f = outer.synthesis.design.prefilter_zpk
        pre = (f if f is not None else ZPK.constant(1.0),)
    extra = {"loops": [{"loop": lp.label, "khf_db": lp.khf_db,
                        "certified_on_its_bounds": bool(lp.certified),
                        "structure": lp.synthesis.structure.describe(),
                        "plant": MODES[lp.problem.plant.mode],
                        "root_range": lp.synthesis.design.extra.get("root_range"),
                        "specs": list(lp.lines)} for lp in (inner, outer)]}
    return MultiDesign((outer.controller, inner.controller), pre, None,
                       problem=problem.name, name="synth", extra=extra)


def _prefixed(say, prefix: str):
    return lambda s: say(prefix + s)
