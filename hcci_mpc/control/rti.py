"""Real-time iteration (RTI) on the ELM, behind the shared controller contract.

:class:`RTIController`: one QP per cycle, linearized along the previous plan shifted by one stage
(:mod:`hcci_mpc.problem.trajectory`; the plan between cycles is :class:`RTIPlan`). The **preparation** phase
(simulate and linearize along the shifted plan, condense the sensitivities) runs at the end of ``step`` for
the next cycle, once u(k) is known and before z(k+1) is measured; the **feedback** phase (embed the measured
state, assemble and solve the QP) is what ``step`` does after the measurement. ``info["t_prepare_us"]`` is
the preparation the cycle used, ``info["t_step_us"]`` the feedback latency.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hcci_mpc.control.contract import Attempt, Controller
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.problem.trajectory import TrajectoryQP
from hcci_mpc.qp import WarmStart

EMBEDDINGS = ("measurement", "prediction")


def check_embedding(embedding: str) -> str:
    if embedding not in EMBEDDINGS:
        raise InputRangeError(f"RTI embedding must be one of {list(EMBEDDINGS)}, got {embedding!r}")
    return embedding


class RTIPlan:
    """The RTI's plan between cycles and what each cycle's QP is linearized along (one policy for the numpy and the
    compiled RTI, which differ only in ``linearize(x_bar0, U_bar, u_prev)`` and ``predict(x, u) -> f(x, u)``).

    ``embedding="measurement"``: the shifted plan is linearized from the measured state in the feedback;
    ``"prediction"``: after the step, from the predicted state (the classic split). Times [us]: ``prepared_us``
    the preparation done after the previous step, ``inside_us`` the one the feedback had to do itself."""

    def __init__(
        self,
        traj: TrajectoryQP,
        embedding: str,
        linearize: Callable[[np.ndarray, np.ndarray, np.ndarray], None],
        predict: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> None:
        self.traj, self.embedding = traj, check_embedding(embedding)
        self.linearize, self.predict = linearize, predict
        self._zero_du = np.zeros(traj.n_du)
        self.reset()

    def reset(self) -> None:
        self.lin_u: np.ndarray | None = None  # the u(k-1) the prepared linearization is for
        self.last: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None  # last step's (x0, u(k-1), moves)
        self.prepared_us = self.inside_us = 0.0

    def ensure(self, z: np.ndarray, u_prev: np.ndarray) -> None:
        """Linearized for this cycle: along the shifted plan from z (measurement embedding), the prepared one if it
        was prepared for this u(k-1), the last plan again with another applied input, or (first cycle) at z held."""
        if self.embedding == "measurement" and self.last is not None:
            self.linearize(z, self.traj.shifted(self.inputs(self.last[1], u_prev, self.last[2])), u_prev)
            return
        if self.lin_u is not None and np.array_equal(self.lin_u, u_prev):
            return
        t0 = time.perf_counter_ns()
        if self.last is not None:
            self.prepare(*self.last[:2], u_prev, self.last[2])
        else:
            self.linearize(z, np.tile(u_prev, (self.traj.config.n_y, 1)), u_prev)
            self.lin_u = u_prev.copy()
        self.inside_us += (time.perf_counter_ns() - t0) / 1e3

    def begin(self) -> None:
        """Before a step: the preparation done after the previous one becomes this cycle's."""
        self.prepared_us, self.inside_us = self.inside_us, 0.0

    def end(self, x0: np.ndarray, u_prev: np.ndarray, u: np.ndarray, info: dict[str, Any]) -> None:
        """After a step: its timings in ``info``, the plan kept, and (prediction embedding) the next preparation."""
        info["t_prepare_us"] = self.prepared_us + self.inside_us  # the preparation this cycle's feedback used
        info["t_feedback_us"] = info["t_step_us"] - self.inside_us  # without a preparation done inside it
        t0 = time.perf_counter_ns()
        self.last = (x0.copy(), np.asarray(u_prev, dtype=float).copy(), info["du_full"])
        if self.embedding == "prediction":
            self.prepare(*self.last[:2], u, info["du_full"])
        self.inside_us = (time.perf_counter_ns() - t0) / 1e3

    def inputs(self, u_prev: np.ndarray, u: np.ndarray, du_plan: np.ndarray | None) -> np.ndarray:
        """The inputs of the last plan (moves ``du_plan`` from u_prev) with the input u actually applied first."""
        plan = self.traj.inputs(u_prev, self._zero_du if du_plan is None else du_plan)
        plan[0] = u
        return plan

    def prepare(self, x0: np.ndarray, u_prev: np.ndarray, u: np.ndarray, du_plan: np.ndarray | None) -> None:
        """The plan of moves ``du_plan`` made at ``x0`` from u_prev, with u applied, shifted one stage, simulated from
        the predicted next state f(x0, u) and linearized."""
        U_bar = self.traj.shifted(self.inputs(u_prev, u, du_plan))
        self.linearize(self.predict(x0, u), U_bar, u)
        self.lin_u = u.copy()


class RTIController(Controller):
    """SQP-RTI: one QP per cycle along the shifted previous plan (:class:`RTIPlan`).

    ``embedding="measurement"`` (default): the shifted plan is simulated and linearized from the measured
    state in the feedback phase (one QP per cycle at the measurement; the preparation is only the shift).
    ``"prediction"``: the classic split, linearized from the predicted state x_bar0 = f(x(k-1), u(k-1))
    after the step, the feedback embedding z(k) - x_bar0 linearly. Measured on the bench's case-2 states
    with the paper's noise: measurement 2.3e-6 median J_NL suboptimality, prediction 4.6e-4 (the noise
    makes z(k) - x_bar0 large enough for the linear embedding to cost accuracy)."""

    def __init__(self, model: ELM, config: MPCConfig, solver: Any, *, embedding: str = "measurement", **settings: Any) -> None:
        self.embedding = check_embedding(embedding)
        super().__init__(model, config, solver, **settings)

    def _setup(self) -> None:
        self.traj = TrajectoryQP(self.model, self.config)
        self.plan = RTIPlan(self.traj, self.embedding, self._linearize, self._predict)
        self._x0 = np.zeros(self.model.n_outputs_)  # the state the last QP was built at (none yet: a hold keeps the plan)

    def _reset_sessions(self) -> None:
        super()._reset_sessions()
        self.plan.reset()

    def _linearize(self, x_bar0: np.ndarray, U_bar: np.ndarray, u_prev: np.ndarray) -> None:
        self._lin = self.traj.linearize(x_bar0, U_bar, u_prev)

    def _predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.model.linearize(x, u)[0]

    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool, warm: WarmStart | None) -> Attempt:
        self._x0 = z
        self.plan.ensure(z, u_prev)
        t0 = time.perf_counter_ns()
        qp = self.traj.qp(self._lin, z, u_prev, r, self._d2, self._margin, soft)
        t1 = time.perf_counter_ns()
        sol = self.sessions[soft].solve(qp, warm)
        t2 = time.perf_counter_ns()
        return Attempt(sol, qp, {"t_linearize_us": 0.0, "t_build_us": (t1 - t0) / 1e3, "t_solve_us": (t2 - t1) / 1e3})

    def step(self, z: Any, u_prev: Any, reference: Any) -> tuple[np.ndarray, dict[str, Any]]:
        """Feedback for this cycle, then the preparation of the next (timed apart, in the info)."""
        self.plan.begin()
        u, info = super().step(z, u_prev, reference)
        self.plan.end(self._x0, u_prev, u, info)
        return u, info


__all__ = ["RTIController", "RTIPlan", "check_embedding"]
