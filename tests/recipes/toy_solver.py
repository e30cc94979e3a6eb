"""A toy QP solver: the fast dual gradient method for exactly ``budget`` iterations (CONTRIBUTING, "Add a solver")."""

from hcci_mpc.qp import QP, Solution, WarmStart
from hcci_mpc.registry import Registry
from hcci_mpc.solvers import Backend, Ladder
from hcci_mpc.solvers import dual_gradient_fast as dgf


def solve(qp: QP, *, warm_start: WarmStart | None = None, budget: int = 20) -> Solution:
    return dgf.solve(qp, warm_start=warm_start, fixed_iterations=budget)


def register(reg: Registry[Backend]) -> None:
    reg.register(
        "toy-fixed-dual",
        Backend(
            "toy-fixed-dual",
            solve,
            description="a toy: 5 or 50 dual iterations",
            ladder=Ladder((("k5", {"budget": 5}), ("k50", {"budget": 50})), ("k50",)),
        ),
    )
