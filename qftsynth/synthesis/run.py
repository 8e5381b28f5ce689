"""The synthesizer's entry points: fixed controller elements and sampled-
data problems reduced to the continuous synthesis; a multi-loop problem
(CONTRACT §8) reduced loop by loop to SISO problems (synthesis.multiloop,
synthesis.cascade), with a pre-compensator Gα first reduced to a diagonal design on
the extended plant P·Gα (model.precompensator)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from ..errors import SpecError
from ..model.design import Design, MultiDesign
from ..model.multiloop import MultiLoopProblem
from ..model.precompensator import precompensated
from ..model.problem import Problem
from ..threads import single_blas_thread
from .cascade import run_cascade
from .continuous import run_continuous
from .digital import synthesize_digital
from .fixed import absorb_for_synthesis, with_fixed_part
from .lowerbound import design_lower_bound, lower_bound_entries
from .multiloop import MultiSynthesis, run_multiloop
from .options import Synthesis, SynthOptions
from .parametrization import Parametrization


def synthesize(problem: Problem | MultiLoopProblem, *, options: SynthOptions | None = None,
               progress: Callable[[str], None] | None = None) -> Design | MultiDesign:
    """Synthesize G (and F) for ``problem``; see :func:`run_synthesis`."""
    return run_synthesis(problem, options=options, progress=progress).design


def run_synthesis(problem: Problem | MultiLoopProblem, *, options: SynthOptions | None = None,
                  progress: Callable[[str], None] | None = None
                  ) -> Synthesis | MultiSynthesis:
    """Synthesize and certify.

    Parameters
    ----------
    problem : Problem or MultiLoopProblem
    options : SynthOptions
    progress : callable(str), optional
        Receives one line per stage / round.

    Returns
    -------
    Synthesis, or for a multi-loop problem MultiSynthesis (its ``design`` a
    MultiDesign, its ``report`` the certificate on the multi-loop closed loop)

    Notes
    -----
    A tracking problem is first shaped on its own tracking band; if the prefilter
    then cannot fit (the band left by G is too thin somewhere), G is shaped again
    on a band narrowed by ``retry_tracking_margin_db`` and the better certified
    result is returned. When no controller of the structure meets the bounds with
    its roots in the default root box, the search runs once more in a box
    ``widen_root_decades`` wider at each end; design.json then records both boxes
    (``root_range``, ``root_range_default``).
    """
    with single_blas_thread():
        if isinstance(problem, MultiLoopProblem):  # loop by loop (CONTRACT §8)
            if problem.cascade is not None:
                return run_cascade(problem, options, progress)
            return _run_sequential(problem, options, progress)
        result = _run_synthesis(problem, options, progress)
        return _with_lower_bound(problem, result, options or SynthOptions(), progress)


def _with_lower_bound(problem: Problem, result: Synthesis, opts: SynthOptions,
                      progress) -> Synthesis:
    """design.json's proven lower bound on khf (CONTRACT §10), after the synthesis."""
    design = result.design
    bound = None
    if opts.lower_bound > 0:
        bound = design_lower_bound(problem, design, result.certified, opts.lower_bound,
                                   progress)
        result.timings["lower bound"] = bound.seconds
    design.extra.update(lower_bound_entries(bound, design.khf_db))
    return result


def _run_sequential(problem: MultiLoopProblem, options: SynthOptions | None,
                    progress: Callable[[str], None] | None) -> MultiSynthesis:
    """The sequential design; with a pre-compensator Gα (Garcia-Sanz's method 2),
    diag(g) designed on the extended plant P·Gα and G = Gα·diag(g) returned."""
    reduced, _ = precompensated(problem)
    result = run_multiloop(reduced, options, progress)
    if reduced is problem:
        return result
    note = (f"pre-compensator Gα ({problem.precompensator_note}): diag(g) designed on the "
            "extended plant P·Gα; G = Gα·diag(g)")
    extra = {**result.design.extra, "notes": [note, *result.design.extra.get("notes", [])]}
    result.design = replace(result.design, precompensator=problem.precompensator,
                            extra=extra)
    result.notes.insert(0, note)
    return result


def _run_synthesis(problem: Problem, options: SynthOptions | None,
                   progress: Callable[[str], None] | None) -> Synthesis:
    opts = options or SynthOptions()
    say = progress or (lambda s: None)
    fixed = problem.controller.fixed
    if fixed is None:
        return _run_unfixed(problem, opts, progress)
    # G = G_fixed·G_shaped: the rest is shaped for the plant in series with G_fixed
    shaped_problem, shaped_opts = absorb_for_synthesis(problem, opts, say)
    result = _run_unfixed(shaped_problem, shaped_opts, progress)
    return with_fixed_part(problem, result, opts, say)


def _run_unfixed(problem: Problem, opts: SynthOptions,
                 progress: Callable[[str], None] | None) -> Synthesis:
    say = progress or (lambda s: None)
    if opts.start is not None:
        problem = _with_start(problem, opts.start, say)
        opts = replace(opts, start=None)
    if problem.digital is not None:  # G(z) on the w-plane equivalent, checked again in z
        return synthesize_digital(problem, opts, progress)
    return run_continuous(problem, opts, progress)


def _with_start(problem: Problem, start: Design, say) -> Problem:
    """The problem with ``start`` (an earlier design) as its first hand design: the
    search starts from it as from any hand design of the structure."""
    from ..model.problem import HandDesign

    if (start.sampling_period is None) != (problem.digital is None):
        raise SpecError("the start design is " + ("digital" if start.sampling_period
                                                   else "continuous") + " but the problem is "
                        + ("sampled" if problem.digital else "continuous"),
                        key="start")
    if problem.digital is not None and \
            abs(start.sampling_period - problem.digital.period) > 1e-12 * problem.digital.period:
        raise SpecError(f"the start design was made at sampling_period = "
                        f"{start.sampling_period:g} s, the problem samples at "
                        f"{problem.digital.period:g} s", key="start")
    st = problem.controller
    got = Parametrization.vector_of(st, start.controller_zpk)
    say(f"start: the controller of '{start.name or 'the start design'}' ({start.khf_db:.2f} dB)"
        + ("" if got is not None else f", which has not the structure {st.describe()}: "
           "it is verified as a candidate only"))
    hand = HandDesign(f"start:{start.name or 'design'}", start.controller_zpk,
                      start.prefilter_zpk)
    return replace(problem, hand_designs=(hand, *problem.hand_designs))
