"""A toy C QP solver (CONTRIBUTING, "A C step or a C QP solver"): its C file (``toy_qp_solver.c``, the interface of
``hcci_qp_solver.h``) and its row; it links DAQP, whose table it calls with a cap of 200 iterations."""

from pathlib import Path

from hcci_mpc.embedded import qp_solvers
from hcci_mpc.embedded.qp_solvers import QPSolverC
from hcci_mpc.registry import Registry

DAQP_FILE = str(Path(qp_solvers.__file__).parent / "hcci_qp_daqp.c")


def register(reg: Registry[QPSolverC]) -> None:
    reg.register(
        "toy",
        QPSolverC(
            "toy",
            ("toy_qp_solver.c", DAQP_FILE),
            "hcci_qp_solver_toy",
            cap=qp_solvers.daqp_cap,
            arena_bytes=qp_solvers.QP_SOLVERS.get("daqp").arena_bytes,
            vendored="daqp",
            description="a toy: DAQP capped at 200 iterations per QP",
            folder=Path(__file__).parent,
        ),
    )
