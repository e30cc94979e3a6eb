"""Sparse solvers on the non-condensed QP (:class:`hcci_mpc.qp.SparseQP`) through ``qpsolvers.solve_problem``.

The structure-exploiting solvers of the field that take sparse matrices: OSQP (ADMM, a sparse LDL'), Clarabel
(interior point, sparse), PIQP (proximal interior point, its sparse interface). Settings pass through unchanged;
status and feasibility tolerance as :mod:`hcci_mpc.solvers.qpsolvers_backend` reads them.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np

from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.qp import ERROR, INACCURATE, MAX_ITER, SOLVED, Solution, SparseQP

from .qpsolvers_backend import PRIMAL_TOL, _iterations, _map_status, _status_text, available

#: The sparse solvers offered (those of them qpsolvers can import here are available).
SPARSE_SOLVERS = ("osqp", "clarabel", "piqp")


def sparse_available() -> list[str]:
    return [s for s in SPARSE_SOLVERS if s in available()]


def solve_sparse(qp: SparseQP, solver: str, warm_x: np.ndarray | None = None, **settings: Any) -> Solution:
    """One solve of the sparse QP; x is the whole variable vector (``x[:qp.n_cond]`` the condensed QP's). A solver
    failure is a status, never an exception."""
    if solver not in SPARSE_SOLVERS:
        raise InputRangeError(f"sparse solver must be one of {list(SPARSE_SOLVERS)}, got {solver!r}")
    from qpsolvers import Problem, solve_problem

    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = solve_problem(Problem(qp.P, qp.q, qp.G, qp.h, qp.A, qp.b, qp.lb, qp.ub), solver=solver, initvals=warm_x, **settings)
    except Exception as exc:  # a solver failure is a status
        return Solution(None, ERROR, solve_time=time.perf_counter() - t0, message=f"{type(exc).__name__}: {exc}", solver=solver)
    dt = time.perf_counter() - t0
    extras = dict(res.extras or {})
    text = _status_text(extras)
    status = _map_status(bool(res.found), text)
    x = None if res.x is None or status not in (SOLVED, MAX_ITER, INACCURATE) else np.asarray(res.x, dtype=float)
    if x is not None and (x.shape != (qp.n,) or not np.all(np.isfinite(x))):
        x, status, text = None, ERROR, "solver returned a non-finite or misshaped x"
    scale = max(1.0, float(np.max(np.abs(np.concatenate([qp.b, qp.h, qp.lb[np.isfinite(qp.lb)], qp.ub[np.isfinite(qp.ub)]])))))
    sol = Solution(x, status, iterations=_iterations(extras), solve_time=dt, message="" if status == SOLVED else text, solver=solver)
    sol.primal_tol = PRIMAL_TOL[solver](settings, scale)
    if x is not None:
        sol.primal_residual = qp.primal_residual(x)
        sol.objective = qp.objective(x)
    return sol


__all__ = ["SPARSE_SOLVERS", "solve_sparse", "sparse_available"]
