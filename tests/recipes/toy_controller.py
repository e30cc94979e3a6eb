"""A toy controller: the paper's linear MPC that plans only the first move (CONTRIBUTING, "Add a controller").

It supplies only how it builds and solves its problem; the contract does the rest (validation, verification,
the soft re-solve, hold, clipping, counters, the info dict)."""

import numpy as np

from hcci_mpc.bench.methods import Capabilities, Method, controller_method
from hcci_mpc.control.contract import Attempt, Controller
from hcci_mpc.problem.condense import LinearizedQP
from hcci_mpc.qp import QP, SOLVED, Solution
from hcci_mpc.registry import Registry
from hcci_mpc.solvers import exact_solve


class FirstMoveMPC(Controller):
    """Solves the paper's QP exactly with the later moves fixed at zero (a move-blocking toy)."""

    def _setup(self) -> None:
        self.qp_at = self.pair(lambda cfg: LinearizedQP(self.model, cfg))

    def _solve(self, z, u_prev, r, soft, warm) -> Attempt:
        qp = self.qp_at[soft].build(z, u_prev, r, self._d2, self._margin)
        m = len(u_prev)
        keep = np.r_[0:m, qp.n_du : qp.n]  # the first move and the slacks
        sub = QP(qp.P[np.ix_(keep, keep)], qp.q[keep], qp.G[:, keep], qp.h)
        x_sub, status = exact_solve(sub)
        if x_sub is None:
            return Attempt(Solution(None, status), qp)
        x = np.zeros(qp.n)
        x[keep] = x_sub
        return Attempt(Solution(x, SOLVED, objective=qp.objective(x)), qp)


def register(reg: Registry[Method]) -> None:
    reg.register(
        "toy-first-move",
        controller_method(
            "toy-first-move",
            lambda model, cfg, settings: FirstMoveMPC(model, cfg),
            capabilities=Capabilities(timing="step"),
            description="a toy: the paper's QP with only the first move free, solved exactly",
        ),
    )
