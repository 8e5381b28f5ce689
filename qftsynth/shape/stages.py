"""The SISO problem each loop of a multi-loop problem is shaped on, with the other
loops fixed at their current controllers (CONTRACT §8), for ``qftsynth shape``.

* a diagonal controller: loop k on its equivalent plant with every other loop
  closed, the multi-loop specs as its bounds
  (:func:`qftsynth.synthesis.multiloop.stage_problem`, what the sequential
  synthesis designs the loop as);
* a pre-compensator Gα (``[loops] precompensator``): the same on the extended
  plant P·Gα (:func:`qftsynth.model.precompensator.compensated_problem`), whose
  S, T, T·F and closed-loop poles are those of P with G = Gα·diag(g);
* a cascade: the outer loop g1 on q = g2·p_o/(1 + g2·p_i) with g2 fixed
  (:func:`qftsynth.synthesis.cascade.outer_problem`), the inner loop g2 on
  p_i + g1·p_o with g1 fixed (:func:`~qftsynth.synthesis.cascade.inner_with_outer_problem`):
  every spec of the cascade exact on the loop being shaped.

Takes: a MultiLoopProblem, the loop, the current controllers and prefilters.
Returns: a :class:`~qftsynth.model.problem.Problem` (the chart's loop), and for a
tracked reference the SISO problem whose tracking spec F is fitted against.
"""

from __future__ import annotations

from ..lti.tf import ZPK
from ..model.multiloop import MultiLoopProblem
from ..model.precompensator import compensated_problem
from ..model.problem import Problem
from ..synthesis.cascade import inner_with_outer_problem, outer_problem
from ..synthesis.multiloop import stage_problem

__all__ = ["diagonal_problem", "chart_problem", "tracking_problem", "prefilter_labels"]


def diagonal_problem(problem: MultiLoopProblem) -> MultiLoopProblem:
    """The problem diag(g) is shaped on: P·Gα with a pre-compensator, else as given."""
    if problem.precompensator is None:
        return problem
    return compensated_problem(problem)


def chart_problem(problem: MultiLoopProblem, k: int, controllers: tuple[ZPK, ...],
                  prefilters: tuple[ZPK, ...] | None,
                  diagonal: MultiLoopProblem | None = None) -> Problem:
    """The SISO problem of loop ``k`` (zero-based; a cascade's 0 = outer g1, 1 = inner
    g2) with the other loops at ``controllers`` (and ``prefilters``, one per tracked
    reference, or None). ``diagonal``: :func:`diagonal_problem` of ``problem``, when
    the caller keeps it."""
    if problem.cascade is not None:
        if k == 0:
            return outer_problem(problem, controllers[1])[0]
        f = prefilters[0] if prefilters else None
        return inner_with_outer_problem(problem, controllers[0], f)[0]
    diagonal = diagonal if diagonal is not None else diagonal_problem(problem)
    designed = {j: g for j, g in enumerate(controllers) if j != k}
    others = None
    if prefilters is not None:
        others = {i: f for i, f in zip(problem.tracking_loops, prefilters, strict=True)
                  if i != k}
    return stage_problem(diagonal, k, designed, (), prefilters=others)[0]


def tracking_problem(problem: MultiLoopProblem, i: int, controllers: tuple[ZPK, ...],
                     diagonal: MultiLoopProblem | None = None) -> Problem:
    """The SISO problem of the loop whose reference ``i`` (an index into
    ``problem.tracking_loops``) is tracked, every other loop closed: its tracking spec
    is the entry's, which F_i is fitted against (a cascade: the outer loop's, on q)."""
    if problem.cascade is not None:
        return outer_problem(problem, controllers[1])[0]
    k = problem.tracking_loops[i]
    diagonal = diagonal if diagonal is not None else diagonal_problem(problem)
    designed = {j: g for j, g in enumerate(controllers) if j != k}
    return stage_problem(diagonal, k, designed, ())[0]


def prefilter_labels(problem: MultiLoopProblem) -> list[str]:
    """One label per prefilter: ``f1 (t11)``, …; a cascade's ``f (outer reference)``."""
    if problem.cascade is not None:
        return ["f (outer reference)"]
    return [f"f{i + 1} (t{i + 1}{i + 1})" for i in problem.tracking_loops]
