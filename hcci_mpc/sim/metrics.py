"""Closed-loop metrics, computed one way for every consumer (the closed-loop command and the bench).

Tracking RMSE [bar, deg] of the tracked outputs; settling after each reference step (both
5-cycle moving averages within 0.05 bar and 1.5 deg of the new reference, within 20 cycles);
Rmax excursions above the ringing limit (count and largest, bar/deg); the closed-loop cost
sum ||y(k+1) - r(k+1)||^2_Q1 + ||du(k)||^2_Q2 of the measured outputs and applied moves.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hcci_mpc.constants import CA50, IMEP, RMAX, RMAX_LIMIT, U_NOMINAL
from hcci_mpc.problem.cases import step_starts
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.registry import Registry
from hcci_mpc.sim.closed_loop import ClosedLoopResult

SETTLE_TOL = (0.05, 1.5)  # bar, deg: 5-cycle moving-average band after a step
SETTLE_HORIZON = 20  # cycles
SETTLE_WINDOW = 5  # cycles of the moving average
RMAX_WINDOW = 20  # cycles of the moving mean of Rmax judged against the limit
TAIL = 30  # cycles at the end of each reference step over which the steady tracking error is taken


def tail_errors(z: np.ndarray, reference: np.ndarray, starts: list[int]) -> tuple[float | None, float | None]:
    """Mean |IMEP error| [bar] and |CA50 error| [deg] over the last TAIL cycles of each step (offset-free?)."""
    edges = [int(s) for s in starts] + [z.shape[0] - 1]
    errs = [
        np.abs(z[max(a + 1, b - TAIL + 1) : b + 1, [IMEP, CA50]].mean(axis=0) - reference[a])
        for a, b in zip([0] + edges[:-1], edges)
        if b > a
    ]
    if not errs:
        return None, None
    e = np.mean(errs, axis=0)
    return float(e[0]), float(e[1])


def settle_cycles(z: np.ndarray, reference: np.ndarray, s: int) -> int | None:
    """Cycles after the step at ``s`` until both moving averages are in band, or None."""
    w = SETTLE_WINDOW
    for k in range(s + w - 1, min(s + SETTLE_HORIZON, z.shape[0] - 1) + 1):
        ma = z[k - w + 1 : k + 1, [IMEP, CA50]].mean(axis=0)
        if abs(ma[0] - reference[s, 0]) <= SETTLE_TOL[0] and abs(ma[1] - reference[s, 1]) <= SETTLE_TOL[1]:
            return k - s
    return None


def closed_loop_cost(z: np.ndarray, u: np.ndarray, reference: np.ndarray, config: MPCConfig, u0: np.ndarray = U_NOMINAL) -> float:
    """Sum over the run of ||y(k+1) - r(k+1)||^2_Q1 + ||du(k)||^2_Q2 (measured outputs; u(-1) = u0)."""
    q1, q2 = np.asarray(config.q1), np.asarray(config.q2)
    e = z[1:, list(config.tracked)] - reference[1:]
    du = np.diff(np.vstack([u0, u]), axis=0)
    return float(np.sum(e**2 * q1) + np.sum(du**2 * q2))


def rmax_figures(z: np.ndarray, suffix: str = "") -> dict[str, Any]:
    """Cycles above the Rmax limit (count, share, largest excess) and the share of 20-cycle windows whose
    mean is above it, for the outputs z(1..K) (measured, or the plant's truth with ``suffix='_true'``)."""
    rmax = z[1:, RMAX]
    over = rmax[rmax > RMAX_LIMIT] - RMAX_LIMIT
    w = RMAX_WINDOW
    means = np.convolve(rmax, np.ones(w) / w, mode="valid") if rmax.size >= w else np.array([])
    return {
        f"rmax_excursions{suffix}": int(over.size),
        f"rmax_share{suffix}": float(over.size / max(1, rmax.size)),
        f"rmax_excursion_max{suffix}": float(over.max()) if over.size else 0.0,
        f"rmax_window_share{suffix}": float(np.mean(means > RMAX_LIMIT)) if means.size else 0.0,
    }


@dataclass(frozen=True)
class LoopData:
    """One closed loop as every metric sees it: outputs z(0..K), inputs u(0..K-1), reference r(0..K), its
    configuration, whether the reference is stepwise, and the plant's truth (None when it has none)."""

    z: np.ndarray
    u: np.ndarray
    reference: np.ndarray
    config: MPCConfig
    stepwise: bool
    z_true: np.ndarray | None


@dataclass(frozen=True)
class Metric:
    """A closed-loop metric: ``compute(loop) -> {key: value}`` (one or more keys). ``bench``: the keys the bench keeps
    in its summary rows; ``sweep``: the keys the sweep gives intervals for; ``labels``: key -> (label, scale, unit)
    for the reports (a key with a label is shown)."""

    compute: Callable[[LoopData], dict[str, Any]]
    bench: tuple[str, ...] = ()
    sweep: tuple[str, ...] = ()
    labels: dict[str, tuple[str, float, str]] = field(default_factory=dict)


def _tracking(d: LoopData) -> dict[str, Any]:
    e = d.z[1:, list(d.config.tracked)] - d.reference[1:]
    return {"rmse_imep": float(np.sqrt(np.mean(e[:, 0] ** 2))), "rmse_ca50": float(np.sqrt(np.mean(e[:, 1] ** 2)))}


def _starts(d: LoopData) -> np.ndarray:
    return step_starts(d.reference) if d.stepwise else np.array([], dtype=int)


def _settling(d: LoopData) -> dict[str, Any]:
    starts = _starts(d)
    settled = [t for t in (settle_cycles(d.z, d.reference, int(s)) for s in starts) if t is not None]
    return {
        "steps": len(starts),
        "steps_settled": len(settled),
        "settle_cycles_median": float(np.median(settled)) if settled else None,
        "settle_cycles_max": int(max(settled)) if settled else None,
    }


def _tail(d: LoopData) -> dict[str, Any]:
    tail_imep, tail_ca50 = tail_errors(d.z, d.reference, list(_starts(d))) if d.stepwise else (None, None)
    return {"tail_err_imep": tail_imep, "tail_err_ca50": tail_ca50}


#: Extension modules, each with ``register(registry)`` adding a :class:`Metric` (CONTRIBUTING.md).
METRIC_MODULES: tuple[str, ...] = ()
METRICS: Registry[Metric] = Registry("closed-loop metric", modules=METRIC_MODULES)
METRICS.register("tracking", Metric(_tracking, bench=("rmse_imep", "rmse_ca50"), sweep=("rmse_imep", "rmse_ca50")))
METRICS.register("settling", Metric(_settling, bench=("steps", "steps_settled")))
METRICS.register("rmax", Metric(lambda d: rmax_figures(d.z), bench=("rmax_excursions", "rmax_window_share"), sweep=("rmax_share",)))
METRICS.register(
    "rmax_true",
    Metric(
        lambda d: rmax_figures(d.z_true, "_true") if d.z_true is not None else {},
        bench=("rmax_excursions_true", "rmax_window_share_true"),
        sweep=("rmax_share_true", "rmax_window_share_true"),
    ),
)
METRICS.register("tail", Metric(_tail, sweep=("tail_err_imep", "tail_err_ca50")))
METRICS.register(
    "cost",
    Metric(
        lambda d: {"closed_loop_cost": closed_loop_cost(d.z, d.u, d.reference, d.config)},
        bench=("closed_loop_cost",),
        sweep=("closed_loop_cost",),
    ),
)


def closed_loop_metrics(
    z: np.ndarray, u: np.ndarray, reference: np.ndarray, config: MPCConfig, stepwise: bool = True, z_true: np.ndarray | None = None
) -> dict[str, Any]:
    """Every registered metric of one run: tracking, settling (step references only), Rmax excursions (measured,
    and true when the plant's truth ``z_true`` is given), steady tracking error, cost, and any extension."""
    d = LoopData(z, u, reference, config, stepwise, z_true)
    out: dict[str, Any] = {}
    for _, metric in METRICS.items():
        out.update(metric.compute(d))
    return out


def bench_keys() -> list[str]:
    """The closed-loop keys the bench keeps, in registration order."""
    return [k for _, m in METRICS.items() for k in m.bench]


def sweep_keys() -> list[str]:
    """The closed-loop keys the sweep gives intervals for, in registration order."""
    return [k for _, m in METRICS.items() for k in m.sweep]


def labels() -> dict[str, tuple[str, float, str]]:
    """Every metric key with a report label: (label, scale, unit)."""
    return {k: v for _, m in METRICS.items() for k, v in m.labels.items()}


def solver_metrics(res: ClosedLoopResult) -> dict[str, Any]:
    """Statuses, counters and whole-step times [us] of a controller's run."""
    t = res.times_us()
    return {
        "status_counts": res.statuses(),
        "counters": res.counters,
        "fallbacks": int(res.counters.get("fallback_soft", 0) + res.counters.get("fallback_hold", 0)),
        "step_us_median": float(np.median(t)),
        "step_us_p99": float(np.percentile(t, 99)),
        "u_mean": res.u.mean(axis=0).tolist(),
    }
