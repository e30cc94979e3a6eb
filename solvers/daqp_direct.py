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
        np.ascontiguousarray(qp.P),
        np.ascontiguousarray(qp.q),
        np.ascontiguousarray(qp.G),
        np.ascontiguousarray(qp.h),
        np.full(qp.m, -1e30),
        np.zeros(qp.m, dtype=np.int32),
        **kw,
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


class BufferSession:
    """DAQP through its Python API on the caller's preallocated buffers (no copies on our side; DAQP's
    wrapper allocates its result arrays and sets its workspace up per call: about 3 us here)."""

    def __init__(
        self, P: np.ndarray, G: np.ndarray, q: np.ndarray, h: np.ndarray, *, blocks: Any = (), n_du: int | None = None, **settings: Any
    ) -> None:
        import daqp

        self._solve = daqp.solve
        self.P, self.G, self.q, self.h = P, G, q, h
        self.lower = np.full(h.shape[0], -1e30)
        self.sense = np.zeros(h.shape[0], dtype=np.int32)
        self.settings = settings
        self.primal_tol = float(settings.get("primal_tol", 1e-6))

    def solve(self, warm_y: np.ndarray | None = None) -> Solution:
        """Solve on the buffers; a warm start marks the rows with positive multipliers as the initial active set
        (DAQP's ``sense`` 1, what its ``dual_start`` does, written in place: 1 us less per call)."""
        t0 = time.perf_counter()
        if warm_y is None:
            self.sense[:] = 0
        else:
            self.sense[:] = warm_y > 0.0
        x, _f, flag, info = self._solve(self.P, self.q, self.G, self.h, self.lower, self.sense, **self.settings)
        dt = time.perf_counter() - t0
        status = EXITFLAGS.get(flag, ERROR)
        if status != SOLVED:
            return Solution(None, status, solve_time=dt, primal_tol=self.primal_tol, message=f"DAQP exitflag {flag}", solver=NAME)
        y = info["lam"]
        np.maximum(y, 0.0, out=y)
        return Solution(x, SOLVED, iterations=info["iterations"], solve_time=dt, y=y, primal_tol=self.primal_tol, solver=NAME)


def register(reg: Registry[Backend]) -> None:
    reg.register(
        NAME,
        Backend(
            NAME,
            solve,
            distributions=("daqp",),
            buffer_session=BufferSession,
            time_limit=lambda t: {"time_limit": t},
            description="DAQP's own API",
        ),
    )
