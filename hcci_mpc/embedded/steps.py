"""The one-call C steps, one row each: what the CLI exports, the build compiles, the bench registers and times and
the ECU scripts emulate all read this table.

A new C step is one row (its controller kind, its QP solver, its Python class, its settings): a row here, or a
module whose ``register(registry)`` adds it, named once in ``C_STEP_MODULES``; a new C QP solver is one row of
:data:`hcci_mpc.embedded.qp_solvers.QP_SOLVERS` plus its C file (``CONTRIBUTING.md``, ``tests/recipes/toy_c_step.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.registry import Registry

from .build import step_sources, step_spec
from .controller import EmbeddedDualMPC, EmbeddedLinearMPC, EmbeddedRTI, EmbeddedSQP
from .qp_solvers import QPSolverC, qp_solver

KINDS = ("linear", "rti", "sqp")  # the controllers hcci_step.c is written as (its HCCI_RTI / HCCI_SQP builds)


@dataclass(frozen=True)
class CStep:
    """One C step. ``name``: the bench method and ``export-c --controller`` name; ``kind``: the controller
    ``hcci_step.c`` is built as (linear MPC, SQP-RTI, SQP); ``solver``: its C QP solver; ``controller``: the
    Python class that calls it; ``settings``: the settings it runs with (they become the exported firmware's
    defaults; the QP solver's cap per QP is its row's rule, :data:`hcci_mpc.embedded.qp_solvers.QP_SOLVERS`);
    ``exported``: ``export-c`` offers it; ``emulated``: the ECU
    figures measure it by default; ``twin``:
    the bench method it is the twin of (the same controller as several calls into generated C); ``budget``: a
    budgeted step's budget in words ("" = to its own convergence); ``quick``: the quick bench runs it."""

    name: str
    kind: str
    solver: str
    controller: type[EmbeddedLinearMPC]
    twin: str
    description: str
    settings: dict[str, Any] = field(default_factory=dict)
    exported: bool = True
    emulated: bool = True
    budget: str = ""
    quick: bool = True

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputRangeError(f"CStep {self.name!r}: kind must be one of {list(KINDS)}, got {self.kind!r}")
        qp_solver(self.solver)
        if (self.controller.KIND, self.controller.SOLVER) != (self.kind, self.solver):
            raise InputRangeError(
                f"CStep {self.name!r}: its controller {self.controller.__name__} builds ({self.controller.KIND!r}, "
                f"{self.controller.SOLVER!r}), not the row's ({self.kind!r}, {self.solver!r})"
            )

    @property
    def qp_solver(self) -> QPSolverC:
        return qp_solver(self.solver)

    @property
    def iterative(self) -> bool:
        """Stops at a tolerance float round-off reaches (the SQP's steps, an iterative QP solver): a looser float
        replay tolerance."""
        return self.kind == "sqp" or self.qp_solver.iterative

    @property
    def sources(self) -> tuple[str, ...]:
        """Its C files' names (the step's own, then its QP solver's)."""
        return tuple(path.name for path in step_sources(self.solver))

    def source_paths(self) -> list[Path]:
        """Its C files."""
        return step_sources(self.solver)

    def make(self, model: ELM, config: MPCConfig, **settings: Any) -> EmbeddedLinearMPC:
        """Its controller (the row's settings, ``settings`` on top)."""
        return self.controller(model, config, **{**self.settings, **settings})

    def spec(self, model: ELM, config: MPCConfig) -> tuple[Any, ...]:
        """Its library, for :func:`hcci_mpc.codegen.compile_ahead`."""
        return step_spec(model, config, self.kind, self.solver)

    def caps(self) -> dict[str, int]:
        """The iteration caps the exported firmware's ``hcci_init`` sets (from the row's settings)."""
        s = self.settings
        out = {"sqp_max_iter": int(s["max_iter"])} if self.kind == "sqp" and "max_iter" in s else {}
        if "change_max_iter" in s:
            out["sqp_change_max_iter"] = int(s["change_max_iter"])
        return out


ADAPTIVE = {"max_iter": 1, "change_max_iter": 3}  # measured: +0.63 % closed-loop loss vs NMPC (case 2, no noise)

C_STEP_MODULES: tuple[str, ...] = ()  # extension modules, each with register(registry)
STEPS: Registry[CStep] = Registry("C step", C_STEP_MODULES)
for _row in (
    CStep("c-step-daqp", "linear", "daqp", EmbeddedLinearMPC, "compiled-daqp", "the paper's linear MPC, DAQP"),
    CStep("c-step-rti-daqp", "rti", "daqp", EmbeddedRTI, "compiled-rti-daqp", "SQP-RTI (measurement embedding), DAQP"),
    CStep("c-step-sqp-daqp", "sqp", "daqp", EmbeddedSQP, "compiled-sqp-daqp", "Gauss-Newton SQP to convergence, DAQP"),
    CStep(
        "c-step-sqp-adaptive-daqp",
        "sqp",
        "daqp",
        EmbeddedSQP,
        "compiled-sqp-adaptive-daqp",
        "SQP, one QP per cycle, up to 3 when the reference window changes, DAQP",
        settings=ADAPTIVE,
        emulated=False,
        budget="1 QP per cycle, up to 3 when the reference window changes",
    ),
    CStep(
        "c-step-dual-fast",
        "linear",
        "dual",
        EmbeddedDualMPC,
        "compiled-dual-fast",
        "the paper's linear MPC, the improved dual gradient method",
        quick=False,
    ),
):
    STEPS.register(_row.name, _row)


def c_step(name: str) -> CStep:
    """The C step called ``name``; an unknown name is an error listing the known ones."""
    return STEPS.get(name)
