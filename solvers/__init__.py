"""QP solvers for the condensed MPC QP, registered by name.

``get(name)`` returns a :class:`~solvers.base.Backend`; ``solve(qp, solver=name, ...)``
solves once; ``available()`` lists what can run here. Optional solvers are imported
only when used; an unknown name raises :class:`SolverNotFound` listing the known ones.
"""

from __future__ import annotations

from functools import partial

from hcci_mpc.exceptions import HcciMpcError
from hcci_mpc.qp import QP

from . import casadi_conic, daqp_direct, dual_gradient_fast, dual_gradient_paper, osqp_direct, qpsolvers_backend
from .base import ERROR, INFEASIBLE, MAX_ITER, SOLVED, STATUSES, Backend, Solution, WarmStart


class SolverNotFound(HcciMpcError, KeyError):
    """Unknown solver name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def _registry() -> dict[str, Backend]:
    reg = {
        dual_gradient_paper.NAME: Backend(dual_gradient_paper.NAME, dual_gradient_paper.solve,
                                          description="the paper's projected dual gradient, as published"),
        dual_gradient_fast.NAME: Backend(dual_gradient_fast.NAME, dual_gradient_fast.solve,
                                         description="GPAD + restart + Jacobi + warm start + infeasibility detection"),
        daqp_direct.NAME: Backend(daqp_direct.NAME, daqp_direct.solve, description="DAQP's own API"),
        osqp_direct.NAME: Backend(osqp_direct.NAME, osqp_direct.solve, osqp_direct.OSQPSession,
                                  description="OSQP setup once, update + warm start per cycle"),
    }
    for s in qpsolvers_backend.available():
        name = f"qpsolvers-{s}"
        reg[name] = Backend(name, qpsolvers_backend.make_solve(s), description=f"{s} through qpsolvers")
    for p in casadi_conic.available():
        name = f"casadi-{p}"
        reg[name] = Backend(name, casadi_conic.make_solve(p), partial(casadi_conic.ConicSession, p),
                            description=f"CasADi conic plugin {p}" + (" (hot start)" if p == "qpoases" else ""))
    return reg


_REGISTRY: dict[str, Backend] | None = None


def registry() -> dict[str, Backend]:
    """All backends that can run on this machine, by name."""
    global _REGISTRY
    if _REGISTRY is None:
        _REGISTRY = _registry()
    return _REGISTRY


def available() -> list[str]:
    return list(registry())


def get(name: str) -> Backend:
    """The backend called ``name``; unknown names list the available ones."""
    reg = registry()
    if name not in reg:
        raise SolverNotFound(f"unknown solver {name!r}; available: {', '.join(reg)}")
    return reg[name]


def solve(qp: QP, solver: str, *, warm_start: WarmStart | None = None, **settings) -> Solution:
    """Solve one QP with the named solver; failures come back as a status."""
    return get(solver).solve(qp, warm_start=warm_start, **settings)


__all__ = [
    "Backend", "Solution", "WarmStart", "SolverNotFound", "available", "get", "registry", "solve",
    "SOLVED", "MAX_ITER", "INFEASIBLE", "ERROR", "STATUSES",
]
