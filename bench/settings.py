"""The bench's settings and keys: what a run compares, on which problem, and what every result is keyed by."""

from __future__ import annotations

from dataclasses import dataclass

from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.config import MPCConfig

from .results import CYCLE_BUDGET_MS

TRUTH_VIOLATION = 1e-5
TRUTH_SUBOPT = 1e-4
SHIFT_US = 0.01 * CYCLE_BUDGET_MS * 1e3  # shifted geometric mean: s = 1 % of the 48 ms budget


def bench_config(case: int, n_y: int | None = None, n_u: int | None = None) -> MPCConfig:
    """The MPC problem the bench compares methods on: the paper's (linearized at the measurement, no
    disturbance estimate), so that every method and NMPC solve the same problem at the same states; ``n_y``,
    ``n_u``: another prediction and control horizon [cycles] (default: the case's, the paper's 3 and 3)."""
    cfg = get_case(case).config(disturbance="none", backoff_kappa=0.0)
    if n_y is None:
        return cfg
    return cfg.replace(n_y=n_y, n_u=min(n_u or n_y, n_y))


@dataclass
class BenchSettings:
    cases: tuple[int, ...] = (1, 2, 3)
    plants: tuple[str, ...] = ("elm", "engine")
    methods: tuple[str, ...] = ()
    quick: bool = False
    seed: int = 0
    budget_ms: float = 1.0
    n_cycles: int | None = None  # default: 180 quick (3 reference steps), 600 full (10 steps)
    closed_loop: bool = True
    ladder: bool = True
    n_y: int | None = None  # prediction horizon [cycles] (None: the case's, the paper's 3)
    n_u: int | None = None  # control horizon [cycles] (None: = n_y)
    emulate: bool = True  # the C steps' emulated Cortex-M7 figures (where the ECU toolchain is installed)

    def config(self, case: int) -> MPCConfig:
        """The bench's problem of ``case`` at these settings' horizons."""
        return bench_config(case, self.n_y, self.n_u)

    @property
    def cycles(self) -> int:
        return self.n_cycles or (180 if self.quick else 600)


@dataclass(frozen=True)
class GroupKey:
    """One (case, plant, method, setting) group of the long-format results."""

    case: int
    plant: str
    method: str
    setting: str


@dataclass(frozen=True)
class RunContext:
    """What every key of one run shares: the model's hash and the package versions."""

    model_sha256: str
    versions: dict[str, str]
    code: str  # the commit (the code is a setting too)
