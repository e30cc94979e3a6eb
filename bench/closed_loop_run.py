"""Closed-loop runs of the paper's cases: trajectories, metrics and the paper-like figures.

Used by ``hcci-mpc closed-loop``. Metrics: tracking RMSE [bar, deg], settling cycles after
each step (5-cycle moving averages within 0.05 bar and 1.5 deg, within 20 cycles),
Rmax excursions above the limit (count and largest), solver statuses and fallbacks.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hcci_mpc.closed_loop import ClosedLoopResult, ELMPlant, EnginePlant, run_closed_loop
from hcci_mpc.elm import ELM
from hcci_mpc.experiments import atomic_write_text
from hcci_mpc.mpc import LinearMPC
from hcci_mpc.mpc_config import MPCConfig

from .scenarios import case_reference, step_starts

SETTLE_TOL = (0.05, 1.5)  # bar, deg: 5-cycle moving-average band after a step
SETTLE_HORIZON = 20  # cycles


def settle_cycles(res: ClosedLoopResult, s: int) -> int | None:
    """Cycles after the step at ``s`` until both 5-cycle moving averages are in band, or None."""
    for k in range(s + 4, min(s + SETTLE_HORIZON, res.z.shape[0] - 1) + 1):
        ma = res.z[k - 4 : k + 1, :2].mean(axis=0)
        if abs(ma[0] - res.reference[s, 0]) <= SETTLE_TOL[0] and abs(ma[1] - res.reference[s, 1]) <= SETTLE_TOL[1]:
            return k - s
    return None


def metrics(res: ClosedLoopResult, config: MPCConfig, rmax_limit: float = 3.5, stepwise: bool = True) -> dict:
    """Tracking, settling (step references only), Rmax and solver figures of one run."""
    e = res.z[1:, :2] - res.reference[1:]
    starts = step_starts(res.reference) if stepwise else []
    settle = [settle_cycles(res, int(s)) for s in starts]
    done = [s for s in settle if s is not None]
    rmax = res.z[1:, 3]
    over = rmax[rmax > rmax_limit] - rmax_limit
    t = res.times_us()
    return {
        "rmse_imep": float(np.sqrt(np.mean(e[:, 0] ** 2))),
        "rmse_ca50": float(np.sqrt(np.mean(e[:, 1] ** 2))),
        "steps": len(starts),
        "steps_settled": len(done),
        "settle_cycles_median": float(np.median(done)) if done else None,
        "settle_cycles_max": int(max(done)) if done else None,
        "rmax_excursions": int(over.size),
        "rmax_excursion_max": float(over.max()) if over.size else 0.0,
        "status_counts": res.statuses(),
        "counters": res.counters,
        "step_us_median": float(np.median(t)),
        "step_us_p99": float(np.percentile(t, 99)),
        "u_mean": res.u.mean(axis=0).tolist(),
    }


def run_case(model: ELM, case: int, plant: str, solver: str, n_cycles: int, seed: int, **solver_settings) -> ClosedLoopResult:
    """One seeded closed loop of a case on a plant with a solver."""
    ref = case_reference(case, n_cycles, seed)
    p = ELMPlant(model, seed=seed) if plant == "elm" else EnginePlant(seed=seed)
    return run_closed_loop(p, LinearMPC(model, MPCConfig.paper(case), solver=solver, solver_settings=solver_settings), ref)


def write_run(out: Path, name: str, res: ClosedLoopResult, meta: dict) -> None:
    """Trajectories as CSV (one row per cycle) and metrics as JSON."""
    out.mkdir(parents=True, exist_ok=True)
    header = "cycle,IMEP,CA50,Pmax,Rmax,torque,lambda,IMEP_ref,CA50_ref,FM,EVC,SOI,status,fallback,step_us"
    lines = [header]
    for k in range(res.z.shape[0]):
        z = ",".join(f"{v:.6g}" for v in res.z[k])
        r = ",".join(f"{v:.6g}" for v in res.reference[k])
        if k < res.u.shape[0]:
            i = res.infos[k]
            u = ",".join(f"{v:.6g}" for v in res.u[k])
            tail = f"{u},{i['status']},{i['fallback'] or ''},{i['t_step_us']:.1f}"
        else:
            tail = ",,,,,"
        lines.append(f"{k},{z},{r},{tail}")
    atomic_write_text(out / f"{name}.csv", "\n".join(lines) + "\n")
    atomic_write_text(out / f"{name}.json", json.dumps(meta, indent=1))
