"""The two dual gradient methods generated to C (CasADi) and run by a small C loop, on preallocated buffers.

* ``compiled-dual-gradient-fast``: the improved method of ``dual_gradient_fast`` (GPAD, adaptive restart,
  Jacobi scaling, warm multipliers, the same stopping rule), without polishing and without the Farkas
  test, with the certified step bound of ``solvers/lipschitz.py``. ``fixed_iterations=K`` runs exactly K
  iterations (the real-time mode); otherwise it stops at the tolerance or ``max_iter``. Its numpy twin is
  ``dual_gradient_fast.solve(qp, polish=False, detect_infeasible=False, lipschitz="trace16", ...)``.
* ``compiled-dual-gradient-paper``: the paper's method as published (``dual_gradient_paper``) with the
  certified step; numpy twin ``dual_gradient_paper.solve(qp, lipschitz="trace16", ...)``.

Generated per QP size (n, m): a setup function (scaling, P^-1 products, the step), one iteration and the
stopping test; the loop around them is C written here (``_DRIVER``), with a wall-clock limit checked every
10 iterations. A session is bound to the caller's buffers (``buffer_session``), or :func:`solve` copies a
``QP`` into its own (for the QP sets and the tests).
"""

from __future__ import annotations

import ctypes
import time
from typing import Any

import numpy as np

from hcci_mpc.codegen import Library, build_library
from hcci_mpc.qp import CERTIFIED_VIOLATION, MAX_ITER, QP, SOLVED, RowBlock, Solution, WarmStart
from hcci_mpc.registry import Registry

from .base import Backend
from .ladders import iteration_ladder
from .lipschitz import SQUARINGS

FAST, PAPER = "compiled-dual-gradient-fast", "compiled-dual-gradient-paper"
CLOCK_EVERY = 10
LINSOL = "ldl"  # CasADi's generated LDL' factorization of the (positive definite) Hessian

_DRIVER = r"""
#include <string.h>
#include <time.h>
static double now_s(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
static casadi_real W_IT[SZW_IT + 1], W_CV[SZW_CV + 1];
static casadi_int IW_IT[SZIW_IT + 1], IW_CV[SZIW_CV + 1];
/* GPAD loop: y, g, x hold the start and return the last iterate; returns 1 if the stopping test holds. */
int PREFIX_fast_run(const casadi_real* Gst, const casadi_real* hs, const casadi_real* Bs, const casadi_real* Pq,
                    const casadi_real* D, const casadi_real* q, const casadi_real* par, casadi_real* y, casadi_real* g,
                    casadi_real* x, long long* out) {
  /* par: invL, K, check (0/1), eps_primal, eps_gap, time_limit [s] (<= 0: none) */
  static casadi_real y_prev[M], g_prev[M], y_new[M], g_new[M], x_new[N];
  casadi_real theta = 1, theta_prev = 1, th_new, thp_new, rst, conv = 0, eps[2] = {par[3], par[4]};
  long long K = (long long) par[1], it, restarts = 0; int check = par[2] != 0; double t0 = now_s();
  memcpy(y_prev, y, sizeof y_prev); memcpy(g_prev, g, sizeof g_prev);
  const casadi_real* cv_arg[7] = {x, y, g, D, hs, q, eps}; casadi_real* cv_res[1] = {&conv};
  if (check) { PREFIX_fast_conv(cv_arg, cv_res, IW_CV, W_CV, 0); if (conv != 0) { out[0] = 0; out[1] = 0; return 1; } }
  const casadi_real* it_arg[11] = {y, y_prev, g, g_prev, &theta, &theta_prev, Gst, hs, Bs, Pq, par};
  casadi_real* it_res[6] = {y_new, g_new, x_new, &th_new, &thp_new, &rst};
  for (it = 1; it <= K; ++it) {
    PREFIX_fast_iter(it_arg, it_res, IW_IT, W_IT, 0);
    memcpy(y_prev, y, sizeof y_prev); memcpy(g_prev, g, sizeof g_prev);
    memcpy(y, y_new, sizeof y_new); memcpy(g, g_new, sizeof g_new); memcpy(x, x_new, sizeof x_new);
    theta = th_new; theta_prev = thp_new; restarts += rst != 0;
    if (par[5] > 0 && it % CLOCK_EVERY == 0 && now_s() - t0 > par[5]) break;
    if (check) { PREFIX_fast_conv(cv_arg, cv_res, IW_CV, W_CV, 0); if (conv != 0) { out[0] = it; out[1] = restarts; return 1; } }
  }
  out[0] = it > K ? K : it; out[1] = restarts;
  PREFIX_fast_conv(cv_arg, cv_res, IW_CV, W_CV, 0);
  return conv != 0;
}
static casadi_real W_P[SZW_P + 1]; static casadi_int IW_P[SZIW_P + 1];
/* The paper's iteration lam <- max(lam + s (Lam1 lam + Lam2), 0), the test before every update. */
int PREFIX_paper_run(const casadi_real* Lam1, const casadi_real* Lam2, const casadi_real* Wet, const casadi_real* Ww,
                     const casadi_real* h, const casadi_real* q, const casadi_real* par, casadi_real* lam, casadi_real* x,
                     long long* out) {
  /* par: step, max_iter, eps_primal, eps_gap, time_limit [s] */
  static casadi_real lam_new[M];
  casadi_real conv = 0; long long it, max_iter = (long long) par[1]; double t0 = now_s();
  const casadi_real* arg[8] = {lam, Lam1, Lam2, Wet, Ww, h, q, par}; casadi_real* res[3] = {lam_new, x, &conv};
  for (it = 0; it <= max_iter; ++it) {
    PREFIX_paper_iter(arg, res, IW_P, W_P, 0);
    if (conv != 0) { out[0] = it; return 1; }
    if (it == max_iter || (par[4] > 0 && it % CLOCK_EVERY == 0 && now_s() - t0 > par[4])) break;
    memcpy(lam, lam_new, sizeof lam_new);
  }
  out[0] = it; return 0;
}
"""


def _symbolic(n: int, m: int, prefix: str) -> list[Any]:
    """The generated functions for QPs of n variables and m rows (see the module docstring)."""
    import casadi as ca

    P, Gt, q, h = ca.MX.sym("P", n, n), ca.MX.sym("Gt", n, m), ca.MX.sym("q", n), ca.MX.sym("h", m)
    y0 = ca.MX.sym("y0", m)
    rhs = ca.solve(P, ca.horzcat(Gt, q), LINSOL)  # one factorization for P^-1 [G' q]
    PinvGt, Pinv_q = rhs[:, :m], rhs[:, m]
    d = ca.sum1(Gt * PinvGt).T  # diag(G P^-1 G')
    D = 1.0 / ca.sqrt(ca.fmax(d, 1e-300))
    Gst, hs, Bs = Gt * ca.repmat(D.T, n, 1), h * D, PinvGt * ca.repmat(D.T, n, 1)  # Gs' = G' D, P^-1 Gs'
    invL = 1.0 / _trace_bound(ca, ca.mtimes(Bs, Gst.T))
    y = ca.fmax(y0, 0) / D
    x = -Pinv_q - ca.mtimes(Bs, y)
    g = ca.mtimes(Gst.T, x) - hs
    setup = ca.Function(
        f"{prefix}_fast_setup",
        [P, Gt, q, h, y0],
        [Gst, hs, Bs, Pinv_q, D, invL, y, g, x],
        ["P", "Gt", "q", "h", "y0"],
        ["Gst", "hs", "Bs", "Pq", "D", "invL", "y", "g", "x"],
    )
    return [setup, *_fast_kernels(ca, n, m, prefix), *_paper_functions(ca, n, m, prefix, P, Gt, q, h)]


def _trace_bound(ca: Any, M: Any) -> Any:
    """solvers/lipschitz.trace_power_bound, symbolically."""
    t = ca.trace(M)
    A = M / t
    for _ in range(SQUARINGS):
        A = ca.mtimes(A, A)
    return t * ca.trace(A) ** (1.0 / 2**SQUARINGS)


def _fast_kernels(ca: Any, n: int, m: int, prefix: str) -> list[Any]:
    y, y_prev, g, g_prev = (ca.SX.sym(k, m) for k in ("y", "y_prev", "g", "g_prev"))
    theta, theta_prev = ca.SX.sym("theta"), ca.SX.sym("theta_prev")
    Gst, hs, Bs, Pq, par = ca.SX.sym("Gst", n, m), ca.SX.sym("hs", m), ca.SX.sym("Bs", n, m), ca.SX.sym("Pq", n), ca.SX.sym("par", 6)
    beta = theta * (1.0 / theta_prev - 1.0)
    w, gw = y + beta * (y - y_prev), g + beta * (g - g_prev)
    y_new = ca.fmax(w + par[0] * gw, 0)
    x_new = -Pq - ca.mtimes(Bs, y_new)
    g_new = ca.mtimes(Gst.T, x_new) - hs
    restart = ca.dot(y_new - w, y_new - y) < 0
    th_next = 0.5 * (ca.sqrt(theta**4 + 4.0 * theta**2) - theta**2)
    it = ca.Function(
        f"{prefix}_fast_iter",
        [y, y_prev, g, g_prev, theta, theta_prev, Gst, hs, Bs, Pq, par],
        [y_new, g_new, x_new, ca.if_else(restart, 1.0, th_next), ca.if_else(restart, 1.0, theta), restart],
        {"cse": True},
    )
    x, D, q, eps = ca.SX.sym("x", n), ca.SX.sym("D", m), ca.SX.sym("q", n), ca.SX.sym("eps", 2)
    J = 0.5 * ca.dot(q, x) - 0.5 * ca.dot(y, g + hs)
    conv = ca.logic_and(ca.mmax(g / D) <= eps[0], ca.fabs(ca.dot(y, g)) <= eps[1] * ca.fmax(1.0, ca.fabs(J)))
    return [it, ca.Function(f"{prefix}_fast_conv", [x, y, g, D, hs, q, eps], [conv], {"cse": True})]


def _paper_functions(ca: Any, n: int, m: int, prefix: str, P: Any, Gt: Any, q: Any, h: Any) -> list[Any]:
    rhs = ca.solve(P, ca.horzcat(Gt, q), LINSOL)
    Wet, Ww = rhs[:, :m], rhs[:, m]  # W1^-1 E', W1^-1 W2
    Lam1, Lam2 = -ca.mtimes(Gt.T, Wet), -h - ca.mtimes(Gt.T, Ww)
    step = 1.0 / _trace_bound(ca, ca.mtimes(Wet, Gt.T))
    setup = ca.Function(
        f"{prefix}_paper_setup", [P, Gt, q, h], [Lam1, Lam2, Wet, Ww, step], ["P", "Gt", "q", "h"], ["Lam1", "Lam2", "Wet", "Ww", "step"]
    )
    lam, L1, L2, We, Wv, hh, qq, par = (
        ca.MX.sym("lam", m),
        ca.MX.sym("Lam1", m, m),
        ca.MX.sym("Lam2", m),
        ca.MX.sym("Wet", n, m),
        ca.MX.sym("Ww", n),
        ca.MX.sym("h", m),
        ca.MX.sym("q", n),
        ca.MX.sym("par", 5),
    )
    g = ca.mtimes(L1, lam) + L2
    x = -(Wv + ca.mtimes(We, lam))
    J = 0.5 * ca.dot(qq, x) - 0.5 * ca.dot(lam, g + hh)
    conv = ca.logic_and(ca.mmax(g) <= par[2], ca.fabs(ca.dot(lam, g)) <= par[3] * ca.fmax(1.0, ca.fabs(J)))
    it = ca.Function(f"{prefix}_paper_iter", [lam, L1, L2, We, Wv, hh, qq, par], [ca.fmax(lam + par[0] * g, 0), x, conv])
    return [setup, it]


_LIBS: dict[tuple[int, int], Library] = {}


def library_spec(n: int, m: int) -> tuple[str, list[Any], str]:
    """(name, functions, extra C: the loop driver) of the library for QPs of n variables and m rows."""
    prefix = f"dg{n}x{m}"
    funcs = _symbolic(n, m, prefix)
    sizes = {f"SZW_{k}": int(f.sz_w()) for k, f in (("IT", funcs[1]), ("CV", funcs[2]), ("P", funcs[4]))}
    sizes |= {f"SZIW_{k}": int(f.sz_iw()) for k, f in (("IT", funcs[1]), ("CV", funcs[2]), ("P", funcs[4]))}
    defs = "".join(f"#define {k} {v}\n" for k, v in {**sizes, "M": m, "N": n, "CLOCK_EVERY": CLOCK_EVERY}.items())
    return f"hcci_dual_{prefix}", funcs, "\n" + defs + _DRIVER.replace("PREFIX", prefix)


def library(n: int, m: int) -> Library:
    """The generated library for QPs of n variables and m rows (built once per process, cached on disk)."""
    if (n, m) not in _LIBS:
        _LIBS[(n, m)] = build_library(*library_spec(n, m))
    return _LIBS[(n, m)]


def libraries_built() -> list[dict[str, Any]]:
    """What this process built or loaded: path, compile seconds (0 when cached) and footprint."""
    return [lib.describe() for lib in _LIBS.values()]


def _ptr(a: np.ndarray) -> int:
    return a.ctypes.data


class _Session:
    """Shared: the library for this QP size, bound to the caller's buffers P (n, n), G (m, n), q, h."""

    def __init__(self, P: np.ndarray, G: np.ndarray, q: np.ndarray, h: np.ndarray, time_limit: float | None) -> None:
        n, m = q.shape[0], h.shape[0]
        self.lib, self.prefix, self.n, self.m = library(n, m), f"dg{n}x{m}", n, m
        self.buffers = {"P": P.reshape(-1), "Gt": G.reshape(-1), "q": q, "h": h}
        self.q, self.h = q, h
        self.time_limit = 0.0 if time_limit is None else float(time_limit)
        self.out = np.zeros(2, dtype=np.int64)

    def _runner(self, name: str, n_args: int) -> Any:
        fn = getattr(self.lib.handle, f"{self.prefix}_{name}")
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p] * n_args
        return fn


class FastSession(_Session):
    """compiled-dual-gradient-fast on buffers (see the module docstring)."""

    def __init__(
        self,
        P: np.ndarray,
        G: np.ndarray,
        q: np.ndarray,
        h: np.ndarray,
        *,
        fixed_iterations: int | None = None,
        max_iter: int = 5000,
        eps_primal: float = 1e-6,
        eps_gap: float = 1e-6,
        time_limit: float | None = None,
        blocks: tuple[RowBlock, ...] = (),
        n_du: int | None = None,
    ) -> None:
        super().__init__(P, G, q, h, time_limit)
        self.setup = self.lib.function(f"{self.prefix}_fast_setup", inputs=self.buffers)
        o = self.setup.output
        self.y0, self.y, self.x, self.D = self.setup.input["y0"], o["y"], o["x"], o["D"]
        check = fixed_iterations is None
        K = max_iter if fixed_iterations is None else int(fixed_iterations)
        self.par = np.array([0.0, K, float(check), eps_primal, eps_gap, self.time_limit])
        self.invL = o["invL"]
        # fixed K: the feasibility the certified K guarantees (bench/certify.py), else the stopping rule's
        self.eps_primal = eps_primal if check else max(eps_primal, CERTIFIED_VIOLATION)
        run = self._runner("fast_run", 11)
        args = tuple(
            _ptr(a) for a in (o["Gst"], o["hs"], o["Bs"], o["Pq"], o["D"], q, self.par, o["y"], o["g"], o["x"], self.out)
        )  # the buffers never move: pointers taken once
        self._run = lambda: run(*args)
        sb = next((b for b in blocks if b.name == "slack"), None)
        self._slack = None if sb is None or n_du is None or sb.stop - sb.start != q.shape[0] - n_du else (sb.rows, n_du)

    def solve(self, warm_y: np.ndarray | None = None) -> Solution:
        t0 = time.perf_counter()
        if warm_y is not None:
            self.y0[:] = warm_y
        else:  # dual_gradient_fast's cold start: zeros, a soft QP's slack rows at their l1 weight
            self.y0[:] = 0.0
            if self._slack is not None:
                np.maximum(self.q[self._slack[1] :], 0.0, out=self.y0[self._slack[0]])
        self.setup()
        self.par[0] = self.invL[0]
        flag = self._run()
        return Solution(
            self.x.copy(),
            SOLVED if flag else MAX_ITER,
            iterations=int(self.out[0]),
            solve_time=time.perf_counter() - t0,
            y=self.y * self.D,
            primal_tol=self.eps_primal,
            extras={"L": 1.0 / float(self.invL[0]), "restarts": int(self.out[1])},
        )


class PaperSession(_Session):
    """compiled-dual-gradient-paper on buffers (see the module docstring)."""

    def __init__(
        self,
        P: np.ndarray,
        G: np.ndarray,
        q: np.ndarray,
        h: np.ndarray,
        *,
        max_iter: int = 20000,
        eps_primal: float = 1e-6,
        eps_gap: float = 1e-6,
        time_limit: float | None = None,
        blocks: tuple[RowBlock, ...] = (),
        n_du: int | None = None,
    ) -> None:
        super().__init__(P, G, q, h, time_limit)
        self.setup = self.lib.function(f"{self.prefix}_paper_setup", inputs=self.buffers)
        o = self.setup.output
        self.lam, self.x = np.zeros(self.m), np.zeros(self.n)
        self.par = np.array([0.0, max_iter, eps_primal, eps_gap, self.time_limit])
        self.step, self.eps_primal = o["step"], eps_primal
        run = self._runner("paper_run", 10)
        args = tuple(_ptr(a) for a in (o["Lam1"], o["Lam2"], o["Wet"], o["Ww"], h, q, self.par, self.lam, self.x, self.out))
        self._run = lambda: run(*args)

    def solve(self, warm_y: np.ndarray | None = None) -> Solution:
        t0 = time.perf_counter()
        if warm_y is None:
            self.lam[:] = 0.0
        else:
            np.maximum(warm_y, 0.0, out=self.lam)
        self.setup()
        self.par[0] = self.step[0]
        flag = self._run()
        return Solution(
            self.x.copy(),
            SOLVED if flag else MAX_ITER,
            iterations=int(self.out[0]),
            solve_time=time.perf_counter() - t0,
            y=self.lam.copy(),
            primal_tol=self.eps_primal,
            extras={"step": float(self.step[0])},
        )


def _on_copies(cls: type[FastSession] | type[PaperSession]) -> Any:
    """A cold ``solve(qp, warm_start=None, **settings)`` that copies the QP into fresh buffers."""

    def solve(qp: QP, *, warm_start: WarmStart | None = None, **settings: Any) -> Solution:
        P, G, q, h = (np.ascontiguousarray(a, dtype=float).copy() for a in (qp.P, qp.G, qp.q, qp.h))
        session = cls(P, G, q, h, blocks=qp.blocks, n_du=qp.n_du, **settings)
        return session.solve(None if warm_start is None else warm_start.y)

    return solve


def libraries(sizes: list[tuple[int, int]]) -> list[tuple[str, list[Any], str]]:
    """The generated libraries of the dual methods for QPs of these sizes (n, m), to compile ahead."""
    return [library_spec(n, m) for n, m in sorted(set(sizes))]


def register(reg: Registry[Backend]) -> None:
    reg.register(
        FAST,
        Backend(
            FAST,
            _on_copies(FastSession),
            ladder=iteration_ladder("fixed_iterations"),
            buffer_session=FastSession,
            time_limit=lambda t: {"time_limit": t},
            libraries=libraries,
            quick=False,
            description="the improved dual gradient method generated to C (certified step)",
        ),
    )
    reg.register(
        PAPER,
        Backend(
            PAPER,
            _on_copies(PaperSession),
            ladder=iteration_ladder("max_iter"),
            buffer_session=PaperSession,
            time_limit=lambda t: {"time_limit": t},
            libraries=libraries,
            quick=False,
            description="the paper's dual gradient method generated to C (certified step)",
        ),
    )
