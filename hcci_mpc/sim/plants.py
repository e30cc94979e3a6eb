"""Closed-loop plants, registered by name: the ELM as in the paper, or the virtual engine.

ELM plant (the paper's set-up): the identified ELM is the engine; white noise of the
variances in ``MPCConfig.noise_var`` (the paper's 0.0012 bar^2 on IMEP, 1.76 deg^2 on
CA50) is added to its tracked outputs and the controller linearizes at that noisy
measurement. The paper does not say whether the noise also enters the ELM's recurrent
state: ``noise_in_state`` switches it; the default is False (a sensor noise).

Engine plant (not in the paper): the virtual engine with its own process and measurement
noise, while the controller keeps the ELM: a model-mismatch test.

Every random draw is seeded and independent of the inputs, so every controller sees the
same noise sequence. Adding a plant: a module with a class that has ``reset(u0) -> z``,
``step(u) -> z`` and ``z_true`` (the output before measurement noise, which the closed loop records) and a
``register(registry)`` function, named once in ``PLANT_MODULES`` (CONTRIBUTING.md; a tested toy:
``tests/recipes/toy_plant.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.engine.virtual import VirtualEngine, steady_state
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.registry import Registry

N_SETTLE = 300  # cycles at u0 before a closed loop starts


class Plant(Protocol):
    """What a closed loop needs of a plant; ``z_true`` is the last output before measurement noise (the
    truth, recorded beside the measurement for the constraint metrics; never given to the controller)."""

    @property
    def z_true(self) -> np.ndarray: ...

    def reset(self, u0: np.ndarray = ..., n_settle: int = ...) -> np.ndarray: ...

    def step(self, u: np.ndarray) -> np.ndarray: ...


class ELMPlant:
    """The ELM as the plant, with measurement noise on the tracked outputs."""

    def __init__(
        self,
        model: ELM,
        noise_var: tuple[float, ...] = MPCConfig().noise_var,
        tracked: tuple[int, ...] = MPCConfig().tracked,
        noise_in_state: bool = False,
        noise: bool = True,
        seed: int = 0,
    ) -> None:
        self.model = model
        self.noise_std = np.zeros(model.n_outputs_)
        if noise:
            self.noise_std[list(tracked)] = np.sqrt(np.asarray(noise_var, dtype=float))
        self.noise_in_state = noise_in_state
        self.rng = np.random.default_rng(seed)
        self.z_true = np.array(model.z_min_ + model.z_max_) / 2

    def reset(self, u0: np.ndarray = U_NOMINAL, n_settle: int = N_SETTLE) -> np.ndarray:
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

    def __init__(self, seed: int = 0, engine: VirtualEngine | None = None) -> None:
        self.engine = engine or VirtualEngine(seed=seed)

    @property
    def z_true(self) -> np.ndarray:
        return self.engine.last_true

    def reset(self, u0: np.ndarray = U_NOMINAL, n_settle: int = N_SETTLE) -> np.ndarray:
        z = self.engine.step(u0)
        for _ in range(n_settle - 1):
            z = self.engine.step(u0)
        return z

    def step(self, u: np.ndarray) -> np.ndarray:
        return self.engine.step(u)


@dataclass(frozen=True)
class PlantSpec:
    """A registered plant: how to make one for a closed loop of a model, configuration and seed."""

    name: str
    description: str
    make: Callable[[ELM, MPCConfig, int], Plant]
    in_all: bool = True  # part of "--plant all" (the paper's set-up and the nominal engine); variants are not
    nominal: Callable[[ELM], np.ndarray] | None = None  # noise-free steady outputs at the nominal input


#: Extension modules, each with ``register(registry)``: adding a plant is one file and one line here.
PLANT_MODULES: tuple[str, ...] = ("hcci_mpc.engine.variants",)

PLANTS: Registry[PlantSpec] = Registry("plant", modules=PLANT_MODULES)


def _elm_nominal(model: ELM) -> np.ndarray:
    plant = ELMPlant(model, noise=False)
    plant.reset(U_NOMINAL)
    return plant.z_true


PLANTS.register(
    "elm",
    PlantSpec(
        "elm",
        "the identified ELM with the paper's measurement noise (the paper's set-up)",
        lambda model, cfg, seed: ELMPlant(model, cfg.noise_var, cfg.tracked, seed=seed),
        nominal=_elm_nominal,
    ),
)
PLANTS.register(
    "engine",
    PlantSpec(
        "engine",
        "the virtual engine (the controller keeps the ELM: model mismatch)",
        lambda model, cfg, seed: EnginePlant(seed=seed),
        nominal=lambda model: steady_state(U_NOMINAL),
    ),
)


def make_plant(name: str, model: ELM, config: MPCConfig, seed: int) -> Plant:
    """A fresh plant of the registered kind ``name``; unknown names list the known ones."""
    return PLANTS.get(name).make(model, config, seed)


def plant_names(all_only: bool = False) -> list[str]:
    """The registered plants (``all_only``: those that ``--plant all`` runs)."""
    return [str(n) for n, spec in PLANTS.items() if spec.in_all or not all_only]
