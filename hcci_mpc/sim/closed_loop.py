"""Closed-loop simulation: a plant (:mod:`hcci_mpc.sim.plants`) and a controller, cycle by cycle.

At cycle k the controller sees the measurement z(k), the previous input u(k-1) and the
reference over its horizon r(k+1 .. k+Ny) (the last reference held past the end).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.plants import Plant


class LoopController(Protocol):
    """What a closed loop needs of a controller (every :class:`~hcci_mpc.control.contract.Controller` is one; so is
    firmware on an emulated core, ``hcci_mpc.bench.pil``): its configuration, its input check's shapes, a reset
    and one step per cycle, and its counters."""

    config: MPCConfig
    check: Any

    def reset(self) -> None: ...

    def step(self, z: Any, u_prev: Any, reference: Any) -> tuple[np.ndarray, dict[str, Any]]: ...

    @property
    def counters(self) -> dict[str, int]: ...


@dataclass
class ClosedLoopResult:
    """Trajectories of one closed-loop run (row k: cycle k)."""

    z: np.ndarray  # (K+1, 6) measurements z(0..K)
    u: np.ndarray  # (K, 3) applied inputs
    reference: np.ndarray  # (K+1, p)
    infos: list[dict[str, Any]] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)
    z_true: np.ndarray | None = None  # (K+1, 6) the plant's outputs before measurement noise

    def statuses(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for i in self.infos:
            out[i["status"]] = out.get(i["status"], 0) + 1
        return out

    def times_us(self, key: str = "t_step_us") -> np.ndarray:
        return np.array([i[key] for i in self.infos])


def horizon_windows(reference: np.ndarray, n_y: int) -> np.ndarray:
    """(K, Ny, p): at cycle k the reference r(k+1 .. k+Ny), the last value held past the end."""
    K = reference.shape[0] - 1
    padded = np.vstack([reference, np.repeat(reference[-1:], n_y, axis=0)])
    return np.stack([padded[k + 1 : k + 1 + n_y] for k in range(K)])


def run_closed_loop(plant: Plant, controller: LoopController, reference: np.ndarray, u0: np.ndarray = U_NOMINAL) -> ClosedLoopResult:
    """Run ``len(reference) - 1`` cycles; at cycle k the controller sees z(k), u(k-1), r(k+1..k+Ny)."""
    reference = np.asarray(reference, dtype=float)
    if reference.ndim != 2 or reference.shape[0] < 2:
        raise InputRangeError(f"reference must have shape (K+1, p) with K >= 1, got {reference.shape}")
    K = reference.shape[0] - 1
    windows = horizon_windows(reference, controller.config.n_y)
    z = np.empty((K + 1, controller.check.z_shape[0]))
    z_true = np.empty_like(z)
    u = np.empty((K, len(u0)))
    z[0] = plant.reset(u0)
    z_true[0] = plant.z_true
    u_prev = np.asarray(u0, dtype=float)
    infos = []
    controller.reset()
    for k in range(K):
        u_k, info = controller.step(z[k], u_prev, windows[k])
        u[k] = u_k
        z[k + 1] = plant.step(u_k)
        z_true[k + 1] = plant.z_true
        u_prev = u_k
        infos.append(info)
    return ClosedLoopResult(z, u, reference, infos, dict(controller.counters), z_true)
