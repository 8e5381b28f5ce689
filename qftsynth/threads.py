"""One BLAS thread while qftsynth computes.

Takes: nothing.  Returns: a context manager (:func:`single_blas_thread`).

Every matrix qftsynth hands to BLAS and LAPACK is tiny (a closed loop's state
matrix, a companion matrix, an optimizer's quasi-Newton update), and there
OpenBLAS's threads only cost: with a busy process on each of two cores,
3,000 calls of ``scipy.linalg.expm`` on a 6 × 6 matrix took 15.5 s with its
default threads and 0.46 s with one (``python benchmarks/bench_threads.py
--hog``: 34 times; 5.9 times on a quiet machine), so the machine's load decided
how far a stage got. The parallel stages use processes (joblib), not BLAS threads.

References
----------
threadpoolctl (https://github.com/joblib/threadpoolctl): limits the thread pools
of native libraries at run time.
"""

from __future__ import annotations

from contextlib import AbstractContextManager

__all__ = ["single_blas_thread"]


def single_blas_thread() -> AbstractContextManager:
    """Within the ``with`` block BLAS uses one thread (restored after it)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")
