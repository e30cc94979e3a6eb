"""The one controller contract: ``controller.step(z, u_prev, reference) -> (u, info)``.

Every controller (linear MPC, NMPC, and any later one) derives from :class:`Controller`
and supplies only how it solves its problem at one state (:meth:`Controller._solve`, for
the primary and for the soft-constrained problem) and how a solution becomes next cycle's
warm start. The base does everything else the same way for all of them:

* input validation, fast path first; a bad input raises an error naming the field and its
  allowed range, and changes nothing (counters and warm starts are kept);
* the failure policy: ``solved``, ``max_iterations`` and ``inaccurate`` solutions are
  applied (an embedded solver applies its last iterate when its budget runs out; the status
  says so, counted as ``inexact``); ``infeasible`` or ``error`` in hard mode re-solve the
  soft-constrained problem of the same cycle (``fallback_soft``); if that fails too, or in
  soft mode, the previous input is held (``fallback_hold``);
* an applied input outside the actuator box is clipped to the box and counted
  (``bound_clips``), never silently;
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
from typing import Any

import numpy as np

from .exceptions import InputRangeError, ShapeError
from .mpc_config import MPCConfig
from .qp import INACCURATE, MAX_ITER, QP, SOLVED, Solution, SolverSession, WarmStart

#: Statuses whose solution is applied.
ACCEPTED = (SOLVED, MAX_ITER, INACCURATE)
#: Statuses applied although the solver did not reach its tolerance (counted as inexact).
INEXACT = (MAX_ITER, INACCURATE)
COUNTERS = ("cycles", "fallback_soft", "fallback_hold", "bound_clips", "inexact")

SessionFactory = Callable[[], SolverSession]


@dataclass
class Attempt:
    """One solve of a controller's problem at one state."""

    solution: Solution
    qp: QP | None = None  # the QP solved (linear controllers); None for an NLP
    timings_us: dict[str, float] = field(default_factory=dict)  # t_linearize_us, t_build_us

    @property
    def accepted(self) -> bool:
        return self.solution.status in ACCEPTED and self.solution.x is not None


class InputCheck:
    """Validates one cycle's (z, u_prev, reference) against the configuration, fast path first."""

    def __init__(self, config: MPCConfig, n_states: int) -> None:
        self.config = config
        self.u_min = np.asarray(config.u_min, dtype=float)
        self.u_max = np.asarray(config.u_max, dtype=float)
        self.y_min = np.asarray(config.y_min, dtype=float)
        self.y_max = np.asarray(config.y_max, dtype=float)
        tol = 1e-9 * np.maximum(1.0, np.abs(self.u_max))
        self._u_lo, self._u_hi = self.u_min - tol, self.u_max + tol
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
                f"u_prev = {u_prev.tolist()} must be finite and inside the actuator box "
                f"[{list(c.u_min)}, {list(c.u_max)}]"
            )
        raise InputRangeError(
            f"reference must be finite and inside the output bounds {c.tracked_names} in "
            f"[{list(c.y_min)}, {list(c.y_max)}], got {np.asarray(r)[0].tolist()}"
        )


class Controller:
    """Base of every controller: the shared policy around a problem-specific ``_solve``."""

    def __init__(self, config: MPCConfig, n_states: int, *, warm_start: bool = True, keep_qp: bool = False,
                 report_active: bool = False) -> None:
        self.config = config
        self.check = InputCheck(config, n_states)
        self.u_min, self.u_max = self.check.u_min, self.check.u_max
        self.use_warm_start = warm_start
        self.keep_qp = keep_qp
        self.report_active = report_active
        self.counters: dict[str, int] = {}
        self._warm: dict[bool, WarmStart | None] = {False: None, True: None}  # keyed by "soft"

    # ------------------------------------------------------------ hooks
    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool,
               warm: WarmStart | None) -> Attempt:
        """Solve the primary (``soft=False``) or soft-constrained problem at this state."""
        raise NotImplementedError

    def _next_warm(self, attempt: Attempt) -> WarmStart:
        """Next cycle's warm start from an applied solution (shifted one stage)."""
        raise NotImplementedError

    def _reset_sessions(self) -> None:
        """Start new solver sessions (a new closed loop)."""

    # ------------------------------------------------------------ policy
    def reset(self) -> None:
        """Forget warm starts and counters, new solver sessions (a new closed loop)."""
        self._reset_sessions()
        self._warm = {False: None, True: None}
        self.counters = dict.fromkeys(COUNTERS, 0)

    def warm_start(self, soft: bool = False) -> WarmStart | None:
        """The warm start the next primary (or soft) solve will get."""
        return self._warm[soft] if self.use_warm_start else None

    def step(self, z: Any, u_prev: Any, reference: Any) -> tuple[np.ndarray, dict[str, Any]]:
        """One cycle: the input to apply u(k) and an info dict (status, fallback, timings [us], ...)."""
        t0 = time.perf_counter_ns()
        z, u_prev, r = self.check(z, u_prev, reference)
        primary = self._solve(z, u_prev, r, False, self.warm_start(False))
        used, fallback = self._apply_policy(primary, z, u_prev, r)
        m = len(u_prev)
        x = None if used is None else used.solution.x
        du = np.zeros(m) if x is None else x[:m]
        u_raw = u_prev + du
        u = np.clip(u_raw, self.u_min, self.u_max)
        clip = float(np.max(np.abs(u - u_raw)))
        self._count(used, fallback, clip)
        t1 = time.perf_counter_ns()
        info = self._info(primary, used, fallback, du, u_raw, clip, (t1 - t0) / 1e3)
        return u, info

    def _apply_policy(self, primary: Attempt, z: np.ndarray, u_prev: np.ndarray,
                      r: np.ndarray) -> tuple[Attempt | None, str | None]:
        """(the attempt applied or None for a hold, fallback name); updates the warm starts."""
        if primary.accepted:
            self._warm[False] = self._next_warm(primary)
            return primary, None
        self._warm[False] = None
        if self.config.mode == "hard":
            soft = self._solve(z, u_prev, r, True, self.warm_start(True))
            if soft.accepted:
                self._warm[True] = self._next_warm(soft)
                return soft, "soft"
        self._warm[True] = None
        return None, "hold"

    def _count(self, used: Attempt | None, fallback: str | None, clip: float) -> None:
        c = self.counters
        c["cycles"] += 1
        if clip > 0:
            c["bound_clips"] += 1
        if fallback:
            c[f"fallback_{fallback}"] += 1
        if used is not None and used.solution.status in INEXACT:
            c["inexact"] += 1

    def _info(self, primary: Attempt, used: Attempt | None, fallback: str | None, du: np.ndarray,
              u_raw: np.ndarray, clip: float, t_step_us: float) -> dict[str, Any]:
        sol = primary.solution
        x = None if used is None else used.solution.x
        n_du = self.config.n_u * len(du)
        info: dict[str, Any] = {
            "status": sol.status, "message": sol.message, "fallback": fallback, "iterations": sol.iterations,
            "primal_residual": sol.primal_residual, "duality_gap": sol.duality_gap, "objective": sol.objective,
            "du": du, "du_full": None if x is None else x[:n_du], "u_raw": u_raw, "bound_clip": clip,
            "t_linearize_us": primary.timings_us.get("t_linearize_us", 0.0),
            "t_build_us": primary.timings_us.get("t_build_us", 0.0),
            "t_solve_us": sol.solve_time * 1e6, "t_step_us": t_step_us,
        }
        if self.report_active:  # outside the timed region
            info["active"] = used.qp.active(x) if used is not None and used.qp is not None and x is not None else {}
        if self.keep_qp:
            info["qp"] = primary.qp
            info["solution"] = sol
        return info
