"""The paper's linearized MPC as a controller: ``controller.step(z, u_prev, reference)``.

Per cycle: linearize the ELM at the measured z(k) and u(k-1) (the paper linearizes at
the noisy measurement): A, B from the analytic Jacobian, d1 = f(z0, u0) - A z0 - B u0,
d2 = 0 (the output map is a selection); build the condensed QP; solve it with the
chosen solver session (set up once, warm-started from the previous cycle's shifted
solution); apply the first move.

Failure policy (documented, counted in ``controller.counters``):

* ``solved`` and ``max_iterations`` solutions are applied (an embedded solver applies its
  last iterate when its budget runs out; the status says so);
* ``infeasible`` or ``error`` in hard mode: re-solve the soft-constrained QP of the same
  linearization with the same solver ("fallback_soft"); if that fails too, or in soft
  mode, hold the previous input ("fallback_hold");
* an applied input outside the actuator box (a solver's inexactness) is never clipped
  silently: it is clipped to the box and counted ("bound_clips") with its size in info.
"""

from __future__ import annotations

import math
import time

import numpy as np

from hcci_mpc import solvers
from hcci_mpc.solvers.base import ERROR, INFEASIBLE, MAX_ITER, SOLVED, WarmStart

from .condense import QPBuilder
from .elm import ELM
from .exceptions import InputRangeError, ShapeError
from .mpc_config import MPCConfig

ACCEPTED = (SOLVED, MAX_ITER)


class LinearMPC:
    """Linearized (LTI-per-cycle) MPC of the paper on an ELM model."""

    def __init__(
        self,
        model: ELM,
        config: MPCConfig | None = None,
        solver: str = "daqp-direct",
        solver_settings: dict | None = None,
        keep_qp: bool = False,
        warm_start: bool = True,
        report_active: bool = False,
    ) -> None:
        self.model = model
        self.config = config or MPCConfig()
        self.solver_name = solver
        self.backend = solvers.get(solver)
        self.solver_settings = dict(solver_settings or {})
        self.builder = QPBuilder(self.config, n_states=model.n_outputs_)
        self.soft_builder = (
            self.builder if self.config.mode == "soft" else QPBuilder(self.config.replace(mode="soft"), model.n_outputs_)
        )
        self.keep_qp = keep_qp
        self.use_warm_start = warm_start
        self.u_min = np.asarray(self.config.u_min, dtype=float)
        self.u_max = np.asarray(self.config.u_max, dtype=float)
        self.y_min = np.asarray(self.config.y_min, dtype=float)
        self.y_max = np.asarray(self.config.y_max, dtype=float)
        tol = 1e-9 * np.maximum(1.0, np.abs(self.u_max))
        self._u_lo, self._u_hi = self.u_min - tol, self.u_max + tol
        p = len(self.config.tracked)
        self._z_shape, self._u_shape = (model.n_outputs_,), (len(self.config.u_min),)
        self._r_row_shape, self._r_shape = (p,), (self.config.n_y, p)
        self.report_active = report_active
        self.reset()

    def reset(self) -> None:
        """Forget warm starts and counters (new closed loop)."""
        self.session = self.backend.session(**self.solver_settings)
        self.soft_session = (
            self.session if self.config.mode == "soft" else self.backend.session(**self.solver_settings)
        )
        self._warm: WarmStart | None = None
        self._warm_soft: WarmStart | None = None
        self.counters = {"cycles": 0, "fallback_soft": 0, "fallback_hold": 0, "bound_clips": 0, "inexact": 0}

    # ---------------------------------------------------------------- checks
    def _check(self, z, u_prev, reference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validate one cycle's inputs (fast path first; a failure names the field and range)."""
        c = self.config
        z = np.asarray(z, dtype=float)
        u_prev = np.asarray(u_prev, dtype=float)
        r = np.asarray(reference, dtype=float)
        if r.shape == self._r_row_shape:
            r = np.broadcast_to(r, self._r_shape)
        if (
            z.shape == self._z_shape
            and u_prev.shape == self._u_shape
            and r.shape == self._r_shape
            and math.isfinite(z.sum())
            and (u_prev >= self._u_lo).all()
            and (u_prev <= self._u_hi).all()
            and (r >= self.y_min).all()
            and (r <= self.y_max).all()
        ):
            return z, u_prev, r
        if z.shape != self._z_shape:
            raise ShapeError(f"z must have shape {self._z_shape}, got {z.shape}")
        if not np.isfinite(z).all():
            raise InputRangeError("z (the measurement) contains NaN or inf")
        if u_prev.shape != self._u_shape:
            raise ShapeError(f"u_prev must have shape {self._u_shape}, got {u_prev.shape}")
        if r.shape != self._r_shape:
            raise ShapeError(f"reference must have shape {self._r_row_shape} or {self._r_shape}, got {r.shape}")
        if not ((u_prev >= self._u_lo).all() and (u_prev <= self._u_hi).all()):
            raise InputRangeError(
                f"u_prev = {u_prev.tolist()} must be finite and inside the actuator box "
                f"[{list(c.u_min)}, {list(c.u_max)}]"
            )
        raise InputRangeError(
            f"reference must be finite and inside the output bounds {c.tracked_names} in "
            f"[{list(c.y_min)}, {list(c.y_max)}], got {np.asarray(r)[0].tolist()}"
        )

    # ------------------------------------------------------------------ step
    def step(self, z: np.ndarray, u_prev: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, dict]:
        """One cycle: returns the input to apply u(k) and an info dict (status, timings, ...)."""
        t0 = time.perf_counter_ns()
        z, u_prev, r = self._check(z, u_prev, reference)
        f0, A, B = self.model.linearize(z, u_prev)
        d1 = f0 - A @ z - B @ u_prev
        t1 = time.perf_counter_ns()
        qp = self.builder.build(A, B, d1, z, u_prev, r)
        t2 = time.perf_counter_ns()
        sol = self.session.solve(qp, self._warm if self.use_warm_start else None)
        fallback = None
        used_qp, used = qp, sol
        if sol.status not in ACCEPTED or sol.x is None:
            if self.config.mode == "hard":
                soft_qp = self.soft_builder.build(A, B, d1, z, u_prev, r)
                soft = self.soft_session.solve(soft_qp, self._warm_soft if self.use_warm_start else None)
                if soft.status in ACCEPTED and soft.x is not None:
                    fallback, used_qp, used = "soft", soft_qp, soft
                    self._warm_soft = WarmStart(soft_qp.shift_primal(soft.x), None if soft.y is None else soft_qp.shift_duals(soft.y))
            if fallback is None:
                fallback = "hold"
        if fallback == "hold":
            du = np.zeros(len(u_prev))
            self._warm = None
        else:
            du = used.x[: len(u_prev)]
            if used is sol:
                self._warm = WarmStart(qp.shift_primal(sol.x), None if sol.y is None else qp.shift_duals(sol.y))
        u_raw = u_prev + du
        u = np.clip(u_raw, self.u_min, self.u_max)
        clip = float(np.max(np.abs(u - u_raw)))
        self.counters["cycles"] += 1
        if clip > 0:
            self.counters["bound_clips"] += 1
        if fallback:
            self.counters[f"fallback_{fallback}"] += 1
        if used.status == MAX_ITER and fallback != "hold":
            self.counters["inexact"] += 1
        t3 = time.perf_counter_ns()
        info = {
            "status": sol.status,
            "message": sol.message,
            "fallback": fallback,
            "iterations": sol.iterations,
            "primal_residual": sol.primal_residual,
            "duality_gap": sol.duality_gap,
            "objective": sol.objective,
            "du": du,
            "u_raw": u_raw,
            "bound_clip": clip,
            "t_linearize_us": (t1 - t0) / 1e3,
            "t_build_us": (t2 - t1) / 1e3,
            "t_solve_us": sol.solve_time * 1e6,
            "t_step_us": (t3 - t0) / 1e3,
        }
        if self.report_active:  # outside the timed region
            info["active"] = used_qp.active(used.x) if used.x is not None and fallback != "hold" else {}
        if self.keep_qp:
            info["qp"] = qp
            info["solution"] = sol
        return u, info


__all__ = ["LinearMPC", "ACCEPTED", "SOLVED", "MAX_ITER", "INFEASIBLE", "ERROR"]
