"""The paper's linearized MPC on the non-condensed QP (:mod:`hcci_mpc.problem.sparse`), solved by a sparse solver.

Same linearization, cost, bounds and policy as :class:`hcci_mpc.control.linear_mpc.LinearMPC`; the QP keeps the
inputs and predicted states as variables and the model's stages as equality rows, so its size grows linearly with
the horizon. ``solve(sparse_qp, warm_x) -> Solution`` is the solver (e.g. ``hcci_mpc.solvers.sparse_qpsolvers``'s,
with its settings bound); the applied move is verified on the sparse QP's own rows (equalities, inequalities,
bounds) and the contract's hard bounds.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hcci_mpc.control.contract import Attempt, Controller
from hcci_mpc.problem.sparse import LinearizedSparseQP
from hcci_mpc.qp import Solution, SparseQP, WarmStart

SparseSolve = Callable[[SparseQP, "np.ndarray | None"], Solution]


class SparseLinearMPC(Controller):
    """Linearized MPC of the paper with the QP left sparse; ``solve`` solves one :class:`~hcci_mpc.qp.SparseQP`."""

    def __init__(self, model: Any, config: Any, solve: SparseSolve, **kw: Any) -> None:
        self.solve = solve
        super().__init__(model, config, None, **kw)

    def _setup(self) -> None:
        self.qp_at = self.pair(lambda cfg: LinearizedSparseQP(self.model, cfg))
        self._full: dict[bool, tuple[SparseQP, np.ndarray | None]] = {}  # this cycle's sparse QP and whole solution
        self._warm_full: dict[bool, np.ndarray | None] = {False: None, True: None}

    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool, warm: WarmStart | None) -> Attempt:
        qp, timings = self.qp_at[soft].build_timed(z, u_prev, r, self._d2, self._margin)
        t0 = time.perf_counter_ns()
        full = self.solve(qp, self._warm_full[soft] if warm is not None else None)
        timings["t_solve_us"] = (time.perf_counter_ns() - t0) / 1e3
        self._full[soft] = (qp, full.x)
        x = None if full.x is None else full.x[: qp.n_cond]  # the condensed QP's variables: moves, then slacks
        sol = Solution(x, full.status, iterations=full.iterations, solve_time=full.solve_time, message=full.message, solver=full.solver)
        sol.primal_tol, sol.primal_residual, sol.objective = full.primal_tol, full.primal_residual, full.objective
        return Attempt(sol, None, timings, soft=soft)

    def _problem_violation(self, attempt: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        qp, x = self._full[attempt.soft]
        return float("inf") if x is None else qp.primal_residual(x)

    def _next_warm(self, attempt: Attempt) -> WarmStart:
        """The whole solution shifted one stage (moves, slacks, inputs, states; the last stage repeated)."""
        qp, x = self._full[attempt.soft]
        assert x is not None and attempt.solution.x is not None
        b = self.qp_at[attempt.soft].builder
        self._warm_full[attempt.soft] = _shifted(x, b)
        return WarmStart(x=attempt.solution.x)

    def reset(self) -> None:
        super().reset()
        self._warm_full = {False: None, True: None}


def _shifted(x: np.ndarray, b: Any) -> np.ndarray:
    """Each stage's block moved one stage earlier, the last repeated (moves: the last move zero)."""
    m, n, Ny, Nu = b.m, b.n, b.Ny, b.Nu
    out = x.copy()
    du = x[: Nu * m].reshape(Nu, m)
    out[: Nu * m] = np.vstack([du[1:], np.zeros((1, m))]).ravel()
    for start, size, stages in ((b.cond.n_du, len(b.cond.slack_signals), Ny if b.cond.soft else 0), (b.o_u, m, Ny), (b.o_z, n, Ny)):
        if stages and size:
            blk = x[start : start + size * stages].reshape(stages, size)
            out[start : start + size * stages] = np.vstack([blk[1:], blk[-1:]]).ravel()
    return out


__all__ = ["SparseLinearMPC"]
