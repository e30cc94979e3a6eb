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

NAME = "dual-gradient-fast"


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
) -> Solution:
    """GPAD + restart + Jacobi; returns ``infeasible`` on a Farkas certificate."""
    t0 = time.perf_counter()
    P, q, G, h = qp.P, qp.q, qp.G, qp.h
    Lc = np.linalg.cholesky(P)
    rhs = np.linalg.solve(P, np.column_stack([G.T, q]))
    PinvGt, Pinv_q = rhs[:, :-1], rhs[:, -1]
    if precondition:
        d = np.einsum("ij,ji->i", G, PinvGt)
        D = 1.0 / np.sqrt(np.maximum(d, 1e-300))
    else:
        D = np.ones(qp.m)
    Gs, hs = G * D[:, None], h * D
    Bs = PinvGt * D  # P^-1 Gs'
    K = np.linalg.solve(Lc, Gs.T)  # L^-1 Gs', so Gs P^-1 Gs' = K'K
    L = float(np.linalg.eigvalsh(K @ K.T)[-1])
    inv_L = 1.0 / L
    G_norm, h_norm = float(np.max(np.abs(G))), float(np.max(np.abs(h))) + 1.0

    if warm_start is not None and warm_start.y is not None:
        y = np.maximum(warm_start.y, 0.0) / D
    else:
        y = np.zeros(qp.m)
        sb = qp.block("slack")
        if sb is not None and sb.stop - sb.start == qp.n - qp.n_du:
            # soft QP: at an inactive soft row the slack's own row carries the whole l1
            # weight (stationarity in the slack: mu = rho), so start those multipliers there
            y[sb.rows] = np.maximum(q[qp.n_du :], 0.0) / D[sb.rows]
    x = -Pinv_q - Bs @ y
    g = Gs @ x - hs
    y_prev, g_prev = y, g
    theta = theta_prev = 1.0
    n_iter = max_iter if fixed_iterations is None else int(fixed_iterations)
    check = fixed_iterations is None
    y_check = y
    status, it, restarts = MAX_ITER, 0, 0

    def converged(x, y, g) -> bool:
        J = 0.5 * (q @ x) - 0.5 * (y @ (g + hs))
        return np.max(g / D) <= eps_primal and abs(y @ g) <= eps_gap * max(1.0, abs(J))

    def polished(active: np.ndarray):
        """Exact solve on the identified active set; returned only if it passes the KKT test."""
        if not 0 < active.size <= qp.n:
            return None
        GA = Gs[active]
        M = GA @ Bs[:, active]
        try:
            lam = np.linalg.solve(M, -(hs[active] + GA @ Pinv_q))
        except np.linalg.LinAlgError:
            return None
        if np.min(lam) < 0.0:
            return None
        yp = np.zeros(qp.m)
        yp[active] = lam
        xp = -Pinv_q - Bs[:, active] @ lam
        gp = Gs @ xp - hs
        return (xp, yp, gp) if converged(xp, yp, gp) else None

    last_active = None

    start = None
    if check:
        if converged(x, y, g):
            start = (x, y, g)
        elif polish:
            # the warm start's active set, then the unconstrained optimum, each checked exactly
            y_ws = np.flatnonzero(y > 0.0)
            start = polished(y_ws) if y_ws.size else None
            if start is None:
                x0 = -Pinv_q
                g0 = Gs @ x0 - hs
                y0 = np.zeros(qp.m)
                start = (x0, y0, g0) if converged(x0, y0, g0) else None
    if start is not None:
        x, y, g = start
        status = SOLVED
    else:
        for it in range(1, n_iter + 1):
            beta = theta * (1.0 / theta_prev - 1.0) if accelerate else 0.0
            w = y + beta * (y - y_prev)
            gw = g + beta * (g - g_prev)  # x(w), g(w) are affine in w
            y_new = np.maximum(w + inv_L * gw, 0.0)
            x_new = -Pinv_q - Bs @ y_new
            g_new = Gs @ x_new - hs
            if accelerate and restart and (y_new - w) @ (y_new - y) < 0.0:
                theta = theta_prev = 1.0
                restarts += 1
            else:
                theta_prev, theta = theta, 0.5 * (np.sqrt(theta**4 + 4.0 * theta**2) - theta**2)
            y_prev, g_prev, y, g, x = y, g, y_new, g_new, x_new
            if not check:
                continue
            if converged(x, y, g):
                status = SOLVED
                break
            if polish and it % check_every == 0:
                active = np.flatnonzero(y > 0.0)
                if last_active is not None and np.array_equal(active, last_active):
                    p = polished(active)
                    if p is not None:
                        x, y, g = p
                        status = SOLVED
                        break
                last_active = active
            if it % (2 * check_every) == 0:
                dl = (y - y_check) * D
                y_check = y
                d = np.maximum(dl, 0.0)
                dn = float(np.max(d))
                # Farkas: d >= 0 (the increment itself, not only its positive part), G'd ~ 0, h'd < 0
                if (
                    dn > 0
                    and it >= 5 * check_every
                    and -float(np.min(dl)) <= eps_inf * dn
                    and np.max(np.abs(G.T @ d)) <= eps_inf * dn * G_norm
                    and h @ d < -eps_inf * dn * h_norm
                ):
                    status = INFEASIBLE
                    break
        if not check and converged(x, y, g):
            status = SOLVED
    return Solution(
        x,
        status,
        iterations=it,
        solve_time=time.perf_counter() - t0,
        y=y * D,
        extras={"L": L, "restarts": restarts},
    )
