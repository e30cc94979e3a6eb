"""A toy case: one IMEP step from the start level (CONTRIBUTING, "Add a case")."""

import numpy as np

from hcci_mpc.problem.cases import START_LEVEL, Case
from hcci_mpc.registry import Registry


def one_step(n_cycles: int, rng: np.random.Generator) -> np.ndarray:
    r = np.tile(START_LEVEL, (n_cycles + 1, 1))
    r[n_cycles // 2 :, 0] += 0.2  # +0.2 bar IMEP half way
    return r


def register(reg: Registry[Case]) -> None:
    reg.register(9, Case(9, "one IMEP step of +0.2 bar", one_step, stepwise=True))
