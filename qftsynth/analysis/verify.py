"""The verifier's entry point: a sampled-data design is verified through its
w-plane reduction (:func:`qftsynth.analysis.digital.verify_digital`), a
continuous one by the dense check (:func:`qftsynth.analysis.check.verify_continuous`).

A multi-loop problem is checked on its multi-loop closed loop
(:func:`qftsynth.analysis.multiloop.verify_multiloop`).

Takes: Problem and Design.  Returns: :class:`~qftsynth.analysis.certificate.Report`.
"""

from __future__ import annotations

import numpy as np

from ..errors import SpecError
from ..model.design import Design, MultiDesign
from ..model.multiloop import MultiLoopProblem
from ..model.problem import Problem
from ..threads import single_blas_thread
from .certificate import Report
from .check import verify_continuous
from .digital import verify_digital
from .mlcertificate import MultiLoopReport
from .multiloop import verify_multiloop
from .worstcase import BoxSearchOptions

__all__ = ["verify"]


def verify(problem: Problem | MultiLoopProblem, design: Design | MultiDesign, *,
           omega: np.ndarray | None = None, values: np.ndarray | None = None,
           time_domain: bool = True, n_jobs: int = 1, keep_curves: int = 60,
           box_search: bool | None = None, box_options: BoxSearchOptions | None = None
           ) -> Report | MultiLoopReport:
    """Verify a design on the dense grid and the dense plant set.

    Parameters
    ----------
    problem : Problem
    design : Design
        A tracking problem's design without a prefilter is checked with F = 1.
    omega : ndarray, optional
        Check frequencies [rad/s]; default ``problem.check_omega`` ∪ design frequencies.
    values : ndarray, shape (n, n_parameters), optional
        Plant parameter samples; default :func:`verification_samples`.
    time_domain : bool
        Compute family step responses (tracking problems).
    n_jobs : int
        joblib workers for callable plants.
    keep_curves : int
        Plants whose curves are kept for plots.
    box_search : bool, optional
        True: after the sampled check, search the parameter box (and ω between the
        check frequencies) for the worst case of every spec and of closed-loop
        stability (:func:`qftsynth.worstcase.search_box`); ``certified`` then also
        needs that nothing found exceeds. False: the sampled certificate only
        (faster). Default: True, unless ``values`` is given (a chosen plant set is
        then verified as given).
    box_options : BoxSearchOptions, optional

    Returns
    -------
    Report, or for a multi-loop problem (CONTRACT §8) the MultiLoopReport of
    :func:`qftsynth.analysis.multiloop.verify_multiloop` (``n_jobs`` unused)
    """
    kwargs = dict(omega=omega, values=values, time_domain=time_domain, n_jobs=n_jobs,
                  keep_curves=keep_curves, box_search=box_search, box_options=box_options)
    with single_blas_thread():
        if isinstance(problem, MultiLoopProblem):
            del kwargs["n_jobs"]
            return verify_multiloop(problem, design, **kwargs)
        if problem.digital is not None or design.sampling_period is not None:
            _same_period(problem, design)
            return verify_digital(problem, design, **kwargs)
        return verify_continuous(problem, design, **kwargs)


def _same_period(problem: Problem, design: Design) -> None:
    """A digital design on its own period's problem only (CONTRACT §5)."""
    t_p = problem.digital.period if problem.digital is not None else None
    t_d = design.sampling_period
    if t_d is None and t_p is not None:
        raise SpecError(f"design '{design.name}' has no sampling_period; the problem is "
                        f"sampled at T = {t_p:g} s (give the design in z with "
                        f"sampling_period = {t_p:g})", key="sampling_period")
    if t_p is None:
        raise SpecError(f"design '{design.name}' is digital (sampling_period = {t_d:g} s) but "
                        "the problem has no [sampling] table", key="sampling_period")
    if abs(t_d - t_p) > 1e-12 * t_p:
        raise SpecError(f"design '{design.name}' was made at sampling_period = {t_d:g} s, the "
                        f"problem samples at {t_p:g} s", key="sampling_period")
