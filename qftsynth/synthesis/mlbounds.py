"""Each loop's QFT bounds at a multi-loop design: the bounds of the SISO problem loop k
sees with every other loop fixed at the design's controllers.

For a diagonal controller (sequential loop closing) loop k's problem is the last
stage of :func:`qftsynth.synthesis.multiloop.stage_problem`: its plant is the
equivalent plant q_k with every other loop closed, and every selected entry of S,
T, S·P, G·S, T·F is an exact bound on g_k, |(A + B·g_k)/(1 + q_k·g_k)| ≤ |W| (the
entry (k, k) as the native SISO spec). For a cascade the outer loop's problem is
:func:`qftsynth.synthesis.cascade.outer_problem` (g2 fixed, q = g2·p_o/(1 + g2·p_i))
and the inner loop's :func:`qftsynth.synthesis.cascade.inner_with_outer_problem`
(g1 fixed, p_i + g1·p_o), every spec exact. The templates and bounds of that
problem at the design frequencies are then the ordinary SISO ones, on the
nominal loop q_k0·g_k: the design meets every spec entry at those frequencies
(for the template plants) exactly when each loop's nominal loop lies outside its
bounds, as a SISO design does.

Takes: MultiLoopProblem, MultiDesign.  Returns: one :class:`LoopBounds` per loop.

References
----------
Horowitz, I. (1979). Quantitative synthesis of uncertain multiple input-output
feedback system. Int. J. Control 30(1), 81-106.
Borghesani, C., Chait, Y., Yaniv, O. (2003). The QFT Frequency Domain Control
Design Toolbox for use with MATLAB, user's guide, examples 7, 8 and 15.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..lti.tf import ZPK
from ..model.design import MultiDesign
from ..model.multiloop import MultiLoopProblem
from ..model.problem import Problem
from ..qft.bounds import Bounds, bounds
from ..qft.templates import Templates, templates
from .cascade import inner_with_outer_problem, outer_problem
from .multiloop import stage_problem

__all__ = ["LoopBounds", "loop_problem", "loop_bounds"]


@dataclass(frozen=True)
class LoopBounds:
    """One loop's bounds with every other loop fixed at a design.

    Attributes
    ----------
    loop : int
        Zero-based (a cascade's 0 = outer g1, 1 = inner g2).
    label : str
        ``loop 1`` …, ``outer``, ``inner``.
    problem : Problem
        The SISO problem the loop sees (:func:`loop_problem`).
    templates : Templates
        Its plant q_k's templates at the design frequencies.
    bounds : Bounds
        Its QFT bounds there (every spec entry, on the nominal loop q_k0·g_k).
    controller : ZPK
        The design's g_k.
    """

    loop: int
    label: str
    problem: Problem
    templates: Templates
    bounds: Bounds
    controller: ZPK

    @property
    def khf_db(self) -> float:
        """g_k's high-frequency gain [dB]."""
        k = abs(self.controller.gain)
        return 20.0 * math.log10(k) if k else -math.inf

    def nominal_loop(self, omega: np.ndarray) -> np.ndarray:
        """q_k0(jω)·g_k(jω) of the nominal plant, shape (n_freq,) complex."""
        w = np.asarray(omega, dtype=float).reshape(-1)
        plant = self.problem.plant
        q0 = plant.response(plant.nominal_values()[None, :], w).value[0]
        return q0 * self.controller.freqresp(w)


def loop_problem(problem: MultiLoopProblem, design: MultiDesign, loop: int) -> Problem:
    """The SISO problem of loop ``loop`` with every other loop fixed at ``design``'s
    controllers (module docstring): every spec entry exact."""
    g = design.controllers
    if problem.cascade is not None:
        if loop == 0:
            return outer_problem(problem, g[1])[0]
        f = design.prefilters[0] if design.prefilters else None
        return inner_with_outer_problem(problem, g[0], f)[0]
    others = {j: gj for j, gj in enumerate(g) if j != loop}
    prefilters = None
    if design.prefilters is not None:
        prefilters = dict(zip(problem.tracking_loops, design.prefilters, strict=True))
    return stage_problem(problem, loop, others, (), prefilters=prefilters)[0]


def loop_bounds(problem: MultiLoopProblem, design: MultiDesign, *, n_phase: int = 360,
                n_jobs: int = 1, loops: Sequence[int] | None = None) -> list[LoopBounds]:
    """Each loop's templates and QFT bounds at the design frequencies with every other
    loop fixed at ``design`` (loop 1 first; a cascade's outer loop first).

    Parameters
    ----------
    problem : MultiLoopProblem
    design : MultiDesign
    n_phase : int
        Phase-grid points over 360° (:func:`qftsynth.bounds`).
    n_jobs : int
        Workers for callable plants and for the bounds over frequencies.
    loops : sequence of int, optional
        Only these loops (0-based), in this order; every loop when None.

    Returns
    -------
    list of LoopBounds
    """
    if len(design.controllers) != problem.n_loops:
        raise ValueError(f"{len(design.controllers)} controllers for {problem.n_loops} loops")
    out = []
    labels = problem.loop_labels
    for k, label in ((k, labels[k]) for k in (range(problem.n_loops) if loops is None
                                               else loops)):
        siso = loop_problem(problem, design, k)
        tpl = templates(siso, n_jobs=n_jobs)
        bnd = bounds(siso, tpl, n_phase=n_phase, n_jobs=n_jobs)
        out.append(LoopBounds(k, label, siso, tpl, bnd, design.controllers[k]))
    return out
