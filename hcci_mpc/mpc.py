"""The paper's linearized MPC as a controller: ``controller.step(z, u_prev, reference)``.

Per cycle: linearize the ELM at the measured z(k) and u(k-1) (the paper linearizes at the
noisy measurement), build the condensed QP (:class:`~hcci_mpc.condense.LinearizedQP`),
solve it with the solver session the controller was given (set up once, warm-started from
the previous cycle's shifted solution) and apply the first move. The failure policy,
clipping, counters and the info dict are the shared contract of
:class:`~hcci_mpc.controller.Controller`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .condense import LinearizedQP
from .controller import Attempt, Controller, SessionFactory
from .elm import ELM
from .mpc_config import MPCConfig
from .qp import WarmStart
from .signals import CYCLE_BUDGET_MS


class LinearMPC(Controller):
    """Linearized (LTI-per-cycle) MPC of the paper on an ELM model.

    ``solver`` is a zero-argument factory of solver sessions, e.g.
    ``hcci_mpc.solvers.get("daqp-direct").session_factory()``; the controller makes one
    session for its primary QP and one for the soft re-solve, anew at every ``reset``.
    """

    def __init__(self, model: ELM, config: MPCConfig, solver: SessionFactory, *, keep_qp: bool = False,
                 warm_start: bool = True, report_active: bool = False, budget_ms: float = CYCLE_BUDGET_MS) -> None:
        super().__init__(config, model.n_outputs_, warm_start=warm_start, keep_qp=keep_qp,
                         report_active=report_active, budget_ms=budget_ms)
        self.model = model
        self.session_factory = solver
        self._setup_observer(model)
        self.qp_at = LinearizedQP(model, config)
        self.soft_qp_at = self.qp_at if config.mode == "soft" else LinearizedQP(model, config.replace(mode="soft"))
        self.reset()

    def _reset_sessions(self) -> None:
        self.session = self.session_factory()
        self.soft_session = self.session if self.config.mode == "soft" else self.session_factory()

    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool,
               warm: WarmStart | None) -> Attempt:
        qp, timings = (self.soft_qp_at if soft else self.qp_at).build_timed(z, u_prev, r, self._d2, self._margin)
        t0 = time.perf_counter_ns()
        sol = (self.soft_session if soft else self.session).solve(qp, warm)
        timings["t_solve_us"] = (time.perf_counter_ns() - t0) / 1e3  # from outside the backend
        return Attempt(sol, qp, timings)

    def _problem_violation(self, attempt: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        sol = attempt.solution
        assert attempt.qp is not None and sol.x is not None
        if math.isfinite(sol.primal_residual):  # computed from x by hcci_mpc.solvers' finalize, not claimed
            return sol.primal_residual
        return attempt.qp.primal_residual(sol.x)

    def _next_warm(self, attempt: Attempt) -> WarmStart:
        assert attempt.qp is not None
        warm = attempt.qp.next_warm_start(attempt.solution)
        assert warm is not None  # an applied solution has an x
        return warm


__all__ = ["LinearMPC"]
