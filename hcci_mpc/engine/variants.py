"""Model-mismatch plants: the virtual engine with perturbed physics, one registered plant each.

The controller keeps the ELM identified on the nominal engine, so each variant tests how a method holds
its constraints and tracks on a plant that is not its model. Perturbations (each against the nominal
``EngineParams``): wall heat transfer +-10 % (Woschni constant), fuel heating value +-5 %, intake
temperature +-10 K, and a wall thermal time constant twice as long (slower wall temperature). Plant names
are ``engine-<variant>``; ``steady_state(name)`` gives a variant's outputs at the nominal input.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.engine.virtual import EngineParams, VirtualEngine, steady_state
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.registry import Registry
from hcci_mpc.sim.plants import EnginePlant, Plant, PlantSpec

NOMINAL = EngineParams()
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "heat-transfer+10": ("wall heat transfer +10 % (Woschni constant)", {"woschni_C": NOMINAL.woschni_C * 1.10}),
    "heat-transfer-10": ("wall heat transfer -10 %", {"woschni_C": NOMINAL.woschni_C * 0.90}),
    "lhv+5": ("fuel lower heating value +5 %", {"LHV": NOMINAL.LHV * 1.05}),
    "lhv-5": ("fuel lower heating value -5 %", {"LHV": NOMINAL.LHV * 0.95}),
    "intake+10K": ("intake temperature +10 K", {"T_im": NOMINAL.T_im + 10.0}),
    "intake-10K": ("intake temperature -10 K", {"T_im": NOMINAL.T_im - 10.0}),
    "slow-wall": ("wall thermal time constant x2", {"wall_tau": NOMINAL.wall_tau * 2.0}),
}


def params(variant: str) -> EngineParams:
    """The engine constants of a variant."""
    return replace(NOMINAL, **VARIANTS[variant][1])


def steady_state_at_nominal(variant: str) -> np.ndarray:
    """Noise-free outputs at the nominal input (FM 22, EVC -110, SOI 320) of a variant."""
    return steady_state(U_NOMINAL, params(variant))


def _maker(p: EngineParams) -> Callable[[ELM, MPCConfig, int], Plant]:
    def make(model: ELM, config: MPCConfig, seed: int) -> Plant:
        return EnginePlant(engine=VirtualEngine(p, seed=seed))

    return make


def _nominal(variant: str) -> Callable[[ELM], np.ndarray]:
    def nominal(model: ELM) -> np.ndarray:
        return steady_state_at_nominal(variant)

    return nominal


def register(reg: Registry[PlantSpec]) -> None:
    for name, (description, _) in VARIANTS.items():
        reg.register(
            f"engine-{name}",
            PlantSpec(
                f"engine-{name}",
                f"the virtual engine, {description} (the controller keeps the nominal ELM)",
                _maker(params(name)),
                in_all=False,
                nominal=_nominal(name),
            ),
        )
