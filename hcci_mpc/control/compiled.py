"""Compiled controllers: the whole QP-data step as generated C on preallocated buffers.

* :class:`CompiledLinearMPC`: the paper's formulation (linearize at the state, condense), one C call
  ``paper_qp_hard(z, u_prev, R, d2, margin)`` that writes P, G, q, h into the QP solver's buffers.
* :class:`CompiledRTI`: SQP-RTI; preparation ``ltv_lin`` + ``ltv_mat_hard`` (after the step, for the next
  cycle), feedback ``ltv_vec_hard`` (q, h at the measured state) and the solve.
* :class:`CompiledSQP`: Gauss-Newton SQP to convergence; per iteration and per line-search trial one
  ``sqp_qp_hard`` (the QP at the trial point, with J_NL and the nonlinear rows there).

Each is the numpy controller's twin (:class:`hcci_mpc.control.linear_mpc.LinearMPC`, :class:`hcci_mpc.control.rti.RTIController`,
:class:`hcci_mpc.control.sqp.SQPController`) with the same contract (:class:`hcci_mpc.control.contract.Controller`):
verification, fallback to the soft problem (its own generated functions), hold. The QP solver is a
buffer session (``Backend.buffer_session_factory()``, e.g. DAQP's). Libraries are generated per
(model, configuration) and compiled at first use (:mod:`hcci_mpc.codegen`); :func:`libraries_built`
tells how long that took. Without a compiler the constructor raises
:class:`~hcci_mpc.codegen.CompilerUnavailable`; the caller uses the numpy twin.
"""

from __future__ import annotations

import hashlib
import json
import time
from typing import Any

import numpy as np

from hcci_mpc.codegen import CFunction, CompilerUnavailable, Library, build_library
from hcci_mpc.control.contract import ACCEPTED, Attempt, Controller
from hcci_mpc.control.estimation import ACCEPTED as MEASURED
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.control.rti import RTIController
from hcci_mpc.control.sqp import SQPController, sqp
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.assembly import NUMPY, hard_violation
from hcci_mpc.problem.condense import QPBuilder
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.problem.symbolic import SymbolicQP
from hcci_mpc.qp import QP, BufferSession, BufferSessionFactory, Solution, WarmStart, dual_shift_index

COMMON = lambda S: [S.verify(False), S.verify(True), *([S.observer()] if S.offset else [])]  # noqa: E731
KINDS = {
    "paper": lambda S: [S.paper_qp(False), S.paper_qp(True), *COMMON(S)],
    "ltv": lambda S: [S.ltv_lin(), S.ltv_mat(False), S.ltv_vec(False), S.ltv_mat(True), S.ltv_vec(True), S.elm_f(), *COMMON(S)],
    "sqp": lambda S: [S.sqp_qp(False), S.sqp_qp(True), *COMMON(S)],
}
_LIBRARIES: dict[str, Library] = {}


def _key(model: ELM, config: MPCConfig, kind: str) -> str:
    return hashlib.sha256(json.dumps([model.to_dict(), config.to_dict(), kind], sort_keys=True).encode()).hexdigest()[:16]


#: One fast-path cycle in this many has its move checked without the library (numpy: the hard bounds and the QP
#: rows), from the first; a failed audit is counted (``audit_failed``) and the cycle takes the shared path.
AUDIT_EVERY = 64

#: The longest prediction horizon generated as straight-line C: the generated code grows with the horizon (the RTI
#: library took 202 s to build at N = 12, a few seconds at N = 3; at N = 50, 12 MB of C that did not compile in 10
#: minutes). Longer horizons run the numpy twins, and say so, until the generated code loops over stages.
MAX_GENERATED_HORIZON = 12


def library_spec(model: ELM, config: MPCConfig, kind: str) -> tuple[str, list[Any], str]:
    """(name, functions, extra C) of one kind's library, for :func:`hcci_mpc.codegen.compile_ahead`."""
    if config.n_y > MAX_GENERATED_HORIZON:
        raise CompilerUnavailable(
            f"n_y = {config.n_y} is over the {MAX_GENERATED_HORIZON} stages generated as straight-line C (its size grows with the horizon)"
        )
    key = _key(model, config, kind)
    return f"hcci_{kind}_{key}", [*KINDS[kind](SymbolicQP(model, config)), _built_for(key)], ""


def _built_for(key: str) -> Any:
    """A generated function returning the (model, configuration, kind) key the library was generated for, as 8
    numbers (two hex digits each): the library says what it is, checked at load (:func:`library`)."""
    import casadi as ca

    return ca.Function("built_for", [], [ca.DM(_key_numbers(key))], [], ["key"])


def _key_numbers(key: str) -> list[float]:
    return [float(int(key[i : i + 2], 16)) for i in range(0, 16, 2)]


def library(model: ELM, config: MPCConfig, kind: str) -> Library:
    """The compiled library of one kind for (model, configuration): built once per process, cached on disk, and
    refused (:class:`CompilerUnavailable`: the numpy twin runs and says why) if it reports another key."""
    key = _key(model, config, kind)
    if key not in _LIBRARIES:
        lib = build_library(*library_spec(model, config, kind))
        fn = lib.function("built_for")
        fn()
        if fn.outputs[0].tolist() != _key_numbers(key):
            raise CompilerUnavailable(f"{lib.path.name} was generated for another model or configuration (it reports another key)")
        _LIBRARIES[key] = lib
    return _LIBRARIES[key]


def libraries_built() -> list[dict[str, Any]]:
    """What this process built or loaded: path, compile seconds (0 when cached) and footprint."""
    return [lib.describe() for lib in _LIBRARIES.values()]


class _BufferQP:
    """One QP's buffers (P, G row-major, q, h, const), its solver session and its shift indices."""

    def __init__(self, builder: QPBuilder, solver: BufferSessionFactory) -> None:
        n, m = builder.n_vars, builder.n_rows
        self.builder = builder
        self.P, self.Gt, self.q, self.h, self.const = np.zeros(n * n), np.zeros(n * m), np.zeros(n), np.zeros(m), np.zeros(1)
        self.G = self.Gt.reshape(m, n)  # G' column-major = G row-major: a view
        self.P2 = self.P.reshape(n, n)
        self.session: BufferSession = solver(self.P2, self.G, self.q, self.h, blocks=builder.blocks, n_du=builder.n_du)
        self.dual_shift = dual_shift_index(builder.blocks, m)
        nd, mm = builder.n_du, len(builder.config.u_min)
        self.primal_shift = np.concatenate([np.arange(mm, nd), np.arange(nd - mm, nd), np.arange(nd, n)])
        self.primal_zero = np.zeros(n, dtype=bool)
        self.primal_zero[nd - mm : nd] = True

    def outputs(self) -> dict[str, np.ndarray]:
        return {"P": self.P, "Gt": self.Gt, "q": self.q, "h": self.h, "const": self.const}

    def solve(self, warm: WarmStart | None) -> Solution:
        sol = self.session.solve(None if warm is None else warm.y)
        if sol.x is not None:
            x = sol.x
            r = self.G @ x - self.h
            Px = self.P2 @ x
            sol.primal_residual = max(0.0, float(r.max()))
            xPx, qx = float(x @ Px), float(self.q @ x)
            sol.objective = 0.5 * xPx + qx + float(self.const[0])
            if sol.y is not None:
                sol.duality_gap = abs(xPx + qx + float(self.h @ sol.y))
        return sol

    def qp(self) -> QP:
        """A validated copy of the current data (for ``keep_qp`` and reports; not on the fast path)."""
        b = self.builder
        return QP(self.P2.copy(), self.q.copy(), self.G.copy(), self.h.copy(), b.blocks, b.n_du, float(self.const[0]), b.config.n_u)

    def next_warm(self, sol: Solution) -> WarmStart:
        assert sol.x is not None
        x = sol.x[self.primal_shift]
        x[self.primal_zero] = 0.0
        return WarmStart(x, None if sol.y is None else sol.y[self.dual_shift])


class OnBuffers(Controller):
    """What makes a controller compiled (a mixin before the numpy controller it compiles): its sessions are one
    :class:`_BufferQP` per problem of the pair, its QP data are written by the generated library of ``KIND``,
    candidates are verified on the buffers, and ``_fast_step`` takes a usual cycle (right shapes, the hard QP
    solved and verified) through C with the same policy, counters and info as the shared path."""

    KIND: str  # the generated library (a key of KINDS)
    ran_as = "generated C"
    audit_every = AUDIT_EVERY  # the fast path's moves checked in numpy: every n-th (1: all, as the tests do; 0: none)
    _fast_cycles = 0
    _suspect = False
    _ok_flag: np.ndarray  # 1.0 when this cycle's inputs passed the check computed in C
    sessions: dict[bool, _BufferQP]

    def _setup(self) -> None:
        super()._setup()
        self.lib = library(self.model, self.config, self.KIND)
        self._builders = self.pair(lambda cfg: QPBuilder(cfg, n_states=self.model.n_outputs_))
        self._zeros = np.zeros(self.model.n_outputs_)

    def _new_sessions(self) -> dict[bool, _BufferQP]:
        factory = self.session_factory  # a buffer session factory (``Backend.buffer_session_factory()``)
        assert factory is not None
        self._fast_cycles = 0
        self._suspect = False  # a failed audit: every later move is checked against rows built in numpy
        self.sessions = {False: _BufferQP(self._builders[False], factory)}
        self.sessions[True] = self.sessions[False] if self.config.mode == "soft" else _BufferQP(self._builders[True], factory)
        self._bind()
        return self.sessions

    def _bind(self) -> None:
        """Bind the generated functions to this loop's buffers (subclasses bind their QP functions too)."""
        lib = self.lib
        self._verify = {
            soft: lib.function(f"verify_{'soft' if soft else 'hard'}", inputs=self.sessions[soft].outputs()) for soft in (False, True)
        }
        c = self.config
        self._shapes = ((self.model.n_outputs_,), (len(c.u_min),), (c.n_y, len(c.tracked)))
        self._obs = lib.function("observer") if self.observer is not None else None

    def _write(self, soft: bool, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        """Write this cycle's hard or soft QP into its buffers; returns the time [us] (the feedback's build)."""
        raise NotImplementedError

    def _next_warm(self, attempt: Attempt) -> WarmStart:
        return self.sessions[attempt.soft].next_warm(attempt.solution)

    def _params(self, fn: CFunction, u_prev: np.ndarray, r: np.ndarray) -> None:
        inp = fn.input
        inp["u_prev"][:] = u_prev
        inp["R"][:] = r.ravel()
        inp["d2"][:] = self._zeros if self._d2 is None else self._d2
        inp["margin"][:] = self._zeros if self._margin is None else self._margin

    # ------------------------------------------------------------ fast path

    def _fast_step(self, z: Any, u_prev: Any, reference: Any, t0: int) -> tuple[np.ndarray, dict[str, Any]] | None:
        """Arrays of the right shapes (and an observer that has started): the input check, the observer, the QP data
        and the verification in C. None: the shared path of the base (it estimates again from the committed state)."""
        zs, us, rs = self._shapes
        if not (
            (self.observer is None or self.observer.x is not None)
            and type(z) is np.ndarray
            and type(u_prev) is np.ndarray
            and type(reference) is np.ndarray
            and z.shape == zs
            and u_prev.shape == us
            and reference.shape == rs
        ):
            return None
        out = self._fast_cycle(self._fast_estimate(z, u_prev), u_prev, reference, t0)
        if out is None:
            self._d2 = self._margin = None
            return None
        return out

    def _fast_estimate(self, z: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """The state the fast path builds at: z (its range is checked in C with the inputs; an implausible z takes the
        shared path), or the observer's gated update in C (committed only on success)."""
        obs = self._obs
        if obs is None:
            self.verdict = MEASURED
            return z
        o, inp = self.observer, obs.inputs
        assert o is not None and o.x is not None
        inp[0][:], inp[1][:], inp[2][:], inp[3][:], inp[4][:] = z, u_prev, o.x, o.d, o.var
        inp[5][0] = 1.0 if o.forced else 0.0
        obs()
        self._d2 = obs.outputs[1]
        self._margin = obs.outputs[3] if self.config.backoff_kappa > 0 else None
        return obs.outputs[0]

    def _commit_estimate(self, z: np.ndarray) -> None:
        o = self.observer
        if self._obs is None or o is None:
            self._remember(z)  # the gate's fallback state without an observer
            return
        out = self._obs.outputs
        o.x, o.d, o.var = out[0].copy(), out[1].copy(), out[2].copy()
        self.verdict = o.commit(out[4][0] == 1.0, out[5][0] == 1.0)

    def _audit_due(self) -> bool:
        """Every ``AUDIT_EVERY``-th fast cycle (``audit_every``), from the first: the move is checked without the library."""
        self._fast_cycles += 1
        return self._suspect or (self.audit_every > 0 and self._fast_cycles % self.audit_every == 1 % self.audit_every)

    def _audit(self, x: np.ndarray, tol: float, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> bool:
        """The fast path's move checked in numpy, not by the library that produced it: the hard increment and input
        bounds over the horizon, and the rows of the QP built in numpy at the same state (:meth:`_numpy_rows`)."""
        hard = hard_violation(NUMPY, self.check.bounds, x[: self.n_du], u_prev)
        rows = self._numpy_rows(x, z, u_prev, r, False)
        return bool(max(hard, rows) <= tol + self._slack)

    def _numpy_rows(self, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool) -> float:
        """Violation of the hard (or soft) problem's rows at x, from data built in numpy where the controller has
        them (the paper's QP); the buffers' rows otherwise."""
        buf = self.sessions[soft]
        return max(0.0, float((buf.G @ x - buf.h).max()))

    def _fast_solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> tuple[Solution, float, float] | None:
        """The hard problem built and solved on the buffers: (solution, build [us], solve [us]); None: bad input."""
        t_build = self._write(False, z, u_prev, r)
        if self._ok_flag[0] != 1.0:  # the shared path explains what is wrong with the input
            return None
        warm = self.warm_start(False)
        t1 = time.perf_counter_ns()
        sol = self.sessions[False].session.solve(None if warm is None else warm.y)
        return sol, t_build, (time.perf_counter_ns() - t1) / 1e3

    def _fast_warm(self, sol: Solution) -> WarmStart:
        """Next cycle's warm start from the fast path's solution (the buffer sessions start from multipliers)."""
        assert sol.y is not None
        return WarmStart(None, sol.y[self.sessions[False].dual_shift])

    def _fast_cycle(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, t0: int) -> tuple[np.ndarray, dict[str, Any]] | None:
        solved = self._fast_solve(z, u_prev, r)
        if solved is None:
            return None
        sol, t_build, t_solve = solved
        buf = self.sessions[False]
        if sol.x is None or sol.status not in ACCEPTED or sol.y is None or sol.x.shape != buf.q.shape or sol.y.shape != buf.h.shape:
            return None  # the shared path handles it (and a misshaped answer becomes an error status there)
        vf = self._verify[False]
        vf.inputs[0][:] = sol.x
        vf.inputs[1][:] = sol.y
        vf.inputs[7][:] = u_prev
        vf()
        o = vf.outputs
        violation = max(o[0][0], o[1][0])
        if not violation <= sol.primal_tol + self._slack:
            return None  # the shared path re-solves and applies the policy (rejection counted there)
        if self._audit_due() and not self._audit(sol.x, sol.primal_tol, z, u_prev, r):
            self.counters["audit_failed"] += 1
            self._suspect = True  # from now on every move is audited, the shared path's too
            return None  # the shared path verifies against the rows built in numpy (a rejection, counted)
        sol.primal_residual, sol.objective, sol.duality_gap = float(o[0][0]), float(o[2][0]), float(o[3][0])
        u, clip = o[4].copy(), float(o[5][0])
        self._commit_estimate(z)
        self._warm[False] = self._fast_warm(sol)
        t_step_us = (time.perf_counter_ns() - t0) / 1e3  # as the shared path: until the move is decided
        timings = {"t_linearize_us": 0.0, "t_build_us": t_build, "t_solve_us": t_solve}
        primary = Attempt(sol, buf.qp() if self.keep_qp else None, timings, float(violation), True)
        return u, self._finish(primary, primary, None, u, u_prev, None, clip, t_step_us)


class OneQPOnBuffers(OnBuffers):
    """A compiled controller that solves one QP per attempt on the buffers (the linear MPC, RTI)."""

    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool, warm: WarmStart | None) -> Attempt:
        t_build_us = self._write(soft, z, u_prev, r)
        buf = self.sessions[soft]
        t0 = time.perf_counter_ns()
        sol = buf.solve(warm)
        t_solve = (time.perf_counter_ns() - t0) / 1e3
        return Attempt(sol, buf.qp() if self.keep_qp else None, {"t_linearize_us": 0.0, "t_build_us": t_build_us, "t_solve_us": t_solve})

    def _problem_violation(self, attempt: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        residual = attempt.solution.primal_residual  # computed from x on this cycle's buffers by _BufferQP.solve
        x = attempt.solution.x
        if self._suspect and x is not None:  # the library failed an audit: its rows are not the only judge
            residual = max(residual, self._numpy_rows(x, z, u_prev, r, attempt.soft))
        return residual


class CompiledLinearMPC(OneQPOnBuffers, LinearMPC):
    """The paper's linearized MPC with the QP data generated in C: :class:`~hcci_mpc.control.linear_mpc.LinearMPC` on buffers."""

    KIND = "paper"

    def _numpy_rows(self, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool) -> float:
        return self.qp_at[soft].build(z, u_prev, r, self._d2, self._margin).primal_residual(x)

    def _bind(self) -> None:
        super()._bind()
        self._fn = {
            soft: self.lib.function(f"paper_qp_{'soft' if soft else 'hard'}", outputs=self.sessions[soft].outputs())
            for soft in (False, True)
        }
        self._ok_flag = self._fn[False].output["ok"]

    def _write(self, soft: bool, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        t0 = time.perf_counter_ns()
        fn = self._fn[soft]
        fn.input["z"][:] = z
        self._params(fn, u_prev, r)
        fn()
        return (time.perf_counter_ns() - t0) / 1e3


class CompiledRTI(OneQPOnBuffers, RTIController):
    """SQP-RTI with preparation and feedback in generated C: :class:`~hcci_mpc.control.rti.RTIController` (the same plan,
    :class:`~hcci_mpc.control.rti.RTIPlan`) with its linearization, prediction and QP data on buffers."""

    KIND = "ltv"

    def _bind(self) -> None:
        super()._bind()
        lib = self.lib
        self._lin_fn = lib.function("ltv_lin")
        out = self._lin_fn.output
        shared = {"free0": out["free0"], "Phi": out["Phi"], "Su": out["Su"]}
        self._mat = {
            soft: lib.function(
                f"ltv_mat_{'soft' if soft else 'hard'}",
                inputs={"Su": shared["Su"]},
                outputs={"P": self.sessions[soft].P, "Gt": self.sessions[soft].Gt},
            )
            for soft in (False, True)
        }
        self._vec = {
            soft: lib.function(
                f"ltv_vec_{'soft' if soft else 'hard'}",
                inputs={**shared, "x_bar0": self._lin_fn.input["x_bar0"]},
                outputs={"q": self.sessions[soft].q, "h": self.sessions[soft].h, "const": self.sessions[soft].const},
            )
            for soft in (False, True)
        }
        self._f = lib.function("elm_f")
        self._ok_flag = self._vec[False].output["ok"]
        self._mat_soft_ready = False

    def _linearize(self, x_bar0: np.ndarray, U_bar: np.ndarray, u_prev: np.ndarray) -> None:
        """Simulate and linearize along (x_bar0, U_bar), then the hard QP's P and G (the soft one's when needed)."""
        inp = self._lin_fn.input
        inp["x_bar0"][:] = x_bar0
        inp["U_bar"][:] = U_bar.ravel()
        inp["u_prev"][:] = u_prev
        self._lin_fn()
        self._mat[False]()
        self._mat_soft_ready = False

    def _predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        f = self._f
        f.inputs[0][:] = x
        f.inputs[1][:] = u
        f()
        return f.outputs[0]

    def _write(self, soft: bool, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        t0 = time.perf_counter_ns()
        self._x0 = z
        self.plan.ensure(z, u_prev)
        if soft and not self._mat_soft_ready:
            self._mat[True]()
            self._mat_soft_ready = True
        fn = self._vec[soft]
        fn.input["x0"][:] = z
        self._params(fn, u_prev, r)
        fn()
        return (time.perf_counter_ns() - t0) / 1e3


class _CompiledSQPEvaluator:
    """The SQP loop in generated C: ``sqp_qp`` builds the QP at a trial point and gives J_NL, g there."""

    def __init__(self, qp_fn: CFunction, buf: _BufferQP) -> None:
        self.qp_fn, self.buf = qp_fn, buf
        self._x, self._J, self._grad = qp_fn.input["x"], qp_fn.output["J"], qp_fn.output["grad"]
        self._viol, self._g_max = qp_fn.output["viol"], qp_fn.output["g_max"]

    def trial(self, x: np.ndarray) -> tuple[float, float, float]:
        self._x[:] = x
        self.qp_fn()
        return float(self._J[0]), float(self._viol[0]), float(self._g_max[0])

    def solve(self, warm_y: np.ndarray | None) -> tuple[Solution, np.ndarray, QP | None]:
        return self.buf.session.solve(warm_y), self._grad, None  # read before the next trial overwrites it

    def rows_at(self, x: np.ndarray) -> np.ndarray:
        return self.qp_fn.output["g"]  # the rows at the last trial point, which is the x the SQP returned


class CompiledSQP(OnBuffers, SQPController):
    """Gauss-Newton SQP with every QP and evaluation in generated C: :class:`~hcci_mpc.control.sqp.SQPController` (the same
    loop, :func:`~hcci_mpc.control.sqp.sqp`) on an evaluator in C."""

    KIND = "sqp"

    def _bind(self) -> None:
        super()._bind()
        self._qp = {
            soft: self.lib.function(f"sqp_qp_{'soft' if soft else 'hard'}", outputs=self.sessions[soft].outputs()) for soft in (False, True)
        }

    def _evaluator(self, soft: bool, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> _CompiledSQPEvaluator:
        qp_fn = self._qp[soft]
        qp_fn.input["z"][:] = z
        self._params(qp_fn, u_prev, r)
        return _CompiledSQPEvaluator(qp_fn, self.sessions[soft])

    def _kept_qp(self, soft: bool, qp: QP | None) -> QP | None:
        return self.sessions[soft].qp() if self.keep_qp else None

    def _fast_solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> tuple[Solution, float, float] | None:
        """The SQP on the hard problem; the buffers then hold the QP at its last point, whose residual is the
        nonlinear rows' violation there (the linearization is exact at its point), checked by ``verify``."""
        fn = self._qp[False]
        fn.input["z"][:] = z
        self._params(fn, u_prev, r)
        warm = self.warm_start(False)
        x = self._start(self._builders[False].n_vars, warm)
        fn.input["x"][:] = x
        fn()
        if fn.output["ok"][0] != 1.0:
            return None
        t1 = time.perf_counter_ns()
        out = fn.output
        start = (float(out["J"][0]), float(out["viol"][0]), float(out["g_max"][0]))  # the trial at x just made
        sol, _ = sqp(_CompiledSQPEvaluator(fn, self.sessions[False]), x, None if warm is None else warm.y, self.cycle_options, start)
        return sol, 0.0, (time.perf_counter_ns() - t1) / 1e3

    def _fast_warm(self, sol: Solution) -> WarmStart:
        return self.sessions[False].next_warm(sol)
