"""QP solvers for the condensed MPC QP, registered by name.

``get(name)`` returns a :class:`~hcci_mpc.solvers.base.Backend` (cold ``solve``, per-loop
``session``, accuracy ``ladder``); ``solve(qp, solver=name, ...)`` solves once;
``available()`` lists what can run here. Optional solvers are imported only when the
registry is first used; an unknown name raises :class:`SolverNotFound` listing the known
ones. Adding a solver: one module with ``solve`` (and optionally a session class), plus
one ``reg.register(...)`` line in :func:`_register_all` (see CONTRIBUTING.md).
"""

from __future__ import annotations

from functools import partial
from typing import Any

from hcci_mpc.qp import ERROR, INFEASIBLE, MAX_ITER, QP, SOLVED, STATUSES, Solution, WarmStart
from hcci_mpc.registry import Registry, UnknownNameError

from . import casadi_conic, daqp_direct, dual_gradient_fast, dual_gradient_paper, osqp_direct, qpsolvers_backend
from .base import Backend
from .exact import exact_solve
from .ladders import EXACT, Ladder, iteration_ladder


class SolverNotFound(UnknownNameError):
    """Unknown solver name."""


def _register_all(reg: Registry[Backend]) -> None:
    reg.register(dual_gradient_paper.NAME, Backend(
        dual_gradient_paper.NAME, dual_gradient_paper.solve, ladder=iteration_ladder(),
        description="the paper's projected dual gradient, as published"))
    reg.register(dual_gradient_fast.NAME, Backend(
        dual_gradient_fast.NAME, dual_gradient_fast.solve, ladder=iteration_ladder(),
        description="GPAD + restart + Jacobi + warm start + infeasibility detection"))
    reg.register(daqp_direct.NAME, Backend(
        daqp_direct.NAME, daqp_direct.solve, distributions=("daqp",), description="DAQP's own API"))
    reg.register(osqp_direct.NAME, Backend(
        osqp_direct.NAME, osqp_direct.solve, osqp_direct.OSQPSession, ladder=osqp_direct.LADDER,
        distributions=("osqp",), description="OSQP setup once, update + warm start per cycle"))
    for s in qpsolvers_backend.available():
        reg.register(f"qpsolvers-{s}", Backend(
            f"qpsolvers-{s}", qpsolvers_backend.make_solve(s), ladder=qpsolvers_backend.ladder(s),
            distributions=("qpsolvers", qpsolvers_backend.DISTRIBUTIONS[s]), description=f"{s} through qpsolvers"))
    for p in casadi_conic.available():
        reg.register(f"casadi-{p}", Backend(
            f"casadi-{p}", casadi_conic.make_solve(p), partial(casadi_conic.ConicSession, p), distributions=("casadi",),
            description=f"CasADi conic plugin {p}" + (" (hot start)" if p == "qpoases" else "")))


_REGISTRY: Registry[Backend] = Registry("solver", loader=_register_all, error=SolverNotFound)


def registry() -> Registry[Backend]:
    """All backends that can run on this machine, by name."""
    return _REGISTRY


def available() -> list[str]:
    return [str(n) for n in _REGISTRY.names()]


def get(name: str) -> Backend:
    """The backend called ``name``; unknown names list the available ones."""
    return _REGISTRY.get(name)


def solve(qp: QP, solver: str, *, warm_start: WarmStart | None = None, **settings: Any) -> Solution:
    """Solve one QP with the named solver; failures come back as a status."""
    return get(solver).solve(qp, warm_start=warm_start, **settings)


__all__ = [
    "Backend", "Solution", "WarmStart", "SolverNotFound", "Ladder", "EXACT", "available", "get", "registry", "solve",
    "exact_solve", "SOLVED", "MAX_ITER", "INFEASIBLE", "ERROR", "STATUSES",
]
