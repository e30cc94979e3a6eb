"""Our improved dual gradient method for the same QP (GPAD with restart and Jacobi scaling).

* Nesterov-accelerated projected dual gradient (GPAD, Patrinos & Bemporad, IEEE TAC 2014),
  in the primal form x(w) = -P^-1 (q + G'w): two n x m products per iteration, never
  forming the m x m dual Hessian.
* Adaptive restart (O'Donoghue & Candes 2015, gradient test) whenever momentum points uphill.
* Diagonal (Jacobi) preconditioning of the dual: rows of G scaled by diag(G P^-1 G')^-1/2;
  the exact L = lambda_max of the scaled dual Hessian from an n x n eigenproblem.
* Warm start from given multipliers (the controller passes the previous cycle's, shifted);
  cold on a soft QP, the slack rows' multipliers start at the l1 weight (their value at
  every inactive soft row), instead of climbing there from zero.
* The same stopping rule as ``dual-gradient-paper`` (primal infeasibility and relative gap),
  and infeasibility detection by a Farkas certificate on the multiplier increments
  (|G'd|_inf <= eps_inf |d|_inf |G|_inf and h'd < -eps_inf |d|_inf (|h|_inf + 1)), so an
  infeasible QP returns ``infeasible`` instead of spinning.
* Active-set polishing (as OSQP polishes): before the first iteration on the warm start's
  active set (and the unconstrained optimum), then every ``check_every`` iterations once the set of
  positive multipliers has not changed since the last check, solve the equality-constrained
  QP on that set exactly (a |A| x |A| system) and accept it only if it passes the same
  stopping test with nonnegative multipliers; otherwise iterate on. ``polish=False`` turns
  it off (pure GPAD).
* Fixed-iteration mode (``fixed_iterations=K``): run exactly K iterations and stop, as a
  real-time controller does; the status then says whether the tolerances were met.
"""

from __future__ import annotations

import time

import numpy as np

from hcci_mpc.qp import INFEASIBLE, MAX_ITER, QP, SOLVED, Solution, WarmStart
from hcci_mpc.registry import Registry

from .base import Backend
from .ladders import iteration_ladder
from .lipschitz import trace_power_bound

NAME = "dual-gradient-fast"
Iterate = tuple[np.ndarray, np.ndarray, np.ndarray]  # (x, scaled multipliers y, scaled residual g = Gs x - hs)


class _ScaledDual:
    """Setup: the Jacobi-scaled dual of one QP, and the tests every phase uses."""

    def __init__(self, qp: QP, precondition: bool, eps_primal: float, eps_gap: float, eps_inf: float, lipschitz: str = "eig") -> None:
        self.qp = qp
        P, q, G, h = qp.P, qp.q, qp.G, qp.h
        Lc = np.linalg.cholesky(P)
        rhs = np.linalg.solve(P, np.column_stack([G.T, q]))
        PinvGt, self.Pinv_q = rhs[:, :-1], rhs[:, -1]
        if precondition:
            d = np.einsum("ij,ji->i", G, PinvGt)
            self.D = 1.0 / np.sqrt(np.maximum(d, 1e-300))
        else:
            self.D = np.ones(qp.m)
        self.Gs, self.hs = G * self.D[:, None], h * self.D
        self.Bs = PinvGt * self.D  # P^-1 Gs'
        if lipschitz == "trace16":  # the certified bound the generated C uses (solvers/lipschitz.py)
            self.L = trace_power_bound(self.Bs @ self.Gs)
        else:
            K = np.linalg.solve(Lc, self.Gs.T)  # L^-1 Gs', so Gs P^-1 Gs' = K'K
            self.L = float(np.linalg.eigvalsh(K @ K.T)[-1])
        self.G_norm, self.h_norm = float(np.max(np.abs(G))), float(np.max(np.abs(h))) + 1.0
        self.eps_primal, self.eps_gap, self.eps_inf = eps_primal, eps_gap, eps_inf

    def primal(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x(y) = -P^-1 (q + Gs'y) and its scaled residual."""
        x = -self.Pinv_q - self.Bs @ y
        return x, self.Gs @ x - self.hs

    def converged(self, x: np.ndarray, y: np.ndarray, g: np.ndarray) -> bool:
        """The stopping rule of the paper's method: primal infeasibility and relative duality gap."""
        J = 0.5 * (self.qp.q @ x) - 0.5 * (y @ (g + self.hs))
        return bool(np.max(g / self.D) <= self.eps_primal and abs(y @ g) <= self.eps_gap * max(1.0, abs(J)))

    def initial_y(self, warm_start: WarmStart | None) -> np.ndarray:
        """Warm multipliers (scaled), or zeros with a soft QP's slack rows at their l1 weight."""
        qp = self.qp
        if warm_start is not None and warm_start.y is not None:
            return np.maximum(warm_start.y, 0.0) / self.D
        y = np.zeros(qp.m)
        sb = qp.block("slack")
        if sb is not None and sb.stop - sb.start == qp.n - qp.n_du:
            # soft QP: at an inactive soft row the slack's own row carries the whole l1
            # weight (stationarity in the slack: mu = rho), so start those multipliers there
            y[sb.rows] = np.maximum(qp.q[qp.n_du :], 0.0) / self.D[sb.rows]
        return y

    def polished(self, active: np.ndarray) -> Iterate | None:
        """Polish: an exact solve on an identified active set, returned only if it passes the KKT test."""
        if not 0 < active.size <= self.qp.n:
            return None
        GA = self.Gs[active]
        try:
            lam = np.linalg.solve(GA @ self.Bs[:, active], -(self.hs[active] + GA @ self.Pinv_q))
        except np.linalg.LinAlgError:
            return None
        if np.min(lam) < 0.0:
            return None
        yp = np.zeros(self.qp.m)
        yp[active] = lam
        xp = -self.Pinv_q - self.Bs[:, active] @ lam
        gp = self.Gs @ xp - self.hs
        return (xp, yp, gp) if self.converged(xp, yp, gp) else None

    def warm_polish(self, x: np.ndarray, y: np.ndarray, g: np.ndarray, polish: bool) -> Iterate | None:
        """Before iterating: the start itself, the warm start's active set, then the unconstrained optimum."""
        if self.converged(x, y, g):
            return x, y, g
        if not polish:
            return None
        y_ws = np.flatnonzero(y > 0.0)
        start = self.polished(y_ws) if y_ws.size else None
        if start is None:
            x0 = -self.Pinv_q
            g0 = self.Gs @ x0 - self.hs
            y0 = np.zeros(self.qp.m)
            start = (x0, y0, g0) if self.converged(x0, y0, g0) else None
        return start

    def infeasible(self, dl: np.ndarray, it: int, check_every: int) -> bool:
        """Certificate: a Farkas direction d >= 0 (the increment itself, not only its positive part), G'd ~ 0, h'd < 0."""
        d = np.maximum(dl, 0.0)
        dn = float(np.max(d))
        return bool(
            dn > 0
            and it >= 5 * check_every
            and -float(np.min(dl)) <= self.eps_inf * dn
            and np.max(np.abs(self.qp.G.T @ d)) <= self.eps_inf * dn * self.G_norm
            and self.qp.h @ d < -self.eps_inf * dn * self.h_norm
        )


# One loop on purpose (the stated exception to C901 <= 10): a helper call per iteration would cost a Python call per
# iteration of the hot path, and move the timing figures this bench reports.
def _iterate(  # noqa: C901
    sd: _ScaledDual,
    x: np.ndarray,
    y: np.ndarray,
    g: np.ndarray,
    n_iter: int,
    check: bool,
    accelerate: bool,
    restart: bool,
    polish: bool,
    check_every: int,
    deadline: float | None = None,
    detect_infeasible: bool = True,
) -> tuple[Iterate, str, int, int]:
    """Iterate: GPAD with adaptive restart, periodic polishing and the infeasibility test; stop at ``deadline``."""
    inv_L = 1.0 / sd.L
    y_prev, g_prev, y_check = y, g, y
    theta = theta_prev = 1.0
    status, it, restarts, last_active = MAX_ITER, 0, 0, None
    for it in range(1, n_iter + 1):
        beta = theta * (1.0 / theta_prev - 1.0) if accelerate else 0.0
        w = y + beta * (y - y_prev)
        gw = g + beta * (g - g_prev)  # x(w), g(w) are affine in w
        y_new = np.maximum(w + inv_L * gw, 0.0)
        x_new, g_new = sd.primal(y_new)
        if accelerate and restart and (y_new - w) @ (y_new - y) < 0.0:
            theta = theta_prev = 1.0
            restarts += 1
        else:
            theta_prev, theta = theta, 0.5 * (np.sqrt(theta**4 + 4.0 * theta**2) - theta**2)
        y_prev, g_prev, y, g, x = y, g, y_new, g_new, x_new
        if deadline is not None and it % check_every == 0 and time.perf_counter() > deadline:
            break
        if not check:
            continue
        if sd.converged(x, y, g):
            return (x, y, g), SOLVED, it, restarts
        if polish and it % check_every == 0:
            active = np.flatnonzero(y > 0.0)
            if last_active is not None and np.array_equal(active, last_active):
                p = sd.polished(active)
                if p is not None:
                    return p, SOLVED, it, restarts
            last_active = active
        if detect_infeasible and it % (2 * check_every) == 0:
            dl = (y - y_check) * sd.D
            y_check = y
            if sd.infeasible(dl, it, check_every):
                return (x, y, g), INFEASIBLE, it, restarts
    if not check and sd.converged(x, y, g):
        status = SOLVED
    return (x, y, g), status, it, restarts


def solve(
    qp: QP,
    *,
    warm_start: WarmStart | None = None,
    max_iter: int = 5000,
    eps_primal: float = 1e-6,
    eps_gap: float = 1e-6,
    eps_inf: float = 1e-6,
    fixed_iterations: int | None = None,
    accelerate: bool = True,
    restart: bool = True,
    precondition: bool = True,
    check_every: int = 5,
    polish: bool = True,
    time_limit: float | None = None,
    lipschitz: str = "eig",
    detect_infeasible: bool = True,
) -> Solution:
    """GPAD + restart + Jacobi; returns ``infeasible`` on a Farkas certificate; ``time_limit`` [s] stops it early.

    ``lipschitz="trace16"``: the step from the certified trace bound of ``solvers/lipschitz.py`` (what the
    generated C uses) instead of the exact eigenvalue; ``detect_infeasible=False`` skips the Farkas test."""
    t0 = time.perf_counter()
    sd = _ScaledDual(qp, precondition, eps_primal, eps_gap, eps_inf, lipschitz)
    y = sd.initial_y(warm_start)
    x, g = sd.primal(y)
    check = fixed_iterations is None
    n_iter = max_iter if fixed_iterations is None else int(fixed_iterations)
    start = sd.warm_polish(x, y, g, polish) if check else None
    if start is not None:
        (x, y, g), status, it, restarts = start, SOLVED, 0, 0
    else:
        deadline = None if time_limit is None else t0 + time_limit
        (x, y, g), status, it, restarts = _iterate(
            sd, x, y, g, n_iter, check, accelerate, restart, polish, check_every, deadline, detect_infeasible
        )
    return Solution(
        x,
        status,
        iterations=it,
        solve_time=time.perf_counter() - t0,
        y=y * sd.D,
        primal_tol=eps_primal,
        extras={"L": sd.L, "restarts": restarts},
    )


def register(reg: Registry[Backend]) -> None:
    reg.register(
        NAME,
        Backend(
            NAME,
            solve,
            ladder=iteration_ladder(),
            time_limit=lambda t: {"time_limit": t},
            description="GPAD + restart + Jacobi + warm start + infeasibility detection",
        ),
    )
