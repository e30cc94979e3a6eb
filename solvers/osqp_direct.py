"""OSQP's own API with setup once and update + warm start per cycle (fixed sparsity).

The condensed QP changes every cycle (P and G with the linearization, q and h with the
state), but its pattern does not: we set OSQP up once with a dense upper-triangular P
pattern and a dense G pattern, then per cycle ``update(Px=, Ax=, q=, u=)`` and
``warm_start(x=, y=)``. OSQP's defaults are kept except ``verbose=False``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from hcci_mpc.qp import ERROR, INACCURATE, INFEASIBLE, MAX_ITER, QP, SOLVED, Solution, WarmStart
from hcci_mpc.registry import Registry

from .base import Backend
from .ladders import tolerance_ladder

NAME = "osqp-direct"
LADDER = tolerance_ladder(lambda eps: {"eps_abs": eps, "eps_rel": eps})


def status_of(text: str) -> str:
    """Our status for OSQP's status text (also used for OSQP reached through qpsolvers)."""
    t = text.lower()
    if "primal infeasible" in t:
        return INFEASIBLE
    if "maximum iterations" in t or "time limit" in t:
        return MAX_ITER
    if "inaccurate" in t:  # "solved inaccurate" (and "dual infeasible inaccurate"): not what was asked
        return INACCURATE
    if t.startswith("solved"):
        return SOLVED
    return ERROR


class OSQPSession:
    """One OSQP workspace per closed loop; the first QP sets the pattern."""

    def __init__(self, **settings: Any) -> None:
        self.settings = {"verbose": False, **settings}
        self.solver: Any = None
        self.shape: tuple[int, int] | None = None

    def _setup(self, qp: QP) -> None:
        import osqp
        import scipy.sparse as sp

        n, m = qp.n, qp.m
        iu, ju = np.triu_indices(n)
        order = np.lexsort((iu, ju))  # column-major
        self.p_rows, self.p_cols = iu[order], ju[order]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(self.p_cols, minlength=n))])
        P = sp.csc_matrix((qp.P[self.p_rows, self.p_cols], self.p_rows, indptr), shape=(n, n))
        A = sp.csc_matrix((qp.G.ravel(order="F"), np.tile(np.arange(m), n), np.arange(0, m * n + 1, m)), shape=(m, n))
        self.solver = osqp.OSQP()
        self.solver.setup(P, qp.q, A, np.full(m, -np.inf), qp.h, **self.settings)
        self.shape = (n, m)

    def solve(self, qp: QP, warm_start: WarmStart | None = None) -> Solution:
        t0 = time.perf_counter()
        if self.solver is None or self.shape != (qp.n, qp.m):
            self._setup(qp)
        else:
            self.solver.update(q=qp.q, u=qp.h, Px=qp.P[self.p_rows, self.p_cols], Ax=qp.G.ravel(order="F"))
        if warm_start is not None and (warm_start.x is not None or warm_start.y is not None):
            self.solver.warm_start(x=warm_start.x, y=warm_start.y)
        res = self.solver.solve(raise_error=False)  # failures are statuses here
        dt = time.perf_counter() - t0
        text = str(res.info.status)
        status = status_of(text)
        x = None if res.x is None or res.x[0] is None else np.array(res.x, dtype=float)
        y = None if res.y is None else np.maximum(np.array(res.y, dtype=float), 0.0)
        tol = self.settings.get("eps_abs", 1e-3) + self.settings.get("eps_rel", 1e-3) * max(1.0, float(np.max(np.abs(qp.h))))
        return Solution(
            x,
            status,
            iterations=int(res.info.iter),
            solve_time=dt,
            y=y,
            primal_tol=tol,
            message="" if status == SOLVED else text,
            extras={"status_text": text},
        )


def solve(qp: QP, *, warm_start: WarmStart | None = None, **settings) -> Solution:
    """Cold solve (a fresh workspace); use a session for setup-once / update."""
    return OSQPSession(**settings).solve(qp, warm_start)


def register(reg: Registry[Backend]) -> None:
    reg.register(
        NAME,
        Backend(
            NAME,
            solve,
            OSQPSession,
            ladder=LADDER,
            distributions=("osqp",),
            time_limit=lambda t: {"time_limit": t},
            description="OSQP setup once, update + warm start per cycle",
        ),
    )
