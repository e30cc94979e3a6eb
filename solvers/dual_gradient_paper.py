"""The paper's fast QP (section V-A), as published: projected gradient ascent on the dual.

    Lambda1 = -E W1^-1 E',  Lambda2 = -F - E W1^-1 W2
    lambda <- max(lambda + step (Lambda1 lambda + Lambda2), 0)
    Delta U = -W1^-1 (W2 + E' lambda)

The paper gives neither the step nor a stopping rule. Our reading, documented here and in
the README: step = 1/L with L = ||E W1^-1 E'||_2 (the dual gradient's Lipschitz constant;
any step in (0, 2/L) converges), and stop when the primal infeasibility max(E dU - F)_+
is at most ``eps_primal`` and the duality gap |lambda'(E dU - F)| is at most
``eps_gap * max(1, |J|)`` (J = 1/2 dU'W1 dU + W2'dU), or after ``max_iter`` iterations.
Kept faithful on purpose: it is the baseline the bench measures.
"""

from __future__ import annotations

import time

import numpy as np

from hcci_mpc.qp import MAX_ITER, QP, SOLVED, Solution, WarmStart
from hcci_mpc.registry import Registry

from .base import Backend
from .ladders import iteration_ladder
from .lipschitz import trace_power_bound

NAME = "dual-gradient-paper"
CLOCK_EVERY = 10  # iterations between two looks at the clock (time limit)


def solve(
    qp: QP,
    *,
    warm_start: WarmStart | None = None,
    step: float | None = None,
    max_iter: int = 20000,
    eps_primal: float = 1e-6,
    eps_gap: float = 1e-6,
    time_limit: float | None = None,
    lipschitz: str = "eig",
) -> Solution:
    """Projected dual gradient ascent in the paper's (Lambda1, Lambda2) form; ``time_limit`` [s] stops it early."""
    t0 = time.perf_counter()
    W1, W2, E, F = qp.P, qp.q, qp.G, qp.h
    sol_rhs = np.linalg.solve(W1, np.column_stack([E.T, W2]))
    W1inv_Et, W1inv_W2 = sol_rhs[:, :-1], sol_rhs[:, -1]
    Lam1 = -E @ W1inv_Et
    Lam2 = -F - E @ W1inv_W2
    # the exact eigenvalue, or the certified trace bound on W1^-1 E'E (the generated C's; solvers/lipschitz.py)
    L = trace_power_bound(W1inv_Et @ E) if lipschitz == "trace16" else float(np.linalg.eigvalsh(-Lam1)[-1])
    s = 1.0 / L if step is None else float(step)
    lam = np.zeros(qp.m) if warm_start is None or warm_start.y is None else np.maximum(warm_start.y, 0.0)
    status, it = MAX_ITER, 0
    for it in range(max_iter + 1):
        g = Lam1 @ lam + Lam2  # = E dU(lambda) - F, the primal residual
        # the test in the published order; x and J are needed only once the primal test passes (same values)
        if np.max(g) <= eps_primal:
            x = -(W1inv_W2 + W1inv_Et @ lam)
            J = 0.5 * (W2 @ x) - 0.5 * (lam @ (g + F))  # stationarity holds exactly in a dual method
            if abs(lam @ g) <= eps_gap * max(1.0, abs(J)):
                status = SOLVED
                break
        if it == max_iter or (time_limit is not None and it % CLOCK_EVERY == 0 and time.perf_counter() - t0 > time_limit):
            break
        lam = np.maximum(lam + s * g, 0.0)
    x = -(W1inv_W2 + W1inv_Et @ lam)  # the primal point of the last multipliers
    return Solution(x, status, iterations=it, solve_time=time.perf_counter() - t0, y=lam, primal_tol=eps_primal, extras={"L": L, "step": s})


def register(reg: Registry[Backend]) -> None:
    reg.register(
        NAME,
        Backend(
            NAME,
            solve,
            ladder=iteration_ladder(),
            time_limit=lambda t: {"time_limit": t},
            quick=False,
            description="the paper's projected dual gradient, as published",
        ),
    )
