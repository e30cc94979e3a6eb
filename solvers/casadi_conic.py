"""QP plugins of CasADi's ``conic`` interface (qpoases, daqp, and others if present).

A session builds the ``conic`` Function once (dense sparsity) and calls it every cycle.
Hot start is on for qpOASES: CasADi's plugin initialises qpOASES on the first call and
hot-starts every later call from the previous active set (so a bench that re-solves one
QP would flatter it; the closed-loop bench solves a new QP each cycle). The cold
``solve`` builds a fresh Function per call. Output is silenced (``printLevel: none``,
``print_time: False``) and ``error_on_fail: False`` so failures come back as statuses.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from hcci_mpc.qp import ERROR, INFEASIBLE, MAX_ITER, QP, SOLVED, Solution, WarmStart
from hcci_mpc.registry import Registry

from .base import Backend
from .daqp_direct import exitflag_status

PLUGINS = ("qpoases", "daqp")
BASE_OPTIONS: dict[str, dict[str, Any]] = {
    "qpoases": {"printLevel": "none", "print_time": False, "error_on_fail": False},
    "daqp": {"print_time": False, "error_on_fail": False},
}


def available() -> list[str]:
    try:
        import casadi as ca
    except ImportError:
        return []
    return [p for p in PLUGINS if ca.has_conic(p)]


@contextlib.contextmanager
def _quiet_c_stdout():
    """Silence C-level stdout (qpOASES prints its banner on its first call)."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        _libc_fflush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _libc_fflush() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - non-POSIX
        pass


def _status(stats: dict) -> tuple[str, str]:
    text = str(stats.get("return_status", ""))
    if text.lstrip("-").isdigit():  # the daqp plugin reports DAQP's exit flag
        return exitflag_status(int(text)), f"DAQP exitflag {text}"
    unified = str(stats.get("unified_return_status", ""))
    if stats.get("success", False):
        return SOLVED, text
    t = (text + " " + unified).lower()
    if "infeas" in t:
        return INFEASIBLE, text
    if "iter" in t or "nwsr" in t or "limit" in t:
        return MAX_ITER, text
    return ERROR, text or unified or "CasADi conic reported failure"


class ConicSession:
    """One CasADi conic Function per closed loop (hot start for qpOASES)."""

    def __init__(self, plugin: str, **options: Any) -> None:
        self.plugin = plugin
        base: dict[str, Any] = BASE_OPTIONS.get(plugin, {"print_time": False, "error_on_fail": False})
        self.options = {**base, **options}
        self.S: Any = None
        self.shape: tuple[int, int] | None = None

    def _build(self, qp: QP) -> None:
        import casadi as ca

        self.S = ca.conic("S", self.plugin, {"h": ca.Sparsity.dense(qp.n, qp.n), "a": ca.Sparsity.dense(qp.m, qp.n)}, self.options)
        self.shape = (qp.n, qp.m)
        self.lba = np.full(qp.m, -np.inf)
        self.first_call = True

    def solve(self, qp: QP, warm_start: WarmStart | None = None) -> Solution:
        t0 = time.perf_counter()
        if self.S is None or self.shape != (qp.n, qp.m):
            with _quiet_c_stdout():
                self._build(qp)
        args = {"h": qp.P, "g": qp.q, "a": qp.G, "lba": self.lba, "uba": qp.h}
        if warm_start is not None:
            if warm_start.x is not None:
                args["x0"] = warm_start.x
            if warm_start.y is not None:
                args["lam_a0"] = warm_start.y
        if self.first_call:
            with _quiet_c_stdout():
                out = self.S(**args)
            self.first_call = False
        else:
            out = self.S(**args)
        dt = time.perf_counter() - t0
        stats = self.S.stats()
        status, text = _status(stats)
        x = np.array(out["x"]).ravel()
        y = np.maximum(np.array(out["lam_a"]).ravel(), 0.0)
        it = stats.get("iter_count", stats.get("n_iter", 0))
        tol = 1e-6 if self.plugin == "daqp" else 1e-9 * max(1.0, float(np.max(np.abs(qp.h))))  # active-set: exact
        return Solution(
            x if status == SOLVED else None,
            status,
            iterations=max(int(it or 0), 0),
            solve_time=dt,
            y=y,
            primal_tol=tol,
            message="" if status == SOLVED else text,
            extras={"status_text": text},
        )


def make_solve(plugin: str) -> Callable[..., Solution]:
    def solve(qp: QP, *, warm_start: WarmStart | None = None, **options: Any) -> Solution:
        return ConicSession(plugin, **options).solve(qp, warm_start)

    solve.__name__ = f"solve_casadi_{plugin}"
    return solve


def register(reg: Registry[Backend]) -> None:
    """One backend per CasADi conic plugin present here, named ``casadi-<plugin>``."""
    for p in available():
        reg.register(
            f"casadi-{p}",
            Backend(
                f"casadi-{p}",
                make_solve(p),
                partial(ConicSession, p),
                distributions=("casadi",),
                quick=False,
                description=f"CasADi conic plugin {p}" + (" (hot start)" if p == "qpoases" else ""),
            ),
        )
