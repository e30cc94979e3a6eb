"""The paper's condensed MPC (section IV-B), derived afresh.

Linear model (paper eq. lin_sys): z(k+1) = A z(k) + B u(k) + d1,  y(k) = C z(k) + d2.
Moves Delta U = [du(k), ..., du(k+Nu-1)], u(k+i) = u(k-1) + sum_{l <= min(i, Nu-1)} du(k+l).
With Gamma_j = C (I + A + ... + A^(j-1)) B, the outputs over the horizon j = 1..Ny are

    Y = Z z(k) + U Delta U + V u(k-1) + D1 d1 + D2 d2,
    Z_j = C A^j,  V_j = Gamma_j,  D1_j = C (I + ... + A^(j-1)),  D2_j = I_p,
    U_(j,l) = Gamma_(j-l) for l <= j-1 (l = 0..Nu-1), else 0.

(The paper prints Delta U's second block as du(k+2|k) and V's last row as CB + CA^(Ny-1)B;
both are index slips: the blocks run k, k+1, ... and V_j sums all powers up to j-1.)
Cost (eq. cost) sum ||r - y||^2_Q1 + sum ||du||^2_Q2 equals 1/2 dU'W1 dU + W2'dU + c0 with
W1 = 2 (U'Q1 U + Q2), W2 = -2 U'Q1 (R - Y_free), c0 = (R - Y_free)'Q1(R - Y_free).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, TypeVar

import numpy as np

from hcci_mpc.problem.assembly import NUMPY, lti_responses, qp_matrices, qp_vectors, weighted_sensitivity
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.qp import QP, RowBlock

Arr = np.ndarray  # shapes in the docstrings


class BoundRows(NamedTuple):
    """One bounded row set of the QP (``sign * (signal - bound) <= 0`` per stage), as data."""

    rows: slice  # its rows of G and h
    idx: np.ndarray  # its rows of the stacked signal prediction Y (Ny ns,)
    sign: float  # +1 for an upper bound, -1 for a lower bound
    bound: np.ndarray  # the bound of each row, tiled over the horizon
    z_of_row: np.ndarray  # the z index of each row's signal (for the back-off margin)


@dataclass(frozen=True)
class Prediction:
    """The paper's prediction matrices for Y = Z z + U dU + V u_prev + D1 d1 + D2 d2."""

    Z: np.ndarray
    U: np.ndarray
    V: np.ndarray
    D1: np.ndarray
    D2: np.ndarray

    def outputs(self, z, du, u_prev, d1, d2) -> np.ndarray:
        """Stacked outputs over the horizon (Ny p,)."""
        return self.Z @ z + self.U @ du + self.V @ u_prev + self.D1 @ d1 + self.D2 @ d2


def prediction_matrices(A: np.ndarray, B: np.ndarray, C: np.ndarray, n_y: int, n_u: int) -> Prediction:
    """Z, U, V, D1, D2 for general Ny >= Nu >= 1, n states, m inputs, p outputs."""
    n, m = B.shape
    p = C.shape[0]
    Z = np.empty((n_y * p, n))
    V = np.empty((n_y * p, m))
    D1 = np.empty((n_y * p, n))
    gammas = []
    A_pow = np.eye(n)  # A^(j-1)
    S = np.zeros((n, n))  # I + A + ... + A^(j-1)
    for j in range(n_y):
        S = S + A_pow
        A_pow = A @ A_pow
        rows = slice(j * p, (j + 1) * p)
        Z[rows] = C @ A_pow
        D1[rows] = C @ S
        gammas.append(D1[rows] @ B)
        V[rows] = gammas[-1]
    U = np.zeros((n_y * p, n_u * m))
    for j in range(n_y):
        for i in range(min(j + 1, n_u)):
            U[j * p : (j + 1) * p, i * m : (i + 1) * m] = gammas[j - i]
    D2 = np.tile(np.eye(p), (n_y, 1))
    return Prediction(Z, U, V, D1, D2)


class QPBuilder:
    """Builds the condensed QP of one cycle; everything that does not change is set up once."""

    def __init__(self, config: MPCConfig, n_states: int = 6) -> None:
        c = config
        self.config = c
        self.m = len(c.u_min)
        Ny, Nu, m = c.n_y, c.n_u, self.m
        self.n_du = Nu * m
        # tracked outputs and constrained states, as rows of the full-state prediction
        self.signals = list(c.tracked) + list(c.constrained_states)
        lo = np.array(list(c.y_min) + list(c.x_min), dtype=float)
        hi = np.array(list(c.y_max) + list(c.x_max), dtype=float)
        self.q1 = np.tile(np.asarray(c.q1, dtype=float), Ny)
        self.q2 = np.tile(np.asarray(c.q2, dtype=float), Nu)
        self.H = np.kron(np.tril(np.ones((Nu, Nu))), np.eye(m))
        self.du_max = np.tile(c.du_max, Nu)
        self.du_min = np.tile(c.du_min, Nu)
        self.u_max = np.tile(c.u_max, Nu)
        self.u_min = np.tile(c.u_min, Nu)
        p = len(c.tracked)
        # bounded rows per stage: (name, signal positions within self.signals, bound values)
        self.row_sets = []
        for name, sel, bound, sign in (
            ("y_max", range(p), hi[:p], 1.0),
            ("y_min", range(p), lo[:p], -1.0),
            ("x_max", range(p, len(self.signals)), hi[p:], 1.0),
            ("x_min", range(p, len(self.signals)), lo[p:], -1.0),
        ):
            keep = [i for i, b in zip(sel, bound) if np.isfinite(b)]
            vals = np.array([b for b in bound if np.isfinite(b)])
            self.row_sets.append((name, keep, vals, sign))
        # soft mode: one slack per (stage, signal with a finite bound)
        bounded = sorted({i for _, keep, _, _ in self.row_sets for i in keep})
        self.soft = c.mode == "soft"
        self.slack_signals = bounded
        self.n_slack = Ny * len(bounded) if self.soft else 0
        self._layout()

    def _layout(self) -> None:
        c, m, Nu, Ny = self.config, self.m, self.config.n_u, self.config.n_y
        nv = self.n_du + self.n_slack
        blocks, rows = [], 0
        for name, size, stages in (("du_max", m, Nu), ("du_min", m, Nu), ("u_max", m, Nu), ("u_min", m, Nu)):
            blocks.append(RowBlock(name, rows, rows + size * stages, stages, size))
            rows += size * stages
        for name, keep, _, _ in self.row_sets:
            blocks.append(RowBlock(name, rows, rows + Ny * len(keep), Ny, len(keep)))
            rows += Ny * len(keep)
        if self.soft:
            blocks.append(RowBlock("slack", rows, rows + self.n_slack, Ny, len(self.slack_signals)))
            rows += self.n_slack
        self.blocks = tuple(blocks)
        self.n_rows, self.n_vars = rows, nv
        # constant part of G
        G0 = np.zeros((rows, nv))
        nd = self.n_du
        eye = np.eye(nd)
        G0[0:nd, :nd] = eye
        G0[nd : 2 * nd, :nd] = -eye
        G0[2 * nd : 3 * nd, :nd] = self.H
        G0[3 * nd : 4 * nd, :nd] = -self.H
        self.signal_rows = []  # per row set: indices into the stacked (Ny * len(signals)) prediction
        ns = len(self.signals)
        for (_, keep, _, _), b in zip(self.row_sets, blocks[4:]):
            idx = np.array([j * ns + i for j in range(Ny) for i in keep], dtype=int)
            self.signal_rows.append(idx)
            if self.soft and len(keep):
                pos = {s: k for k, s in enumerate(self.slack_signals)}
                for r, (j, i) in enumerate((j, i) for j in range(Ny) for i in keep):
                    G0[b.start + r, nd + j * len(self.slack_signals) + pos[i]] = -1.0
        if self.soft:
            sb = blocks[-1]
            G0[sb.start : sb.stop, nd:] = -np.eye(self.n_slack)
        self.G0 = G0
        self.h_static = np.concatenate([self.du_max, -self.du_min])
        # The one description of the QP's rows and cost terms, read by every execution of it: the numpy assembly
        # here, the CasADi expressions of hcci_mpc.problem.symbolic (generated C) and the nonlinear rows of the SQP.
        self.signal_index = np.array(self.signals, dtype=int)  # z index of each predicted signal
        self.bound_rows = [  # per bounded row set with rows
            BoundRows(b.rows, idx, sign, np.tile(vals, Ny), self.signal_index[idx % ns])
            for (name, keep, vals, sign), idx, b in zip(self.row_sets, self.signal_rows, blocks[4:])
            if len(keep)
        ]
        self.bound_slack_G = [G0[r.rows, nd:] for r in self.bound_rows]  # each bound row set's slack columns of G
        p = len(c.tracked)
        self.track_rows = (np.arange(Ny)[:, None] * len(self.signals) + np.arange(p)).ravel()  # tracked outputs in Y
        self.P_moves = 2.0 * np.diag(self.q2)  # the move penalty's Hessian, 2 Q2
        self.P_slack = np.zeros((nv, nv))  # soft mode: the slacks' quadratic penalty (the moves' block is W1)
        self.q_slack = np.zeros(0)  # soft mode: the slacks' linear penalty
        self.h_slack = np.zeros(self.n_slack)  # soft mode: the slacks' own rows, -eps <= 0
        if self.soft:
            self.P_slack[nd:, nd:] = c.soft_l2 * np.eye(self.n_slack)
            self.q_slack = np.full(self.n_slack, c.soft_l1)

    def _responses(self, A: np.ndarray, B: np.ndarray, d1: np.ndarray, z: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Free response (dU = 0) and step-response blocks Gamma_j of the signals over the horizon."""
        return lti_responses(NUMPY, self, A, B, d1, z, u_prev)

    def build(self, A: Arr, B: Arr, d1: Arr, z: Arr, u_prev: Arr, reference: Arr, d2: Arr | None = None, margin: Arr | None = None) -> QP:
        """The QP at this cycle's linearization (reference: (Ny, p) in physical units).

        ``d2``: an output offset (n,) added to every predicted stage (the paper's D2 d2; an output-disturbance
        estimate). ``margin``: (n,) tightening of every bound row of that output (constraint back-off).
        """
        free, Su = self._responses(A, B, d1, z, u_prev)
        return self.assemble(free, Su, u_prev, reference, d2, margin)

    def assemble(self, free: Arr, Su: Arr, u_prev: Arr, reference: Arr, d2: Arr | None = None, margin: Arr | None = None) -> QP:
        """The QP from the predicted signals: ``free`` (Ny ns,) at dU = 0 and their sensitivity ``Su``
        (Ny ns, Nu m) to dU (rows stage by stage, signals = tracked then constrained states). The arithmetic is
        :mod:`hcci_mpc.problem.assembly`'s, the one the generated C is built from."""
        sens = weighted_sensitivity(NUMPY, self, Su)
        P, G = qp_matrices(NUMPY, self, Su, sens)
        q, h, const = qp_vectors(NUMPY, self, free, Su, u_prev, reference, d2, margin, sens)
        return QP(P, q, G, h, self.blocks, self.n_du, const, self.config.n_u)


class LinearizedQP:
    """The controller's QP at a state: linearize the model at (z(k), u(k-1)), then condense.

    A, B from the analytic Jacobian, d1 = f(z0, u0) - A z0 - B u0 (the paper linearizes at the
    measurement); one builder per configuration, set up once. ``model`` is anything with
    ``linearize(z, u) -> (f, A, B)`` and ``n_outputs_`` (the ELM).
    """

    def __init__(self, model: Any, config: MPCConfig) -> None:
        self.model = model
        self.builder = QPBuilder(config, n_states=model.n_outputs_)

    def build(
        self, z: np.ndarray, u_prev: np.ndarray, reference: np.ndarray, d2: np.ndarray | None = None, margin: np.ndarray | None = None
    ) -> QP:
        """The QP of one cycle (reference: (Ny, p) in physical units; ``d2``, ``margin`` as in QPBuilder)."""
        return self.build_timed(z, u_prev, reference, d2, margin)[0]

    def build_timed(
        self, z: np.ndarray, u_prev: np.ndarray, reference: np.ndarray, d2: np.ndarray | None = None, margin: np.ndarray | None = None
    ) -> tuple[QP, dict[str, float]]:
        """The QP and how long linearizing and building took [us]."""
        return linearize_and_build(self.model, self.builder.build, z, u_prev, reference, d2, margin)


T = TypeVar("T")


def linearize_and_build(
    model: Any, build: Callable[..., T], z: Arr, u_prev: Arr, reference: Arr, d2: Any, margin: Any
) -> tuple[T, dict[str, float]]:
    """``build(A, B, d1, z, u_prev, reference, d2, margin)`` at the model linearized at (z(k), u(k-1)) (the paper's
    linearization at the measurement, d1 = f(z, u) - A z - B u), and how long each part took [us]."""
    t0 = time.perf_counter_ns()
    f0, A, B = model.linearize(z, u_prev)
    d1 = f0 - A @ z - B @ u_prev
    t1 = time.perf_counter_ns()
    qp = build(A, B, d1, z, u_prev, reference, d2, margin)
    t2 = time.perf_counter_ns()
    return qp, {"t_linearize_us": (t1 - t0) / 1e3, "t_build_us": (t2 - t1) / 1e3}
