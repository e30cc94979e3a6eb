"""Real-time controllers as bench methods: RTI and SQP (numpy), and the compiled (generated C) controllers.

Their state solver is the controller itself, stepped through ``controller.step`` on the common states
in order (as in its loop: its plan, warm starts and preparation carry over), so the timing is what a
control engineer would measure: the step (for RTI the feedback phase; its preparation in
``prepare_us``). The QP metrics use the paper's QP at the same state (built outside the timed step).

The compiled methods need a C compiler; without one they run their numpy twin and the bench header
says so (``compiled.available``), never a crash.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from hcci_mpc import solvers
from hcci_mpc.codegen import CompilerUnavailable
from hcci_mpc.control.compiled import CompiledLinearMPC, CompiledRTI, CompiledSQP, libraries_built, library_spec
from hcci_mpc.control.contract import Controller, solve_budget_s
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.control.rti import RTIController
from hcci_mpc.control.sqp import SQPController
from hcci_mpc.embedded.steps import STEPS, CStep
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.registry import Registry
from hcci_mpc.solvers import compiled_dual
from hcci_mpc.solvers.ladders import EXACT, Ladder

from .methods import Capabilities, ControllerMaker, Method, Spec, controller_method, qp_sizes

SQP_LADDER = Ladder(tuple((f"iter{k}", {"max_iter": k}) for k in (1, 2, 3, 5)), ())  # quick: to convergence only


def _daqp_sessions() -> Any:
    return solvers.get("daqp-direct").session_factory(budget_s=solve_budget_s())


def _daqp_buffers() -> Any:
    return solvers.get("daqp-direct").buffer_session_factory()


SOLVER_SETTINGS = ("fixed_iterations", "max_iter")
ADAPTIVE = STEPS.get("c-step-sqp-adaptive-daqp").settings  # measured: +0.63 % closed-loop loss vs NMPC (case 2, no noise)
DUAL_LADDER = Ladder(tuple((f"K{k}", {"fixed_iterations": k}) for k in (10, 20, 50, 100, 200, 500, 1000)), ("K100",))


def _ctrl(settings: dict[str, Any]) -> dict[str, Any]:
    """The controller's own settings (the rest go to its solver)."""
    return {k: v for k, v in settings.items() if k not in SOLVER_SETTINGS}


def _solver_settings(name: str, settings: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in settings.items() if k in SOLVER_SETTINGS}
    backend = solvers.get(name)
    if "fixed_iterations" not in out and backend.time_limit is not None:
        out.update(backend.time_limit(solve_budget_s()))
    return out


def _buffers(name: str, settings: dict[str, Any]) -> Any:
    return solvers.get(name).buffer_session_factory(**_solver_settings(name, settings))


def _sessions(name: str, settings: dict[str, Any]) -> Any:
    """The numpy twin's sessions: the same settings, the C's step bound and no polishing (what the C runs)."""
    twin: dict[str, Any] = {"lipschitz": "trace16"}
    if name == "dual-gradient-fast":
        twin.update(polish=False, detect_infeasible=False)
    return solvers.get(name).session_factory(**twin, **_solver_settings(name, settings))


def _compiled_or_twin(compiled: ControllerMaker, twin: ControllerMaker) -> ControllerMaker:
    """The compiled controller; its numpy twin where no C compiler works (the header says so)."""

    def make(model: ELM, cfg: MPCConfig, settings: dict[str, Any]) -> Controller:
        try:
            return compiled(model, cfg, settings)
        except CompilerUnavailable as exc:
            ctrl = twin(model, cfg, settings)
            ctrl.ran_as = f"numpy twin (generated C unavailable: {exc})"
            return ctrl

    return make


@dataclass(frozen=True)
class Entry:
    """One real-time controller method: how to make it, its ladder, what it is, what it needs generated."""

    make: ControllerMaker
    ladder: Ladder
    description: str
    capabilities: Capabilities
    libraries: Callable[[ELM, MPCConfig], list[Spec]] | None = None
    own_qp: ControllerMaker | None = None  # a trajectory-QP method's numpy twin, whose kept QP is the one it solves


def _own(twin: type, **fixed: Any) -> ControllerMaker:
    """The numpy twin that keeps its QP (``info["qp"]``): the QP a trajectory-QP method solves at the bench's state."""
    return lambda mo, c, s: twin(mo, c, _daqp_sessions(), keep_qp=True, **{**fixed, **s})


def _kind(kind: str) -> Callable[[ELM, MPCConfig], list[Spec]]:
    return lambda mo, c: [library_spec(mo, c, kind)]


def _paper_and_dual(mo: ELM, c: MPCConfig) -> list[Spec]:
    return [library_spec(mo, c, "paper"), *compiled_dual.libraries(qp_sizes(c))]


RTI = Capabilities(family="rti", judged_on="trajectory-qp", timing="feedback")
SQP = Capabilities(family="sqp", judged_on="nlp", timing="step")
LINEAR_C = Capabilities(timing="step", needs_compiler=True)


def _numpy(cls: Any, **fixed: Any) -> ControllerMaker:
    """A numpy controller on DAQP sessions (``fixed`` settings, the ladder's on top)."""
    return lambda mo, c, s: cls(mo, c, _daqp_sessions(), **{**fixed, **s})


def _daqp(compiled: Any, twin: Any, **fixed: Any) -> ControllerMaker:
    """A compiled controller on DAQP's buffers; its numpy twin (the class it compiles) where no compiler works."""
    return _compiled_or_twin(lambda mo, c, s: compiled(mo, c, _daqp_buffers(), **{**fixed, **s}), _numpy(twin, **fixed))


def _dual(variant: str) -> ControllerMaker:
    """The paper's QP data in C with a dual gradient method in C (``variant``: fast or paper); numpy twin without."""
    return _compiled_or_twin(
        lambda mo, c, s: CompiledLinearMPC(mo, c, _buffers(f"compiled-dual-gradient-{variant}", s), **_ctrl(s)),
        lambda mo, c, s: LinearMPC(mo, c, _sessions(f"dual-gradient-{variant}", s), **_ctrl(s)),
    )


SPLIT = {"embedding": "prediction"}
ON_BUFFERS = "DAQP on preallocated buffers"
MAKERS: dict[str, Entry] = {
    "rti-daqp": Entry(
        _numpy(RTIController),
        EXACT,
        "SQP-RTI along the shifted plan, one DAQP QP per cycle (numpy)",
        replace(RTI, quick=False),
        own_qp=_own(RTIController),
    ),
    "rti-split-daqp": Entry(
        _numpy(RTIController, **SPLIT),
        EXACT,
        "SQP-RTI, classic split: prepared at the predicted state, z embedded linearly (numpy)",
        replace(RTI, quick=False),
        own_qp=_own(RTIController, **SPLIT),
    ),
    "sqp-daqp": Entry(
        _numpy(SQPController), SQP_LADDER, "Gauss-Newton SQP to convergence, merit line search, DAQP (numpy)", replace(SQP, quick=False)
    ),
    "compiled-daqp": Entry(
        _daqp(CompiledLinearMPC, LinearMPC),
        EXACT,
        f"the paper's QP data in generated C, {ON_BUFFERS}",
        replace(LINEAR_C, quick=False),
        _kind("paper"),
    ),
    "compiled-sqp-adaptive-daqp": Entry(
        _daqp(CompiledSQP, SQPController, **ADAPTIVE),
        EXACT,
        "SQP in generated C, one QP per cycle (RTI-like), up to 3 when the reference window changes",
        replace(SQP, needs_compiler=True, budget="1 QP per cycle, up to 3 when the reference window changes", quick=False),
        _kind("sqp"),
    ),
    "compiled-dual-fast": Entry(
        _dual("fast"),
        DUAL_LADDER,
        "the paper's QP data and the improved dual gradient method, both generated C, on buffers",
        replace(LINEAR_C, quick=False),
        _paper_and_dual,
    ),
    "compiled-dual-paper": Entry(
        _dual("paper"),
        EXACT,
        "the paper's QP data and the paper's dual gradient method, both generated C, on buffers",
        replace(LINEAR_C, quick=False),
        _paper_and_dual,
    ),
    "compiled-rti-daqp": Entry(
        _daqp(CompiledRTI, RTIController),
        EXACT,
        f"SQP-RTI, preparation and feedback in generated C, {ON_BUFFERS}",
        replace(RTI, needs_compiler=True, quick=False),
        _kind("ltv"),
        own_qp=_own(RTIController),
    ),
    "compiled-rti-split-daqp": Entry(
        _daqp(CompiledRTI, RTIController, **SPLIT),
        EXACT,
        "SQP-RTI, classic split in generated C: preparation after the step, feedback = q, h and the solve",
        replace(RTI, needs_compiler=True, quick=False),
        _kind("ltv"),
        own_qp=_own(RTIController, **SPLIT),
    ),
    "compiled-sqp-daqp": Entry(
        _daqp(CompiledSQP, SQPController),
        SQP_LADDER,
        f"Gauss-Newton SQP, every QP and evaluation in generated C, {ON_BUFFERS}",
        replace(SQP, needs_compiler=True, quick=False),
        _kind("sqp"),
    ),
}


#: Per controller kind of a C step: its numpy twin (where no compiler works), its ladder, what it is.
C_STEP_KINDS: dict[str, tuple[type, Ladder, Capabilities]] = {
    "linear": (LinearMPC, EXACT, LINEAR_C),
    "rti": (RTIController, EXACT, replace(RTI, needs_compiler=True)),
    "sqp": (SQPController, SQP_LADDER, replace(SQP, needs_compiler=True)),
}
#: Per C QP solver: the ladder of its own settings (None: the kind's), the numpy twin's QP sessions (None: DAQP's);
#: a solver not listed has the kind's ladder and DAQP's sessions.
C_STEP_SOLVERS: dict[str, tuple[Ladder | None, str | None]] = {"daqp": (None, None), "dual": (DUAL_LADDER, "dual-gradient-fast")}


def c_step_entry(step: CStep) -> Entry:
    """A row of the C-step table as a bench method: the step, or its numpy twin where no compiler works."""
    twin_cls, ladder, caps = C_STEP_KINDS[step.kind]
    solver_ladder, sessions = C_STEP_SOLVERS.get(step.solver, (None, None))
    fixed = dict(step.settings)
    if sessions is None:
        twin = _numpy(twin_cls, **fixed)
    else:
        twin = lambda mo, c, s: twin_cls(mo, c, _sessions(sessions, s), **{**fixed, **_ctrl(s)})  # noqa: E731
    return Entry(
        _compiled_or_twin(lambda mo, c, s: step.make(mo, c, **s), twin),
        EXACT if step.settings else (solver_ladder or ladder),
        f"{step.description}, as one C function per step ({', '.join(step.sources)}: gate, observer, QP, solve, "
        "verification, fallbacks), one call from Python",
        replace(caps, c_step=step.name, budget=step.budget, quick=step.quick),
        lambda mo, c: [step.spec(mo, c)],
        own_qp=_own(twin_cls, **fixed) if step.kind == "rti" else None,
    )


def _method(name: str, e: Entry) -> Method:
    return controller_method(name, e.make, e.ladder, e.capabilities, e.description, e.libraries, ("casadi", "daqp"), e.own_qp)


def c_step_method(step: CStep) -> Method:
    """The bench method of a row of the C-step table (every row is registered as one)."""
    return _method(step.name, c_step_entry(step))


def built_libraries() -> list[dict[str, Any]]:
    """Every generated library this process loaded (controllers' and dual methods')."""
    return libraries_built() + compiled_dual.libraries_built()


def register(reg: Registry[Method]) -> None:
    for name, entry in MAKERS.items():
        reg.register(name, _method(name, entry))
    for _, step in STEPS.items():
        reg.register(step.name, c_step_method(step))
