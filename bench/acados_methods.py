"""acados as bench methods, where it is installed: ``acados-rti`` (SQP-RTI) and ``acados-sqp`` (SQP to convergence),
full condensing + HPIPM, Gauss-Newton, on the same ELM, cost, bounds and soft fallback as the project's own methods
(:mod:`hcci_mpc.control.acados_mpc`). Without acados neither is registered and the bench header says why
(:data:`hcci_mpc.bench.methods.OPTIONAL`). Registered by :data:`hcci_mpc.bench.methods.OTHER_MODULES`."""

from __future__ import annotations

from typing import Any

from hcci_mpc.control.acados_mpc import AcadosMPC, solvers_built
from hcci_mpc.control.acados_runtime import acados_status
from hcci_mpc.registry import Registry
from hcci_mpc.solvers.ladders import EXACT

from .methods import OPTIONAL, Capabilities, Method, controller_method

METHODS = {
    "acados-rti": (
        "rti",
        Capabilities(family="rti", judged_on="trajectory-qp", timing="step", needs_compiler=True, numpy_fallback=False, quick=False),
        "acados SQP-RTI (one Gauss-Newton QP per cycle along the shifted previous solution, full condensing + HPIPM), "
        "generated C, its C interface from Python; step = preparation and feedback (acados' preparation uses the "
        "reference, so it cannot run before the next window is known)",
    ),
    "acados-sqp": (
        "sqp",
        Capabilities(family="sqp", judged_on="nlp", timing="step", needs_compiler=True, numpy_fallback=False, quick=False),
        "acados SQP to convergence (Gauss-Newton, full condensing + HPIPM, tolerances 1e-10), generated C, its C interface from Python",
    ),
}


def status() -> dict[str, Any]:
    """acados here (origin, version) or why not, the methods it gives, the solvers this process generated or loaded."""
    return {**acados_status(), "methods": list(METHODS), "solvers": solvers_built()}


def _maker(kind: str) -> Any:
    return lambda model, cfg, settings: AcadosMPC(model, cfg, kind=kind, **settings)


def register(reg: Registry[Method]) -> None:
    OPTIONAL["acados"] = status
    if not acados_status()["available"]:
        return
    for name, (kind, caps, text) in METHODS.items():
        reg.register(name, controller_method(name, _maker(kind), EXACT, caps, text, distributions=("casadi",)))
