"""The paper's linearized MPC as a controller: ``controller.step(z, u_prev, reference)``.

Per cycle: linearize the ELM at the measured z(k) and u(k-1) (the paper linearizes at the
noisy measurement), build the condensed QP (:class:`~hcci_mpc.problem.condense.LinearizedQP`),
solve it with the solver session the controller was given (set up once, warm-started from
the previous cycle's shifted solution) and apply the first move. The failure policy,
clipping, counters and the info dict are the shared contract of
:class:`~hcci_mpc.control.contract.Controller`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from hcci_mpc.control.contract import Attempt, Controller
from hcci_mpc.problem.condense import LinearizedQP
from hcci_mpc.qp import WarmStart


class LinearMPC(Controller):
    """Linearized (LTI-per-cycle) MPC of the paper on an ELM model.

    ``solver`` is a zero-argument factory of solver sessions, e.g.
    ``hcci_mpc.solvers.get("daqp-direct").session_factory()``; the controller makes one
    session for its primary QP and one for the soft re-solve, anew at every ``reset``.
    """

    def _setup(self) -> None:
        self.qp_at = self.pair(lambda cfg: LinearizedQP(self.model, cfg))

    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool, warm: WarmStart | None) -> Attempt:
        qp, timings = self.qp_at[soft].build_timed(z, u_prev, r, self._d2, self._margin)
        t0 = time.perf_counter_ns()
        sol = self.sessions[soft].solve(qp, warm)
        timings["t_solve_us"] = (time.perf_counter_ns() - t0) / 1e3  # from outside the backend
        return Attempt(sol, qp, timings)

    def _problem_violation(self, attempt: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        sol = attempt.solution
        if math.isfinite(sol.primal_residual):  # computed from x by hcci_mpc.solvers' finalize, not claimed
            return sol.primal_residual
        return super()._problem_violation(attempt, z, u_prev, r)


__all__ = ["LinearMPC"]
