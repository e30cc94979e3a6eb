"""Solvers through ``qpsolvers.solve_problem`` (osqp, clarabel, proxqp, daqp, quadprog, piqp).

Settings pass through to qpsolvers unchanged; no wrapper-side default is changed. The
status comes from the solver's own report where qpsolvers forwards it (clarabel's
``status``, OSQP/PIQP/ProxQP ``info.status``); where it does not (daqp, quadprog through
qpsolvers) a failed solve is reported as ``error`` with that reason, never guessed.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from hcci_mpc.qp import ERROR, INACCURATE, INFEASIBLE, MAX_ITER, QP, SOLVED, Solution, WarmStart
from hcci_mpc.registry import Registry

from .base import Backend
from .ladders import EXACT, Ladder, Settings, tolerance_ladder

CANDIDATES = ("osqp", "clarabel", "proxqp", "daqp", "quadprog", "piqp")
#: The distribution (PyPI name) behind each qpsolvers backend, for the bench's versions header.
DISTRIBUTIONS = {"osqp": "osqp", "clarabel": "clarabel", "proxqp": "proxsuite", "daqp": "daqp", "quadprog": "quadprog", "piqp": "piqp"}
#: Each iterative backend's own tolerance settings at one accuracy eps (active-set ones have none).
TOLERANCE_SETTINGS: dict[str, Callable[[float], Settings]] = {
    "osqp": lambda eps: {"eps_abs": eps, "eps_rel": eps},
    "clarabel": lambda eps: {"tol_gap_abs": eps, "tol_gap_rel": eps, "tol_feas": eps},
    "proxqp": lambda eps: {"eps_abs": eps},
    "piqp": lambda eps: {"eps_abs": eps, "eps_rel": eps},
}


#: Each backend's stated feasibility tolerance [constraint units] from its settings (library defaults).
PRIMAL_TOL: dict[str, Callable[[Settings, float], float]] = {
    "osqp": lambda s, hn: s.get("eps_abs", 1e-3) + s.get("eps_rel", 1e-3) * hn,
    "clarabel": lambda s, hn: s.get("tol_feas", 1e-8) * hn,
    "proxqp": lambda s, hn: s.get("eps_abs", 1e-5) + s.get("eps_rel", 0.0) * hn,
    "piqp": lambda s, hn: s.get("eps_abs", 1e-8) + s.get("eps_rel", 1e-9) * hn,
    "daqp": lambda s, hn: s.get("primal_tol", 1e-6),
    "quadprog": lambda s, hn: 1e-9 * hn,
}
#: Backends that can be told to stop after t seconds, and the setting that does it.
TIME_LIMIT = {"osqp": "time_limit", "clarabel": "time_limit"}


def ladder(solver: str) -> Ladder:
    """The tolerance ladder of an iterative backend (the quick bench runs its default only: OSQP's own ladder and the
    dual gradient method's show the trade-off there); active-set backends are exact."""
    fn = TOLERANCE_SETTINGS.get(solver)
    return EXACT if fn is None else tolerance_ladder(fn, quick=())


def available() -> list[str]:
    """The candidate backends that qpsolvers can import here."""
    try:
        import qpsolvers
    except ImportError:
        return []
    return [s for s in CANDIDATES if s in qpsolvers.available_solvers]


def _status_text(extras: dict[str, Any]) -> str:
    if not extras:
        return ""
    if "status" in extras:
        return str(extras["status"])
    info = extras.get("info")
    if info is not None and hasattr(info, "status"):
        return str(info.status)
    return ""


def _iterations(extras: dict[str, Any]) -> int:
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
    if "inaccurate" in t:
        return INACCURATE
    if found:
        return SOLVED
    return ERROR


def make_solve(solver: str) -> Callable[..., Solution]:
    """A ``solve(qp, *, warm_start=None, **settings)`` for one qpsolvers backend."""

    def solve(qp: QP, *, warm_start: WarmStart | None = None, **settings: Any) -> Solution:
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
        x = res.x if status in (SOLVED, MAX_ITER, INACCURATE) else None  # no x from a failed solve
        msg = "" if status == SOLVED else (text or "qpsolvers reported found=False without a reason")
        tol = PRIMAL_TOL[solver](settings, max(1.0, float(np.max(np.abs(qp.h)))))
        return Solution(
            x, status, iterations=_iterations(extras), solve_time=dt, y=res.z, message=msg, primal_tol=tol, extras={"status_text": text}
        )

    solve.__name__ = f"solve_{solver}"
    return solve


#: The qpsolvers backends the quick bench runs (an interior-point method; OSQP and DAQP run there by their own APIs).
QUICK = ("clarabel",)


def register(reg: Registry[Backend]) -> None:
    """One backend per solver qpsolvers can import here, named ``qpsolvers-<solver>``."""
    for s in available():
        reg.register(
            f"qpsolvers-{s}",
            Backend(
                f"qpsolvers-{s}",
                make_solve(s),
                ladder=ladder(s),
                distributions=("qpsolvers", DISTRIBUTIONS[s]),
                time_limit=_time_limit(s),
                quick=s in QUICK,
                description=f"{s} through qpsolvers",
            ),
        )


def _time_limit(solver: str) -> Callable[[float], Settings] | None:
    name = TIME_LIMIT.get(solver)
    return None if name is None else (lambda t: {name: t})
