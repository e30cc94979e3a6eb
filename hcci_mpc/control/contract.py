"""The one controller contract: ``controller.step(z, u_prev, reference) -> (u, info)``.

Every controller (linear MPC, NMPC, and any later one) derives from :class:`Controller`
and supplies only how it solves its problem at one state (:meth:`Controller._solve`, for
the primary and for the soft-constrained problem) and how a solution becomes next cycle's
warm start. The base does everything else the same way for all of them:

* input validation, fast path first; a bad input raises an error naming the field and its
  allowed range, and changes nothing (counters and warm starts are kept);
* verification, never trust: a ``solved``, ``max_iterations`` or ``inaccurate`` solution is
  a candidate only; it is applied if its moves satisfy the problem it came from (the QP's rows,
  or the NLP's constraints) and the hard increment and input bounds over the whole horizon, to
  the solver's stated feasibility tolerance (``Solution.primal_tol``) plus 1e-9 of the bounds'
  size. A candidate that fails is ``rejected`` (counted) and treated as a failure;
* the failure policy: a verified ``max_iterations``/``inaccurate`` solution is applied and
  counted as ``inexact``; a failed or rejected solve in hard mode re-solves the
  soft-constrained problem of the same cycle (``fallback_soft``); if that fails too, or in
  soft mode, the previous input is held (``fallback_hold``);
* the applied first move is clipped into the hard increment and input bounds (what remains
  after verification is round-off) and any clip is counted (``bound_clips``), never silent;
* timing: ``t_solve_us`` is measured around the solver call from outside; a step longer than
  the cycle budget (``budget_ms``, default 48 ms) is counted as an ``overrun``. Solvers that can
  be told to stop at a time limit get it from their session factory
  (``Backend.session_factory(budget_s=...)``);
* warm starts: after an applied primary solution, the next primary solve starts from it
  (shifted); after a soft fallback the soft problem's next solve starts from the soft
  solution and the primary starts cold; after a hold both start cold;
* the info dict: the same keys and timings [us] for every controller.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from hcci_mpc.constants import CYCLE_BUDGET_MS
from hcci_mpc.control.estimation import ACCEPTED as MEASURED
from hcci_mpc.control.estimation import IMPLAUSIBLE, GateRule, OutputDisturbanceObserver
from hcci_mpc.exceptions import InputRangeError, ShapeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.assembly import NUMPY, hard_violation
from hcci_mpc.problem.config import HardBounds, MPCConfig
from hcci_mpc.qp import ERROR, INACCURATE, MAX_ITER, QP, SOLVED, Solution, SolverSession, WarmStart

#: Statuses whose solution is applied.
ACCEPTED = (SOLVED, MAX_ITER, INACCURATE)
#: Statuses applied although the solver did not reach its tolerance (counted as inexact).
INEXACT = (MAX_ITER, INACCURATE)
COUNTERS = (
    "cycles",
    "fallback_soft",
    "fallback_hold",
    "bound_clips",
    "inexact",
    "rejected",
    "overruns",
    "measurement_rejected",
    "audit_failed",
)
ROUND_OFF = 1e-9  # relative slack of the verification beyond the solver's stated tolerance
SOLVE_SHARE = 0.40  # of the cycle budget, for each of the (at most two) solves of a cycle


def solve_budget_s(budget_ms: float = CYCLE_BUDGET_MS) -> float:
    """The time limit [s] of one solve, so that a solve and its soft re-solve fit in the cycle budget."""
    return SOLVE_SHARE * budget_ms / 1e3


SessionFactory = Callable[[], SolverSession]
#: The keyword settings every controller takes (its constructor passes them to the contract).
SETTINGS = ("warm_start", "keep_qp", "report_active", "budget_ms")
T = TypeVar("T")


@dataclass(slots=True)
class Attempt:
    """One solve of a controller's problem at one state."""

    solution: Solution
    qp: QP | None = None  # the QP solved (linear controllers); None for an NLP
    timings_us: dict[str, float] = field(default_factory=dict)  # t_linearize_us, t_build_us, t_solve_us
    violation: float = float("nan")  # largest violation of the problem's rows and the hard bounds
    verified: bool = False  # a candidate status and its violation within tolerance
    soft: bool = False  # the soft-constrained problem's solution (recorded by the policy, never inferred)

    @property
    def candidate(self) -> bool:
        x = self.solution.x
        return self.solution.status in ACCEPTED and x is not None and bool(np.all(np.isfinite(x)))


class InputCheck:
    """Validates one cycle's (z, u_prev, reference) against the configuration, fast path first."""

    def __init__(self, config: MPCConfig, n_states: int) -> None:
        self.config = config
        self.u_min = np.asarray(config.u_min, dtype=float)
        self.u_max = np.asarray(config.u_max, dtype=float)
        self.y_min = np.asarray(config.y_min, dtype=float)
        self.y_max = np.asarray(config.y_max, dtype=float)
        self.bounds = HardBounds.of(config)  # the input box here, the hard rows for the controller's verification
        self._u_lo, self._u_hi = self.bounds.u_lo, self.bounds.u_hi
        p = len(config.tracked)
        self.z_shape, self.u_shape = (n_states,), (len(config.u_min),)
        self.r_row_shape, self.r_shape = (p,), (config.n_y, p)

    def __call__(self, z: Any, u_prev: Any, reference: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = np.asarray(z, dtype=float)
        u_prev = np.asarray(u_prev, dtype=float)
        r = np.asarray(reference, dtype=float)
        if r.shape == self.r_row_shape:
            r = np.broadcast_to(r, self.r_shape)
        if (
            z.shape == self.z_shape
            and u_prev.shape == self.u_shape
            and r.shape == self.r_shape
            and math.isfinite(z.sum())
            and (u_prev >= self._u_lo).all()
            and (u_prev <= self._u_hi).all()
            and (r >= self.y_min).all()
            and (r <= self.y_max).all()
        ):
            return z, u_prev, r
        self._explain(z, u_prev, r)
        raise AssertionError("unreachable")  # pragma: no cover

    def _explain(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> None:
        c = self.config
        if z.shape != self.z_shape:
            raise ShapeError(f"z must have shape {self.z_shape}, got {z.shape}")
        if not np.isfinite(z).all():
            raise InputRangeError("z (the measurement) contains NaN or inf")
        if u_prev.shape != self.u_shape:
            raise ShapeError(f"u_prev must have shape {self.u_shape}, got {u_prev.shape}")
        if r.shape != self.r_shape:
            raise ShapeError(f"reference must have shape {self.r_row_shape} or {self.r_shape}, got {r.shape}")
        if not ((u_prev >= self._u_lo).all() and (u_prev <= self._u_hi).all()):
            raise InputRangeError(
                f"u_prev = {u_prev.tolist()} must be finite and inside the actuator box [{list(c.u_min)}, {list(c.u_max)}]"
            )
        raise InputRangeError(
            f"reference must be finite and inside the output bounds {c.tracked_names} in "
            f"[{list(c.y_min)}, {list(c.y_max)}], got {np.asarray(r)[0].tolist()}"
        )


class Controller:
    """Base of every controller: the shared policy around a problem-specific ``_solve``.

    ``ran_as`` says what executes its problem (``numpy``; ``generated C`` for the compiled controllers; a numpy
    twin standing in for a compiled controller says so and why): the bench and ``closed-loop`` report it.

    A subclass sets its own fields, then calls ``super().__init__``, which builds the observer, calls
    :meth:`_setup` (the subclass builds its (primary, soft) problem pair there, with :meth:`pair`) and
    :meth:`reset`. ``solver`` is the factory of the sessions :meth:`reset` makes: ``self.sessions[soft]``.
    """

    ran_as = "numpy"

    def __init__(
        self,
        model: ELM,
        config: MPCConfig,
        solver: Callable[..., Any] | None = None,
        *,
        warm_start: bool = True,
        keep_qp: bool = False,
        report_active: bool = False,
        budget_ms: float = CYCLE_BUDGET_MS,
    ) -> None:
        self.model, self.config, self.session_factory = model, config, solver
        self.check = InputCheck(config, model.n_outputs_)
        self.u_min, self.u_max = self.check.u_min, self.check.u_max
        self.budget_us = 1e3 * budget_ms
        nu, m = config.n_u, len(config.u_min)
        self.n_du = nu * m
        self._du_min, self._du_max = np.asarray(config.du_min, float), np.asarray(config.du_max, float)
        self._slack = ROUND_OFF * max(1.0, float(np.max(np.abs(np.concatenate([self.u_min, self.u_max])))))
        # hard bounds over the horizon, as rows of one check: [dU; u_prev + H dU] within [lo, hi]
        self.use_warm_start = warm_start
        self.keep_qp = keep_qp
        self.report_active = report_active
        self.counters: dict[str, int] = {}
        self._warm: dict[bool, WarmStart | None] = {False: None, True: None}  # keyed by "soft"
        self.gate = GateRule.of(model, config)  # the measurement gate (hcci_mpc.control.estimation)
        self.observer: OutputDisturbanceObserver | None = None
        if config.disturbance == "output":  # offset-free prediction (hcci_mpc.control.estimation)
            gains = (config.observer_state_gain, config.observer_disturbance_gain)
            self.observer = OutputDisturbanceObserver(model, *gains, self.gate)
        self._x_last = np.zeros(model.n_outputs_)  # without an observer: the state last built at (the gate's fallback)
        self._x_known = False
        self.verdict = MEASURED  # this cycle's verdict of the gate
        self._d2: np.ndarray | None = None  # this cycle's output-disturbance estimate (offset-free prediction)
        self._margin: np.ndarray | None = None  # this cycle's back-off of the bounds
        self._setup()
        self.reset()

    def pair(self, make: Callable[[MPCConfig], T]) -> dict[bool, T]:
        """The (primary, soft) pair ``{False: make(config), True: make(soft config)}``; one object in soft mode."""
        return self.config.pair(make)

    # ------------------------------------------------------------ hooks
    def _setup(self) -> None:
        """Build what the controller solves (its problem pair); called once by the constructor."""

    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool, warm: WarmStart | None) -> Attempt:
        """Solve the primary (``soft=False``) or soft-constrained problem at this state."""
        raise NotImplementedError

    def _next_warm(self, attempt: Attempt) -> WarmStart:
        """Next cycle's warm start from an applied solution (shifted one stage): the QP's, by default."""
        assert attempt.qp is not None
        warm = attempt.qp.next_warm_start(attempt.solution)
        assert warm is not None  # an applied solution has an x
        return warm

    def _problem_violation(self, attempt: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        """Largest violation of the attempt's own problem (QP rows, or NLP constraints) at its x: the QP's, by default."""
        assert attempt.qp is not None and attempt.solution.x is not None
        return attempt.qp.primal_residual(attempt.solution.x)

    def _reset_sessions(self) -> None:
        """Start new solver sessions and estimators (a new closed loop)."""
        self.sessions = self._new_sessions()

    def _new_sessions(self) -> dict[bool, Any]:
        """One solver session per problem of the pair, from the controller's session factory."""
        factory = self.session_factory
        return {} if factory is None else self.pair(lambda cfg: factory())

    def _fast_step(self, z: Any, u_prev: Any, reference: Any, t0: int) -> tuple[np.ndarray, dict[str, Any]] | None:
        """A controller's own shortcut through a usual cycle, with the same policy and info; None: the shared path."""
        return None

    def _estimate(self, z: np.ndarray, u_prev: np.ndarray) -> np.ndarray | None:
        """The state the problem is built at: the measurement, or with an observer its filtered state x^
        (the problem then predicts x + d^ and backs its state bounds off by kappa innovation spreads). A sample the
        gate rejects is replaced by the model's prediction; None: no plausible sample yet (the step holds)."""
        o = self.observer
        if o is None:
            return self._gate_only(z, u_prev)
        self.verdict = o.update(z, u_prev)
        if o.x is None:
            return None
        self._d2 = o.d
        kappa = self.config.backoff_kappa
        self._margin = kappa * o.innovation_std if kappa > 0 else None
        return o.x

    def _gate_only(self, z: np.ndarray, u_prev: np.ndarray) -> np.ndarray | None:
        """Without an observer: z if plausible, else f(x_last, u(k-1)) from the state last built at."""
        if self.gate.plausible(z):
            self.verdict = MEASURED
            self._remember(z)
            return z
        self.verdict = IMPLAUSIBLE
        if not self._x_known:
            return None
        self._remember(self.model.f(self._x_last, u_prev))
        return self._x_last

    def _remember(self, x: np.ndarray) -> None:
        np.copyto(self._x_last, x)
        self._x_known = True

    # ------------------------------------------------------------ policy
    def reset(self) -> None:
        """Forget warm starts and counters, new solver sessions (a new closed loop)."""
        self._reset_sessions()
        if self.observer is not None:
            self.observer.reset()
        self._x_known = False
        self._warm = {False: None, True: None}
        self.counters = dict.fromkeys(COUNTERS, 0)

    def warm_start(self, soft: bool = False) -> WarmStart | None:
        """The warm start the next primary (or soft) solve will get."""
        return self._warm[soft] if self.use_warm_start else None

    def step(self, z: Any, u_prev: Any, reference: Any) -> tuple[np.ndarray, dict[str, Any]]:
        """One cycle: the input to apply u(k) and an info dict (status, fallback, timings [us], ...)."""
        t0 = time.perf_counter_ns()
        fast = self._fast_step(z, u_prev, reference, t0)
        if fast is not None:
            return fast
        z, u_prev, r = self.check(z, u_prev, reference)
        x_est = self._estimate(z, u_prev)
        if x_est is None:
            return self._hold_unmeasured(u_prev, t0)
        z = x_est
        primary = self._verified(self._guarded_solve(z, u_prev, r, False), z, u_prev, r)
        used, fallback = self._apply_policy(primary, z, u_prev, r)
        m = len(u_prev)
        x = None if used is None else used.solution.x
        du = np.zeros(m) if x is None else x[:m]
        u_raw = u_prev + du
        u = np.clip(u_prev + np.clip(du, self._du_min, self._du_max), self.u_min, self.u_max)
        clip = float(np.max(np.abs(u - u_raw)))
        t_step_us = (time.perf_counter_ns() - t0) / 1e3  # the step: until the move is decided (not its reporting)
        return u, self._finish(primary, used, fallback, u, u_prev, u_raw, clip, t_step_us)

    def _hold_unmeasured(self, u_prev: np.ndarray, t0: int) -> tuple[np.ndarray, dict[str, Any]]:
        """No plausible measurement since the loop started: nothing to build a problem at, the input is held."""
        why = f"no plausible measurement yet (the gate: {self.gate.describe()})"
        primary = Attempt(Solution(None, ERROR, message=why))
        t_step_us = (time.perf_counter_ns() - t0) / 1e3
        return u_prev.copy(), self._finish(primary, None, "hold", u_prev.copy(), u_prev, u_prev, 0.0, t_step_us)

    def _finish(
        self,
        primary: Attempt,
        used: Attempt | None,
        fallback: str | None,
        u: np.ndarray,
        u_prev: np.ndarray,
        u_raw: np.ndarray | None,
        clip: float,
        t_step_us: float,
    ) -> dict[str, Any]:
        """The end of every cycle, whichever path it took (after its timer stopped): the counters and the info dict.
        ``u_raw`` (u(k-1) plus the unclipped first move): None to compute it here from the applied solution."""
        if u_raw is None:
            x = None if used is None else used.solution.x
            u_raw = u_prev if x is None else u_prev + x[: u.shape[0]]
        self._count(primary, used, fallback, clip, t_step_us)
        return self._info(primary, used, fallback, u - u_prev, u_raw, clip, t_step_us)

    def _guarded_solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool) -> Attempt:
        """``_solve``, with any exception of the solver turned into an ``error`` status (never raised)."""
        t0 = time.perf_counter_ns()
        try:
            attempt = self._solve(z, u_prev, r, soft, self.warm_start(soft))
        except Exception as exc:  # a solver failure is a status, never an exception out of the loop
            dt = (time.perf_counter_ns() - t0) / 1e9
            attempt = Attempt(
                Solution(None, ERROR, solve_time=dt, message=f"{type(exc).__name__}: {exc}"), timings_us={"t_solve_us": dt * 1e6}
            )
        attempt.soft = soft
        return attempt

    def _verified(self, attempt: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> Attempt:
        """Check a candidate against its problem and the hard bounds; sets ``violation`` and ``verified``."""
        if not attempt.candidate:
            return attempt
        x = attempt.solution.x
        assert x is not None
        hard = hard_violation(NUMPY, self.check.bounds, x[: self.n_du], u_prev)  # the generated verify's arithmetic too
        attempt.violation = max(hard, self._problem_violation(attempt, z, u_prev, r))
        attempt.verified = bool(attempt.violation <= attempt.solution.primal_tol + self._slack)
        return attempt

    def _apply_policy(self, primary: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> tuple[Attempt | None, str | None]:
        """(the attempt applied or None for a hold, fallback name); updates the warm starts."""
        if primary.verified:
            self._warm[False] = self._next_warm(primary)
            return primary, None
        self._warm[False] = None
        if self.config.mode == "hard":
            soft = self._verified(self._guarded_solve(z, u_prev, r, True), z, u_prev, r)
            if soft.verified:
                self._warm[True] = self._next_warm(soft)
                return soft, "soft"
        self._warm[True] = None
        return None, "hold"

    def _count(self, primary: Attempt, used: Attempt | None, fallback: str | None, clip: float, t_step_us: float) -> None:
        c = self.counters
        c["cycles"] += 1
        if clip > 0:
            c["bound_clips"] += 1
        if fallback:
            c[f"fallback_{fallback}"] += 1
        if used is not None and used.solution.status in INEXACT:
            c["inexact"] += 1
        if not primary.verified and primary.candidate:  # (verified implies a candidate: the cheap test first)
            c["rejected"] += 1
        if t_step_us > self.budget_us:
            c["overruns"] += 1
        if self.verdict != MEASURED:
            c["measurement_rejected"] += 1

    def _info(
        self, primary: Attempt, used: Attempt | None, fallback: str | None, du: np.ndarray, u_raw: np.ndarray, clip: float, t_step_us: float
    ) -> dict[str, Any]:
        sol = primary.solution
        x = None if used is None else used.solution.x
        n_du = self.n_du
        info: dict[str, Any] = {
            "status": sol.status,
            "message": sol.message,
            "fallback": fallback,
            "iterations": sol.iterations,
            "primal_residual": sol.primal_residual,
            "duality_gap": sol.duality_gap,
            "objective": sol.objective,
            "du": du,
            "du_full": None if x is None else x[:n_du],
            "u_raw": u_raw,
            "bound_clip": clip,
            "verified": primary.verified,
            "violation": primary.violation,
            "primal_tol": sol.primal_tol,
            "t_linearize_us": primary.timings_us.get("t_linearize_us", 0.0),
            "t_build_us": primary.timings_us.get("t_build_us", 0.0),
            "t_solve_us": primary.timings_us.get("t_solve_us", sol.solve_time * 1e6),
            "t_inner_us": primary.timings_us.get("t_inner_us", float("nan")),  # a solver's own time of its solve (acados')
            "t_step_us": t_step_us,
            "overrun": t_step_us > self.budget_us,
            "measurement": self.verdict,
        }
        if self.report_active:  # outside the timed region
            info["active"] = used.qp.active(x) if used is not None and used.qp is not None and x is not None else {}
        if self.keep_qp:
            info["qp"] = primary.qp
            info["solution"] = sol
        return info
