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

import numpy as np

from ..analysis.closedloop import PADE_ORDER
from ..analysis.mimoloop import feedback
from ..analysis.multiloop import verify_multiloop
from ..lti.tf import ZPK
from ..model.design import MultiDesign
from ..model.general import FamilyTF, GeneralTerms, known_names
from ..model.multiloop import LoopSpec, MultiLoopProblem
from ..model.plant import PlantFamily, PlantResponse
from ..model.problem import HandDesign, Problem, Spec
from ..model.statespace import BatchSS, realize_zpk
from .mlequivalent import padded_minimal
from .mlspecs import NATIVE_KIND, scaled
from .multiloop import LoopDesign, MultiSynthesis, loop_options, siso_synthesis
from .options import SynthOptions

__all__ = ["CascadeLoopPlant", "run_cascade", "inner_problem", "outer_problem",
           "INNER_RELAX_DB"]

#: the relaxation [dB] of the inner loop's input-disturbance bound, attempt by attempt
INNER_RELAX_DB = (0.0, 6.0, 20.0)


class _Chunk:
    """p_inner, p_outer and g2 at some rows and frequencies (grid (m, n_freq), or
    (m, 1) at points)."""

    def __init__(self, pi: np.ndarray, po: np.ndarray, g2: np.ndarray | None) -> None:
        self.pi, self.po, self.g2 = pi, po, g2
        with np.errstate(all="ignore"):
            self.x = None if g2 is None else 1.0 / (1.0 + g2 * pi)


class CascadeLoopPlant(PlantFamily):
    """One loop of a cascade as a SISO family: the inner loop's plant p_inner
    (``inner=None``), or the outer loop's q = g2·p_o/(1 + g2·p_i) with g2 = ``inner``.

    Responses from the column's entries (exact delays); the state space from the
    column's minimal realization (the inner loop closed by g2 for the outer loop),
    reduced to the channel's minimal realization; sampled general-spec terms from
    ``terms`` (name -> callable of the chunk's p_i, p_o, g2, x = 1/(1 + g2·p_i)).
    """

    def __init__(self, problem: MultiLoopProblem, inner: ZPK | None,
                 terms: Mapping[str, Callable[[_Chunk], np.ndarray]] | None = None) -> None:
        self.column = problem.plant
        self.rows = (problem.cascade.inner, problem.cascade.outer)
        self.g2 = inner
        self.terms = dict(terms or {})
        self.parameters = self.column.parameters
        first = self.column.entries[0][0]
        self._known = known_names(first)
        self._env_of = getattr(first, "_env", None)
        self._cache: OrderedDict = OrderedDict()

    def _env(self, values: np.ndarray) -> dict[str, np.ndarray]:
        if self._env_of is not None:
            return self._env_of(values)
        values = np.atleast_2d(np.asarray(values, dtype=float))
        return {name: values[:, i] for i, name in enumerate(self.names)}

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
        g2 = None if self.g2 is None else self.g2.freqresp(w.reshape(-1)).reshape(w.shape)
        out = _Chunk(p[..., self.rows[0]], p[..., self.rows[1]], g2)
        self._cache[key] = out
        while len(self._cache) > 3:
            self._cache.popitem(last=False)
        return out

    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int = 1
                 ) -> PlantResponse:
        c = self.chunk(values, omega)
        q = c.pi if self.g2 is None else c.g2 * c.po * c.x
        return PlantResponse(np.array(q, complex), np.ones(q.shape, complex))

    def sampled_term(self, name: str, values: np.ndarray, omega: np.ndarray,
                     grid: bool) -> np.ndarray:
        c = self.chunk(values, omega, grid)
        out = np.broadcast_to(self.terms[name](c), c.pi.shape)
        return out if grid else out[:, 0]

    def polynomials(self, values: np.ndarray) -> None:
        return None

    def delays(self, values: np.ndarray) -> np.ndarray:
        return np.zeros(np.atleast_2d(values).shape[0])

    def validate(self, values: np.ndarray) -> None:
        self.column.validate(values)

    def state_space(self, values: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        values = np.atleast_2d(np.asarray(values, dtype=float))
        inner, outer = self.rows
        found = []
        for rows, plant in self.column.realization(values, PADE_ORDER):
            if self.g2 is None:  # u -> y_inner
                ch = plant.channel(inner, 0)
            else:  # the inner reference v -> y_outer, u = g2 (v − y_inner)
                closed, _ = feedback(plant, _inner_controller(self.g2, inner), 1)
                ch = closed.channel(outer, 0)
            found.append((rows, ch))
        return padded_minimal(found, values.shape[0])

    def lti(self, values: np.ndarray):
        import control

        a, b, c, d = self.state_space(np.atleast_2d(values)[:1])
        return control.ss(a[0], b[0], c[0], d[0])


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


# -- the two stages ------------------------------------------------------------------

def inner_problem(problem: MultiLoopProblem, relax_db: float = 0.0
                  ) -> tuple[Problem, list[str]]:
    """The SISO problem of the inner loop g2 (module docstring's middle column)."""
    terms: dict = {}
    specs, lines = [], []
    for sp in problem.specs:
        label = _label(sp)
        if sp.kind == "stability" and sp.loop == "inner":
            specs.append(Spec("stability", sp.spec.bound, band=sp.band, name=label))
            lines.append(f"{label}: the inner loop's own |T| (native)"
                         + ("" if sp.other == "open" else ", the outer loop open"))
        elif sp.kind == "input_disturbance":
            terms[f"p_outer {label}"] = lambda c: c.po
            specs.append(Spec("general", scaled(sp.spec.bound, -relax_db), band=sp.band,
                              name=f"{label} (outer open)", terms=GeneralTerms(
                                  FamilyTF(sampled=f"p_outer {label}"), FamilyTF(gain=0.0),
                                  FamilyTF(gain=1.0), FamilyTF.the_plant())))
            lines.append(f"{label}: |p_outer/(1 + g2·p_inner)| with the outer loop open"
                         + (f", {relax_db:g} dB relaxed" if relax_db else ""))
        else:
            lines.append(f"{label}: left to the outer loop")
    plant = CascadeLoopPlant(problem, None, terms)
    hands = tuple(HandDesign(h.name, h.controllers[1]) for h in problem.hand_designs)
    siso = Problem(f"{problem.name} inner", plant, tuple(specs), problem.design_omega,
                   check_omega=problem.check_omega, sampling=problem.sampling,
                   verification=problem.verification, controller=problem.controllers[1],
                   hand_designs=hands, description=f"the inner loop of {problem.name}",
                   source=problem.source)
    return siso, lines


def outer_problem(problem: MultiLoopProblem, g2: ZPK, tighten: dict | None = None
                  ) -> tuple[Problem, list[str]]:
    """The SISO problem of the outer loop g1 on q = g2·p_o/(1 + g2·p_i) (the module
    docstring's last column); ``tighten``: spec index -> dB."""
    terms: dict = {}
    specs, lines = [], []
    tighten = tighten or {}

    def term(name, fn):
        terms[name] = fn
        return FamilyTF(sampled=name)

    one, zero, plant_term = FamilyTF(gain=1.0), FamilyTF(gain=0.0), FamilyTF.the_plant()
    for si, sp in enumerate(problem.specs):
        label = _label(sp)
        db = tighten.get(si, 0.0)
        w = scaled(sp.spec.bound, db)
        general = None
        if sp.kind == "stability" and sp.loop == "inner":
            if sp.other == "open":
                lines.append(f"{label}: the inner loop's alone, met by g2")
                continue
            general = (term(f"T_inner {label}", lambda c: c.g2 * c.pi * c.x), zero,
                       plant_term)
        elif sp.kind == "stability" and sp.other == "open":
            l1 = term(f"g2 p_outer {label}", lambda c: c.g2 * c.po)
            general = (zero, l1, l1)
        elif sp.kind == "input_disturbance":
            general = (term(f"p_outer x {label}", lambda c: c.po * c.x), zero, plant_term)
        elif sp.kind == "control_effort":
            general = (zero, term(f"g2 x {label}", lambda c: c.g2 * c.x), plant_term)
        if general is None:
            kind = NATIVE_KIND["T" if sp.kind == "stability" else _matrix(sp.kind)]
            if kind == "tracking":
                specs.append(Spec("tracking", sp.spec.bound, sp.spec.lower, band=sp.band,
                                  name=label, step=sp.spec.step))
            else:
                if kind == "stability" and db:
                    kind, w = "stability", sp.spec.bound
                specs.append(Spec(kind, w, band=sp.band, name=label))
            lines.append(f"{label}: the outer loop's own {kind} on q = g2·p_o/(1 + g2·p_i)")
        else:
            a, b, d = general
            specs.append(Spec("general", w, band=sp.band, name=label,
                              terms=GeneralTerms(a, b, one, d)))
            lines.append(f"{label}: exact, |(A + B·g1)/(C + D·g1)| on the outer loop")
    plant = CascadeLoopPlant(problem, g2, terms)
    prefilter = problem.prefilters[0] if problem.prefilters is not None else None
    if not any(s.kind == "tracking" for s in specs):
        prefilter = None
    hands = tuple(HandDesign(h.name, h.controllers[0],
                             h.prefilters[0] if h.prefilters and prefilter else None)
                  for h in problem.hand_designs)
    siso = Problem(f"{problem.name} outer", plant, tuple(specs), problem.design_omega,
                   check_omega=problem.check_omega, sampling=problem.sampling,
                   verification=problem.verification, controller=problem.controllers[0],
                   prefilter=prefilter, hand_designs=hands,
                   description=f"the outer loop of {problem.name} with the inner loop closed",
                   source=problem.source)
    return siso, lines


def _matrix(kind: str) -> str:
    return {"output_disturbance": "S", "input_disturbance": "SP", "control_effort": "GS",
            "tracking": "TF"}[kind]


def _label(sp: LoopSpec) -> str:
    return sp.rows()[0][0] if sp.loop is None else f"{sp.name} {sp.rows()[0][0]}"


# -- the synthesis -------------------------------------------------------------------

def run_cascade(problem: MultiLoopProblem, options: SynthOptions | None = None,
                progress: Callable[[str], None] | None = None) -> MultiSynthesis:
    """Inner loop first, then the outer loop on what the inner loop leaves, then the
    certificate on the cascade (module docstring)."""
    opts = options or SynthOptions()
    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    deadline = None if opts.time_limit is None else t0 + opts.time_limit
    order = (1, 0)
    if problem.loop_order == (0, 1):
        reason = ("[loops] order asks for the outer loop first (the toolbox's example 8); "
                  "that method is not available yet: designed inner first instead")
    elif problem.loop_order is not None:
        reason = "as given in [loops] order: the inner loop first (the toolbox's example 7)"
    else:
        reason = ("chosen: the inner loop first (the toolbox's example 7): the fast loop "
                  "closes first, and the outer loop is designed on p_outer·g2/(1 + "
                  "g2·p_inner)")
    say(f"loop order inner, outer: {reason}")
    notes: list[str] = []
    best = None
    for attempt, relax in enumerate(INNER_RELAX_DB):
        siso_in, lines_in = inner_problem(problem, relax)
        say_in = _prefixed(say, "inner: ")
        res_in = siso_synthesis(siso_in, loop_options(opts, deadline, 2), say_in)
        inner = LoopDesign(1, "inner", res_in, siso_in, tuple(lines_in), relax)
        say_in(f"khf {inner.khf_db:.2f} dB, " + ("certified on its bounds" if inner.certified
                                                 else "NOT certified on its bounds"))
        siso_out, lines_out = outer_problem(problem, inner.controller)
        say_out = _prefixed(say, "outer: ")
        res_out = siso_synthesis(siso_out, loop_options(opts, deadline, 1), say_out)
        outer = LoopDesign(0, "outer", res_out, siso_out, tuple(lines_out))
        say_out(f"khf {outer.khf_db:.2f} dB, " + ("certified on its bounds"
                                                  if outer.certified else
                                                  "NOT certified on its bounds"))
        design = _design(problem, inner, outer)
        say("cascade check of (g1, g2) on the cascade itself …")
        report = verify_multiloop(problem, design, time_domain=False)
        say(f"  {'CERTIFIED' if report.certified else 'NOT CERTIFIED'}")
        result = ([inner, outer], design, report)
        if best is None or (not report.certified, sum(design.khf_db)) < \
                (not best[2].certified, sum(best[1].khf_db)):
            best = result
        if report.certified or attempt == len(INNER_RELAX_DB) - 1 or \
                (deadline is not None and time.perf_counter() > deadline):
            break
        nxt = INNER_RELAX_DB[attempt + 1]
        notes.append(("the outer loop could not be designed" if not outer.certified else
                      "the cascade check failed") + " after the inner loop: the inner loop "
                     f"redesigned with its input-disturbance bound {nxt:g} dB relaxed (more "
                     "of the rejection left to the outer loop)")
        say(notes[-1])
    loops, design, report = best
    report = verify_multiloop(problem, design)
    diagnosis = [] if report.certified else [
        f"{lp.label}: not certified on its bounds" for lp in loops if not lp.certified] + [
        "the cascade check fails: " + ", ".join(
            f"{c.spec} {c.worst_excess_db:+.2f} dB" for c in report.checks if not c.passed)]
    design = MultiDesign(design.controllers, design.prefilters, order, problem=problem.name,
                         name="synth", extra={**design.extra,
                                              "certified": bool(report.certified),
                                              "notes": notes, "diagnosis": diagnosis,
                                              "loop_order_reason": reason,
                                              "khf_db_sum": float(sum(design.khf_db))})
    return MultiSynthesis(design, report, loops, order, reason, notes, diagnosis,
                          {"total": time.perf_counter() - t0}, method="inner first")


def _design(problem: MultiLoopProblem, inner: LoopDesign, outer: LoopDesign) -> MultiDesign:
    pre = None
    if problem.has_tracking:
        f = outer.synthesis.design.prefilter_zpk
        pre = (f if f is not None else ZPK.constant(1.0),)
    extra = {"loops": [{"loop": lp.label, "khf_db": lp.khf_db,
                        "certified_on_its_bounds": bool(lp.certified),
                        "structure": lp.synthesis.structure.describe(),
                        "specs": list(lp.lines)} for lp in (inner, outer)]}
    return MultiDesign((outer.controller, inner.controller), pre, (1, 0),
                       problem=problem.name, name="synth", extra=extra)


def _prefixed(say, prefix: str):
    return lambda s: say(prefix + s)
