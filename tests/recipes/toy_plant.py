"""A toy plant: the ELM without measurement noise (CONTRIBUTING, "Add a plant")."""

import numpy as np

from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.registry import Registry
from hcci_mpc.sim.plants import PlantSpec


class NoiselessELM:
    """``reset``, ``step`` and ``z_true`` (the output before measurement noise; here the same)."""

    def __init__(self, model, seed: int) -> None:
        self.model, self.seed = model, seed
        self.z_true = (model.z_min_ + model.z_max_) / 2

    def reset(self, u0: np.ndarray = U_NOMINAL, n_settle: int = 50) -> np.ndarray:
        for _ in range(n_settle):
            self.z_true = self.model.f(self.z_true, u0)
        return self.z_true.copy()

    def step(self, u: np.ndarray) -> np.ndarray:
        self.z_true = self.model.f(self.z_true, u)
        return self.z_true.copy()


def register(reg: Registry[PlantSpec]) -> None:
    reg.register(
        "toy-noiseless",
        PlantSpec("toy-noiseless", "the ELM without measurement noise", lambda model, cfg, seed: NoiselessELM(model, seed), in_all=False),
    )
