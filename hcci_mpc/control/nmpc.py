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
silenced; its return status maps onto the statuses of :mod:`hcci_mpc.qp`.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hcci_mpc.control.contract import Attempt, Controller
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.qp import ERROR, INFEASIBLE, MAX_ITER, SOLVED, Solution, WarmStart

IPOPT_STATUS = {
    "Solve_Succeeded": SOLVED,
    "Solved_To_Acceptable_Level": SOLVED,
    "Infeasible_Problem_Detected": INFEASIBLE,
    "Maximum_Iterations_Exceeded": MAX_ITER,
    "Maximum_CpuTime_Exceeded": MAX_ITER,
    "Maximum_WallTime_Exceeded": MAX_ITER,
}
DEFAULT_TOL = 1e-10


def interruptible(call: Callable[..., Any], args: dict[str, Any]) -> Any:
    """``call(**args)`` of a CasADi solver, with a Ctrl-C during it raised as ``KeyboardInterrupt`` after it returns:
    CasADi's IPOPT catches the interrupt, ends the solve as failed (``NonIpopt_Exception_Thrown``) and swallows it,
    so a loop would hold the input and go on. Only the main thread receives signals (elsewhere: the plain call)."""
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous in (signal.SIG_IGN, None):
        return call(**args)
    seen: list[int] = []

    def note(signum: int, frame: Any) -> None:
        seen.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, note)
    try:
        out = call(**args)
    finally:
        signal.signal(signal.SIGINT, previous)
    if seen:
        raise KeyboardInterrupt
    return out


class NMPCProblem:
    """The NLP of one configuration, built once; ``solve(z, u_prev, R, warm_start)`` per cycle."""

    def __init__(
        self, model: ELM, config: MPCConfig, tol: float = DEFAULT_TOL, max_iter: int = 500, extra_options: dict[str, Any] | None = None
    ) -> None:
        import casadi as ca

        self.model, self.config, self.tol = model, config, tol
        c = config
        n, m, p = model.n_outputs_, model.n_inputs_, len(c.tracked)
        self.n_du = c.n_u * m
        lo = list(c.y_min) + list(c.x_min)
        hi = list(c.y_max) + list(c.x_max)
        self._signals = list(c.tracked) + list(c.constrained_states)
        self._lo, self._hi = lo, hi
        self._bounded = [i for i, (a, b) in enumerate(zip(lo, hi)) if math.isfinite(a) or math.isfinite(b)]
        self.soft = c.mode == "soft"
        self.offset = c.disturbance == "output"  # parameters d (output disturbance) and margin (back-off)
        self.n_slack = c.n_y * len(self._bounded) if self.soft else 0
        dU = ca.SX.sym("dU", self.n_du + self.n_slack)
        par = ca.SX.sym("p", n + m + c.n_y * p + (2 * n if self.offset else 0))
        J, g, g_lo, g_hi = self._cost_and_constraints(ca, dU, par, n, m, p)
        self.lbg, self.ubg = np.array(g_lo, dtype=float), np.array(g_hi, dtype=float)
        self.lbx = np.concatenate([np.tile(c.du_min, c.n_u), np.zeros(self.n_slack)])
        self.ubx = np.concatenate([np.tile(c.du_max, c.n_u), np.full(self.n_slack, np.inf)])
        nlp = {"x": dU, "p": par, "f": J, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, _ipopt_options(tol, max_iter, extra_options))
        self.cost = ca.Function("J", [dU, par], [J])
        self.constraints = ca.Function("g", [dU, par], [ca.vertcat(*g)])

    def _cost_and_constraints(self, ca: Any, dU: Any, par: Any, n: int, m: int, p: int) -> tuple[Any, list, list, list]:
        """The paper's cost over the horizon and the rows g(dU) with their bounds (single shooting)."""
        c = self.config
        f, _ = self.model.to_casadi()
        k = n + m + c.n_y * p
        z, u_prev, R = par[:n], par[n : n + m], ca.reshape(par[n + m : k], p, c.n_y).T
        d, margin = (par[k : k + n], par[k + n : k + 2 * n]) if self.offset else (None, None)
        q1, q2 = np.asarray(c.q1, dtype=float), np.asarray(c.q2, dtype=float)
        J: Any = 0
        u = u_prev
        g: list = []
        g_lo: list[float] = []
        g_hi: list[float] = []
        for j in range(c.n_y):
            if j < c.n_u:
                du = dU[j * m : (j + 1) * m]
                u = u + du
                J += ca.sum1(q2 * du**2)
                g.append(u)
                g_lo += list(c.u_min)
                g_hi += list(c.u_max)
            z = f(z, u)
            zd = z if d is None else z + d  # the predicted output: model state plus the disturbance estimate
            y = ca.vertcat(*[zd[i] for i in c.tracked])
            J += ca.sum1(q1 * (R[j, :].T - y) ** 2)
            self._signal_rows(ca, dU, zd, j, g, g_lo, g_hi, margin)
        if self.soft:
            eps = dU[self.n_du :]
            J += c.soft_l1 * ca.sum1(eps) + 0.5 * c.soft_l2 * ca.sum1(eps**2)
        return J, g, g_lo, g_hi

    def _signal_rows(self, ca: Any, dU: Any, z: Any, j: int, g: list, g_lo: list, g_hi: list, margin: Any = None) -> None:
        """Rows of stage j for the bounded tracked outputs and states (with slacks in soft mode; with a
        back-off ``margin``, upper and lower bound rows tightened by it)."""
        lo, hi, nb = self._lo, self._hi, len(self._bounded)
        for k, s in enumerate(self._bounded):
            val = z[self._signals[s]]
            if margin is not None:
                mg = margin[self._signals[s]]
                eps = dU[self.n_du + j * nb + k] if self.soft else 0
                g += [val + mg - eps, val - mg + eps]
                g_lo += [-ca.inf, lo[s] if math.isfinite(lo[s]) else -ca.inf]
                g_hi += [hi[s] if math.isfinite(hi[s]) else ca.inf, ca.inf]
            elif self.soft:
                eps = dU[self.n_du + j * nb + k]
                g += [val - eps, val + eps]
                g_lo += [-ca.inf, lo[s] if math.isfinite(lo[s]) else -ca.inf]
                g_hi += [hi[s] if math.isfinite(hi[s]) else ca.inf, ca.inf]
            else:
                g.append(val)
                g_lo.append(lo[s])
                g_hi.append(hi[s])

    def params(self, z, u_prev, R, d=None, margin=None) -> np.ndarray:
        """The NLP's parameters; ``d`` and ``margin`` (n,) exist with offset-free prediction only (zeros if None)."""
        base = [z, u_prev, np.asarray(R, dtype=float).ravel()]
        if self.offset:
            n = self.model.n_outputs_
            base += [np.zeros(n) if d is None else d, np.zeros(n) if margin is None else margin]
        return np.concatenate(base)

    def objective(self, du: np.ndarray, z, u_prev, R, d=None, margin=None) -> float:
        """J_NL: the paper's cost of the moves ``du`` on the nonlinear ELM prediction."""
        x = np.zeros(self.n_du + self.n_slack)
        x[: len(du)] = du
        return float(self.cost(x, self.params(z, u_prev, R, d, margin)))

    def violation(self, du: np.ndarray, z, u_prev, R, d=None, margin=None) -> float:
        """Largest nonlinear constraint violation of ``du`` (hard rows; slacks at zero)."""
        x = np.zeros(self.n_du + self.n_slack)
        x[: len(du)] = du
        return self.violation_x(x, z, u_prev, R, d, margin)

    def violation_x(self, x: np.ndarray, z, u_prev, R, d=None, margin=None) -> float:
        """Largest violation of the NLP's rows and variable bounds at the full variable vector ``x``."""
        gv = np.array(self.constraints(x, self.params(z, u_prev, R, d, margin))).ravel()
        return float(max(0.0, np.max(self.lbg - gv), np.max(gv - self.ubg), np.max(self.lbx - x), np.max(x - self.ubx)))

    def solve(
        self,
        z,
        u_prev,
        R,
        warm_start: WarmStart | None = None,
        x0: np.ndarray | None = None,
        d: np.ndarray | None = None,
        margin: np.ndarray | None = None,
    ) -> Solution:
        """One IPOPT solve; ``x0`` overrides the starting point (multistart)."""
        args = {"p": self.params(z, u_prev, R, d, margin), "lbx": self.lbx, "ubx": self.ubx, "lbg": self.lbg, "ubg": self.ubg}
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
            out = interruptible(self.solver, args)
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
            primal_tol=max(1e-8, 10.0 * self.tol),
            iterations=int(st.get("iter_count", 0)),
            solve_time=dt,
            y=np.array(out["lam_g"]).ravel(),
            objective=float(out["f"]),
            message="" if status == SOLVED else text,
            solver="nmpc-ipopt",
            extras={"return_status": text},
        )

    def next_warm_start(self, sol: Solution) -> WarmStart | None:
        """Next cycle's warm start from a solution: moves shifted one stage, multipliers as they are."""
        return None if sol.x is None else WarmStart(self.shift(sol.x), sol.y)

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


def _ipopt_options(tol: float, max_iter: int, extra: dict[str, Any] | None) -> dict[str, Any]:
    """IPOPT silenced, warm-startable, failures as statuses (``error_on_fail`` off)."""
    return {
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
        **(extra or {}),
    }


class NonlinearMPC(Controller):
    """NMPC with IPOPT behind the shared controller contract (:class:`~hcci_mpc.control.contract.Controller`)."""

    ran_as = "CasADi + IPOPT"

    def __init__(self, model: ELM, config: MPCConfig, tol: float = DEFAULT_TOL, warm_start: bool = True, **options: Any) -> None:
        self.tol, self.options = tol, options
        super().__init__(model, config, warm_start=warm_start)

    def _setup(self) -> None:
        self.problems = self.pair(lambda cfg: NMPCProblem(self.model, cfg, tol=self.tol, **self.options))

    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool, warm: WarmStart | None) -> Attempt:
        t0 = time.perf_counter_ns()
        sol = self.problems[soft].solve(z, u_prev, r, warm, d=self._d2, margin=self._margin)
        return Attempt(sol, None, {"t_solve_us": (time.perf_counter_ns() - t0) / 1e3})

    def _problem_violation(self, attempt: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        x = attempt.solution.x
        assert x is not None
        return self.problems[attempt.soft].violation_x(x, z, u_prev, r, self._d2, self._margin)

    def _next_warm(self, attempt: Attempt) -> WarmStart:
        warm = self.problems[attempt.soft].next_warm_start(attempt.solution)
        assert warm is not None  # an applied solution has an x
        return warm
