"""The exact reference solution of a QP: DAQP to tight tolerance, cross-checked with quadprog."""

from __future__ import annotations

import numpy as np

from hcci_mpc.qp import QP, SOLVED

from . import daqp_direct, qpsolvers_backend
from .base import guarded

DISPUTED = "solved-disputed"  # DAQP and quadprog disagree by more than 1e-6 (relative)


def exact_solve(qp: QP) -> tuple[np.ndarray | None, str]:
    """(x*, status): ``solved``, ``solved-disputed`` (x* kept), or DAQP's failure status (x* None)."""
    ref = guarded(daqp_direct.NAME, daqp_direct.solve, qp, primal_tol=1e-10)
    if ref.status != SOLVED or ref.x is None:
        return None, ref.status
    if "quadprog" in qpsolvers_backend.available():
        chk = guarded("qpsolvers-quadprog", qpsolvers_backend.make_solve("quadprog"), qp)
        if chk.x is not None and np.max(np.abs(chk.x - ref.x)) > 1e-6 * max(1.0, np.max(np.abs(ref.x))):
            return ref.x, DISPUTED
    return ref.x, SOLVED
