"""The paper's three closed-loop cases, as data: references, constraint set and plant.

* case 1: random steps of IMEP in [2.6, 3.2] bar and CA50 in [-10, -4] deg (both change at
  each step), no Rmax constraint;
* case 2: the same references with Rmax <= 3.5 bar/deg;
* case 3: slowly varying sinusoidal IMEP and CA50 references.

Each case runs with ``plant="elm"`` (the paper's set-up) or ``plant="engine"`` (the virtual
engine; the controller keeps the ELM). References are seeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.mpc_config import MPCConfig

CASES = (1, 2, 3)
PLANTS = ("elm", "engine")
STEP_HOLD = 60  # cycles between reference steps
IMEP_RANGE = (2.6, 3.2)  # bar
CA50_RANGE = (-10.0, -4.0)  # deg


@dataclass(frozen=True)
class Scenario:
    case: int
    plant: str
    n_cycles: int
    seed: int

    @property
    def name(self) -> str:
        return f"case{self.case}-{self.plant}"

    def reference(self) -> np.ndarray:
        return case_reference(self.case, self.n_cycles, self.seed)

    def config(self, **changes) -> MPCConfig:
        return MPCConfig.paper(self.case, **changes)


def case_reference(case: int, n_cycles: int = 600, seed: int = 0) -> np.ndarray:
    """Reference (n_cycles + 1, 2) of IMEP [bar] and CA50 [deg] for a case."""
    if case not in CASES:
        raise InputRangeError(f"case must be one of {list(CASES)}, got {case!r}")
    if n_cycles < 2:
        raise InputRangeError(f"n_cycles must be >= 2, got {n_cycles}")
    k = np.arange(n_cycles + 1)
    if case in (1, 2):
        rng = np.random.default_rng(seed)
        n_steps = n_cycles // STEP_HOLD + 1
        levels = np.column_stack([rng.uniform(*IMEP_RANGE, n_steps), rng.uniform(*CA50_RANGE, n_steps)])
        levels[0] = [2.9, -7.0]  # start at the operating point the loop settles at
        last = max(0, (n_cycles - 1) // STEP_HOLD)  # no step in the final cycle
        return levels[np.minimum(k // STEP_HOLD, last)]
    imep = 2.9 + 0.25 * np.sin(2 * np.pi * k / 300.0)
    ca50 = -7.0 + 2.5 * np.sin(2 * np.pi * k / 400.0 + 1.0)
    return np.column_stack([imep, ca50])


def step_starts(reference: np.ndarray) -> np.ndarray:
    """Cycles at which the reference steps."""
    return np.flatnonzero(np.any(np.diff(reference, axis=0) != 0, axis=1)) + 1
