"""Nonlinear MPC reference: the paper's cost and constraints over the nonlinear ELM, solved by IPOPT.

Formulation: **single shooting** over the input increments Delta U (Nu m = 9 variables): the
outputs over the horizon are the composition y(k+j) = C f(... f(z(k), u(k)) ..., u(k+j-1)) of
the exported CasADi ELM. With Ny = 3 and a stable, smooth model, multiple shooting would add
Ny n = 18 state variables and as many equality constraints without improving the conditioning;
single shooting keeps the NLP as small as the QP. Constraints: increment bounds as variable
bounds, input bounds (cumulative sums) as linear rows, tracked-output and state bounds over the
horizon as nonlinear rows; ``mode="soft"`` adds one slack per (stage, bounded signal) with the
same l1 + small quadratic penalty as the linear MPC.

The NLP is built once per configuration (``nlpsol`` with parameters [z(k), u(k-1), R]) and
warm-started from the previous cycle's shifted solution and multipliers; IPOPT's output is
silenced; its return status maps onto the statuses of :mod:`solvers.base`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from hcci_mpc.solvers.base import ERROR, INFEASIBLE, MAX_ITER, SOLVED, Solution, WarmStart

from .elm import ELM
from .exceptions import InputRangeError, ShapeError
from .mpc_config import MPCConfig

IPOPT_STATUS = {
    "Solve_Succeeded": SOLVED,
    "Solved_To_Acceptable_Level": SOLVED,
    "Infeasible_Problem_Detected": INFEASIBLE,
    "Maximum_Iterations_Exceeded": MAX_ITER,
    "Maximum_CpuTime_Exceeded": MAX_ITER,
    "Maximum_WallTime_Exceeded": MAX_ITER,
}
DEFAULT_TOL = 1e-10


class NMPCProblem:
    """The NLP of one configuration, built once; ``solve(z, u_prev, R, warm_start)`` per cycle."""

    def __init__(self, model: ELM, config: MPCConfig, tol: float = DEFAULT_TOL, max_iter: int = 500,
                 extra_options: dict | None = None) -> None:
        import casadi as ca

        self.model, self.config = model, config
        c = config
        n, m = model.n_outputs_, model.n_inputs_
        Ny, Nu = c.n_y, c.n_u
        p = len(c.tracked)
        f, _ = model.to_casadi()
        self.n_du = Nu * m
        signals = list(c.tracked) + list(c.constrained_states)
        lo = list(c.y_min) + list(c.x_min)
        hi = list(c.y_max) + list(c.x_max)
        bounded = [i for i, (a, b) in enumerate(zip(lo, hi)) if math.isfinite(a) or math.isfinite(b)]
        self.soft = c.mode == "soft"
        self.n_slack = Ny * len(bounded) if self.soft else 0
        dU = ca.SX.sym("dU", self.n_du + self.n_slack)
        par = ca.SX.sym("p", n + m + Ny * p)
        z0, u_prev, R = par[:n], par[n : n + m], ca.reshape(par[n + m :], p, Ny).T
        q1, q2 = np.asarray(c.q1, dtype=float), np.asarray(c.q2, dtype=float)
        J = 0
        u = u_prev
        z = z0
        g, g_lo, g_hi = [], [], []
        for j in range(Ny):
            if j < Nu:
                du = dU[j * m : (j + 1) * m]
                u = u + du
                J += ca.sum1(q2 * du**2)
                g.append(u)
                g_lo += list(c.u_min)
                g_hi += list(c.u_max)
            z = f(z, u)
            y = ca.vertcat(*[z[i] for i in c.tracked])
            J += ca.sum1(q1 * (R[j, :].T - y) ** 2)
            for k, s in enumerate(bounded):
                val = z[signals[s]]
                if self.soft:
                    eps = dU[self.n_du + j * len(bounded) + k]
                    g += [val - eps, val + eps]
                    g_lo += [-ca.inf, lo[s] if math.isfinite(lo[s]) else -ca.inf]
                    g_hi += [hi[s] if math.isfinite(hi[s]) else ca.inf, ca.inf]
                else:
                    g.append(val)
                    g_lo.append(lo[s])
                    g_hi.append(hi[s])
        if self.soft:
            eps = dU[self.n_du :]
            J += c.soft_l1 * ca.sum1(eps) + 0.5 * c.soft_l2 * ca.sum1(eps**2)
        self.lbg, self.ubg = np.array(g_lo, dtype=float), np.array(g_hi, dtype=float)
        self.lbx = np.concatenate([np.tile(c.du_min, Nu), np.zeros(self.n_slack)])
        self.ubx = np.concatenate([np.tile(c.du_max, Nu), np.full(self.n_slack, np.inf)])
        opts = {
            "ipopt.tol": tol,
            "ipopt.constr_viol_tol": max(tol, 1e-12),
            "ipopt.max_iter": max_iter,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-9,
            "ipopt.warm_start_mult_bound_push": 1e-9,
            "ipopt.mu_init": 1e-4,
            "error_on_fail": False,
            **(extra_options or {}),
        }
        nlp = {"x": dU, "p": par, "f": J, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        self.cost = ca.Function("J", [dU, par], [J])
        self.constraints = ca.Function("g", [dU, par], [ca.vertcat(*g)])
        self.tol = tol

    def params(self, z, u_prev, R) -> np.ndarray:
        return np.concatenate([z, u_prev, np.asarray(R, dtype=float).ravel()])

    def objective(self, du: np.ndarray, z, u_prev, R) -> float:
        """J_NL: the paper's cost of the moves ``du`` on the nonlinear ELM prediction."""
        x = np.zeros(self.n_du + self.n_slack)
        x[: len(du)] = du
        return float(self.cost(x, self.params(z, u_prev, R)))

    def violation(self, du: np.ndarray, z, u_prev, R) -> float:
        """Largest nonlinear constraint violation of ``du`` (hard rows; slacks at zero)."""
        x = np.zeros(self.n_du + self.n_slack)
        x[: len(du)] = du
        gv = np.array(self.constraints(x, self.params(z, u_prev, R))).ravel()
        return float(max(0.0, np.max(self.lbg - gv), np.max(gv - self.ubg)))

    def solve(self, z, u_prev, R, warm_start: WarmStart | None = None, x0: np.ndarray | None = None) -> Solution:
        """One IPOPT solve; ``x0`` overrides the starting point (multistart)."""
        args = {"p": self.params(z, u_prev, R), "lbx": self.lbx, "ubx": self.ubx, "lbg": self.lbg, "ubg": self.ubg}
        if x0 is not None:
            args["x0"] = x0
        elif warm_start is not None and warm_start.x is not None:
            args["x0"] = warm_start.x
            if warm_start.y is not None:
                args["lam_g0"] = warm_start.y
        else:
            args["x0"] = np.zeros(self.n_du + self.n_slack)
        t0 = time.perf_counter()
        try:
            out = self.solver(**args)
        except RuntimeError as exc:  # never through the loop
            return Solution(None, ERROR, solve_time=time.perf_counter() - t0, message=str(exc), solver="nmpc-ipopt")
        dt = time.perf_counter() - t0
        st = self.solver.stats()
        text = str(st.get("return_status", ""))
        status = IPOPT_STATUS.get(text, ERROR)
        x = np.array(out["x"]).ravel()
        return Solution(
            x if np.all(np.isfinite(x)) else None,
            status,
            iterations=int(st.get("iter_count", 0)),
            solve_time=dt,
            y=np.array(out["lam_g"]).ravel(),
            objective=float(out["f"]),
            message="" if status == SOLVED else text,
            solver="nmpc-ipopt",
            extras={"return_status": text},
        )

    def shift(self, x: np.ndarray) -> np.ndarray:
        """Moves shifted one stage (last move zero), slacks kept."""
        m = self.model.n_inputs_
        out = np.zeros_like(x)
        out[: self.n_du - m] = x[m : self.n_du]
        out[self.n_du :] = x[self.n_du :]
        return out


def multistart(problem: NMPCProblem, z, u_prev, R, n_starts: int = 8, seed: int = 0) -> dict:
    """Solve from ``n_starts`` random points in the increment box; did any beat the zero start?"""
    rng = np.random.default_rng(seed)
    base = problem.solve(z, u_prev, R)
    best = base.objective if base.status == SOLVED else math.inf
    better = 0
    for _ in range(n_starts):
        x0 = np.concatenate([rng.uniform(problem.lbx[: problem.n_du], problem.ubx[: problem.n_du]), np.zeros(problem.n_slack)])
        s = problem.solve(z, u_prev, R, x0=x0)
        if s.status == SOLVED and s.objective < best - 1e-8 * max(1.0, abs(best)):
            better += 1
            best = s.objective
    return {"base_objective": base.objective, "best_objective": best, "n_better": better, "base_status": base.status}


class NonlinearMPC:
    """NMPC with IPOPT behind the same ``step(z, u_prev, reference) -> (u, info)`` as LinearMPC."""

    def __init__(self, model: ELM, config: MPCConfig | None = None, tol: float = DEFAULT_TOL, warm_start: bool = True,
                 **options) -> None:
        self.model = model
        self.config = config or MPCConfig()
        self.problem = NMPCProblem(model, self.config, tol=tol, **options)
        self.soft_problem = self.problem if self.config.mode == "soft" else NMPCProblem(
            model, self.config.replace(mode="soft"), tol=tol, **options)
        self.use_warm_start = warm_start
        self.u_min = np.asarray(self.config.u_min, dtype=float)
        self.u_max = np.asarray(self.config.u_max, dtype=float)
        self.solver_name = "nmpc-ipopt"
        self.reset()

    def reset(self) -> None:
        self._warm: WarmStart | None = None
        self.counters = {"cycles": 0, "fallback_soft": 0, "fallback_hold": 0, "bound_clips": 0, "inexact": 0}

    def step(self, z: np.ndarray, u_prev: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, dict]:
        """One cycle of NMPC (same contract and fallback policy as LinearMPC.step)."""
        t0 = time.perf_counter_ns()
        c = self.config
        z = np.asarray(z, dtype=float)
        u_prev = np.asarray(u_prev, dtype=float)
        r = np.broadcast_to(np.asarray(reference, dtype=float), (c.n_y, len(c.tracked)))
        if z.shape != (self.model.n_outputs_,) or not np.all(np.isfinite(z)):
            raise ShapeError(f"z must be finite with shape ({self.model.n_outputs_},)")
        if u_prev.shape != self.u_min.shape or np.any(u_prev < self.u_min - 1e-9) or np.any(u_prev > self.u_max + 1e-9):
            raise InputRangeError(f"u_prev = {u_prev.tolist()} must be inside [{list(c.u_min)}, {list(c.u_max)}]")
        sol = self.problem.solve(z, u_prev, r, self._warm if self.use_warm_start else None)
        fallback, used = None, sol
        if sol.status not in (SOLVED, MAX_ITER) or sol.x is None:
            if c.mode == "hard":
                soft = self.soft_problem.solve(z, u_prev, r)
                if soft.status in (SOLVED, MAX_ITER) and soft.x is not None:
                    fallback, used = "soft", soft
            if fallback is None:
                fallback = "hold"
        m = len(u_prev)
        du = np.zeros(m) if fallback == "hold" else used.x[:m]
        if used is sol and fallback is None:
            self._warm = WarmStart(self.problem.shift(sol.x), sol.y)
        else:
            self._warm = None
        u_raw = u_prev + du
        u = np.clip(u_raw, self.u_min, self.u_max)
        clip = float(np.max(np.abs(u - u_raw)))
        self.counters["cycles"] += 1
        if clip > 1e-9:
            self.counters["bound_clips"] += 1
        if fallback:
            self.counters[f"fallback_{fallback}"] += 1
        t1 = time.perf_counter_ns()
        return u, {
            "status": sol.status, "message": sol.message, "fallback": fallback, "iterations": sol.iterations,
            "du": du, "du_full": None if used.x is None else used.x[: self.problem.n_du], "u_raw": u_raw,
            "bound_clip": clip, "objective": sol.objective, "primal_residual": float("nan"),
            "duality_gap": float("nan"), "t_linearize_us": 0.0, "t_build_us": 0.0,
            "t_solve_us": sol.solve_time * 1e6, "t_step_us": (t1 - t0) / 1e3,
        }
