"""The continuous synthesis: the search, or the step-target rounds, within the
time limit, with joblib's workers started in the background.

Takes: Problem (continuous, no fixed elements) and SynthOptions.
Returns: Synthesis.
"""

from __future__ import annotations

import os
from collections.abc import Callable

from ..model.problem import Problem
from .budget import Budget, with_budget
from .options import Synthesis, SynthOptions
from .search import search_structures
from .steprounds import has_step_targets, meet_step_targets

__all__ = ["run_continuous"]


def run_continuous(problem: Problem, opts: SynthOptions,
                   progress: Callable[[str], None] | None) -> Synthesis:
    """The continuous synthesis (:func:`qftsynth.run_synthesis` after its reductions:
    no fixed controller elements, no sampling, no start design left): the search, on
    the step targets where the problem has them, within ``opts.time_limit``."""
    say = progress or (lambda s: None)
    budget = Budget(opts.time_limit)
    _start_workers(opts.n_jobs)
    if has_step_targets(problem) and opts.step_responses:
        result = meet_step_targets(problem, opts, say, budget)
    else:
        result = search_structures(problem, opts, say, budget)
    return with_budget(result, budget, say)


def _warm_worker() -> int:
    """Load IPOPT's plugin (unpickling this function in a worker imports this module,
    and with it every module the NLP starts and the checks run)."""
    import casadi as ca

    x = ca.SX.sym("x")
    ca.nlpsol("warm", "ipopt", {"x": x, "f": x * x}, {"ipopt.print_level": 0,
                                                      "print_time": 0, "ipopt.sb": "yes"})
    return os.getpid()


def _start_workers(n_jobs: int) -> None:
    """Start joblib's loky worker processes in the background (they take about 2 s to
    start and import qftsynth, casadi and IPOPT's plugin; the first parallel stage
    then finds them ready while the templates, bounds and global stage run here).
    Only for the default loky backend: a backend that ``joblib.parallel_config``
    chose (threads, dask) is left as it is."""
    if n_jobs == 1:
        return
    import threading

    from joblib import Parallel, delayed
    from joblib._parallel_backends import LokyBackend
    from joblib.parallel import get_active_backend

    backend, _ = get_active_backend()
    if not isinstance(backend, LokyBackend):
        return
    workers = n_jobs if n_jobs > 0 else os.cpu_count() or 1
    if workers < 2:
        return
    threading.Thread(target=lambda: Parallel(n_jobs=workers)(
        delayed(_warm_worker)() for _ in range(workers)), daemon=True,
        name="qftsynth-warm-workers").start()
