"""The condensed QP of one cycle from its predicted signals, written once for both executions.

The QP's arithmetic (the paper's W1 = 2 (Uc' Q1 Uc + Q2), W2 = -2 Uc' Q1 e, c0 = e' Q1 e, the bound rows of G and
h, the soft penalty) is written here once over a small set of array operations, ``ops``: :data:`NUMPY` evaluates
it on arrays (the controllers' numpy path, :meth:`hcci_mpc.problem.condense.QPBuilder.assemble`), :data:`CASADI`
builds the SX expressions the generated C is made of (:mod:`hcci_mpc.problem.symbolic`). The data it combines
(rows, bounds, weights) are the builder's (:class:`~hcci_mpc.problem.condense.QPBuilder`). The twin tests
(``tests/test_compiled.py``) prove that both executions agree to round-off.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class QPDescription(Protocol):
    """The data the arithmetic combines (what :class:`hcci_mpc.problem.condense.QPBuilder` holds)."""

    config: Any
    n_du: int
    n_slack: int
    soft: bool
    q1: np.ndarray
    P_moves: np.ndarray
    P_slack: np.ndarray
    q_slack: np.ndarray
    h_slack: np.ndarray
    G0: np.ndarray
    h_static: np.ndarray
    u_max: np.ndarray
    u_min: np.ndarray
    signal_index: np.ndarray
    track_rows: np.ndarray
    bound_rows: list[Any]
    bound_slack_G: list[np.ndarray]
    q2: np.ndarray


class NumpyOps:
    """Array operations on numpy arrays (the data are used as they are)."""

    @staticmethod
    def const(a: np.ndarray) -> Any:
        return a

    @staticmethod
    def take(a: Any, idx: np.ndarray) -> Any:
        return a[idx]

    @staticmethod
    def weigh_columns(a: Any, w: np.ndarray) -> Any:
        """a @ diag(w)."""
        return a * w

    @staticmethod
    def mm(a: Any, b: Any) -> Any:
        return a @ b

    @staticmethod
    def dot(a: Any, b: Any) -> Any:
        return float(a @ b)

    @staticmethod
    def repeat(v: Any, n: int) -> Any:
        return np.concatenate((v,) * n)

    @staticmethod
    def concat(parts: list[Any]) -> Any:
        return np.concatenate(parts)

    @staticmethod
    def flat(a: Any) -> Any:
        return a.ravel()

    @staticmethod
    def total(a: Any) -> Any:
        return a.sum()

    @staticmethod
    def amax(a: Any) -> Any:
        return float(np.max(a))

    @staticmethod
    def eye(n: int) -> Any:
        return np.eye(n)

    @staticmethod
    def zeros(n: int, m: int = 0) -> Any:
        return np.zeros(n) if m == 0 else np.zeros((n, m))

    @staticmethod
    def put(a: Any, rows: slice, cols: slice, block: Any) -> Any:
        a[rows, cols] = block
        return a

    @staticmethod
    def max2(a: Any, b: Any) -> Any:
        return max(a, b)

    @staticmethod
    def stack_rows(parts: list[Any]) -> Any:
        return np.concatenate(parts) if parts else np.zeros(0)

    @staticmethod
    def copy_const(a: np.ndarray) -> Any:
        """A copy of the data ``a`` that blocks can be written into."""
        return a.copy()

    @staticmethod
    def set_block(a: Any, rows: slice, n_cols: int, block: Any) -> Any:
        """``block`` written into ``a``'s rows ``rows`` and first ``n_cols`` columns."""
        a[rows, :n_cols] = block
        return a

    # the measurement gate's operations (:func:`hcci_mpc.control.estimation.gated_update`)
    @staticmethod
    def within(a: Any, lo: np.ndarray, hi: np.ndarray) -> Any:
        return (a >= lo) & (a <= hi)

    @staticmethod
    def le(a: Any, b: Any) -> Any:
        return a <= b

    @staticmethod
    def all_true(a: Any) -> Any:
        return bool(np.all(a))

    @staticmethod
    def fmax(a: Any, b: Any) -> Any:
        return np.maximum(a, b)

    @staticmethod
    def logic_and(a: Any, b: Any) -> Any:
        return bool(a) and bool(b)

    @staticmethod
    def logic_or(a: Any, b: Any) -> Any:
        return bool(a) or bool(b)

    @staticmethod
    def where(cond: Any, a: Any, b: Any) -> Any:
        return a if cond else b


class CasadiOps:
    """The same operations building CasADi expressions (constants become DM): on SX (``CASADI``, straight-line
    generated code) or on MX (``CASADI_MX``, generated code that calls the model's functions and loops over matrices)."""

    def __init__(self, symbols: str = "SX") -> None:
        self.symbols = symbols

    def X(self) -> Any:
        """The symbol class new matrices are made of."""
        import casadi as ca

        return getattr(ca, self.symbols)

    @staticmethod
    def const(a: np.ndarray) -> Any:
        import casadi as ca

        return ca.DM(a)

    @staticmethod
    def take(a: Any, idx: np.ndarray) -> Any:
        return a[idx.tolist(), :]

    @staticmethod
    def weigh_columns(a: Any, w: np.ndarray) -> Any:
        import casadi as ca

        return ca.mtimes(a, ca.diag(ca.DM(w)))

    @staticmethod
    def mm(a: Any, b: Any) -> Any:
        import casadi as ca

        return ca.mtimes(a, b)

    @staticmethod
    def dot(a: Any, b: Any) -> Any:
        import casadi as ca

        return ca.dot(a, b)

    @staticmethod
    def repeat(v: Any, n: int) -> Any:
        import casadi as ca

        return ca.repmat(v, n, 1)

    @staticmethod
    def concat(parts: list[Any]) -> Any:
        import casadi as ca

        return ca.vertcat(*parts)

    @staticmethod
    def flat(a: Any) -> Any:
        return a

    @staticmethod
    def total(a: Any) -> Any:
        import casadi as ca

        return ca.sum1(a)

    @staticmethod
    def amax(a: Any) -> Any:
        import casadi as ca

        return ca.mmax(a)

    def eye(self, n: int) -> Any:

        return self.X().eye(n)

    def zeros(self, n: int, m: int = 0) -> Any:

        return self.X().zeros(n) if m == 0 else self.X().zeros(n, m)

    @staticmethod
    def put(a: Any, rows: slice, cols: slice, block: Any) -> Any:
        a[list(range(rows.start, rows.stop)), list(range(cols.start, cols.stop))] = block
        return a

    @staticmethod
    def max2(a: Any, b: Any) -> Any:
        import casadi as ca

        return ca.fmax(a, b)

    def stack_rows(self, parts: list[Any]) -> Any:
        import casadi as ca

        return ca.vertcat(*parts) if parts else self.X().zeros(0)

    def copy_const(self, a: np.ndarray) -> Any:
        import casadi as ca

        return self.X()(ca.DM(a))

    @staticmethod
    def set_block(a: Any, rows: slice, n_cols: int, block: Any) -> Any:
        a[list(range(rows.start, rows.stop)), list(range(n_cols))] = block
        return a

    # the measurement gate's operations (:func:`hcci_mpc.control.estimation.gated_update`)
    @staticmethod
    def within(a: Any, lo: np.ndarray, hi: np.ndarray) -> Any:
        import casadi as ca

        return [ca.logic_and(a[i] >= float(lo[i]), a[i] <= float(hi[i])) for i in range(a.shape[0])]

    @staticmethod
    def le(a: Any, b: Any) -> Any:
        return [a[i] <= b[i] for i in range(a.shape[0])]

    @staticmethod
    def all_true(conds: Any) -> Any:
        import casadi as ca

        out = conds[0]
        for c in conds[1:]:
            out = ca.logic_and(out, c)
        return out

    @staticmethod
    def fmax(a: Any, b: Any) -> Any:
        import casadi as ca

        return ca.fmax(a, ca.DM(b))

    @staticmethod
    def logic_and(a: Any, b: Any) -> Any:
        import casadi as ca

        return ca.logic_and(a, b)

    @staticmethod
    def logic_or(a: Any, b: Any) -> Any:
        import casadi as ca

        return ca.logic_or(a, b)

    @staticmethod
    def where(cond: Any, a: Any, b: Any) -> Any:
        import casadi as ca

        return ca.if_else(cond, a, b)


NUMPY, CASADI, CASADI_MX = NumpyOps(), CasadiOps(), CasadiOps("MX")


def lti_responses(ops: Any, b: QPDescription, A: Any, B: Any, d1: Any, z: Any, u_prev: Any) -> tuple[Any, Any]:
    """The paper's prediction with one linearization (A, B, d1): the signals' free response (Ny ns,) at dU = 0 and
    their step-response blocks Su (Ny ns, Nu m): Gamma_(j+1) = (I + A + ... + A^j) B sits in block (j + i, i)."""
    c, sig = b.config, b.signal_index
    m = len(c.u_min)
    ns = len(sig)
    Su = ops.zeros(c.n_y * ns, b.n_du)
    free = []
    Bu = ops.mm(B, u_prev) + d1
    zj, S_B, AB = z, B, B
    for j in range(c.n_y):
        zj = ops.mm(A, zj) + Bu
        free.append(ops.take(zj, sig))
        g = ops.take(S_B, sig)
        for i in range(min(c.n_u, c.n_y - j)):
            Su = ops.put(Su, slice((j + i) * ns, (j + i + 1) * ns), slice(i * m, (i + 1) * m), g)
        AB = ops.mm(A, AB)
        S_B = S_B + AB
    return ops.concat(free), Su


def trajectory_responses(
    ops: Any, b: QPDescription, cum: np.ndarray, stages: list[tuple[Any, Any, Any, Any]], u_prev: Any, n: int
) -> tuple[Any, Any, Any]:
    """The QP along a trajectory: (free0, Phi, Su), the signals at dU = 0 and x(k) = x_bar0, their sensitivity to
    x(k) - x_bar0 and to dU, from the stages' linearizations ``(f, A, B, u_bar)`` (each execution's own model)."""
    sig = b.signal_index
    Phi, ct, M = ops.eye(n), ops.zeros(n), ops.zeros(n, b.n_du)
    free, Phis, Sus = [], [], []
    for j, (f, A, B, u_bar) in enumerate(stages):
        Phi, ct, M = ops.mm(A, Phi), ops.mm(A, ct) + ops.mm(B, u_prev - u_bar), ops.mm(A, M) + ops.mm(B, ops.const(cum[j]))
        free.append(ops.take(f + ct, sig))
        Phis.append(ops.take(Phi, sig))
        Sus.append(ops.take(M, sig))
    return ops.concat(free), ops.concat(Phis), ops.concat(Sus)


def weighted_sensitivity(ops: Any, b: QPDescription, Su: Any) -> tuple[Any, Any]:
    """(Uc, Uc' Q1): the tracked outputs' sensitivity to dU and its transpose weighted by Q1 (both products use it)."""
    Uc = ops.take(Su, b.track_rows)
    return Uc, ops.weigh_columns(Uc.T, b.q1)


def qp_matrices(ops: Any, b: QPDescription, Su: Any, sens: tuple[Any, Any] | None = None) -> tuple[Any, Any]:
    """(P, G) from the sensitivities ``Su`` (Ny ns, Nu m): the Gauss-Newton Hessian and the rows."""
    nd = b.n_du
    Uc, UQ = weighted_sensitivity(ops, b, Su) if sens is None else sens
    W1 = 2.0 * ops.mm(UQ, Uc) + ops.const(b.P_moves)
    G = ops.copy_const(b.G0)
    for rows, idx, sign, _bound, _z in b.bound_rows:
        G = ops.set_block(G, rows, nd, ops.take(Su, idx) if sign > 0 else -ops.take(Su, idx))
    P = ops.set_block(ops.copy_const(b.P_slack), slice(0, nd), nd, W1) if b.soft else W1
    return P, G


def qp_vectors(
    ops: Any,
    b: QPDescription,
    free: Any,
    Su: Any,
    u_prev: Any,
    R: Any,
    d2: Any = None,
    margin: Any = None,
    sens: tuple[Any, Any] | None = None,
) -> tuple[Any, Any, Any]:
    """(q, h, const) from the free response ``free`` (Ny ns,) at dU = 0 and the reference window ``R``, with the
    output offset ``d2`` (n,) in every stage and the bound rows backed off by ``margin`` (n,), both optional."""
    c = b.config
    if d2 is not None:
        free = free + ops.repeat(ops.take(d2, b.signal_index), c.n_y)
    e = ops.flat(R) - ops.take(free, b.track_rows)
    UQ = (weighted_sensitivity(ops, b, Su) if sens is None else sens)[1]
    W2 = -2.0 * ops.mm(UQ, e)
    const = ops.dot(e, ops.const(b.q1) * e)
    U_prev = ops.repeat(u_prev, c.n_u)
    parts = [ops.const(b.h_static), ops.const(b.u_max) - U_prev, U_prev - ops.const(b.u_min)]
    for _rows, idx, sign, bound, z_of_row in b.bound_rows:
        hr = sign * (ops.const(bound) - ops.take(free, idx))
        parts.append(hr if margin is None else hr - ops.take(margin, z_of_row))
    if b.soft:
        parts.append(ops.const(b.h_slack))
    q = ops.concat([W2, ops.const(b.q_slack)]) if b.soft else W2
    return q, ops.concat(parts), const


def nonlinear_cost_rows(ops: Any, b: QPDescription, Y: Any, R: Any, x: Any, d2: Any = None, margin: Any = None) -> tuple[Any, Any]:
    """(J_NL, g): the NLP's cost and its bound rows g(x) <= 0 at the variables ``x`` (moves, then slacks), from the
    signals ``Y`` (Ny ns,) the nonlinear model predicts for the moves (each execution simulates its own model)."""
    c = b.config
    if d2 is not None:
        Y = Y + ops.repeat(ops.take(d2, b.signal_index), c.n_y)
    e = ops.flat(R) - ops.take(Y, b.track_rows)
    du, eps = x[: b.n_du], x[b.n_du :]
    J = ops.dot(e, ops.const(b.q1) * e) + ops.dot(du, ops.const(b.q2) * du)
    if b.soft:
        J = J + (c.soft_l1 * ops.total(eps) + ops.dot(0.5 * c.soft_l2 * eps, eps))
    g = []
    for (_rows, idx, sign, bound, z_of_row), G_eps in zip(b.bound_rows, b.bound_slack_G):
        r = ops.mm(ops.const(G_eps), eps) + sign * (ops.take(Y, idx) - ops.const(bound))
        g.append(r + (0.0 if margin is None else ops.take(margin, z_of_row)))
    return J, ops.stack_rows(g)


def hard_violation(ops: Any, bounds: Any, du: Any, u_prev: Any) -> Any:
    """The largest violation (>= 0) of the hard increment and input bounds over the control horizon by the moves
    ``du`` (Nu m,) from u(k-1) (``bounds``: :class:`hcci_mpc.problem.config.HardBounds`)."""
    v = ops.mm(ops.const(bounds.rows_map), du) + ops.const(bounds.u_mask) * ops.take(u_prev, bounds.u_rows)
    return ops.max2(ops.max2(0.0, ops.amax(v - ops.const(bounds.hi))), ops.amax(ops.const(bounds.lo) - v))


__all__ = [
    "CASADI",
    "NUMPY",
    "hard_violation",
    "lti_responses",
    "trajectory_responses",
    "nonlinear_cost_rows",
    "qp_matrices",
    "qp_vectors",
    "weighted_sensitivity",
]
