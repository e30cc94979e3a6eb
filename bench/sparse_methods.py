"""The paper's linear MPC on the non-condensed QP, one method per sparse solver (``sparse-osqp``, ``sparse-clarabel``,
``sparse-piqp``): the remedy for the dense condensed QP's growth with the horizon, for the horizon ladder
(``hcci-mpc bench --horizon``). Registered by :data:`hcci_mpc.bench.methods.OTHER_MODULES`."""

from __future__ import annotations

from typing import Any

from hcci_mpc.control.sparse_mpc import SparseLinearMPC
from hcci_mpc.registry import Registry
from hcci_mpc.solvers.ladders import tolerance_ladder
from hcci_mpc.solvers.qpsolvers_backend import DISTRIBUTIONS, TOLERANCE_SETTINGS
from hcci_mpc.solvers.sparse_qpsolvers import solve_sparse, sparse_available

from .methods import Capabilities, Method, controller_method

#: The paper's problem, a whole controller step timed; full bench and ``--solvers`` only.
SPARSE = Capabilities(family="linear-mpc", judged_on="paper-qp", timing="step", quick=False)


def _maker(solver: str) -> Any:
    def make(model: Any, cfg: Any, settings: dict[str, Any]) -> SparseLinearMPC:
        return SparseLinearMPC(model, cfg, lambda qp, warm: solve_sparse(qp, solver, warm, **settings))

    return make


def sparse_method(solver: str) -> Method:
    return controller_method(
        f"sparse-{solver}",
        _maker(solver),
        tolerance_ladder(TOLERANCE_SETTINGS[solver], quick=()),
        SPARSE,
        f"the paper's linear MPC on the non-condensed QP (inputs and states as variables, O(N) nonzeros), {solver}'s sparse solver",
        distributions=("qpsolvers", DISTRIBUTIONS[solver]),
    )


def register(reg: Registry[Method]) -> None:
    for solver in sparse_available():
        reg.register(f"sparse-{solver}", sparse_method(solver))
