"""A toy C step (CONTRIBUTING, "A C step or a C QP solver"): the paper's linear MPC with the toy C QP solver."""

from hcci_mpc.embedded.controller import EmbeddedLinearMPC
from hcci_mpc.embedded.steps import CStep
from hcci_mpc.registry import Registry


class ToyStep(EmbeddedLinearMPC):
    """The linear C step built with the toy QP solver."""

    SOLVER = "toy"


def register(reg: Registry[CStep]) -> None:
    reg.register("c-step-toy", CStep("c-step-toy", "linear", "toy", ToyStep, "compiled-daqp", "a toy: the linear MPC, the toy C QP solver"))
