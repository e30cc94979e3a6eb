"""acados on the paper's problem: SQP-RTI and SQP over the ELM, behind the shared controller contract.

The optimal control problem is the one :class:`hcci_mpc.control.nmpc.NMPCProblem` gives IPOPT, written in
acados' multiple-shooting form (Gauss-Newton Hessian, full condensing, HPIPM):

* state x = [z; u(k-1)] (n + m), control = the move du (m), N = Ny stages, discrete dynamics
  x+ = [f(z, u + du); u + du] with f the exported CasADi ELM; du = 0 from stage Nu on (its bounds);
* cost, linear least squares, 0.5 ||y - yref||_W^2 with W twice the paper's weights so that it is the paper's
  J: y = [du; C z] at stages 0..N-1 (the tracking part weighted from stage 1, on z(k+j), j >= 1), C z at N;
  an output-disturbance estimate d shifts the references (R - C d);
* bounds: du within its limits; at stages 1..N the input u (its actuator box) and every bounded signal
  (tracked outputs, bounded states) within its bounds, shifted by -d and tightened by a back-off margin;
  an infinite side becomes one beyond the ELM's reachable range (HPIPM takes two-sided bounds), never active;
  ``mode="soft"``: those signal bounds soft, with the paper's l1 + quadratic slack price (the NLP's).

Every cycle the iterate is set explicitly (the previous solution shifted one stage, or the zero-move rollout
when cold), so a solve depends only on its inputs. The applied move is verified by the project, never taken
on trust: the SQP's against the NLP's own rows (:meth:`NMPCProblem.violation_x`, as for IPOPT), the RTI's
against the QP it solved, its states recomputed from the moves through the linearization at that iterate.

Solvers are generated once per (model, configuration, options, acados) into the compile cache
(``<cache>/acados_ocp/<key>``) and loaded from there afterwards. The per-cycle data go through acados' C
interface with its functions bound once (:class:`_SolverIO`), not through ``AcadosOcpSolver.set``, which
re-declares its ctypes signatures on every call. ``t_inner_us``: acados' own time of the solve (``time_tot``).
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import io
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.codegen import build_library, cache_dir
from hcci_mpc.control.acados_runtime import AcadosRuntime, load_acados
from hcci_mpc.control.contract import Attempt, Controller
from hcci_mpc.control.nmpc import NMPCProblem
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.qp import ERROR, MAX_ITER, SOLVED, Solution, WarmStart

NLP_SOLVERS = {"rti": "SQP_RTI", "sqp": "SQP"}
#: acados' return codes (0 success, 1 NaN, 2 maximum iterations, 3 minimum step, 4 QP failure).
STATUS = {0: SOLVED, 2: MAX_ITER}
DEFAULT_TOL = 1e-6  # the SQP's stationarity and complementarity tolerances (absolute; J_NL then within 2e-10 of IPOPT's)
FEAS_TOL = 1e-9  # its equality and inequality tolerances (within what the applied move is verified to)
QP_TOL = 1e-10  # HPIPM's stationarity, equality, inequality and complementarity tolerances
PRIMAL_TOL = 1e-8  # what the applied move is verified to (the NLP's rows, the RTI's QP rows)


def reachable_range(model: ELM) -> tuple[np.ndarray, np.ndarray]:
    """Bounds every ELM output satisfies for any input: z_min + span/2 (1 +- sum |W|) (hidden units within [-1, 1])."""
    half = 0.5 * (model.z_max_ - model.z_min_)
    reach = np.sum(np.abs(model.W_), axis=0)
    return model.z_min_ + half * (1.0 - reach), model.z_min_ + half * (1.0 + reach)


class OcpLayout:
    """Sizes and bounds of the acados OCP of one configuration (the NLP's bounded signals, in its order)."""

    def __init__(self, model: ELM, cfg: MPCConfig) -> None:
        self.n, self.m, self.p = model.n_outputs_, model.n_inputs_, len(cfg.tracked)
        self.N, self.n_u = cfg.n_y, cfg.n_u
        signals = list(cfg.tracked) + list(cfg.constrained_states)
        lo, hi = list(cfg.y_min) + list(cfg.x_min), list(cfg.y_max) + list(cfg.x_max)
        keep = [i for i in range(len(signals)) if math.isfinite(lo[i]) or math.isfinite(hi[i])]  # NMPCProblem._bounded
        self.signals = np.array([signals[i] for i in keep], dtype=int)
        self.lo = np.array([lo[i] for i in keep], dtype=float)  # with infinities (what is verified)
        self.hi = np.array([hi[i] for i in keep], dtype=float)
        r_lo, r_hi = reachable_range(model)
        width = (r_hi - r_lo)[self.signals] if len(keep) else np.zeros(0)
        self.lo_finite = np.where(np.isfinite(self.lo), self.lo, r_lo[self.signals] - width)
        self.hi_finite = np.where(np.isfinite(self.hi), self.hi, r_hi[self.signals] + width)
        self.nb = len(keep)
        self.soft = cfg.mode == "soft"
        self.u_min, self.u_max = np.asarray(cfg.u_min, float), np.asarray(cfg.u_max, float)
        self.idxbx = np.concatenate([self.n + np.arange(self.m), self.signals]).astype(int)

    def state_bounds(self, d: np.ndarray | None, margin: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """lbx, ubx of stages 1..N: the input box, then the signals' bounds shifted by -d and tightened by margin."""
        lo, hi = self.lo_finite.copy(), self.hi_finite.copy()
        if d is not None:
            lo, hi = lo - d[self.signals], hi - d[self.signals]
        if margin is not None:
            lo, hi = lo + margin[self.signals], hi - margin[self.signals]
        return np.concatenate([self.u_min, lo]), np.concatenate([self.u_max, hi])


def augmented_dynamics(model: ELM) -> Any:
    """CasADi function F(x, du) -> [f(z, u + du); u + du], x = [z; u(k-1)]: the OCP's discrete dynamics (the one
    description the solver, the cold-start rollout and the RTI's check are built from)."""
    import casadi as ca

    f, _ = model.to_casadi()
    n, m = model.n_outputs_, model.n_inputs_
    x, du = ca.SX.sym("x", n + m), ca.SX.sym("du", m)
    u = x[n:] + du
    return ca.Function("augmented_dynamics", [x, du], [ca.vertcat(f(x[:n], u), u)], ["x", "du"], ["x_next"])


def _describe(rt: AcadosRuntime, F: Any, cfg: MPCConfig, lay: OcpLayout, name: str, nlp: str, opts: dict[str, Any]) -> Any:
    """The acados OCP (``AcadosOcp``) of the paper's problem (the module docstring); ``F``: :func:`augmented_dynamics`."""
    import casadi as ca

    t = rt.template
    n, m, p = lay.n, lay.m, lay.p
    x, du = ca.SX.sym("x", n + m), ca.SX.sym("du", m)
    mdl = t.AcadosModel()
    mdl.name, mdl.x, mdl.u = name, x, du
    mdl.disc_dyn_expr = F(x, du)
    ocp = t.AcadosOcp()
    ocp.model, ocp.dims.N = mdl, lay.N
    Vx, Vu = np.zeros((m + p, n + m)), np.vstack([np.eye(m), np.zeros((p, m))])
    Vx[m + np.arange(p), list(cfg.tracked)] = 1.0
    q1, q2 = 2.0 * np.asarray(cfg.q1, float), 2.0 * np.asarray(cfg.q2, float)
    c = ocp.cost
    c.cost_type = c.cost_type_0 = c.cost_type_e = "LINEAR_LS"
    c.Vx, c.Vu, c.W, c.yref = Vx, Vu, np.diag(np.concatenate([q2, q1])), np.zeros(m + p)
    c.Vx_0, c.Vu_0, c.W_0, c.yref_0 = Vx, Vu, np.diag(np.concatenate([q2, np.zeros(p)])), np.zeros(m + p)
    c.Vx_e, c.W_e, c.yref_e = Vx[m:, :], np.diag(q1), np.zeros(p)
    k = ocp.constraints
    k.x0 = np.zeros(n + m)
    k.idxbu, k.lbu, k.ubu = np.arange(m), np.asarray(cfg.du_min, float), np.asarray(cfg.du_max, float)
    lbx, ubx = lay.state_bounds(None, None)
    k.idxbx = k.idxbx_e = lay.idxbx
    k.lbx = k.lbx_e = lbx
    k.ubx = k.ubx_e = ubx
    if lay.soft and lay.nb:
        soft_idx = m + np.arange(lay.nb)  # the signals' bounds (after the input box) within idxbx
        l1, l2 = np.full(lay.nb, cfg.soft_l1), np.full(lay.nb, cfg.soft_l2)
        k.idxsbx = k.idxsbx_e = soft_idx
        c.zl = c.zu = c.zl_e = c.zu_e = l1
        c.Zl = c.Zu = c.Zl_e = c.Zu_e = l2
    o = ocp.solver_options
    o.integrator_type, o.hessian_approx, o.qp_solver = "DISCRETE", "GAUSS_NEWTON", "FULL_CONDENSING_HPIPM"
    o.nlp_solver_type, o.tf, o.print_level = nlp, float(lay.N), 0
    o.nlp_solver_max_iter = int(opts["max_iter"])
    o.nlp_solver_tol_stat = o.nlp_solver_tol_comp = float(opts["tol"])
    o.nlp_solver_tol_eq = o.nlp_solver_tol_ineq = FEAS_TOL
    o.qp_solver_tol_eq = o.qp_solver_tol_ineq = o.qp_solver_tol_stat = o.qp_solver_tol_comp = QP_TOL
    o.qp_solver_iter_max = int(opts["qp_iter_max"])
    o.globalization = opts["globalization"]
    return ocp


def solver_key(rt: AcadosRuntime, model: ELM, cfg: MPCConfig, nlp: str, opts: dict[str, Any]) -> str:
    """What a generated solver is made of: the model's weights, the configuration, the options, the acados build and
    this module's code (which describes the problem to acados)."""
    code = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()
    doc = {"model": model.to_dict(), "config": asdict(cfg), "nlp": nlp, "options": opts, "acados": [rt.origin, rt.version], "code": code}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


@contextlib.contextmanager
def _acados_environment(rt: AcadosRuntime) -> Any:
    """acados_template's variables set while it generates or loads (and restored), its prints kept off the terminal."""
    saved = {k: os.environ.get(k) for k in rt.environment()}
    os.environ.update(rt.environment())
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def _working_directory(path: Path) -> Any:
    """``path`` as the working directory while acados' build runs there (it writes next to itself), then back."""
    before = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(before)


def generated_solver(rt: AcadosRuntime, ocp_of: Any, key: str, name: str) -> tuple[Any, dict[str, Any]]:
    """The ``AcadosOcpSolver`` of ``key``: generated and built into the cache once (in a folder of its own, moved into
    place whole), loaded from there afterwards; and what that cost (seconds, cached or not)."""
    root = cache_dir() / "acados_ocp"
    root.mkdir(parents=True, exist_ok=True)
    final = root / key[:32]
    t0 = time.perf_counter()
    with open(root / ".lock", "w") as lock, _acados_environment(rt):
        fcntl.flock(lock, fcntl.LOCK_EX)  # one build at a time per cache (another process may build the same)
        cached = (final / "ocp.json").is_file()
        if not cached:
            _build_into(rt, ocp_of, final, name)
        ocp = ocp_of()
        ocp.code_export_directory = str(final / "c_generated_code")
        solver = rt.template.AcadosOcpSolver(ocp, json_file=str(final / "ocp.json"), build=False, generate=False, verbose=False)
    return solver, {"solver": name, "dir": str(final), "cached": cached, "build_s": time.perf_counter() - t0}


def _build_into(rt: AcadosRuntime, ocp_of: Any, final: Path, name: str) -> None:
    """Generate and build the solver in a folder of its own, then move it to ``final`` whole; on any failure the
    folder this call made is removed (the cache keeps nothing half-built)."""
    tmp = Path(tempfile.mkdtemp(prefix=f"{final.name[:8]}-", dir=final.parent))
    try:
        ocp = ocp_of()
        ocp.code_export_directory = str(tmp / "c_generated_code")
        with _working_directory(tmp):
            rt.template.AcadosOcpSolver.generate(ocp, json_file=str(tmp / "ocp.json"))
            rt.template.AcadosOcpSolver.build(ocp.code_export_directory, with_cython=False, verbose=False)
        if not (tmp / "c_generated_code" / f"libacados_ocp_solver_{name}.so").is_file():
            raise OSError(f"acados did not build libacados_ocp_solver_{name}.so")
        doc = json.loads((tmp / "ocp.json").read_text())
        doc["code_export_directory"] = str(final / "c_generated_code")
        (tmp / "ocp.json").write_text(json.dumps(doc))
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # gone already after the move


_P = ctypes.c_void_p


class _SolverIO:
    """acados' C interface for the per-cycle data, its ctypes signatures declared once (ocp_nlp_interface.h)."""

    def __init__(self, solver: Any) -> None:
        lib = solver.shared_lib
        self._config, self._dims, self._in, self._out = solver.nlp_config, solver.nlp_dims, solver.nlp_in, solver.nlp_out
        self._solver, self._capsule = solver.nlp_solver, solver.capsule
        self._out_set, self._out_get = lib.ocp_nlp_out_set, lib.ocp_nlp_out_get
        self._cost_set, self._cons_set = lib.ocp_nlp_cost_model_set, lib.ocp_nlp_constraints_model_set
        for fn in (self._out_set, self._out_get, self._cost_set, self._cons_set):
            fn.argtypes, fn.restype = [_P, _P, _P, ctypes.c_int, ctypes.c_char_p, _P], None
        self._get = lib.ocp_nlp_get
        self._get.argtypes, self._get.restype = [_P, _P, ctypes.c_char_p, _P], None
        self._solve = getattr(lib, f"{solver.model_name}_acados_solve")
        self._solve.argtypes, self._solve.restype = [_P], ctypes.c_int
        self._reset = getattr(lib, f"{solver.model_name}_acados_reset")
        self._reset.argtypes, self._reset.restype = [_P, ctypes.c_int], ctypes.c_int
        self._time, self._iter = ctypes.c_double(), ctypes.c_int()

    # ``at``: the address of a float64 buffer allocated once (``rows``), never a temporary's
    def set_iterate(self, field: bytes, stage: int, at: int) -> None:
        self._out_set(self._config, self._dims, self._out, stage, field, at)

    def get_iterate(self, field: bytes, stage: int, at: int) -> None:
        self._out_get(self._config, self._dims, self._out, stage, field, at)

    def set_cost(self, field: bytes, stage: int, at: int) -> None:
        self._cost_set(self._config, self._dims, self._in, stage, field, at)

    def set_bounds(self, field: bytes, stage: int, at: int) -> None:
        self._cons_set(self._config, self._dims, self._in, stage, field, at)

    def solve(self) -> tuple[int, float, int]:
        """(acados' return code, its own time of the solve [s], SQP iterations)."""
        status = int(self._solve(self._capsule))
        self._get(self._config, self._solver, b"time_tot", ctypes.addressof(self._time))
        self._get(self._config, self._solver, b"sqp_iter", ctypes.addressof(self._iter))
        return status, self._time.value, self._iter.value

    def reset(self) -> None:
        """The iterate, multipliers and QP solver memory back to zero (a new closed loop)."""
        self._reset(self._capsule, 1)


def rows(a: np.ndarray) -> list[int]:
    """The address of each row of a C-contiguous float64 array (computed once; the array must outlive its use)."""
    if a.dtype != np.float64 or not a.flags.c_contiguous:
        raise ValueError("acados buffers must be C-contiguous float64")
    base, step = a.ctypes.data, a.strides[0] if a.ndim > 1 else 0
    return [base + j * step for j in range(a.shape[0] if a.ndim > 1 else 1)]


GLOBALIZATIONS = ("FIXED_STEP", "MERIT_BACKTRACKING")
#: acados' default, full steps, for both (measured on 30 cold states of case 2: the merit line search takes as many
#: iterations or more, and twice the time).
DEFAULT_GLOBALIZATION = {"rti": "FIXED_STEP", "sqp": "FIXED_STEP"}


def _check_options(kind: str, max_iter: int | None, tol: float, qp_iter_max: int, globalization: str | None = None) -> dict[str, Any]:
    if kind not in NLP_SOLVERS:
        raise InputRangeError(f"acados solver kind must be one of {list(NLP_SOLVERS)}, got {kind!r}")
    iters = (1 if kind == "rti" else 100) if max_iter is None else max_iter
    if not isinstance(iters, int) or iters < 1 or (kind == "rti" and iters != 1):
        raise InputRangeError(f"acados max_iter must be an int >= 1 (1 for rti), got {max_iter!r}")
    if not (isinstance(tol, float | int) and 0 < tol < 1):
        raise InputRangeError(f"acados tol must lie in (0, 1), got {tol!r}")
    if not isinstance(qp_iter_max, int) or qp_iter_max < 1:
        raise InputRangeError(f"acados qp_iter_max must be an int >= 1, got {qp_iter_max!r}")
    glob = DEFAULT_GLOBALIZATION[kind] if globalization is None else globalization
    if glob not in GLOBALIZATIONS:
        raise InputRangeError(f"acados globalization must be one of {list(GLOBALIZATIONS)}, got {globalization!r}")
    return {"max_iter": iters, "tol": float(tol), "qp_iter_max": qp_iter_max, "globalization": glob}


_BUILT: dict[str, dict[str, Any]] = {}  # each acados solver this process generated or loaded: its first build or load


def solvers_built() -> list[dict[str, Any]]:
    """Each acados solver this process generated or loaded (the bench header): its first build or load, and how many
    times it was opened."""
    return list(_BUILT.values())


def _record(built: dict[str, Any]) -> None:
    first = _BUILT.setdefault(built["solver"], {**built, "opened": 0})
    first["opened"] += 1


def _linearized_prediction(F: Any, lay: OcpLayout) -> Any:
    """CasADi function (XL, UL, DU, x0) -> the bounded signals at stages 1..N (nb, N) predicted from the moves DU
    through the dynamics ``F`` linearized at the iterate (XL, UL): what the RTI's QP predicts, recomputed."""
    import casadi as ca

    n, m, N = lay.n, lay.m, lay.N
    xs, us = ca.SX.sym("x", n + m), ca.SX.sym("du", m)
    Fx = F(xs, us)
    lin = ca.Function("lin", [xs, us], [Fx, ca.jacobian(Fx, xs), ca.jacobian(Fx, us)])
    XL, UL, DU, x0 = ca.SX.sym("XL", n + m, N + 1), ca.SX.sym("UL", m, N), ca.SX.sym("DU", m, N), ca.SX.sym("x0", n + m)
    x, out = x0, []
    for j in range(N):
        Fj, Aj, Bj = lin(XL[:, j], UL[:, j])
        x = Fj + ca.mtimes(Aj, x - XL[:, j]) + ca.mtimes(Bj, DU[:, j] - UL[:, j])
        out.append(ca.vertcat(*[x[int(s)] for s in lay.signals]) if lay.nb else ca.SX(0, 1))
    return ca.Function("lin_prediction", [XL, UL, DU, x0], [ca.horzcat(*out)], ["XL", "UL", "DU", "x0"], ["signals"])


def _rollout(F: Any, lay: OcpLayout) -> Any:
    """CasADi function x0 -> the iterate of zero moves (n + m, N + 1) through the dynamics ``F``: the cold start."""
    import casadi as ca

    x0 = ca.SX.sym("x0", lay.n + lay.m)
    x, cols = x0, [x0]
    for _ in range(lay.N):
        x = F(x, ca.DM.zeros(lay.m))
        cols.append(x)
    return ca.Function("rollout", [x0], [ca.horzcat(*cols)])


class AcadosProblem:
    """One generated acados solver (RTI or SQP) of one configuration; ``solve`` per cycle, ``violation`` to verify."""

    def __init__(self, model: ELM, cfg: MPCConfig, kind: str, options: dict[str, Any]) -> None:
        rt = load_acados()
        self.model, self.cfg, self.kind = model, cfg, kind
        self.lay = lay = OcpLayout(model, cfg)
        nlp = NLP_SOLVERS[kind]
        F = augmented_dynamics(model)
        key = solver_key(rt, model, cfg, nlp, options)
        name = f"hcci_{key[:12]}"
        self.solver, built = generated_solver(rt, lambda: _describe(rt, F, cfg, lay, name, nlp, options), key, name)
        self.built = {**built, "kind": kind, "mode": cfg.mode, "n_y": cfg.n_y, "n_u": cfg.n_u}  # generated or loaded
        _record(self.built)
        self.io = _SolverIO(self.solver)
        n, m, N = lay.n, lay.m, lay.N
        self.n_du, self.n_slack = cfg.n_u * m, (N * lay.nb if lay.soft else 0)
        self.XL, self.UL = np.zeros((N + 1, n + m)), np.zeros((N, m))  # the iterate a solve starts from
        self._roll = _rollout(F, lay)
        self.nlp = NMPCProblem(model, cfg) if kind == "sqp" else None  # the SQP is verified on the NLP's own rows
        # the check of the applied move, generated C (the NLP's rows; the RTI's QP rows): a few us, not CasADi's VM
        check = self.nlp.constraints if self.nlp is not None else _linearized_prediction(F, lay)
        given = {} if self.nlp is not None else {"XL": self.XL.reshape(-1), "UL": self.UL.reshape(-1)}
        self._check = build_library(f"acados_check_{key[:16]}", [check]).function(check.name(), inputs=given)
        self.X, self.U = np.zeros((N + 1, n + m)), np.zeros((N, m))  # its solution
        self._x0, self._yref, self._yref_e = np.zeros(n + m), np.zeros((N, m + lay.p)), np.zeros(lay.p)
        self._sl, self._su = np.zeros((N + 1, lay.nb)), np.zeros((N + 1, lay.nb))
        self._lbx, self._ubx = np.zeros(m + lay.nb), np.zeros(m + lay.nb)
        self._zero_u = np.zeros(m)
        # the address of every buffer (row) handed to acados, computed once
        bufs = {"XL": self.XL, "UL": self.UL, "X": self.X, "U": self.U, "yref": self._yref, "sl": self._sl, "su": self._su}
        self._at: dict[str, list[int]] = {k: rows(v) for k, v in bufs.items()}
        vecs = {"x0": self._x0, "yref_e": self._yref_e, "lbx": self._lbx, "ubx": self._ubx, "zero_u": self._zero_u}
        self._ptr: dict[str, int] = {k: rows(v)[0] for k, v in vecs.items()}
        self._tracked = np.asarray(cfg.tracked, dtype=int)
        self._plain_bounds = True
        for j in range(cfg.n_u, N):  # no moves beyond the control horizon
            self.io.set_bounds(b"lbu", j, self._ptr["zero_u"])
            self.io.set_bounds(b"ubu", j, self._ptr["zero_u"])

    def reset(self) -> None:
        self.io.reset()

    def _start(self, x0: np.ndarray, warm: WarmStart | None) -> None:
        """The iterate of this solve: the previous solution shifted (``warm.x``), else the zero-move rollout."""
        lay = self.lay
        if warm is None or warm.x is None:
            self.io.reset()
            self.XL[:] = np.asarray(self._roll(x0)).T
            self.UL[:] = 0.0
        else:
            k = (lay.N + 1) * (lay.n + lay.m)
            self.XL[:] = warm.x[:k].reshape(self.XL.shape)
            self.UL[:] = warm.x[k:].reshape(self.UL.shape)
        self.XL[0] = x0
        at, io = self._at, self.io
        for j in range(lay.N + 1):
            io.set_iterate(b"x", j, at["XL"][j])
        for j in range(lay.N):
            io.set_iterate(b"u", j, at["UL"][j])

    def _set_data(self, x0: np.ndarray, R: np.ndarray, d: np.ndarray | None, margin: np.ndarray | None) -> None:
        """The measured state, the references (shifted by the disturbance estimate) and, with one, the bounds."""
        io, lay, at, ptr = self.io, self.lay, self._at, self._ptr
        io.set_bounds(b"lbx", 0, ptr["x0"])
        io.set_bounds(b"ubx", 0, ptr["x0"])
        ref = R if d is None else R - d[self._tracked]
        self._yref[1:, lay.m :] = ref[: lay.N - 1]
        for j in range(1, lay.N):
            io.set_cost(b"yref", j, at["yref"][j])
        self._yref_e[:] = ref[lay.N - 1]
        io.set_cost(b"yref", lay.N, ptr["yref_e"])
        if d is None and margin is None and self._plain_bounds:
            return
        self._lbx[:], self._ubx[:] = lay.state_bounds(d, margin)
        for j in range(1, lay.N + 1):
            io.set_bounds(b"lbx", j, ptr["lbx"])
            io.set_bounds(b"ubx", j, ptr["ubx"])
        self._plain_bounds = d is None and margin is None

    def solve(self, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray, warm: WarmStart | None = None, d=None, margin=None) -> Solution:
        """One acados solve at (z, u(k-1)) for the reference window R (Ny, p); x = [moves (Nu m); slacks]."""
        lay, io = self.lay, self.io
        x0 = self._x0
        x0[: lay.n], x0[lay.n :] = z, u_prev
        self._start(x0, warm)
        self._set_data(x0, np.asarray(R, dtype=float), d, margin)
        t0 = time.perf_counter()
        code, t_inner, iters = io.solve()
        dt = time.perf_counter() - t0
        at_u = self._at["U"]
        for j in range(lay.N):
            io.get_iterate(b"u", j, at_u[j])
        x = np.concatenate([self.U[: self.cfg.n_u].ravel(), self._slacks()])
        status = STATUS.get(code, ERROR)
        ok = bool(np.all(np.isfinite(x)))
        return Solution(
            x if ok else None,
            status if ok else ERROR,
            iterations=iters,
            solve_time=dt,
            primal_tol=PRIMAL_TOL,
            message="" if status == SOLVED else f"acados status {code}",
            solver=f"acados-{self.kind}",
            extras={"t_inner_us": 1e6 * t_inner, "acados_status": code},
        )

    def _slacks(self) -> np.ndarray:
        """The NLP's slack per (stage, bounded signal): the larger of acados' lower and upper slack."""
        if not self.n_slack:
            return np.zeros(0)
        io, at = self.io, self._at
        for j in range(1, self.lay.N + 1):
            io.get_iterate(b"sl", j, at["sl"][j])
            io.get_iterate(b"su", j, at["su"][j])
        return np.maximum(self._sl[1:], self._su[1:]).ravel()

    def shifted_iterate(self) -> np.ndarray:
        """The last solution shifted one stage (the last state repeated, the last move zero), flat: the warm start."""
        at_x = self._at["X"]
        for j in range(self.lay.N + 1):
            self.io.get_iterate(b"x", j, at_x[j])
        X = np.vstack([self.X[1:], self.X[-1:]])
        U = np.vstack([self.U[1:], np.zeros((1, self.lay.m))])
        return np.concatenate([X.ravel(), U.ravel()])

    def violation(self, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray, d=None, margin=None) -> float:
        """Largest violation of the solved problem's rows at x: the NLP's (SQP), or the rows of the RTI's QP, its
        states recomputed from the moves through the linearization at the iterate the solve started from."""
        chk = self._check
        if self.nlp is not None:
            nlp = self.nlp
            chk.inputs[0][:] = x
            chk.inputs[1][:] = nlp.params(z, u_prev, R, d, margin)
            chk()
            g = chk.outputs[0]
            return float(max(0.0, np.max(nlp.lbg - g), np.max(g - nlp.ubg), np.max(nlp.lbx - x), np.max(x - nlp.ubx)))
        lay = self.lay
        if not lay.nb:
            return 0.0
        val = self.predicted_signals(x, z, u_prev)  # an infinite bound gives -inf below, never NaN
        if d is not None:
            val = val + d[lay.signals]
        loose = 0.0 if margin is None else -margin[lay.signals]  # a back-off tightens both sides
        if self.n_slack:
            loose = loose + x[self.n_du :].reshape(lay.N, lay.nb)
        return float(max(0.0, np.max(val - loose - lay.hi), np.max(lay.lo - loose - val)))

    def predicted_signals(self, x: np.ndarray, z: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """The RTI's bounded signals at stages 1..N (N, nb) predicted from the moves in ``x`` through the dynamics
        linearized at the iterate the last solve started from (generated C; a view of its output buffer)."""
        chk, lay = self._check, self.lay
        du = chk.input["DU"]  # (m, N) column-major: stage after stage
        du[:] = 0.0
        du[: self.n_du] = x[: self.n_du]
        chk.input["x0"][: lay.n], chk.input["x0"][lay.n :] = z, u_prev
        chk()
        return chk.output["signals"].reshape(lay.N, lay.nb)


class AcadosMPC(Controller):
    """acados' SQP-RTI (``kind="rti"``) or SQP (``"sqp"``) on the paper's problem, with the shared contract:
    verification, the soft re-solve, the hold (:class:`~hcci_mpc.control.contract.Controller`)."""

    def __init__(
        self,
        model: ELM,
        config: MPCConfig,
        kind: str = "rti",
        max_iter: int | None = None,
        tol: float = DEFAULT_TOL,
        qp_iter_max: int = 100,
        globalization: str | None = None,
        **contract: Any,
    ) -> None:
        self.kind, self.options = kind, _check_options(kind, max_iter, tol, qp_iter_max, globalization)
        self.ran_as = f"acados {NLP_SOLVERS[kind]} (generated C, full condensing + HPIPM), its C interface from Python"
        super().__init__(model, config, **contract)

    def _setup(self) -> None:
        self.problems = self.pair(lambda cfg: AcadosProblem(self.model, cfg, self.kind, self.options))

    def _reset_sessions(self) -> None:
        super()._reset_sessions()
        for p in self.problems.values():
            p.reset()

    def _solve(self, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray, soft: bool, warm: WarmStart | None) -> Attempt:
        t0 = time.perf_counter_ns()
        sol = self.problems[soft].solve(z, u_prev, r, warm, self._d2, self._margin)
        t_us = (time.perf_counter_ns() - t0) / 1e3
        return Attempt(sol, None, {"t_solve_us": t_us, "t_inner_us": float(sol.extras.get("t_inner_us", math.nan))})

    def _problem_violation(self, attempt: Attempt, z: np.ndarray, u_prev: np.ndarray, r: np.ndarray) -> float:
        x = attempt.solution.x
        assert x is not None
        return self.problems[attempt.soft].violation(x, z, u_prev, r, self._d2, self._margin)

    def _next_warm(self, attempt: Attempt) -> WarmStart:
        return WarmStart(self.problems[attempt.soft].shifted_iterate())
