"""The refinement's fits (docs/SERVICE.md, "Refinement").

Importing them pins numpy's and scipy's BLAS (OpenBLAS) to one thread, process-wide (threadpoolctl):
the fits' matrices are small (3 x 3 products, 62 x 62 solves), so a second BLAS thread only spins on the
core the network or another process needs (two processes refining at once on 2 cores: 0.9-1.1 s each
with the default threads, 0.5-0.65 s with one; one alone: the same wall time, a third less CPU time), and an
answer no longer depends on how many cores the machine has (BLAS splits its sums by thread count: the
floats differed by 1e-11 and, through the search's choices, 5 of 18 answers on real photos by 0.4-8.5 cm). ``HOITG_BLAS_THREADS``
(an integer) sets another count, for a process whose own numpy work has large matrices.
"""
import os

import numpy  # noqa: F401 - both BLAS libraries loaded before the limit is set: threadpoolctl limits only
import scipy.linalg  # noqa: F401 - the libraries already loaded (numpy's and scipy's own OpenBLAS)
from threadpoolctl import threadpool_limits


def _blas_threads() -> int:
    raw = os.environ.get("HOITG_BLAS_THREADS", "1")
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"HOITG_BLAS_THREADS must be a whole number of threads (1 or more), not {raw!r}; "
                         "unset it for the default (1)")
    return n


threadpool_limits(_blas_threads(), user_api="blas")


def solve_terms(terms, n: int, **least_squares_kw):
    """scipy's ``least_squares`` from zeros(n) on ``terms(x) -> (residuals, Jacobian)``, each x evaluated once
    (the solver asks for the residuals and then the Jacobian at the same x); -> its result."""
    import numpy as np
    from scipy.optimize import least_squares

    last = {}

    def at(x):
        key = x.tobytes()
        if key not in last:
            last.clear()
            last[key] = terms(x)
        return last[key]

    return least_squares(lambda x: at(x)[0], np.zeros(n), jac=lambda x: at(x)[1], **least_squares_kw)
