"""The methods the bench compares, registered by name, each with its accuracy ladder.

A method knows how to solve the MPC problem at a given state (:class:`StateSolver`, used on
the common reference states) and how to make a controller for its own closed loop. Every
registered QP solver is a method (its ladder comes with its registration in
``hcci_mpc.solvers``); NMPC with IPOPT is registered here. Adding a method that is not a QP
solver: one module with a ``Method`` and one ``register`` line in :func:`_register_all`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from hcci_mpc import solvers
from hcci_mpc.condense import LinearizedQP
from hcci_mpc.controller import Controller, solve_budget_s
from hcci_mpc.elm import ELM
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.mpc import LinearMPC
from hcci_mpc.mpc_config import MPCConfig
from hcci_mpc.nmpc import NMPCProblem, NonlinearMPC
from hcci_mpc.qp import QP, Solution, SolverSession, WarmStart
from hcci_mpc.registry import Registry, UnknownNameError
from hcci_mpc.solvers import Ladder
from hcci_mpc.solvers.ladders import tolerance_ladder

NMPC = "nmpc-ipopt"
IPOPT_TOLS = (1e-4, 1e-6, 1e-8)
QUICK_IPOPT_TOLS = (1e-6,)


class StateSolver(Protocol):
    """Solves one method's problem at given states, in order, warm-started from its own last solution."""

    def reset(self) -> None: ...

    def solve_at(self, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray) -> tuple[QP, Solution, float]:
        """(the linear MPC's QP at this state, the method's solution, whole-step time [us])."""
        ...


@dataclass(frozen=True)
class Method:
    """A bench method: its ladder, its state solver and its closed-loop controller."""

    name: str
    ladder: Ladder
    state_solver: Callable[[ELM, MPCConfig, dict[str, Any]], StateSolver]
    controller: Callable[[ELM, MPCConfig], Controller]
    judged_on_nlp: bool = False  # NMPC's own accuracy is judged on the nonlinear problem
    distributions: tuple[str, ...] = ()  # whose versions the bench header records


class QPStateSolver:
    """Linearize, build the QP and solve it with one session of a QP backend (the controller's step)."""

    def __init__(self, model: ELM, config: MPCConfig, session: Callable[[], SolverSession]) -> None:
        self.qp_at = LinearizedQP(model, config)
        self.make_session = session
        self.reset()

    def reset(self) -> None:
        self.session = self.make_session()
        self.warm: WarmStart | None = None

    def solve_at(self, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray) -> tuple[QP, Solution, float]:
        t0 = time.perf_counter_ns()
        qp = self.qp_at.build(z, u_prev, R)
        sol = self.session.solve(qp, self.warm)
        t1 = time.perf_counter_ns()
        self.warm = qp.next_warm_start(sol)
        return qp, sol, (t1 - t0) / 1e3


class NMPCStateSolver:
    """IPOPT on the nonlinear ELM; its step time is the NLP solve (no linearization needed)."""

    def __init__(self, model: ELM, config: MPCConfig, settings: dict[str, Any]) -> None:
        self.qp_at = LinearizedQP(model, config)  # for the QP metrics of NMPC's moves
        self.problem = NMPCProblem(model, config, **settings)
        self.reset()

    def reset(self) -> None:
        self.warm: WarmStart | None = None

    def solve_at(self, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray) -> tuple[QP, Solution, float]:
        qp = self.qp_at.build(z, u_prev, R)
        t0 = time.perf_counter_ns()
        sol = self.problem.solve(z, u_prev, R, self.warm)
        t1 = time.perf_counter_ns()
        self.warm = self.problem.next_warm_start(sol)
        return qp, sol, (t1 - t0) / 1e3


def qp_method(backend: solvers.Backend) -> Method:
    """The bench method of a registered QP backend."""
    return Method(
        backend.name, backend.ladder,
        lambda model, cfg, settings: QPStateSolver(model, cfg, backend.session_factory(**settings)),
        lambda model, cfg: LinearMPC(model, cfg, backend.session_factory(budget_s=solve_budget_s())),
        distributions=backend.distributions,
    )


NMPC_METHOD = Method(
    NMPC, tolerance_ladder(lambda tol: {"tol": tol}, IPOPT_TOLS, QUICK_IPOPT_TOLS, prefix="tol"),
    lambda model, cfg, settings: NMPCStateSolver(model, cfg, settings),
    lambda model, cfg: NonlinearMPC(model, cfg),
    judged_on_nlp=True, distributions=("casadi",),
)


#: Methods that are not QP solvers (every registered QP solver is a method by itself).
OTHER_MODULES: tuple[str, ...] = ("hcci_mpc.bench.realtime_methods",)  # modules with register(registry)
OTHER_METHODS: Registry[Method] = Registry("method", modules=OTHER_MODULES)
OTHER_METHODS.register(NMPC, NMPC_METHOD)


#: Not in the quick bench by default (the full bench and ``--solvers`` run them): the numpy twins of the compiled
#: controllers and the paper's method generated to C (each costs seconds per case and adds nothing to a quick look).
FULL_ONLY = ("rti-daqp", "rti-split-daqp", "sqp-daqp", "compiled-dual-paper", "compiled-dual-gradient-paper")


def all_methods(quick: bool = False) -> list[str]:
    """Every method that can run here: the QP solvers, then the others (NMPC); ``quick``: without FULL_ONLY."""
    names = solvers.available() + [str(n) for n in OTHER_METHODS.names()]
    return [n for n in names if not (quick and n in FULL_ONLY)]


def get_method(name: str) -> Method:
    """The method called ``name``; unknown names list the known ones."""
    if name in solvers.registry():
        return qp_method(solvers.get(name))
    if name in OTHER_METHODS:
        return OTHER_METHODS.get(name)
    raise UnknownNameError(f"unknown method {name!r}; available: {', '.join(all_methods())}")


def parse_methods(text: str | None) -> list[str]:
    """A comma-separated list of method names; unknown names list the allowed ones."""
    known = all_methods()
    if text is None:
        return known
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in known]
    if bad:
        raise InputRangeError(f"unknown method(s) {bad}; allowed: {', '.join(known)}")
    return names
