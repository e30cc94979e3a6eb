"""The paper's MPC QP without condensing: the moves, the slacks, the inputs and the predicted states all variables.

The standard remedy when the dense condensed QP grows with the horizon: keep the model's stages as equality rows
(banded: each row couples one stage to the next), so the problem has O(N) nonzeros and a sparse solver's work grows
about linearly in N (the condensed QP has (Nu m)^2 Hessian entries and rows as dense as the horizon).

Variables x = [dU (Nu m) | slacks (soft mode: Ny per bounded signal) | u(k..k+Ny-1) (Ny m) | z(k+1..k+Ny) (Ny n)],
the first two blocks exactly the condensed QP's (:class:`hcci_mpc.problem.condense.QPBuilder`, whose description
of the signals, weights, bound rows and slacks this reads), so a solution is the condensed QP's by a slice and has
the same optimum. Rows:

* inputs: u(k) - dU_0 = u(k-1), u(k+j) - u(k+j-1) - dU_j = 0 (j < Nu; no move after Nu);
* model (the paper's linearization at the measurement): z(k+1) - B u(k) = A z(k) + d1,
  z(k+j+1) - A z(k+j) - B u(k+j) = d1;
* the bound rows of the signals, sign (z_sig + d2_sig - bound) + margin_sig - eps <= 0;
* the moves', the inputs' (first Nu stages, as the condensed QP) and the slacks' bounds as ``lb <= x <= ub``.

Cost: sum_j (r_j - z_trk - d2_trk)' Q1 (...) + dU' Q2 dU + soft_l1 sum eps + soft_l2/2 eps'eps, as the condensed QP's.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from hcci_mpc.problem.condense import QPBuilder, linearize_and_build
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.qp import SparseQP


class _Entries:
    """(row, column, value) triplets of a sparse matrix, appended one by one."""

    def __init__(self) -> None:
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []

    def put(self, r: int, c: int, v: float) -> None:
        self.rows.append(r)
        self.cols.append(c)
        self.vals.append(v)


class SparseQPBuilder:
    """The non-condensed QP of one configuration; the sparsity pattern and everything constant set up once."""

    def __init__(self, config: MPCConfig, n_states: int = 6) -> None:
        b = self.cond = QPBuilder(config, n_states=n_states)
        c, m, n = config, b.m, n_states
        Ny, Nu = c.n_y, c.n_u
        self.n, self.m, self.Ny, self.Nu = n, m, Ny, Nu
        self.o_u = b.n_du + b.n_slack
        self.o_z = self.o_u + Ny * m
        self.nx = self.o_z + Ny * n
        self._equality_pattern()
        self._inequalities()
        self._cost_and_bounds()

    def _u(self, j: int) -> int:
        return self.o_u + j * self.m

    def _z(self, j: int) -> int:  # z(k+j+1), j = 0..Ny-1
        return self.o_z + j * self.n

    def _equality_pattern(self) -> None:
        """Rows, columns and the constant values of A's entries; A's and B's entries are filled per cycle."""
        m, n, Ny, Nu = self.m, self.n, self.Ny, self.Nu
        e = _Entries()
        put = e.put
        for j in range(Ny):
            for i in range(m):
                r = j * m + i
                put(r, self._u(j) + i, 1.0)
                if j > 0:
                    put(r, self._u(j - 1) + i, -1.0)
                if j < Nu:
                    put(r, j * m + i, -1.0)
        base = Ny * m
        for j in range(Ny):
            for i in range(n):
                put(base + j * n + i, self._z(j) + i, 1.0)
        a_r, a_c, b_r, b_c = [], [], [], []
        for j in range(Ny):
            r0 = base + j * n
            if j > 0:  # -A z(k+j)
                a_r += [r0 + i for i in range(n) for _ in range(n)]
                a_c += [self._z(j - 1) + k for _ in range(n) for k in range(n)]
            b_r += [r0 + i for i in range(n) for _ in range(m)]  # -B u(k+j)
            b_c += [self._u(j) + k for _ in range(n) for k in range(m)]
        self.n_eq = base + Ny * n
        # the CSC pattern once: per cycle only its values are filled, in CSC order (``_eq_order``), never sorted again
        rows, cols = np.array(e.rows + a_r + b_r, dtype=int), np.array(e.cols + a_c + b_c, dtype=int)
        pattern = sp.csc_matrix((np.arange(1.0, len(rows) + 1.0), (rows, cols)), shape=(self.n_eq, self.nx))
        assert pattern.nnz == len(rows)  # every entry its own (row, column): nothing summed
        self._eq_order = pattern.data.astype(int) - 1
        self._eq_indices, self._eq_indptr = pattern.indices, pattern.indptr
        self._eq_const = np.array(e.vals)

    def _inequalities(self) -> None:
        """The signals' bound rows: per row set, stage by stage, as the condensed QP orders them."""
        b, e = self.cond, _Entries()
        put = e.put
        self._h_parts = []  # (sign, bound per row, z index per row)
        r = 0
        ns = len(b.signals)
        pos = {s: k for k, s in enumerate(b.slack_signals)}
        for br in b.bound_rows:
            for idx in br.idx:
                j, i = divmod(int(idx), ns)
                put(r, self._z(j) + int(b.signal_index[i]), br.sign)
                if b.soft:
                    put(r, b.n_du + j * len(b.slack_signals) + pos[i], -1.0)
                r += 1
            self._h_parts.append((br.sign, br.bound, br.z_of_row))
        self.G = sp.csc_matrix((e.vals, (e.rows, e.cols)), shape=(r, self.nx))

    def _cost_and_bounds(self) -> None:
        b, c = self.cond, self.cond.config
        p = len(c.tracked)
        diag = np.zeros(self.nx)
        diag[: b.n_du] = 2.0 * b.q2
        if b.soft:
            diag[b.n_du : self.o_u] = c.soft_l2
        self.track_cols = np.array([self._z(j) + c.tracked[t] for j in range(self.Ny) for t in range(p)], dtype=int)
        diag[self.track_cols] = 2.0 * b.q1
        self.P = sp.diags(diag, format="csc")
        inf = np.full(self.nx, np.inf)
        self.lb, self.ub = -inf.copy(), inf.copy()
        self.lb[: b.n_du], self.ub[: b.n_du] = b.du_min, b.du_max
        if b.soft:
            self.lb[b.n_du : self.o_u] = 0.0
        nu_rows = slice(self.o_u, self._u(self.Nu))
        self.lb[nu_rows], self.ub[nu_rows] = b.u_min, b.u_max

    def build(self, A: np.ndarray, B: np.ndarray, d1: np.ndarray, z: np.ndarray, u_prev: np.ndarray, reference: np.ndarray,
              d2: np.ndarray | None = None, margin: np.ndarray | None = None) -> SparseQP:  # fmt: skip
        """The QP at this cycle's linearization (reference (Ny, p) in physical units; ``d2``, ``margin`` as the
        condensed builder's)."""
        b, c = self.cond, self.cond.config
        Ny = self.Ny
        data = np.concatenate([self._eq_const, np.tile(-A.ravel(), Ny - 1), np.tile(-B.ravel(), Ny)])
        Aeq = sp.csc_matrix((data[self._eq_order], self._eq_indices, self._eq_indptr), shape=(self.n_eq, self.nx))
        beq = np.concatenate([u_prev, np.zeros((Ny - 1) * self.m), A @ z + d1, np.tile(d1, Ny - 1)])
        off = np.zeros(self.n) if d2 is None else d2
        h = np.concatenate([sign * (bound - off[zi]) - (0.0 if margin is None else margin[zi]) for sign, bound, zi in self._h_parts])
        e_ref = np.ravel(reference) - np.tile(off[list(c.tracked)], Ny)
        q = np.zeros(self.nx)
        q[: b.n_du + b.n_slack] = np.concatenate([np.zeros(b.n_du), b.q_slack]) if b.soft else 0.0
        q[self.track_cols] = -2.0 * b.q1 * e_ref
        return SparseQP(self.P, q, Aeq, beq, self.G, h, self.lb, self.ub, b.n_du + b.n_slack, float(e_ref @ (b.q1 * e_ref)))


class LinearizedSparseQP:
    """The non-condensed QP at a state: the ELM linearized at (z(k), u(k-1)) as the condensed controller does."""

    def __init__(self, model: Any, config: MPCConfig) -> None:
        self.model = model
        self.builder = SparseQPBuilder(config, n_states=model.n_outputs_)

    def build_timed(
        self, z: np.ndarray, u_prev: np.ndarray, reference: np.ndarray, d2: Any = None, margin: Any = None
    ) -> tuple[SparseQP, dict[str, float]]:
        """The QP and how long linearizing and building took [us] (the condensed controller's linearization)."""
        return linearize_and_build(self.model, self.builder.build, z, u_prev, reference, d2, margin)


__all__ = ["LinearizedSparseQP", "SparseQPBuilder"]
