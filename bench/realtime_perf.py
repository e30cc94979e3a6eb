"""The real-time controllers in their own closed loops (a benchmark, not a unit test).

Run: ``python -m hcci_mpc.bench.realtime_perf [--cycles 600] [--out results/realtime_perf.json]``.

Case 2, the paper's problem (``bench_config``), the ELM plant with the paper's noise and without it, seed 0,
single-threaded BLAS, garbage collector off, after a 100-cycle warm-up loop of the same controller: per
controller the step (for RTI the feedback) median / p99, the preparation, the generated code's build and the
solve, the Python around them (step - build - solve, medians of the differences), and the closed-loop cost
against NMPC's on the same noise. ``--repeats`` (3) loops per controller, interleaved across controllers;
the figures are those of the repeat with the lowest median step (the least disturbed on a shared machine),
the medians and p99s of all repeats beside them. Compare controllers as ratios within one run.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
from collections.abc import Callable
from typing import Any

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from hcci_mpc.control.contract import Controller  # noqa: E402
from hcci_mpc.control.nmpc import NonlinearMPC  # noqa: E402
from hcci_mpc.io import atomic_write_text  # noqa: E402
from hcci_mpc.model.identify import load_default_model  # noqa: E402
from hcci_mpc.problem.cases import get_case  # noqa: E402
from hcci_mpc.problem.config import MPCConfig  # noqa: E402
from hcci_mpc.sim.closed_loop import run_closed_loop  # noqa: E402
from hcci_mpc.sim.metrics import closed_loop_cost  # noqa: E402
from hcci_mpc.sim.plants import make_plant  # noqa: E402

from .methods import all_methods, get_method  # noqa: E402
from .run import bench_config  # noqa: E402

REFERENCE = "daqp-direct"  # the paper's linear MPC with DAQP through its Python API, the baseline of the ratios


def controllers() -> list[str]:
    """The reference and every registered method timed as a controller step (``Capabilities.controller_timed``)."""
    return [REFERENCE, *(n for n in all_methods() if get_method(n).capabilities.controller_timed)]


def _make(name: str) -> Callable[[Any, MPCConfig], Controller]:
    return get_method(name).controller


def _stats(a: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99))}


def measure(model: Any, cfg: MPCConfig, name: str, ref: np.ndarray, seed: int, warm_up: bool = True) -> tuple[dict[str, Any], float]:
    """One controller's timed closed loop: its timing figures and its closed-loop cost."""
    make = _make(name)
    if warm_up:
        run_closed_loop(make_plant("elm", model, cfg, seed), make(model, cfg), ref[:100])  # (and first compile)
    gc.disable()
    try:
        res = run_closed_loop(make_plant("elm", model, cfg, seed), make(model, cfg), ref)
    finally:
        gc.enable()
    step = np.array([i.get("t_feedback_us", i["t_step_us"]) for i in res.infos])
    build = res.times_us("t_linearize_us") + res.times_us("t_build_us")
    solve = res.times_us("t_solve_us")
    prep = np.array([i.get("t_prepare_us", 0.0) for i in res.infos])
    its = [i["iterations"] for i in res.infos]
    row = {
        "step_us": _stats(step),
        "prepare_us": _stats(prep),
        "build_us": _stats(build),
        "solve_us": _stats(solve),
        "python_around_us": float(np.median(step - build - solve)),
        "iterations_median": float(np.median(its)),
        "counters": res.counters,
    }
    return row, float(closed_loop_cost(res.z, res.u, ref, cfg))


def _least_disturbed(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The repeat with the lowest median step (the least disturbed by other load); the spread over repeats beside it."""
    best = dict(min(runs, key=lambda r: r["step_us"]["median"]))
    best["step_median_over_repeats_us"] = [r["step_us"]["median"] for r in runs]
    best["step_p99_over_repeats_us"] = [r["step_us"]["p99"] for r in runs]
    return best


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    model = load_default_model()
    ref = get_case(2).reference(args.cycles, seed=0)
    doc: dict[str, Any] = {"case": 2, "cycles": args.cycles, "seed": 0, "repeats": args.repeats}
    for label, cfg in (("noise", bench_config(2)), ("no_noise", bench_config(2).replace(noise_var=(0.0, 0.0)))):
        nm = run_closed_loop(make_plant("elm", model, cfg, 0), NonlinearMPC(model, cfg), ref)
        J_ref = float(closed_loop_cost(nm.z, nm.u, ref, cfg))
        names = controllers()
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
        costs: dict[str, float] = {}
        for r in range(args.repeats):  # interleaved: a noisy neighbour hits one repeat, not one controller
            for name in names:
                row, costs[name] = measure(model, cfg, name, ref, 0, warm_up=r == 0)
                runs[name].append(row)
        rows = {}
        for name in names:
            row = _least_disturbed(runs[name])
            row["closed_loop_loss_vs_nmpc"] = (costs[name] - J_ref) / J_ref
            rows[name] = row
            print(
                f"{label:9s} {name:26s} step {row['step_us']['median']:8.1f} us (p99 {row['step_us']['p99']:8.1f}), "
                f"prepare {row['prepare_us']['median']:6.1f}, python {row['python_around_us']:6.1f}, "
                f"loss vs NMPC {100 * row['closed_loop_loss_vs_nmpc']:+.3f} %"
            )
        doc[label] = rows
    if args.out:
        atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    return doc


if __name__ == "__main__":
    main()
