"""Closed-loop simulation: a plant (the ELM as in the paper, or the virtual engine) and a controller.

ELM plant (the paper's set-up): the identified ELM is the engine; white noise of the
paper's variances (0.0012 bar^2 on IMEP, 1.76 deg^2 on CA50) is added to its IMEP and
CA50 outputs and the controller linearizes at that noisy measurement. The paper does not
say whether the noise also enters the ELM's recurrent state: ``noise_in_state`` switches
it; the default is False (the noise is a sensor noise; the model state evolves noise-free).

Engine plant (not in the paper): the virtual engine with its default noise, while the
controller keeps the ELM: a model-mismatch test.

Every random draw is seeded and independent of the inputs, so every controller sees the
same noise sequence.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .elm import ELM
from .engine import VirtualEngine
from .exceptions import InputRangeError
from .signals import U_NOMINAL


class ELMPlant:
    """The ELM as the plant, with measurement noise on IMEP and CA50."""

    def __init__(
        self,
        model: ELM,
        noise_std: tuple[float, float] = (float(np.sqrt(0.0012)), float(np.sqrt(1.76))),
        noise_in_state: bool = False,
        noise: bool = True,
        seed: int = 0,
    ) -> None:
        self.model = model
        self.noise_std = np.zeros(model.n_outputs_)
        if noise:
            self.noise_std[:2] = noise_std
        self.noise_in_state = noise_in_state
        self.rng = np.random.default_rng(seed)
        self.z_true = None

    def reset(self, u0: np.ndarray = U_NOMINAL, n_settle: int = 300) -> np.ndarray:
        """Start at the model's steady state for u0; returns the first measurement."""
        z = np.array(self.model.z_min_ + self.model.z_max_) / 2
        for _ in range(n_settle):
            z = self.model.f(z, u0)
        self.z_true = z
        return self._measure()

    def _measure(self) -> np.ndarray:
        z_meas = self.z_true + self.noise_std * self.rng.standard_normal(self.z_true.shape)
        if self.noise_in_state:
            self.z_true = z_meas
        return z_meas

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply u for one cycle; returns the next (noisy) measurement."""
        self.z_true = self.model.f(self.z_true, u)
        return self._measure()


class EnginePlant:
    """The virtual engine as the plant (its own process and measurement noise)."""

    def __init__(self, seed: int = 0, **engine_kwargs) -> None:
        self.engine = VirtualEngine(seed=seed, **engine_kwargs)
        self.z_true = None

    def reset(self, u0: np.ndarray = U_NOMINAL, n_settle: int = 300) -> np.ndarray:
        z = None
        for _ in range(n_settle):
            z = self.engine.step(u0)
        return z

    def step(self, u: np.ndarray) -> np.ndarray:
        return self.engine.step(u)


@dataclass
class ClosedLoopResult:
    """Trajectories of one closed-loop run (row k: cycle k)."""

    z: np.ndarray  # (K+1, 6) measurements z(0..K)
    u: np.ndarray  # (K, 3) applied inputs
    reference: np.ndarray  # (K+1, p)
    infos: list = field(default_factory=list)
    counters: dict = field(default_factory=dict)

    def statuses(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for i in self.infos:
            out[i["status"]] = out.get(i["status"], 0) + 1
        return out

    def times_us(self, key: str = "t_step_us") -> np.ndarray:
        return np.array([i[key] for i in self.infos])


def run_closed_loop(plant, controller, reference: np.ndarray, u0: np.ndarray = U_NOMINAL) -> ClosedLoopResult:
    """Run ``len(reference) - 1`` cycles; at cycle k the controller sees z(k), u(k-1), r(k+1..k+Ny)."""
    reference = np.asarray(reference, dtype=float)
    if reference.ndim != 2 or reference.shape[0] < 2:
        raise InputRangeError(f"reference must have shape (K+1, p) with K >= 1, got {reference.shape}")
    K = reference.shape[0] - 1
    Ny = controller.config.n_y
    padded = np.vstack([reference, np.repeat(reference[-1:], Ny, axis=0)])
    z = np.empty((K + 1, controller.model.n_outputs_))
    u = np.empty((K, len(u0)))
    z[0] = plant.reset(u0)
    u_prev = np.asarray(u0, dtype=float)
    infos = []
    controller.reset()
    for k in range(K):
        u_k, info = controller.step(z[k], u_prev, padded[k + 1 : k + 1 + Ny])
        u[k] = u_k
        z[k + 1] = plant.step(u_k)
        u_prev = u_k
        infos.append(info)
    return ClosedLoopResult(z, u, reference, infos, dict(controller.counters))
