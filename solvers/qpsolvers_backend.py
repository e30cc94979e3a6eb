"""Solvers through ``qpsolvers.solve_problem`` (osqp, clarabel, proxqp, daqp, quadprog, piqp).

Settings pass through to qpsolvers unchanged; no wrapper-side default is changed. The
status comes from the solver's own report where qpsolvers forwards it (clarabel's
``status``, OSQP/PIQP/ProxQP ``info.status``); where it does not (daqp, quadprog through
qpsolvers) a failed solve is reported as ``error`` with that reason, never guessed.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from hcci_mpc.qp import QP

from .base import ERROR, INFEASIBLE, MAX_ITER, SOLVED, Solution, WarmStart

CANDIDATES = ("osqp", "clarabel", "proxqp", "daqp", "quadprog", "piqp")


def available() -> list[str]:
    """The candidate backends that qpsolvers can import here."""
    try:
        import qpsolvers
    except ImportError:
        return []
    return [s for s in CANDIDATES if s in qpsolvers.available_solvers]


def _status_text(extras: dict) -> str:
    if not extras:
        return ""
    if "status" in extras:
        return str(extras["status"])
    info = extras.get("info")
    if info is not None and hasattr(info, "status"):
        return str(info.status)
    return ""


def _iterations(extras: dict) -> int:
    info = extras.get("info") if extras else None
    for attr in ("iter", "iterations"):
        if info is not None and hasattr(info, attr):
            return int(getattr(info, attr))
    it = extras.get("iterations") if extras else None
    if it is not None:
        return int(np.ravel(it)[0])
    return 0


def _map_status(found: bool, text: str) -> str:
    t = text.lower()
    if "dual" not in t and "infeas" in t:
        return INFEASIBLE
    if "iter" in t or "max" in t:
        return MAX_ITER
    if found:
        return SOLVED
    return ERROR


def make_solve(solver: str):
    """A ``solve(qp, *, warm_start=None, **settings)`` for one qpsolvers backend."""

    def solve(qp: QP, *, warm_start: WarmStart | None = None, **settings) -> Solution:
        from qpsolvers import Problem, solve_problem

        init = None if warm_start is None else warm_start.x
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = solve_problem(Problem(qp.P, qp.q, qp.G, qp.h), solver=solver, initvals=init, **settings)
        dt = time.perf_counter() - t0
        extras = dict(res.extras or {})
        text = _status_text(extras)
        status = _map_status(bool(res.found), text)
        x = res.x if status == SOLVED else (res.x if res.x is not None else None)
        msg = "" if status == SOLVED else (text or "qpsolvers reported found=False without a reason")
        return Solution(x, status, iterations=_iterations(extras), solve_time=dt, y=res.z, message=msg,
                        extras={"status_text": text})

    solve.__name__ = f"solve_{solver}"
    return solve
