"""What every solver backend returns, and the shared bookkeeping around a solve.

A backend is an object with ``name``, ``solve(qp, *, warm_start=None, **settings) ->
Solution`` (cold, stateless) and ``session(**settings)`` returning an object whose
``solve(qp, warm_start=None)`` keeps state between cycles (OSQP's setup once / update,
qpOASES hot start, the dual method's previous multipliers). :func:`guarded` turns any
exception, None or NaN from a solver into ``status="error"``, never an exception.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from hcci_mpc.qp import QP

SOLVED, MAX_ITER, INFEASIBLE, ERROR = "solved", "max_iterations", "infeasible", "error"


def _parse_slowdown(text: str) -> dict[str, float]:
    """HCCI_MPC_SLOWDOWN="name=factor[,name=factor]": a test hook that makes solvers slower."""
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, factor = part.partition("=")
        try:
            out[name.strip()] = float(factor)
        except ValueError:
            pass
    return out


#: Injected slowdown per solver name (for the timing-regression check's own test); empty normally.
SLOWDOWN: dict[str, float] = _parse_slowdown(os.environ.get("HCCI_MPC_SLOWDOWN", ""))
STATUSES = (SOLVED, MAX_ITER, INFEASIBLE, ERROR)


@dataclass(frozen=True)
class WarmStart:
    """Primal and/or dual starting point (dual: multipliers of the rows of G)."""

    x: np.ndarray | None = None
    y: np.ndarray | None = None


@dataclass
class Solution:
    """Result of one QP solve (qpsolvers-like)."""

    x: np.ndarray | None
    status: str
    iterations: int = 0
    solve_time: float = 0.0  # s, the solver call alone
    y: np.ndarray | None = None  # multipliers of G x <= h (>= 0) where the method has them
    primal_residual: float = float("nan")  # max(0, max(Gx - h))
    duality_gap: float = float("nan")  # |x'Px + q'x + h'y| (qpsolvers' definition)
    objective: float = float("nan")  # 1/2 x'Px + q'x + const
    message: str = ""
    solver: str = ""
    extras: dict = field(default_factory=dict)

    @property
    def found(self) -> bool:
        return self.status == SOLVED and self.x is not None

    def warm_start(self) -> WarmStart:
        return WarmStart(self.x, self.y)


class Session(Protocol):
    def solve(self, qp: QP, warm_start: WarmStart | None = None) -> Solution: ...


def finalize(qp: QP, sol: Solution) -> Solution:
    """Fill residual, gap and objective uniformly for every backend; NaN x becomes an error."""
    if sol.x is None:
        if sol.status == SOLVED:
            sol.status, sol.message = ERROR, sol.message or "solver returned no solution"
        return sol
    x = np.asarray(sol.x, dtype=float).ravel()
    if x.shape != (qp.n,) or not np.all(np.isfinite(x)):
        sol.x, sol.status = None, ERROR
        sol.message = sol.message or "solver returned a non-finite or misshaped x"
        return sol
    sol.x = x
    sol.primal_residual = qp.primal_residual(x)
    xPx = float(x @ (qp.P @ x))  # once: objective and gap both need it (this runs every cycle)
    qx = float(qp.q @ x)
    sol.objective = 0.5 * xPx + qx + qp.const
    if sol.y is not None:
        y = np.asarray(sol.y, dtype=float).ravel()
        if y.shape == (qp.m,) and np.all(np.isfinite(y)):
            sol.y = y
            sol.duality_gap = float(abs(xPx + qx + qp.h @ y))
        else:
            sol.y = None
    return sol


def guarded(name: str, fn: Callable[..., Solution], qp: QP, *args, **kwargs) -> Solution:
    """Call a backend; exceptions, None and NaN come back as ``status="error"`` with the message."""
    t0 = time.perf_counter()
    try:
        sol = fn(qp, *args, **kwargs)
    except Exception as exc:  # a solver failure is a status, never an exception out of the loop
        return Solution(None, ERROR, solve_time=time.perf_counter() - t0, message=f"{type(exc).__name__}: {exc}", solver=name)
    if sol is None:
        return Solution(None, ERROR, solve_time=time.perf_counter() - t0, message="solver returned None", solver=name)
    if SLOWDOWN and name in SLOWDOWN:  # busy-wait so the solve takes `factor` times as long
        factor = SLOWDOWN[name]
        end = time.perf_counter() + (factor - 1.0) * sol.solve_time
        while time.perf_counter() < end:
            pass
        sol.solve_time *= factor
    sol.solver = name
    return finalize(qp, sol)


class FunctionSession:
    """Session for a stateless backend: settings fixed, warm start passed through."""

    def __init__(self, backend: "Backend", settings: dict) -> None:
        self.backend, self.settings = backend, settings

    def solve(self, qp: QP, warm_start: WarmStart | None = None) -> Solution:
        return self.backend.solve(qp, warm_start=warm_start, **self.settings)


class Backend:
    """A named solver: ``solve`` (cold) and ``session`` (stateful per closed loop)."""

    def __init__(
        self,
        name: str,
        solve_fn: Callable[..., Solution],
        session_cls: type | None = None,
        description: str = "",
        default_settings: dict | None = None,
    ) -> None:
        self.name = name
        self._solve = solve_fn
        self._session_cls = session_cls
        self.description = description
        self.default_settings = dict(default_settings or {})

    def solve(self, qp: QP, *, warm_start: WarmStart | None = None, **settings) -> Solution:
        """One solve; settings pass through unchanged to the solver."""
        return guarded(self.name, self._solve, qp, warm_start=warm_start, **{**self.default_settings, **settings})

    def session(self, **settings):
        """A per-closed-loop solver object with ``solve(qp, warm_start=None)``."""
        merged = {**self.default_settings, **settings}
        if self._session_cls is None:
            return FunctionSession(self, merged)
        return _GuardedSession(self.name, self._session_cls(**merged))

    def __repr__(self) -> str:
        return f"Backend({self.name!r})"


class _GuardedSession:
    def __init__(self, name: str, inner) -> None:
        self.name, self.inner = name, inner

    def solve(self, qp: QP, warm_start: WarmStart | None = None) -> Solution:
        return guarded(self.name, self.inner.solve, qp, warm_start=warm_start)


def timed(fn: Callable, *args, **kwargs):
    """(result, seconds) of one call."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0
