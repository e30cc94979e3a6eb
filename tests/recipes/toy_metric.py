"""A toy closed-loop metric: the largest applied FM move [mg] (CONTRIBUTING, "Add a closed-loop metric")."""

import numpy as np

from hcci_mpc.constants import FM, U_NOMINAL
from hcci_mpc.registry import Registry
from hcci_mpc.sim.metrics import LoopData, Metric


def largest_fm_move(d: LoopData) -> dict[str, float]:
    return {"fm_move_max": float(np.max(np.abs(np.diff(np.vstack([U_NOMINAL, d.u])[:, FM]))))}


def register(reg: Registry[Metric]) -> None:
    reg.register(
        "fm_move",
        Metric(largest_fm_move, bench=("fm_move_max",), sweep=("fm_move_max",), labels={"fm_move_max": ("largest FM move", 1.0, "mg")}),
    )
