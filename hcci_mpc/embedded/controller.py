"""The one-call C step as a controller of the contract: ``step`` is one ctypes call into ``hcci_step``.

Everything the Python contract does per cycle (input check, measurement gate and observer, the QP, DAQP, the
verification against the QP's rows and the hard bounds, the soft re-solve, the hold, the clipped move, the
counters) happens inside the C function (``hcci_step.c``); Python copies the inputs into preallocated buffers,
calls it once, and turns its info struct into the contract's info dict (after the timer stopped). A bad input is
refused by C (a status, nothing changed) and then explained by the contract's input check (the same error as
every controller). Its twin is :class:`~hcci_mpc.control.compiled.CompiledLinearMPC` with DAQP.
"""

from __future__ import annotations

import ctypes
import time
from typing import Any

import numpy as np

from hcci_mpc.control.contract import COUNTERS, Controller
from hcci_mpc.control.estimation import ACCEPTED, IMPLAUSIBLE, INNOVATION
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.qp import ERROR, INFEASIBLE, MAX_ITER, SOLVED

from .build import PRIMAL_TOL, step_library

STATUSES = (SOLVED, MAX_ITER, INFEASIBLE, ERROR, "bad_input")
FALLBACKS = (None, "soft", "hold")
VERDICTS = (ACCEPTED, IMPLAUSIBLE, INNOVATION)
BAD_INPUT = 4


def _info_struct(n_du: int) -> type[ctypes.Structure]:
    """ctypes layout of ``hcci_info`` (hcci_step.c) for ``n_du`` moves."""
    ints = [(k, ctypes.c_int) for k in ("status", "fallback", "verified", "measurement", "iterations", "soft_iterations")]
    reals = [(k, ctypes.c_double) for k in ("violation", "objective", "primal_residual", "duality_gap", "clip")]
    return type("HcciInfo", (ctypes.Structure,), {"_fields_": [*ints, *reals, ("du", ctypes.c_double * n_du)]})


class EmbeddedLinearMPC(Controller):
    """The paper's linear MPC (and the offset-free observer, the gate, back-off) as one C call per step."""

    ran_as = "one C step (hcci_step.c, generated model code, DAQP from source)"
    KIND = "linear"  # which controller hcci_step.c is built as: linear, rti or sqp (hcci_mpc.embedded.steps)
    SOLVER = "daqp"  # its QP solver (a row of hcci_mpc.embedded.qp_solvers.QP_SOLVERS)

    def __init__(self, model: ELM, config: MPCConfig, solver: Any = None, qp_max_iter: int | None = None, **settings: Any) -> None:
        if qp_max_iter is not None and not (isinstance(qp_max_iter, int) and 1 <= qp_max_iter <= 10**6):
            raise InputRangeError(
                f"qp_max_iter (the QP solver's iteration cap per QP) must be an integer in [1, 1000000], got {qp_max_iter!r}"
            )
        self.qp_max_iter = qp_max_iter  # None: the build's own cap (HCCI_QP_MAX_ITER)
        super().__init__(model, config, None, **settings)

    def _setup(self) -> None:
        self.lib = step_library(self.model, self.config, self.KIND, self.SOLVER)
        h = self.lib.handle
        self._step_fn = h.hcci_step
        self._step_fn.restype = ctypes.c_int
        self._step_fn.argtypes = [ctypes.c_void_p] * 6
        h.hcci_workspace_size.restype = ctypes.c_size_t
        h.hcci_counter.restype = ctypes.c_long
        h.hcci_counter.argtypes = [ctypes.c_void_p, ctypes.c_int]
        self._ws = ctypes.create_string_buffer(int(h.hcci_workspace_size()))
        c, m = self.config, len(self.config.u_min)
        self._z, self._u_prev, self._r, self._u = (
            np.zeros(self.model.n_outputs_),
            np.zeros(m),
            np.zeros(c.n_y * len(c.tracked)),
            np.zeros(m),
        )
        self._info_c = _info_struct(self.n_du)()
        self._ptrs = [ctypes.addressof(self._ws), *(a.ctypes.data for a in (self._z, self._u_prev, self._r, self._u))]
        self._ptrs.append(ctypes.addressof(self._info_c))
        self._shapes = (self._z.shape, self._u_prev.shape, (c.n_y, len(c.tracked)))
        self._overruns = 0

    def reset(self) -> None:
        """A new closed loop: the workspace zeroed in C (counters, warm starts, estimator), the QP cap set."""
        self.lib.handle.hcci_init(self._ws)
        self._overruns = 0
        if self.qp_max_iter is not None:
            self.lib.handle.hcci_set_qp_budget.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
            if self.lib.handle.hcci_set_qp_budget(self._ws, self.qp_max_iter, 0) != 0:
                raise InputRangeError(f"the C step's QP solver refused the cap qp_max_iter={self.qp_max_iter}")

    @property
    def counters(self) -> dict[str, int]:
        """The C step's counters (and the overruns timed here)."""
        out = {k: int(self.lib.handle.hcci_counter(self._ws, i)) for i, k in enumerate(COUNTERS)}
        out["overruns"] = self._overruns
        return out

    @counters.setter
    def counters(self, value: dict[str, int]) -> None:  # the base constructor's assignment; the C step owns them
        pass

    def step(self, z: Any, u_prev: Any, reference: Any) -> tuple[np.ndarray, dict[str, Any]]:
        t0 = time.perf_counter_ns()
        zs, us, rs = self._shapes
        if not (
            type(z) is np.ndarray and type(u_prev) is np.ndarray and type(reference) is np.ndarray and z.shape == zs and u_prev.shape == us
        ):
            z, u_prev, reference = self.check(z, u_prev, reference)  # explains or broadcasts (a row reference)
        if reference.shape != rs:
            z, u_prev, reference = self.check(z, u_prev, reference)
        np.copyto(self._z, z)
        np.copyto(self._u_prev, u_prev)
        np.copyto(self._r, reference.ravel())
        rc = self._step_fn(*self._ptrs)
        t_step_us = (time.perf_counter_ns() - t0) / 1e3
        if rc == BAD_INPUT:
            self.check(z, u_prev, reference)  # raises the contract's error naming the field
            raise InputRangeError("the C step refused the input (outside the ranges its configuration allows)")
        if t_step_us > self.budget_us:
            self._overruns += 1
        return self._u.copy(), self._info_dict(u_prev, t_step_us)

    def _info_dict(self, u_prev: np.ndarray, t_step_us: float) -> dict[str, Any]:
        ci = self._info_c
        m = u_prev.shape[0]
        fallback = FALLBACKS[ci.fallback]
        du_full = None if fallback == "hold" else np.array(ci.du)
        u = self._u
        return {
            "status": STATUSES[ci.status],
            "message": "" if ci.status == 0 else f"C step status {STATUSES[ci.status]}",
            "fallback": fallback,
            "iterations": ci.iterations,
            "soft_iterations": ci.soft_iterations,  # the soft re-solve's (0: none)
            "primal_residual": ci.primal_residual,
            "duality_gap": ci.duality_gap,
            "objective": ci.objective,
            "du": u - u_prev,
            "du_full": du_full,
            "u_raw": u_prev if du_full is None else u_prev + du_full[:m],
            "bound_clip": ci.clip,
            "verified": bool(ci.verified),
            "violation": ci.violation,
            "primal_tol": PRIMAL_TOL,
            "t_linearize_us": 0.0,
            "t_build_us": 0.0,
            "t_solve_us": t_step_us,
            "t_inner_us": float("nan"),
            "t_step_us": t_step_us,
            "overrun": t_step_us > self.budget_us,
            "measurement": VERDICTS[ci.measurement],
        }


class EmbeddedRTI(EmbeddedLinearMPC):
    """SQP-RTI (measurement embedding: the previous plan shifted, simulated and linearized from this cycle's state)
    as one C call per step; the twin of :class:`~hcci_mpc.control.compiled.CompiledRTI`."""

    KIND = "rti"


class EmbeddedSQP(EmbeddedLinearMPC):
    """Gauss-Newton SQP to convergence (merit line search; :func:`hcci_mpc.control.sqp.sqp`) as one C call per step;
    the twin of :class:`~hcci_mpc.control.compiled.CompiledSQP`. ``max_iter`` QPs per cycle, ``change_max_iter`` on a
    cycle whose reference window changed (:class:`hcci_mpc.control.sqp.ReferenceWatch`)."""

    KIND = "sqp"

    def __init__(self, model: ELM, config: MPCConfig, solver: Any = None, **settings: Any) -> None:
        from hcci_mpc.control.contract import SETTINGS
        from hcci_mpc.control.sqp import sqp_options

        self.options = sqp_options(**{k: v for k, v in settings.items() if k not in (*SETTINGS, "qp_max_iter")})
        super().__init__(model, config, None, **{k: v for k, v in settings.items() if k in (*SETTINGS, "qp_max_iter")})

    def reset(self) -> None:
        super().reset()
        h = self.lib.handle
        h.hcci_set_budget.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
        if h.hcci_set_budget(self._ws, self.options.max_iter, self.options.change_max_iter or 0) != 0:
            raise InputRangeError(f"the C step refused the SQP budget {self.options}")


class EmbeddedDualMPC(EmbeddedLinearMPC):
    """The paper's linear MPC as one C call per step with the project's improved dual gradient method in C
    (hcci_qp_dual.c) as its QP solver; the twin of ``compiled-dual-fast``. ``max_iter`` iterations to its tolerance, or
    exactly ``fixed_iterations`` (the real-time mode)."""

    SOLVER = "dual"

    def __init__(self, model: ELM, config: MPCConfig, solver: Any = None, **settings: Any) -> None:
        from hcci_mpc.control.contract import SETTINGS

        own = {k: v for k, v in settings.items() if k not in SETTINGS}
        unknown = set(own) - {"max_iter", "fixed_iterations"}
        if unknown:
            raise InputRangeError(f"unknown dual-method setting(s) {sorted(unknown)}; known: max_iter, fixed_iterations")
        self.max_iter, self.fixed_iterations = int(own.get("max_iter", 5000)), int(own.get("fixed_iterations") or 0)
        super().__init__(model, config, None, **{k: v for k, v in settings.items() if k in SETTINGS})

    def reset(self) -> None:
        super().reset()
        h = self.lib.handle
        h.hcci_set_qp_budget.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
        budget = self.fixed_iterations if self.fixed_iterations > 0 else self.max_iter
        if self.fixed_iterations < 0 or h.hcci_set_qp_budget(self._ws, budget, int(self.fixed_iterations > 0)) != 0:
            raise InputRangeError(f"max_iter must be >= 1 and fixed_iterations >= 0, got {self.max_iter}, {self.fixed_iterations}")
