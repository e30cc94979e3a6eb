"""Gauss-Newton SQP on the ELM, behind the shared controller contract.

:class:`SQPController`: the RTI's QP (:mod:`hcci_mpc.problem.trajectory`) iterated to convergence at one cycle,
with an l1 exact-penalty merit function and an Armijo backtracking line search. Stopping rule: the step is
below 1e-9 (relative, 2-norm) or, after a full step, J_NL's predicted change along it is below 1e-10 of J_NL,
with the nonlinear rows satisfied to 1e-8 (:class:`SQPOptions`); otherwise ``max_iterations`` after
``max_iter`` QPs. A fixed point of the iteration is a KKT point of the NLP of :mod:`hcci_mpc.control.nmpc`
(the Gauss-Newton QP's gradient is the NLP's), so it is a second, independent nonlinear reference next to
IPOPT. The loop (:func:`sqp`) runs on an evaluator: numpy here, generated C in :mod:`hcci_mpc.control.compiled`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from hcci_mpc.control.contract import SETTINGS, Attempt, Controller
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.assembly import NUMPY, nonlinear_cost_rows
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.problem.trajectory import TrajectoryQP
from hcci_mpc.qp import ERROR, MAX_ITER, QP, SOLVED, Solution, WarmStart

ROUND_OFF = 1e-13  # relative size below which a merit decrease is not measurable


class NonlinearRows:
    """The NLP's cost J_NL and bound rows at a variable vector, by simulating the ELM (numpy)."""

    def __init__(self, traj: TrajectoryQP, soft: bool) -> None:
        self.traj = traj
        self.builder = traj.builders[soft]

    def signals(self, x0: np.ndarray, u_prev: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The predicted signals (Ny ns,) of the moves in ``x``, simulated with the nonlinear model."""
        U = self.traj.inputs(u_prev, x)
        sig, z, out = self.traj.signal_index, x0, []
        for j in range(U.shape[0]):
            z = self.traj.model.linearize(z, U[j])[0]
            out.append(z[sig])
        return np.concatenate(out)

    def evaluate(
        self, x0: np.ndarray, u_prev: np.ndarray, R: np.ndarray, x: np.ndarray, d2: np.ndarray | None, margin: np.ndarray | None
    ) -> tuple[float, np.ndarray]:
        """(J_NL, the row values g(x) that must be <= 0): :func:`hcci_mpc.problem.assembly.nonlinear_cost_rows`."""
        J, g = nonlinear_cost_rows(NUMPY, self.builder, self.signals(x0, u_prev, x), R, x, d2, margin)
        return float(J), g


class SQPController(Controller):
    """Gauss-Newton SQP to convergence at every cycle (merit line search; see the module docstring).

    The loop (:func:`sqp`) runs on an evaluator (:class:`SQPEvaluator`) made by :meth:`_evaluator`: numpy here,
    generated C in :class:`hcci_mpc.control.compiled.CompiledSQP`."""

    def __init__(self, model: ELM, config: MPCConfig, solver: Any, **settings: Any) -> None:
        """``settings``: the contract's (:data:`~hcci_mpc.control.contract.SETTINGS`), the rest :class:`SQPOptions`."""
        self.options = sqp_options(**{k: v for k, v in settings.items() if k not in SETTINGS})
        self.watch = ReferenceWatch(self.options)
        self.cycle_options = self.options
        super().__init__(model, config, solver, **{k: v for k, v in settings.items() if k in SETTINGS})

    def _setup(self) -> None:
        self.traj = TrajectoryQP(self.model, self.config)
        self.rows = self.pair(lambda cfg: NonlinearRows(self.traj, cfg.mode == "soft"))

    def _reset_sessions(self) -> None:
        super()._reset_sessions()
        self.watch.reset()
        self.cycle_options = self.options

    def step(self, z: Any, u_prev: Any, reference: Any) -> tuple[np.ndarray, dict[str, Any]]:
        self.cycle_options = self.watch.for_cycle(reference)
        return super().step(z, u_prev, reference)

    def _evaluator(self, soft: bool, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> SQPEvaluator:
        return NumpySQPEvaluator(self.traj, self.rows[soft], self.sessions[soft], z, u_prev, r, self._d2, self._margin, soft)

    def _start(self, n: int, warm: WarmStart | None) -> np.ndarray:
        """The SQP's first point: the warm start's moves, or zero."""
        return np.zeros(n) if warm is None or warm.x is None or warm.x.shape != (n,) else warm.x

    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool, warm: WarmStart | None) -> Attempt:
        t0 = time.perf_counter_ns()
        x = self._start(self.traj.builders[soft].n_vars, warm)
        ev = self._evaluator(soft, z, u_prev, r)
        sol, qp = sqp(ev, x, None if warm is None else warm.y, self.cycle_options)
        sol.solve_time = (time.perf_counter_ns() - t0) / 1e9
        self._last_eval = ev
        return Attempt(sol, self._kept_qp(soft, qp), {"t_solve_us": sol.solve_time * 1e6})

    def _kept_qp(self, soft: bool, qp: QP | None) -> QP | None:
        """The QP the attempt carries (its last one)."""
        return qp

    def _problem_violation(self, attempt: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        x = attempt.solution.x
        assert x is not None
        g = self._last_eval.rows_at(x)
        return float(max(0.0, g.max())) if g.size else 0.0


class SQPEvaluator(Protocol):
    """What the SQP loop needs at one cycle: ``trial(x)`` builds the QP along the rollout of ``x`` and returns
    (J_NL, sum of the violations max(g, 0), max(g)) of the nonlinear rows g(x) <= 0 there; ``solve(warm_y)``
    solves the QP of the last trial point and
    returns (its solution, its gradient P x + q at that point, which is J_NL's, the QP if one was built)."""

    def trial(self, x: np.ndarray) -> tuple[float, float, float]: ...

    def solve(self, warm_y: np.ndarray | None) -> tuple[Solution, np.ndarray, QP | None]: ...

    def rows_at(self, x: np.ndarray) -> np.ndarray:
        """The nonlinear rows g(x) (<= 0 when met) at the point the SQP returned."""
        ...


class NumpySQPEvaluator:
    """The SQP's QPs and nonlinear evaluations in numpy, solved by a QP session."""

    def __init__(
        self,
        traj: TrajectoryQP,
        rows: NonlinearRows,
        session: Any,
        x0: np.ndarray,
        u_prev: np.ndarray,
        R: np.ndarray,
        d2: np.ndarray | None,
        margin: np.ndarray | None,
        soft: bool,
    ) -> None:
        self.traj, self.rows, self.session, self.soft = traj, rows, session, soft
        self.x0, self.u_prev, self.R, self.d2, self.margin = x0, u_prev, R, d2, margin

    def trial(self, x: np.ndarray) -> tuple[float, float, float]:
        self.x = x
        J, g = self.rows.evaluate(self.x0, self.u_prev, self.R, x, self.d2, self.margin)
        return J, float(np.maximum(g, 0.0).sum()), float(g.max(initial=0.0))

    def solve(self, warm_y: np.ndarray | None) -> tuple[Solution, np.ndarray, QP | None]:
        lin = self.traj.linearize(self.x0, self.traj.inputs(self.u_prev, self.x), self.u_prev)
        qp = self.traj.qp(lin, self.x0, self.u_prev, self.R, self.d2, self.margin, self.soft)
        return self.session.solve(qp, WarmStart(None, warm_y)), qp.P @ self.x + qp.q, qp

    def rows_at(self, x: np.ndarray) -> np.ndarray:
        return self.rows.evaluate(self.x0, self.u_prev, self.R, x, self.d2, self.margin)[1]


@dataclass(frozen=True)
class SQPOptions:
    """Stopping rule of the SQP: converged when the step is small (|p|_2^2 <= step_tol^2 (1 + |x|_2^2)) or, after
    a full step, the predicted change of J_NL along it is (``decrease_tol``, relative to J), with the nonlinear
    rows met to ``violation_tol``; at most ``max_iter`` QPs."""

    max_iter: int = 30
    step_tol: float = 1e-9
    decrease_tol: float = 1e-10
    violation_tol: float = 1e-8
    change_max_iter: int | None = None  # QPs allowed when the reference window changed (None: max_iter always)

    def converged(self, p: np.ndarray, x: np.ndarray, t: float, slope: float, J: float, g_max: float) -> bool:
        if g_max > self.violation_tol:
            return False
        if t == 1.0 and abs(slope) <= self.decrease_tol * max(abs(J), 1e-12):
            return True
        return bool(p @ p <= self.step_tol**2 * (1.0 + float(x @ x)))  # |p|_2 <= step_tol (1 + |x|_2), about


def sqp(
    ev: SQPEvaluator, x: np.ndarray, warm_y: np.ndarray | None, opt: SQPOptions, start: tuple[float, float, float] | None = None
) -> tuple[Solution, QP | None]:
    """Gauss-Newton SQP from ``x``; returns (solution with J_NL as objective, the last QP if built). ``start``:
    ``ev.trial(x)`` if the caller has just made it (its QP is the one the first iteration solves)."""
    mu, qp, qp_sol = 0.0, None, None
    max_iter, violation_tol = opt.max_iter, opt.violation_tol
    J, viol, g_max = ev.trial(x) if start is None else start
    for it in range(1, max_iter + 1):
        qp_sol, grad, qp = ev.solve(warm_y)
        if qp_sol.status != SOLVED or qp_sol.x is None:
            return Solution(
                None,
                qp_sol.status if qp_sol.status != SOLVED else ERROR,
                iterations=it,
                message=f"SQP iteration {it}: QP {qp_sol.status} {qp_sol.message}".strip(),
            ), qp
        p = qp_sol.x - x
        if qp_sol.y is not None:
            mu = max(mu, 1.1 * float(qp_sol.y.max(initial=0.0)) + 1e-6)
        slope = float(grad @ p)
        t, J, viol, g_max, x = _line_search(ev, x, p, J, viol, slope, mu)
        warm_y = qp_sol.y
        if opt.converged(p, x, t, slope, J, g_max):
            return _sqp_solution(x, SOLVED, it, J, qp_sol, violation_tol), qp
    assert qp_sol is not None
    return _sqp_solution(x, MAX_ITER, max_iter, J, qp_sol, violation_tol, "SQP iteration limit"), qp


class ReferenceWatch:
    """The SQPOptions of each cycle: ``change_max_iter`` QPs on a cycle whose reference window differs from the
    previous cycle's, else ``max_iter`` (with max_iter = 1: one QP per cycle, as RTI, and more on a new setpoint)."""

    def __init__(self, opt: SQPOptions) -> None:
        self.steady = opt
        self.changed = opt if opt.change_max_iter is None else replace(opt, max_iter=opt.change_max_iter)
        self.last: np.ndarray | None = None

    def reset(self) -> None:
        self.last = None

    def for_cycle(self, reference: Any) -> SQPOptions:
        if self.changed is self.steady:  # no reference-aware budget: nothing to watch
            return self.steady
        r = np.asarray(reference, dtype=float)
        changed = self.last is None or self.last.shape != r.shape or not np.array_equal(self.last, r)
        self.last = r.copy()
        return self.changed if changed else self.steady


def sqp_options(**options: Any) -> SQPOptions:
    """SQPOptions from keyword arguments; unknown names or values out of range are a clear error."""
    try:
        opt = SQPOptions(**options)
    except TypeError as exc:
        raise InputRangeError(
            f"unknown SQP option in {sorted(options)}; known: max_iter, step_tol, decrease_tol, violation_tol, change_max_iter"
        ) from exc
    for name in ("max_iter", "change_max_iter"):
        v = getattr(opt, name)
        if not (v is None and name == "change_max_iter") and not (isinstance(v, int) and v >= 1):
            raise InputRangeError(f"SQP {name} must be an integer >= 1, got {v!r}")
    for name in ("step_tol", "decrease_tol", "violation_tol"):
        if not getattr(opt, name) > 0:
            raise InputRangeError(f"SQP {name} must be > 0, got {getattr(opt, name)!r}")
    return opt


def _line_search(
    ev: SQPEvaluator, x: np.ndarray, p: np.ndarray, J: float, viol: float, slope_J: float, mu: float
) -> tuple[float, float, float, float, np.ndarray]:
    """Armijo backtracking on phi = J + mu |g+|_1 along p; returns (t, J, viol, max g, x) at the accepted point."""
    phi, slope = J + mu * viol, slope_J - mu * viol  # directional derivative of phi (the linearized rows hold)
    t = 1.0
    while True:
        x_t = x + p if t == 1.0 else x + t * p
        J_t, viol_t, g_max = ev.trial(x_t)
        # accepted on sufficient decrease, or when no decrease is measurable above round-off
        if J_t + mu * viol_t <= phi + 1e-4 * t * min(slope, 0.0) or -slope <= ROUND_OFF * max(1.0, abs(phi)) or t < 1e-6:
            return t, J_t, viol_t, g_max, x_t
        t *= 0.5


def _sqp_solution(x: np.ndarray, status: str, it: int, J: float, qp_sol: Solution, violation_tol: float, message: str = "") -> Solution:
    return Solution(
        x,
        status,
        iterations=it,
        y=qp_sol.y,
        objective=J,
        primal_tol=max(violation_tol, qp_sol.primal_tol),
        message=message,
        solver="sqp",
        extras={"qp_iterations": qp_sol.iterations},
    )


__all__ = ["NonlinearRows", "NumpySQPEvaluator", "SQPController", "SQPEvaluator", "SQPOptions", "sqp"]
