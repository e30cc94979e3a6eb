"""The paper's closed-loop cases, registered by name: reference, constraint set, metrics.

* case 1: random steps of IMEP in [2.6, 3.2] bar and CA50 in [-10, -4] deg (both change at
  each step), no Rmax constraint;
* case 2: the same references with Rmax <= 3.5 bar/deg (``signals.RMAX_LIMIT``);
* case 3: slowly varying sinusoidal IMEP and CA50 references.

References are seeded. Adding a case: a module with a :class:`Case` (its reference function and
its changes to the MPC configuration) and a ``register(registry)`` function, named once in
``CASE_MODULES`` (CONTRIBUTING.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hcci_mpc.constants import RMAX, RMAX_LIMIT
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.registry import Registry

STEP_HOLD = 60  # cycles between reference steps
IMEP_RANGE = (2.6, 3.2)  # bar
CA50_RANGE = (-10.0, -4.0)  # deg
START_LEVEL = (2.9, -7.0)  # bar, deg: the operating point the loop settles at


@dataclass(frozen=True)
class Case:
    """One closed-loop scenario: a seeded reference and the MPC configuration it runs with."""

    number: int
    description: str
    make_reference: Callable[[int, np.random.Generator], np.ndarray]  # (n_cycles, rng) -> (n_cycles + 1, 2)
    config_changes: dict[str, Any] = field(default_factory=dict)
    stepwise: bool = True  # step references: settling metrics apply

    def reference(self, n_cycles: int = 600, seed: int = 0) -> np.ndarray:
        """Reference (n_cycles + 1, 2) of IMEP [bar] and CA50 [deg]."""
        if not isinstance(n_cycles, int) or n_cycles < 2:
            raise InputRangeError(f"n_cycles must be an integer >= 2, got {n_cycles!r}")
        return self.make_reference(n_cycles, np.random.default_rng(seed))

    def config(self, **changes: Any) -> MPCConfig:
        """The paper's MPC configuration of this case, with ``changes`` on top."""
        return MPCConfig(**{**self.config_changes, **changes})


def random_steps(n_cycles: int, rng: np.random.Generator) -> np.ndarray:
    """Steps every STEP_HOLD cycles to uniform levels (the first level is START_LEVEL; no step in the final cycle)."""
    k = np.arange(n_cycles + 1)
    n_steps = n_cycles // STEP_HOLD + 1
    # each step's two levels drawn in turn, so a shorter run's reference is a prefix of a longer one's
    levels = np.array([[rng.uniform(*IMEP_RANGE), rng.uniform(*CA50_RANGE)] for _ in range(n_steps)])
    levels[0] = START_LEVEL
    last = max(0, (n_cycles - 1) // STEP_HOLD)
    return levels[np.minimum(k // STEP_HOLD, last)]


def sinusoids(n_cycles: int, rng: np.random.Generator) -> np.ndarray:
    """IMEP 2.9 +- 0.25 bar (period 300 cycles) and CA50 -7 +- 2.5 deg (period 400), unseeded."""
    k = np.arange(n_cycles + 1)
    imep = START_LEVEL[0] + 0.25 * np.sin(2 * np.pi * k / 300.0)
    ca50 = START_LEVEL[1] + 2.5 * np.sin(2 * np.pi * k / 400.0 + 1.0)
    return np.column_stack([imep, ca50])


#: Extension modules, each with ``register(registry)``: adding a case is one file and one line here.
CASE_MODULES: tuple[str, ...] = ()

CASES: Registry[Case] = Registry("case", modules=CASE_MODULES)
CASES.register(1, Case(1, "random IMEP/CA50 steps", random_steps))
CASES.register(
    2,
    Case(
        2,
        "random steps with Rmax <= 3.5 bar/deg",
        random_steps,
        {"constrained_states": (RMAX,), "x_min": (-math.inf,), "x_max": (RMAX_LIMIT,)},
    ),
)
CASES.register(3, Case(3, "sinusoidal references", sinusoids, stepwise=False))


def get_case(number: int) -> Case:
    """The registered case ``number``; unknown numbers list the known ones."""
    return CASES.get(number)


def case_numbers() -> list[int]:
    return [int(str(n)) for n in CASES.names()]


def step_starts(reference: np.ndarray) -> np.ndarray:
    """Cycles at which the reference steps."""
    return np.flatnonzero(np.any(np.diff(reference, axis=0) != 0, axis=1)) + 1
