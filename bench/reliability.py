"""Reliability of the controller contract: fuzzed closed loops and a closed loop on infeasible QPs.

Run: ``python -m hcci_mpc.bench.reliability [--loops 40] [--cycles 150] [--out results/reliability.json]``.

* Fuzzed loops: each loop draws (seeded) a case, a plant, a solver and its setting (including
  fixed iteration budgets that leave iterates infeasible), and corrupts the measurement: on each cycle,
  with 5 % chance each, a stuck sensor (last value repeated), an outlier (the state scaled by 0.5-3x) or
  a dropped sample (NaN: the controller refuses it with an error and the loop holds its input). Counted:
  crashes (any other exception), applied moves outside the hard input or increment bounds, and
  ``solved`` claims that were neither verified nor flagged (rejected).
* Infeasible QPs: case 2 with IMEP >= 3.5 bar and Rmax <= 2 bar/deg (no input satisfies both), every
  solver at its defaults with the per-solve time limit the closed loop uses: every cycle's whole step
  against the 48 ms budget (garbage collector off in that loop, as in the bench), and hard-bound violations.
"""

from __future__ import annotations

import argparse
import gc
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads
    os.environ.setdefault(_var, "1")

from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from hcci_mpc import solvers  # noqa: E402
from hcci_mpc.constants import CYCLE_BUDGET_MS, U_NOMINAL  # noqa: E402
from hcci_mpc.control.contract import solve_budget_s  # noqa: E402
from hcci_mpc.control.linear_mpc import LinearMPC  # noqa: E402
from hcci_mpc.exceptions import InputRangeError  # noqa: E402
from hcci_mpc.io import write_json  # noqa: E402
from hcci_mpc.model.elm import ELM  # noqa: E402
from hcci_mpc.model.identify import load_default_model  # noqa: E402
from hcci_mpc.problem.cases import case_numbers, get_case  # noqa: E402
from hcci_mpc.problem.config import MPCConfig  # noqa: E402
from hcci_mpc.sim.closed_loop import horizon_windows  # noqa: E402
from hcci_mpc.sim.plants import make_plant, plant_names  # noqa: E402

EXTRA_SETTINGS: dict[str, list[dict[str, Any]]] = {
    "dual-gradient-fast": [{"fixed_iterations": 3}],
    "dual-gradient-paper": [{"max_iter": 20}],
    "osqp-direct": [{"max_iter": 10}],
}


def _hard_violation(u: np.ndarray, u_prev: np.ndarray, cfg: MPCConfig) -> bool:
    du = u - u_prev
    return bool(
        np.any(u < np.array(cfg.u_min))
        or np.any(u > np.array(cfg.u_max))
        or np.any(du < np.array(cfg.du_min))
        or np.any(du > np.array(cfg.du_max))
    )


def _corrupt(z: np.ndarray, last: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    r = rng.random()
    if r < 0.05:
        return last.copy(), "stuck"
    if r < 0.10:
        return z * rng.uniform(0.5, 3.0, z.shape), "outlier"
    if r < 0.15:
        return np.full_like(z, np.nan), "dropped"
    return z, ""


def fuzz_loop(model: ELM, seed: int, cycles: int) -> dict[str, Any]:
    """One fuzzed closed loop; returns its counts."""
    rng = np.random.default_rng(seed)
    case = get_case(int(rng.choice(case_numbers())))
    plant_name = str(rng.choice(plant_names()))
    name = str(rng.choice(solvers.available()))
    options: list[dict[str, Any]] = [{}] + EXTRA_SETTINGS.get(name, [])
    settings = options[int(rng.integers(len(options)))]
    cfg = case.config()
    ctrl = LinearMPC(model, cfg, solvers.get(name).session_factory(budget_s=solve_budget_s(), **settings))
    plant = make_plant(plant_name, model, cfg, seed)
    windows = horizon_windows(case.reference(cycles, seed), cfg.n_y)
    z = last = plant.reset(U_NOMINAL)
    u_prev = U_NOMINAL.copy()
    counts = {
        "crashes": 0,
        "hard_violations": 0,
        "solved_claims": 0,
        "solved_unverified_unflagged": 0,
        "stuck": 0,
        "outlier": 0,
        "dropped": 0,
        "cycles": cycles,
    }
    for k in range(cycles):
        seen, fault = _corrupt(z, last, rng)
        if fault:
            counts[fault] += 1
        try:
            u, info = ctrl.step(seen, u_prev, windows[k])
        except InputRangeError:  # the documented policy for a non-finite measurement: refused; hold
            u, info = u_prev.copy(), None
        except Exception:  # noqa: BLE001 - counting what must not happen
            counts["crashes"] += 1
            u, info = u_prev.copy(), None
        counts["hard_violations"] += int(_hard_violation(u, u_prev, cfg))
        if info is not None and info["status"] == "solved":
            counts["solved_claims"] += 1
            counts["solved_unverified_unflagged"] += int(not info["verified"] and info["fallback"] is None)
        last, u_prev = (seen if np.all(np.isfinite(seen)) else last), u
        z = plant.step(u)
    return {"seed": seed, "case": case.number, "plant": plant_name, "solver": name, "settings": settings, **counts}


def infeasible_loop(model: ELM, name: str, cycles: int) -> dict[str, Any]:
    """A closed loop whose every hard QP is infeasible: the step time and the applied moves."""
    cfg = get_case(2).config(y_min=(3.5, -14.0), x_max=(2.0,))
    ctrl = LinearMPC(model, cfg, solvers.get(name).session_factory(budget_s=solve_budget_s()))
    plant = make_plant("elm", model, cfg, 0)
    z, u_prev = plant.reset(U_NOMINAL), U_NOMINAL.copy()
    steps: list[float] = []
    statuses: dict[str, int] = {}
    violations = 0
    gc.disable()  # as in the bench's timed loops: a collector pause is not the controller's time
    try:
        for _ in range(cycles):
            u, info = ctrl.step(z, u_prev, [3.52, -6.5])
            steps.append(info["t_step_us"])
            statuses[info["status"]] = statuses.get(info["status"], 0) + 1
            violations += int(_hard_violation(u, u_prev, cfg))
            z, u_prev = plant.step(u), u
    finally:
        gc.enable()
    t = np.array(steps)
    return {
        "solver": name,
        "cycles": cycles,
        "step_us_median": float(np.median(t)),
        "step_us_max": float(t.max()),
        "over_48ms": int(np.sum(t > CYCLE_BUDGET_MS * 1e3)),
        "hard_violations": violations,
        "statuses": statuses,
        "counters": dict(ctrl.counters),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--loops", type=int, default=40)
    ap.add_argument("--cycles", type=int, default=150)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    model = load_default_model()
    loops = [fuzz_loop(model, seed, args.cycles) for seed in range(args.loops)]
    total = {
        k: sum(r[k] for r in loops)
        for k in ("cycles", "crashes", "hard_violations", "solved_claims", "solved_unverified_unflagged", "stuck", "outlier", "dropped")
    }
    print(f"fuzzed closed loops: {args.loops} loops x {args.cycles} cycles: {total}")
    infeasible = [infeasible_loop(model, name, 60) for name in solvers.available()]
    for r in infeasible:
        print(
            f"infeasible QPs {r['solver']:22s} step median {r['step_us_median']:9.0f} us, max {r['step_us_max']:9.0f} us, "
            f"over 48 ms {r['over_48ms']}, hard violations {r['hard_violations']}, {r['statuses']}"
        )
    if args.out:
        write_json(args.out, {"fuzz": {"total": total, "loops": loops}, "infeasible": infeasible})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
