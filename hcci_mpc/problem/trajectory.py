"""The MPC QP linearized along a trajectory (LTV), the form real-time iterations and SQP use.

The paper linearizes once, at the measurement, and predicts with that one (A, B) over the
horizon. Here the ELM is linearized stage by stage along a trajectory (x_bar_j, u_bar_j),
j = 0..Ny-1, simulated with the nonlinear model from x_bar_0 (so the defects are zero):

    x_bar_(j+1) = f(x_bar_j, u_bar_j),   A_j, B_j = df/dz, df/du at (x_bar_j, u_bar_j)
    x_j = x_bar_j + c_j,  c_(j+1) = A_j c_j + B_j (u_j - u_bar_j),  c_0 = x(k) - x_bar_0
    u_j = u(k-1) + sum_(l <= min(j, Nu-1)) du_l

so every predicted signal is affine in (x(k) - x_bar_0, dU):  Y = free0 + Phi (x(k) - x_bar_0) + Su dU.
The QP is then assembled exactly as the paper's (same variables, rows, weights and Gauss-Newton
Hessian 2 (Su' Q1 Su + Q2)) by :meth:`hcci_mpc.problem.condense.QPBuilder.assemble`. ``Phi`` separates what
needs the measurement (the feedback phase: one matrix-vector product) from what does not (the
preparation phase: the whole linearization and the sensitivities).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hcci_mpc.problem.assembly import NUMPY, trajectory_responses
from hcci_mpc.problem.condense import QPBuilder
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.qp import QP


@dataclass(frozen=True)
class Linearization:
    """The part of one cycle's QP that does not need the measurement (the preparation phase's result)."""

    x_bar0: np.ndarray  # (n,) the state the trajectory starts from
    U_bar: np.ndarray  # (Ny, m) the inputs it is simulated with
    X_bar: np.ndarray  # (Ny + 1, n) the simulated trajectory
    free0: np.ndarray  # (Ny ns,) predicted signals at dU = 0 and x(k) = x_bar0
    Phi: np.ndarray  # (Ny ns, n) their sensitivity to x(k) - x_bar0
    Su: np.ndarray  # (Ny ns, Nu m) their sensitivity to dU


class TrajectoryQP:
    """Linearize the model along a trajectory and condense into the paper's QP shape.

    ``model`` is anything with ``linearize(z, u) -> (f, A, B)`` and ``n_outputs_`` (the ELM).
    """

    def __init__(self, model: Any, config: MPCConfig) -> None:
        self.model, self.config = model, config
        self.builders = config.pair(lambda cfg: QPBuilder(cfg, n_states=model.n_outputs_))  # (primary, soft)
        self.builder = self.builders[False]
        c, m = config, len(config.u_min)
        self.m, self.n_du = m, c.n_u * m
        # cum[j] (m, Nu m): u_j = u(k-1) + cum[j] @ dU (moves after Nu held)
        self.cum = np.zeros((c.n_y, m, self.n_du))
        for j in range(c.n_y):
            for i in range(min(j, c.n_u - 1) + 1):
                self.cum[j, :, i * m : (i + 1) * m] = np.eye(m)
        self.signal_index = self.builder.signal_index

    def inputs(self, u_prev: np.ndarray, dU: np.ndarray) -> np.ndarray:
        """The inputs over the horizon (Ny, m) of moves ``dU`` (Nu m,) from u(k-1)."""
        return u_prev + self.cum @ dU[: self.n_du]

    def shifted(self, U: np.ndarray) -> np.ndarray:
        """A plan's inputs one stage on: stages 1..Ny-1, the last held."""
        return np.vstack([U[1:], U[-1:]])

    def linearize(self, x_bar0: np.ndarray, U_bar: np.ndarray, u_prev: np.ndarray) -> Linearization:
        """Simulate from ``x_bar0`` with ``U_bar``, linearize at every stage, condense the sensitivities."""
        c = self.config
        X = np.empty((c.n_y + 1, len(x_bar0)))
        X[0] = x_bar0
        stages = []
        for j in range(c.n_y):
            f, A, B = self.model.linearize(X[j], U_bar[j])
            X[j + 1] = f
            stages.append((f, A, B, U_bar[j]))
        free0, Phi_s, Su = trajectory_responses(NUMPY, self.builder, self.cum, stages, u_prev, len(x_bar0))
        return Linearization(np.array(x_bar0, dtype=float), U_bar, X, free0, Phi_s, Su)

    def qp(
        self,
        lin: Linearization,
        x0: np.ndarray,
        u_prev: np.ndarray,
        reference: np.ndarray,
        d2: np.ndarray | None = None,
        margin: np.ndarray | None = None,
        soft: bool = False,
    ) -> QP:
        """The feedback phase: the QP at the measured (or estimated) state ``x0``."""
        free = lin.free0 + lin.Phi @ (x0 - lin.x_bar0)
        return self.builders[soft].assemble(free, lin.Su, u_prev, reference, d2, margin)


__all__ = ["Linearization", "TrajectoryQP"]
