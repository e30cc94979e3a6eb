"""DAQP's own Python API (``daqp.solve``): dual active set, the exact reference solver.

Exit flags (DAQP's ``daqp.h``): 1 optimal, 2 soft optimal, -1 infeasible, -2 cycling,
-3 unbounded, -4 iteration limit, -5 non-convex, -6 overdetermined initial set, -7 time limit.
A warm start passes the previous multipliers as ``dual_start`` (sets the initial active set).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from hcci_mpc.qp import ERROR, INFEASIBLE, MAX_ITER, QP, SOLVED, Solution, WarmStart
from hcci_mpc.registry import Registry

from .base import Backend

NAME = "daqp-direct"
EXITFLAGS = {1: SOLVED, 2: SOLVED, -1: INFEASIBLE, -4: MAX_ITER, -7: MAX_ITER}


def exitflag_status(flag: int) -> str:
    """Our status for one of DAQP's exit flags (used here and by CasADi's daqp plugin)."""
    return EXITFLAGS.get(int(flag), ERROR)


def solve(qp: QP, *, warm_start: WarmStart | None = None, **settings: Any) -> Solution:
    """One DAQP solve of min 1/2 x'Px + q'x s.t. Gx <= h."""
    import daqp

    kw = dict(settings)
    if warm_start is not None and warm_start.y is not None and "dual_start" not in kw:
        kw["dual_start"] = np.ascontiguousarray(warm_start.y, dtype=float)
    t0 = time.perf_counter()
    x, fval, flag, info = daqp.solve(
        np.ascontiguousarray(qp.P), np.ascontiguousarray(qp.q), np.ascontiguousarray(qp.G),
        np.ascontiguousarray(qp.h), np.full(qp.m, -1e30), np.zeros(qp.m, dtype=np.int32), **kw,
    )
    dt = time.perf_counter() - t0
    status = exitflag_status(flag)
    return Solution(
        np.array(x, dtype=float) if status == SOLVED else None,
        status,
        iterations=int(info.get("iterations", 0)),
        solve_time=dt,
        y=np.maximum(np.array(info["lam"], dtype=float), 0.0) if status == SOLVED else None,
        primal_tol=float(kw.get("primal_tol", 1e-6)),
        message="" if status == SOLVED else f"DAQP exitflag {int(flag)}",
        extras={"exitflag": int(flag), "daqp_solve_time": info.get("solve_time")},
    )


def register(reg: Registry[Backend]) -> None:
    reg.register(NAME, Backend(NAME, solve, distributions=("daqp",), time_limit=lambda t: {"time_limit": t},
                               description="DAQP's own API"))
