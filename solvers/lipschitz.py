"""A certified upper bound of the largest eigenvalue of the dual Hessian, computable without an eigensolver.

For the dual of min 1/2 x'Px + q'x s.t. Gx <= h the Lipschitz constant of the dual gradient is
L = lambda_max(G P^-1 G'), whose nonzero eigenvalues are those of the n x n matrix M = P^-1 G'G
(similar to the symmetric L^-1 G'G L^-T, so real and >= 0). For k squarings,

    lambda_max <= (trace M^(2^k))^(1/2^k) <= n^(1/2^k) lambda_max,

so with k = 4 the bound is at most 9^(1/16) = 1.15 times L for n = 9. It is a finite sequence of
products and one root: the same formula runs in numpy and in generated C (``solvers/compiled_dual.py``),
where no eigensolver exists; any step 1/L' with L' >= L keeps the dual gradient method convergent.
"""

from __future__ import annotations

import numpy as np

SQUARINGS = 4


def trace_power_bound(M: np.ndarray, squarings: int = SQUARINGS) -> float:
    """(trace M^(2^k))^(1/2^k) for an n x n matrix with real eigenvalues >= 0 (scaled by its trace: no overflow)."""
    t = float(np.trace(M))
    if t <= 0.0:
        return 0.0
    A = M / t
    for _ in range(squarings):
        A = A @ A
    return t * float(np.trace(A)) ** (1.0 / 2**squarings)
