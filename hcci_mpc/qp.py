"""The QP problem and result types every layer shares: ``QP``, ``Solution``, ``WarmStart``, statuses.

The condensed MPC QP is a validated, frozen dataclass (qpsolvers' convention):

    minimize    1/2 x' P x + q' x (+ const)
    subject to  G x <= h

x = Delta U (hard mode) or [Delta U; slacks] (soft mode). ``blocks`` name the row
blocks of G (du_max, du_min, u_max, u_min, y_max, y_min, x_max, x_min, slack) so a
report can say which constraint is active or violated, and so duals can be shifted
one stage for a warm start.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Protocol

import numpy as np

from hcci_mpc.exceptions import InputRangeError, ShapeError

#: Solver statuses: every backend and controller reports one of these. ``inaccurate``: the solver
#: stopped on its own with a solution it says misses the requested accuracy (OSQP's "solved
#: inaccurate"); ``max_iterations``: the iteration (or time) budget ran out.
SOLVED, MAX_ITER, INACCURATE, INFEASIBLE, ERROR = "solved", "max_iterations", "inaccurate", "infeasible", "error"
#: The violation a certified fixed iteration count of the dual methods guarantees (bench/certify.py): the tolerance
#: their real-time (fixed-iteration) candidates are verified to, in numpy, generated C and the C step alike.
CERTIFIED_VIOLATION = 1e-5
STATUSES = (SOLVED, MAX_ITER, INACCURATE, INFEASIBLE, ERROR)


@dataclass(frozen=True)
class RowBlock:
    """Rows [start, stop) of G: ``n_stages`` stages of ``stage_size`` rows each."""

    name: str
    start: int
    stop: int
    n_stages: int
    stage_size: int

    @property
    def rows(self) -> slice:
        return slice(self.start, self.stop)


@dataclass(frozen=True, eq=False)
class QP:
    """A strictly convex QP min 1/2 x'Px + q'x + const s.t. Gx <= h, checked when built."""

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    blocks: tuple[RowBlock, ...] = ()
    n_du: int = -1  # number of Delta U variables (the rest are slacks); -1: all
    const: float = 0.0
    n_stages_du: int = 1  # control horizon Nu, for shifting x

    def __post_init__(self) -> None:
        n, m = self._check_shapes()
        # one cheap test on the fast path (a NaN or inf anywhere makes the sum non-finite)
        total = self.P.sum() + self.q.sum() + self.G.sum() + self.h.sum() + self.const
        if not math.isfinite(total):
            self._explain_non_finite()
        if np.abs(self.P - self.P.T).max() > 1e-9 * max(1.0, np.abs(self.P).max()):
            raise InputRangeError("QP.P must be symmetric")
        try:  # strictly convex: P positive definite (a Cholesky factorization exists)
            np.linalg.cholesky(self.P)
        except np.linalg.LinAlgError:
            raise InputRangeError("QP.P must be positive definite (the QP must be strictly convex)") from None
        if self.blocks:
            _check_blocks(self.blocks, m)
        if self.n_du == -1:
            object.__setattr__(self, "n_du", n)
        elif not (1 <= self.n_du <= n):
            raise ShapeError(f"QP.n_du must be in [1, {n}], got {self.n_du}")

    def _check_shapes(self) -> tuple[int, int]:
        """(n, m) once P, q, G and h have consistent shapes."""
        n = self.q.shape[0] if np.ndim(self.q) == 1 else -1
        if n < 1:
            raise ShapeError(f"QP.q must be a 1-D array, got shape {np.shape(self.q)}")
        if np.shape(self.P) != (n, n):
            raise ShapeError(f"QP.P must have shape ({n}, {n}), got {np.shape(self.P)}")
        if np.ndim(self.G) != 2 or self.G.shape[1] != n:
            raise ShapeError(f"QP.G must have shape (m, {n}), got {np.shape(self.G)}")
        m = self.G.shape[0]
        if np.shape(self.h) != (m,):
            raise ShapeError(f"QP.h must have shape ({m},), got {np.shape(self.h)}")
        return n, m

    def _explain_non_finite(self) -> None:
        for name in ("P", "q", "G", "h"):
            if not np.isfinite(getattr(self, name)).all():
                raise InputRangeError(f"QP.{name} contains NaN or inf")
        if not math.isfinite(self.const):
            raise InputRangeError("QP.const must be finite")
        raise InputRangeError("QP data too large: its sum overflows")

    @property
    def n(self) -> int:
        return self.q.shape[0]

    @property
    def m(self) -> int:
        return self.G.shape[0]

    def objective(self, x: np.ndarray) -> float:
        """1/2 x'Px + q'x + const."""
        return float(0.5 * x @ (self.P @ x) + self.q @ x + self.const)

    def primal_residual(self, x: np.ndarray) -> float:
        """max(0, max(Gx - h)), in the constraints' own units."""
        return float(max(0.0, np.max(self.G @ x - self.h))) if self.m else 0.0

    def violations(self, x: np.ndarray) -> dict[str, float]:
        """Largest violation per row block (0 when satisfied)."""
        r = self.G @ x - self.h
        return {b.name: float(max(0.0, np.max(r[b.rows]))) for b in self.blocks if b.stop > b.start}

    def active(self, x: np.ndarray, tol: float = 1e-7) -> dict[str, int]:
        """Number of rows within ``tol`` of their bound, per block."""
        r = self.G @ x - self.h
        return {b.name: int(np.sum(r[b.rows] >= -tol)) for b in self.blocks if b.stop > b.start}

    def block(self, name: str) -> RowBlock | None:
        return next((b for b in self.blocks if b.name == name), None)

    def shift_duals(self, y: np.ndarray) -> np.ndarray:
        """Multipliers shifted one stage forward (last stage repeated), for next cycle's warm start."""
        return y[dual_shift_index(self.blocks, self.m)]

    def next_warm_start(self, sol: Solution) -> WarmStart | None:
        """Next cycle's warm start from a solution of this QP: moves and multipliers shifted one stage."""
        if sol.x is None:
            return None
        return WarmStart(self.shift_primal(sol.x), None if sol.y is None else self.shift_duals(sol.y))

    def shift_primal(self, x: np.ndarray) -> np.ndarray:
        """Delta U shifted one stage (last move zero); slacks copied as they are (next cycle's guess)."""
        out = np.zeros_like(x)
        nu = self.n_stages_du
        m = self.n_du // nu
        out[: self.n_du - m] = x[m : self.n_du]
        ns = self.n - self.n_du
        if ns:
            out[self.n_du :] = x[self.n_du :]
        return out


@dataclass(frozen=True)
class WarmStart:
    """Primal and/or dual starting point (dual: multipliers of the rows of G)."""

    x: np.ndarray | None = None
    y: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class SparseQP:
    """A QP kept sparse: min 1/2 x'Px + q'x + const s.t. A x = b, G x <= h, lb <= x <= ub (P, A, G scipy.sparse
    CSC). ``n_cond``: the first variables are the condensed QP's (its moves, then its slacks), so that a solution
    maps to the condensed QP's variables by a slice."""

    P: Any
    q: np.ndarray
    A: Any
    b: np.ndarray
    G: Any
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    n_cond: int
    const: float = 0.0

    @property
    def n(self) -> int:
        return self.q.shape[0]

    def objective(self, x: np.ndarray) -> float:
        return float(0.5 * x @ (self.P @ x) + self.q @ x + self.const)

    def primal_residual(self, x: np.ndarray) -> float:
        """The largest violation of its equality rows, inequality rows and bounds at x (constraint units)."""
        parts = [np.abs(self.A @ x - self.b), self.G @ x - self.h, self.lb - x, x - self.ub]
        return float(max(0.0, *(float(np.max(v)) for v in parts if v.size)))


@dataclass
class Solution:
    """Result of one QP (or NLP) solve, qpsolvers-like."""

    x: np.ndarray | None
    status: str
    iterations: int = 0
    solve_time: float = 0.0  # s, the solver call alone
    y: np.ndarray | None = None  # multipliers of G x <= h (>= 0) where the method has them
    primal_residual: float = float("nan")  # max(0, max(Gx - h))
    duality_gap: float = float("nan")  # |x'Px + q'x + h'y| (qpsolvers' definition)
    objective: float = float("nan")  # 1/2 x'Px + q'x + const
    primal_tol: float = 1e-6  # the solver's stated feasibility tolerance for this QP [constraint units]
    message: str = ""
    solver: str = ""
    extras: dict[str, Any] = field(default_factory=dict)


class SolverSession(Protocol):
    """A solver object kept for one closed loop (set up once, updated per cycle)."""

    def solve(self, qp: QP, warm_start: WarmStart | None = None) -> Solution: ...


class BufferSession(Protocol):
    """A QP solver bound to preallocated buffers (compiled controllers): ``P`` (n, n), ``G`` (m, n) row-major,
    ``q`` (n,), ``h`` (m,), refilled in place every cycle. ``solve`` reads them as they are at the call."""

    def solve(self, warm_y: np.ndarray | None = None) -> Solution: ...


#: Makes a buffer session: ``factory(P, G, q, h, blocks=..., n_du=...)`` (the buffers are views, never
#: copied; ``blocks`` and ``n_du`` describe the QP's rows and variables as in :class:`QP`).
BufferSessionFactory = Callable[..., BufferSession]


@lru_cache(maxsize=64)
def _check_blocks(blocks: tuple[RowBlock, ...], m: int) -> bool:
    edges = [b.start for b in blocks] + [blocks[-1].stop]
    if edges[0] != 0 or edges[-1] != m or any(b.stop != nxt for b, nxt in zip(blocks, edges[1:])):
        raise ShapeError("QP.blocks must tile the rows of G contiguously")
    for b in blocks:
        if (b.stop - b.start) != b.n_stages * b.stage_size:
            raise ShapeError(f"QP block {b.name!r}: rows != n_stages * stage_size")
    return True


@lru_cache(maxsize=64)
def dual_shift_index(blocks: tuple[RowBlock, ...], m: int) -> np.ndarray:
    idx = np.arange(m)
    if not blocks:
        return idx
    for b in blocks:
        rows = np.arange(b.start, b.stop).reshape(b.n_stages, b.stage_size)
        idx[b.start : b.stop] = np.vstack([rows[1:], rows[-1:]]).ravel() if b.n_stages > 1 else rows.ravel()
    return idx
