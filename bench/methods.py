"""The methods the bench compares, registered by name, each with its accuracy ladder.

A method knows how to solve the MPC problem at a given state (:class:`StateSolver`, used on
the common reference states), how to make a controller for its own closed loop, and what it is
(:class:`Capabilities`, read by the runner, the check and the report). Every registered QP solver is a
method (its ladder comes with its registration in ``hcci_mpc.solvers``); NMPC with IPOPT is registered
here. Adding a controller: one module whose ``register(registry)`` adds a :func:`controller_method`, named
once in :data:`OTHER_MODULES` (CONTRIBUTING.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from hcci_mpc import solvers
from hcci_mpc.control.contract import Controller, solve_budget_s
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.control.nmpc import NMPCProblem, NonlinearMPC
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.condense import LinearizedQP, QPBuilder
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.qp import QP, Solution, SolverSession, WarmStart
from hcci_mpc.registry import Registry, UnknownNameError
from hcci_mpc.solvers import Ladder
from hcci_mpc.solvers.ladders import EXACT, tolerance_ladder

NMPC = "nmpc-ipopt"
IPOPT_TOLS = (1e-4, 1e-6, 1e-8)
QUICK_IPOPT_TOLS: tuple[float, ...] = ()  # the quick bench runs IPOPT at its reference tolerance only


class StateSolver(Protocol):
    """Solves one method's problem at given states, in order, warm-started from its own last solution."""

    @property
    def ran_as(self) -> str:
        """What executed the method's problem (numpy, generated C, a numpy twin and why, ...)."""
        ...

    def reset(self) -> None: ...

    def solve_at(self, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray) -> tuple[QP, Solution, float]:
        """(the linear MPC's QP at this state, the method's solution, whole-step time [us])."""
        ...


def time_at(solver: StateSolver, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray) -> float:
    """The timed step [us] at one state with only what the method itself does around it (the clean timing pass):
    a solver's own ``time_at`` if it has one (a controller: its step alone, no QP built for the metrics), else
    ``solve_at``'s time (a QP solver's solve of the QP it is handed)."""
    own = getattr(solver, "time_at", None)
    return float(own(z, u_prev, R)) if own is not None else solver.solve_at(z, u_prev, R)[2]


FAMILIES = ("linear-mpc", "rti", "sqp", "nmpc")
JUDGED_ON = ("paper-qp", "trajectory-qp", "nlp")
TIMINGS = ("solve", "step", "feedback")
Spec = tuple[Any, ...]  # a library to generate: (name, CasADi functions, extra C[, compiler arguments])


@dataclass(frozen=True)
class Capabilities:
    """What a method is, declared where it is registered; the runner, the check and the report read only this.

    ``family``: the paper's linear MPC with a QP solver, RTI, SQP or NMPC. ``judged_on``: the problem it solves
    (the paper's QP, the QP along a trajectory, the NLP). ``timing``: what the bench times as its cost
    (``solve``: the solver call alone, the QP solver's or IPOPT's; ``step``: the whole controller step;
    ``feedback``: the step's feedback phase, the preparation for the next cycle timed apart).
    ``needs_compiler``: it runs generated C (its numpy twin where no compiler works). ``quick``: the quick bench
    runs it. ``budget``: a budgeted method's budget, in words ("" = it runs to its own convergence). ``c_step``: the
    one-call C step it runs (a name of ``hcci_mpc.embedded.steps.STEPS``; the bench measures its C time, footprint and
    emulated figures)."""

    family: str = "linear-mpc"
    judged_on: str = "paper-qp"
    timing: str = "solve"
    needs_compiler: bool = False
    quick: bool = True
    budget: str = ""
    numpy_fallback: bool = True  # with needs_compiler: a numpy twin runs where the generated C cannot (else not run)
    c_step: str = ""  # the one-call C step it runs (a name of hcci_mpc.embedded.steps.STEPS; "" = none)

    def __post_init__(self) -> None:
        for name, allowed in (("family", FAMILIES), ("judged_on", JUDGED_ON), ("timing", TIMINGS)):
            if getattr(self, name) not in allowed:
                raise InputRangeError(f"Capabilities.{name} must be one of {list(allowed)}, got {getattr(self, name)!r}")

    @property
    def controller_timed(self) -> bool:
        """Timed as a whole controller step (its cost is the code around the solve too), not as a QP solve."""
        return self.timing != "solve"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Capabilities:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


@dataclass(frozen=True)
class Method:
    """A bench method: its ladder, its state solver, its closed-loop controller and its capabilities."""

    name: str
    ladder: Ladder
    state_solver: Callable[[ELM, MPCConfig, dict[str, Any]], StateSolver]
    controller: Callable[[ELM, MPCConfig], Controller]
    capabilities: Capabilities = Capabilities()
    distributions: tuple[str, ...] = ()  # whose versions the bench header records
    libraries: Callable[[ELM, MPCConfig], list[Spec]] | None = None  # generated C to compile ahead of any timing
    description: str = ""


class QPStateSolver:
    """Linearize, build the QP and solve it with one session of a QP backend (the controller's step)."""

    def __init__(self, model: ELM, config: MPCConfig, session: Callable[[], SolverSession], ran_as: str = "numpy") -> None:
        self.qp_at = LinearizedQP(model, config)
        self.make_session = session
        self.ran_as = ran_as  # the QP data in numpy; the solver as it is (a C solver runs only where it compiles)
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
        self.ran_as = NonlinearMPC.ran_as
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


class ControllerStateSolver:
    """A controller stepped on the bench's states; its info becomes the row's solution and timings. ``own``: for a
    method that solves a QP of its own (an RTI's, along its trajectory), a twin stepped in lockstep outside the
    timed step whose kept QP is that QP: the method's moves are scored against its exact solution
    (``extras["subopt_own_qp"]``)."""

    def __init__(self, model: ELM, config: MPCConfig, make: Callable[[], Controller], own: Callable[[], Controller] | None = None) -> None:
        self.qp_at = LinearizedQP(model, config)
        self.make, self.make_own = make, own
        self.reset()

    def reset(self) -> None:
        self.controller = self.make()
        self.own = None if self.make_own is None else self.make_own()

    @property
    def ran_as(self) -> str:
        return self.controller.ran_as

    def solve_at(self, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray) -> tuple[QP, Solution, float]:
        _, info = self.controller.step(z, u_prev, R)
        qp = self.qp_at.build(z, u_prev, R)  # for the QP metrics, outside the timed step
        x = None if info["du_full"] is None else np.concatenate([info["du_full"], np.zeros(qp.n - len(info["du_full"]))])
        sol = Solution(
            x,
            info["status"],
            iterations=int(info["iterations"]),
            solve_time=info["t_solve_us"] / 1e6,
            primal_tol=info["primal_tol"],
            extras={
                "t_prepare_us": info.get("t_prepare_us", 0.0),
                "t_inner_us": info.get("t_inner_us", float("nan")),
                "verified": bool(info["verified"]),
            },
        )
        if self.own is not None:  # outside the timed step
            sol.extras["subopt_own_qp"] = own_qp_subopt(self.own.step(z, u_prev, R)[1], info)
        return qp, sol, float(info.get("t_feedback_us", info["t_step_us"]))

    def time_at(self, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray) -> float:
        """The controller's step alone [us] (as ``solve_at`` times it, without the QP built for the metrics)."""
        info = self.controller.step(z, u_prev, R)[1]
        return float(info.get("t_feedback_us", info["t_step_us"]))


ControllerMaker = Callable[[ELM, MPCConfig, dict[str, Any]], Controller]  # (model, config, settings) -> controller


def own_qp_subopt(own_info: dict[str, Any], info: dict[str, Any]) -> float:
    """(J(x) - J*)/max(|J*|, 1e-9) on the QP the twin kept (the method's own QP at this state; constant dropped), x
    the method's moves with the smallest slacks they need (soft mode); NaN where the method applied no primary-QP
    solution (a fallback) or the QP has no exact solution."""
    qp, du = own_info.get("qp"), info.get("du_full")
    if qp is None or du is None or info.get("fallback") or own_info.get("fallback"):
        return float("nan")
    x_star, status = solvers.exact_solve(qp)
    if x_star is None:
        return float("nan")
    x = np.zeros(qp.n)
    x[: qp.n_du] = du
    if qp.n > qp.n_du:  # each slack at the largest residual of its rows (the cheapest feasible slack for these moves)
        slack_cols = qp.G[:, qp.n_du :] < 0
        resid = qp.G[:, : qp.n_du] @ du - qp.h
        x[qp.n_du :] = [max(0.0, float(np.max(resid[col]))) if col.any() else 0.0 for col in slack_cols.T]
    J_star = qp.objective(x_star) - qp.const
    return (qp.objective(x) - qp.const - J_star) / max(abs(J_star), 1e-9)


def controller_method(
    name: str,
    make: ControllerMaker,
    ladder: Ladder = EXACT,
    capabilities: Capabilities = Capabilities(),
    description: str = "",
    libraries: Callable[[ELM, MPCConfig], list[Spec]] | None = None,
    distributions: tuple[str, ...] = (),
    own_qp: ControllerMaker | None = None,
) -> Method:
    """The bench method of a controller: stepped on the bench's states by its own ``step`` (plan, warm starts and
    preparation carry over as in its loop), and in its own closed loop with its default settings."""
    return Method(
        name,
        ladder,
        lambda model, cfg, settings: ControllerStateSolver(
            model, cfg, lambda: make(model, cfg, settings), None if own_qp is None else (lambda: own_qp(model, cfg, settings))
        ),
        lambda model, cfg: make(model, cfg, {}),
        capabilities,
        distributions=distributions,
        libraries=libraries,
        description=description,
    )


def qp_sizes(cfg: MPCConfig) -> list[tuple[int, int]]:
    """The (n, m) of this configuration's hard and soft QPs."""
    return sorted({(b.n_vars, b.n_rows) for b in (QPBuilder(cfg), QPBuilder(cfg.replace(mode="soft")))})


def qp_method(backend: solvers.Backend) -> Method:
    """The bench method of a registered QP backend (the paper's linear MPC with it)."""
    libs = backend.libraries
    return Method(
        backend.name,
        backend.ladder,
        lambda model, cfg, settings: QPStateSolver(
            model, cfg, backend.session_factory(**settings), "numpy QP data, solver in generated C" if libs else "numpy"
        ),
        lambda model, cfg: LinearMPC(model, cfg, backend.session_factory(budget_s=solve_budget_s())),
        Capabilities(needs_compiler=libs is not None, quick=backend.quick, numpy_fallback=libs is None),
        distributions=backend.distributions,
        libraries=None if libs is None else (lambda model, cfg: libs(qp_sizes(cfg))),
        description=backend.description,
    )


NMPC_METHOD = Method(
    NMPC,
    tolerance_ladder(lambda tol: {"tol": tol}, IPOPT_TOLS, QUICK_IPOPT_TOLS, prefix="tol"),
    lambda model, cfg, settings: NMPCStateSolver(model, cfg, settings),
    lambda model, cfg: NonlinearMPC(model, cfg),
    Capabilities(family="nmpc", judged_on="nlp"),
    distributions=("casadi",),
    description="nonlinear MPC: IPOPT on the ELM, single shooting (the reference)",
)


#: Methods that are not QP solvers (every registered QP solver is a method by itself).
OTHER_MODULES: tuple[str, ...] = (  # modules with register(registry)
    "hcci_mpc.bench.realtime_methods",
    "hcci_mpc.bench.sparse_methods",
    "hcci_mpc.bench.acados_methods",
)
OTHER_METHODS: Registry[Method] = Registry("method", modules=OTHER_MODULES)
OTHER_METHODS.register(NMPC, NMPC_METHOD)
#: Optional libraries whose methods register only where they are installed: name -> status() with ``available``,
#: ``reason`` (where not), ``methods`` (the names they give); filled by their modules' ``register``.
OPTIONAL: dict[str, Callable[[], dict[str, Any]]] = {}


def optional_status() -> dict[str, dict[str, Any]]:
    """Each optional library's status (the bench header: what it gives here, or why not)."""
    OTHER_METHODS.names()  # loads the modules, which fill OPTIONAL
    return {name: status() for name, status in sorted(OPTIONAL.items())}


def all_methods(quick: bool = False) -> list[str]:
    """Every method that can run here: the QP solvers, then the others (NMPC); ``quick``: those that declare it."""
    names = solvers.available() + [str(n) for n in OTHER_METHODS.names()]
    return [n for n in names if not quick or get_method(n).capabilities.quick]


def capabilities_of(row: dict[str, Any]) -> Capabilities:
    """A result row's capabilities: as saved with it, else (results written before they were) the registered
    method's, else a QP solver's."""
    if isinstance(row.get("capabilities"), dict):
        return Capabilities.from_dict(row["capabilities"])
    try:
        return get_method(str(row["method"])).capabilities
    except UnknownNameError:
        return Capabilities()


def get_method(name: str) -> Method:
    """The method called ``name``; unknown names list the known ones."""
    if name in solvers.registry():
        return qp_method(solvers.get(name))
    if name in OTHER_METHODS:
        return OTHER_METHODS.get(name)
    missing = needs_optional([name])
    if missing:
        raise UnknownNameError(missing)
    raise UnknownNameError(f"unknown method {name!r}; available: {', '.join(all_methods())}")


def needs_optional(names: list[str]) -> str:
    """For the names that are methods of an optional library missing here: what each needs and how to add it
    (one line), else ""."""
    absent = {lib: st for lib, st in optional_status().items() if not st["available"]}
    missing = [(n, lib) for lib, st in absent.items() for n in st["methods"] if n in names]
    return "; ".join(f"{n} needs {lib}, not available here: {absent[lib]['reason']}" for n, lib in missing)


def parse_methods(text: str | None) -> list[str]:
    """A comma-separated list of method names; unknown names list the allowed ones."""
    known = all_methods()
    if text is None:
        return known
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in known]
    missing = needs_optional(bad)
    if missing:
        raise InputRangeError(missing)
    if bad:
        raise InputRangeError(f"unknown method(s) {bad}; allowed: {', '.join(known)}")
    return names
