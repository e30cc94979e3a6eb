"""QP solvers for the condensed MPC QP, registered by name.

``get(name)`` returns a :class:`~hcci_mpc.solvers.base.Backend` (cold ``solve``, per-loop
``session``, accuracy ``ladder``); ``solve(qp, solver=name, ...)`` solves once;
``available()`` lists what can run here. Optional solvers are imported only when the
registry is first used; an unknown name raises :class:`SolverNotFound` listing the known
ones. Adding a solver: one module with ``solve`` (and optionally a session class) and a
``register(registry)`` function declaring its ladder, plus its name in :data:`MODULES`
(CONTRIBUTING.md).
"""

from __future__ import annotations

from typing import Any

from hcci_mpc.qp import ERROR, INFEASIBLE, MAX_ITER, QP, SOLVED, STATUSES, Solution, WarmStart
from hcci_mpc.registry import Registry, UnknownNameError

from .base import Backend
from .exact import exact_solve
from .ladders import EXACT, Ladder


class SolverNotFound(UnknownNameError):
    """Unknown solver name."""


#: The solver modules, each with ``register(registry)``; adding a solver is one file and one line here.
MODULES = (
    "dual_gradient_paper",
    "dual_gradient_fast",
    "daqp_direct",
    "compiled_dual",
    "osqp_direct",
    "qpsolvers_backend",
    "casadi_conic",
)

_REGISTRY: Registry[Backend] = Registry("solver", modules=tuple(f"{__name__}.{m}" for m in MODULES), error=SolverNotFound)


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
    "Backend",
    "Solution",
    "WarmStart",
    "SolverNotFound",
    "Ladder",
    "EXACT",
    "available",
    "get",
    "registry",
    "solve",
    "exact_solve",
    "SOLVED",
    "MAX_ITER",
    "INFEASIBLE",
    "ERROR",
    "STATUSES",
]
