"""The condensed MPC QP as a validated, frozen dataclass (qpsolvers' convention).

    minimize    1/2 x' P x + q' x (+ const)
    subject to  G x <= h

x = Delta U (hard mode) or [Delta U; slacks] (soft mode). ``blocks`` name the row
blocks of G (du_max, du_min, u_max, u_min, y_max, y_min, x_max, x_min, slack) so a
report can say which constraint is active or violated, and so duals can be shifted
one stage for a warm start.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .exceptions import ShapeError, InputRangeError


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
        for name in ("P", "q", "G", "h"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise InputRangeError(f"QP.{name} contains NaN or inf")
        if not np.isfinite(self.const):
            raise InputRangeError("QP.const must be finite")
        scale = max(1.0, float(np.max(np.abs(self.P))))
        if np.max(np.abs(self.P - self.P.T)) > 1e-9 * scale:
            raise InputRangeError("QP.P must be symmetric")
        if self.blocks:
            edges = [b.start for b in self.blocks] + [self.blocks[-1].stop]
            if edges[0] != 0 or edges[-1] != m or any(b.stop != nxt for b, nxt in zip(self.blocks, edges[1:])):
                raise ShapeError("QP.blocks must tile the rows of G contiguously")
            for b in self.blocks:
                if (b.stop - b.start) != b.n_stages * b.stage_size:
                    raise ShapeError(f"QP block {b.name!r}: rows != n_stages * stage_size")
        if self.n_du == -1:
            object.__setattr__(self, "n_du", n)
        elif not (1 <= self.n_du <= n):
            raise ShapeError(f"QP.n_du must be in [1, {n}], got {self.n_du}")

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
        out = np.empty_like(y)
        for b in self.blocks:
            yb = y[b.rows].reshape(b.n_stages, b.stage_size)
            out[b.rows] = np.vstack([yb[1:], yb[-1:]]).ravel() if b.n_stages > 1 else yb.ravel()
        return out

    def shift_primal(self, x: np.ndarray) -> np.ndarray:
        """Delta U shifted one stage (last move zero); slacks shifted likewise."""
        out = np.zeros_like(x)
        nu = self.n_stages_du
        m = self.n_du // nu
        out[: self.n_du - m] = x[m : self.n_du]
        ns = self.n - self.n_du
        if ns:
            out[self.n_du :] = x[self.n_du :]
        return out
