"""What every solver backend returns, and the shared bookkeeping around a solve.

A backend is an object with ``name``, ``solve(qp, *, warm_start=None, **settings) ->
Solution`` (cold, stateless) and ``session(**settings)`` returning an object whose
``solve(qp, warm_start=None)`` keeps state between cycles (OSQP's setup once / update,
qpOASES hot start, the dual method's previous multipliers). :func:`guarded` turns any
exception, None or NaN from a solver into ``status="error"``, never an exception.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.qp import ERROR, QP, SOLVED, BufferSession, BufferSessionFactory, Solution, SolverSession, WarmStart

from .ladders import EXACT, Ladder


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


def guarded(name: str, fn: Callable[..., Solution | None], qp: QP, *args: Any, **kwargs: Any) -> Solution:
    """Call a backend; exceptions, None and NaN come back as ``status="error"`` with the message."""
    t0 = time.perf_counter()
    try:
        sol = fn(qp, *args, **kwargs)
    except Exception as exc:  # a solver failure is a status, never an exception out of the loop
        return Solution(None, ERROR, solve_time=time.perf_counter() - t0, message=f"{type(exc).__name__}: {exc}", solver=name)
    if sol is None:
        return Solution(None, ERROR, solve_time=time.perf_counter() - t0, message="solver returned None", solver=name)
    sol.solver = name
    return finalize(qp, sol)


class FunctionSession:
    """Session for a stateless backend: settings fixed, warm start passed through."""

    def __init__(self, backend: Backend, settings: dict[str, Any]) -> None:
        self.backend, self.settings = backend, settings

    def solve(self, qp: QP, warm_start: WarmStart | None = None) -> Solution:
        return self.backend.solve(qp, warm_start=warm_start, **self.settings)


@dataclass(frozen=True, repr=False)
class Backend:
    """A named solver: ``solve`` (cold), ``session`` (stateful per closed loop), its accuracy ladder
    and the distributions whose versions the bench header records."""

    name: str
    solve_fn: Callable[..., Solution]
    session_cls: Callable[..., Any] | None = None  # a stateful session class (setup once, update per cycle)
    description: str = ""
    ladder: Ladder = EXACT
    distributions: tuple[str, ...] = ()
    time_limit: Callable[[float], dict[str, Any]] | None = None  # settings that stop a solve after t seconds
    buffer_session: Callable[..., BufferSession] | None = None  # solve on preallocated buffers (compiled controllers)
    quick: bool = True  # run by the quick bench (False: only the full bench and ``--solvers`` run it)
    libraries: Callable[[list[tuple[int, int]]], list[Any]] | None = None  # generated C it needs per QP size (n, m)

    def solve(self, qp: QP, *, warm_start: WarmStart | None = None, **settings: Any) -> Solution:
        """One solve; settings pass through unchanged to the solver."""
        return guarded(self.name, self.solve_fn, qp, warm_start=warm_start, **settings)

    def session(self, **settings: Any) -> SolverSession:
        """A per-closed-loop solver object with ``solve(qp, warm_start=None)``."""
        if self.session_cls is None:
            return FunctionSession(self, settings)
        return _GuardedSession(self.name, self.session_cls(**settings))

    def session_factory(self, *, budget_s: float | None = None, **settings: Any) -> Callable[[], SolverSession]:
        """A zero-argument factory of sessions with these settings (what a controller receives).

        ``budget_s``: stop each solve after this wall time [s] where the solver can be told to (its
        ``time_limit``); other solvers run to their own end and the controller reports the overrun.
        """
        if budget_s is not None and self.time_limit is not None:
            settings = {**self.time_limit(budget_s), **settings}
        return functools.partial(self.session, **settings)

    def buffer_session_factory(self, **settings: Any) -> BufferSessionFactory:
        """``factory(P, G, q, h)`` of sessions on preallocated buffers; a backend without one cannot."""
        if self.buffer_session is None:
            raise InputRangeError(f"solver {self.name!r} cannot solve on preallocated buffers (compiled controllers need one that can)")
        cls = self.buffer_session
        return lambda P, G, q, h, **layout: _GuardedBufferSession(self.name, cls(P, G, q, h, **layout, **settings))

    def __repr__(self) -> str:
        return f"Backend({self.name!r})"


class _GuardedSession:
    def __init__(self, name: str, inner: SolverSession) -> None:
        self.name, self.inner = name, inner

    def solve(self, qp: QP, warm_start: WarmStart | None = None) -> Solution:
        return guarded(self.name, self.inner.solve, qp, warm_start=warm_start)


class _GuardedBufferSession:
    """Exceptions of a buffer session become ``status="error"`` (never through the loop)."""

    def __init__(self, name: str, inner: BufferSession) -> None:
        self.name, self.inner = name, inner

    def solve(self, warm_y: np.ndarray | None = None) -> Solution:
        try:
            return self.inner.solve(warm_y)
        except Exception as exc:  # a solver failure is a status, never an exception out of the loop
            return Solution(None, ERROR, message=f"{type(exc).__name__}: {exc}", solver=self.name)
