"""The worst case of every C step over a stress set (issue 27 item 3; a benchmark, not a unit test).

Run: ``python -m hcci_mpc.bench.stress [--states 10000] [--emulated-states 10000] [--out results/stress.json]``.

The stress set: ``--states`` states drawn (seeded) across the ELM's envelope, not only a closed loop's easy ones:
the measured outputs uniform over the model's output range, the previous input uniform over the actuator box, a
reference window held at a point drawn over the tracked outputs' bounds (case 2's configuration, the bench's
problem). Every state is stepped from a fresh workspace (no warm start, no plan: the cold first cycle, the hardest
for an active-set method). On the host (the double C step): the QP iterations and statuses per state, and the
iteration cap chosen from them (twice the largest count, at least 10 above it, rounded up to a multiple of 10). On
the emulated Cortex-M7 (the PIL firmware, single precision, -O2; some 200,000 emulated instructions a second, so not
all 10,000): the instructions per state over ``--emulated-states`` of them, half the states that took the most
host iterations and half drawn at random, their median / p99 / max, beside the bench's closed-loop states' (case 2,
``--cycles``).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.embedded.export import export_c
from hcci_mpc.embedded.steps import STEPS, c_step
from hcci_mpc.exceptions import HcciMpcError
from hcci_mpc.io import atomic_write_text, output_file_problem
from hcci_mpc.model.elm import ELM
from hcci_mpc.model.identify import load_default_model
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.closed_loop import horizon_windows, run_closed_loop
from hcci_mpc.sim.plants import make_plant

from .ecu import Emulated, build_elf, toolchain


def stress_states(model: ELM, cfg: MPCConfig, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Z (n, nz), U_prev (n, nu), R (n, Ny, p)) drawn across the envelope (see the module docstring)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    Z = rng.uniform(model.z_min_, model.z_max_, size=(n, model.n_outputs_))
    U = rng.uniform(cfg.u_min, cfg.u_max, size=(n, len(cfg.u_min)))
    lo = np.maximum(model.z_min_[list(cfg.tracked)], cfg.y_min)
    hi = np.minimum(model.z_max_[list(cfg.tracked)], cfg.y_max)
    points = rng.uniform(lo, hi, size=(n, len(cfg.tracked)))
    return Z, U, np.repeat(points[:, None, :], cfg.n_y, axis=1)


def closed_loop_states(model: ELM, cfg: MPCConfig, step: str, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The states of the step's own closed loop on the ELM plant (case 2, the paper's noise): the bench's states."""
    ref = get_case(2).reference(n, seed)
    res = run_closed_loop(make_plant("elm", model, cfg, seed), c_step(step).make(model, cfg), ref)
    return res.z[:n].copy(), np.vstack([U_NOMINAL, res.u[:-1]]), horizon_windows(ref, cfg.n_y)


def host_cold(model: ELM, cfg: MPCConfig, step: str, Z: np.ndarray, U: np.ndarray, R: np.ndarray, **settings: Any) -> dict[str, Any]:
    """Every state from a fresh workspace on the host's double C step: iterations (the larger of the first attempt's
    and the soft re-solve's), statuses, fallbacks, moves."""
    ctrl = c_step(step).make(model, cfg, **settings)
    moves: list[np.ndarray] = []
    iters: list[int] = []
    statuses: dict[str, int] = {}
    fallbacks: dict[str, int] = {}
    for z, u, r in zip(Z, U, R):
        ctrl.reset()
        u_k, info = ctrl.step(z, u, r)
        moves.append(u_k)
        iters.append(max(int(info["iterations"]), int(info.get("soft_iterations", 0))))  # either attempt's
        statuses[info["status"]] = statuses.get(info["status"], 0) + 1
        fallbacks[str(info["fallback"])] = fallbacks.get(str(info["fallback"]), 0) + 1
    it = np.asarray(iters)
    return {"iterations": {"median": float(np.median(it)), "p99": float(np.percentile(it, 99)), "max": int(it.max())}} | {
        "statuses": statuses,
        "fallbacks": fallbacks,
        "moves": np.asarray(moves),
        "per_state": it,
    }


def chosen_cap(max_iterations: int) -> int:
    """The iteration cap from the largest count measured: twice it, at least 10 above it, to a multiple of 10."""
    return int(10 * math.ceil(max(2 * max_iterations, max_iterations + 10) / 10))


def emulated_cold(folder: Path, Z: np.ndarray, U: np.ndarray, R: np.ndarray, fresh: bool = True) -> np.ndarray:
    """Instructions of the PIL firmware's step per state on the emulated M7 (single, -O2), each from a fresh
    workspace (``fresh``) or in sequence (a closed loop's states)."""
    em = Emulated(build_elf(folder, "m7", "-O2", entry="pil"), "m7")
    counts = []
    em.call("hcci_pil_init")
    for z, u, r in zip(Z, U, R):
        if fresh:
            em.call("hcci_pil_init")
        em.pil_step(z, u, r, True)
        counts.append(em.count)
    return np.asarray(counts)


def emulated_pick(iterations: np.ndarray, k: int, seed: int) -> np.ndarray:
    """The stress states to emulate: the k/2 that took the most host iterations, and k/2 of the rest at random."""
    worst = np.argsort(iterations, kind="stable")[::-1][: k // 2]
    rest = np.setdiff1d(np.arange(len(iterations)), worst)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    return np.sort(np.concatenate([worst, rng.choice(rest, size=min(k - len(worst), len(rest)), replace=False)]))


def _host_rows(model: ELM, cfg: MPCConfig, step: str, Z: np.ndarray, U: np.ndarray, R: np.ndarray) -> tuple[dict[str, Any], np.ndarray]:
    """The host's cold figures with the build's cap (its QP solver's rule), and whether that cap binds: the moves with
    a cap of 10,000 against the build's, state by state (not for the dual method, whose cap is its own setting)."""
    row = c_step(step)
    capped = host_cold(model, cfg, step, Z, U, R)
    out: dict[str, Any] = {"controller": step, "qp_solver": row.solver, "qp_cap": build_cap(model, cfg, row.solver)}
    if not row.qp_solver.fixed_mode:
        free = host_cold(model, cfg, step, Z, U, R, qp_max_iter=10_000)
        out["states_where_the_cap_binds"] = int(np.sum(np.any(capped["moves"] != free["moves"], axis=1)))
    out["host_cold"] = {k: v for k, v in capped.items() if k not in ("moves", "per_state")}
    out["states_at_the_cap"] = int(capped["statuses"].get("max_iterations", 0))  # the QP's, the SQP's or the dual's cap
    if c_step(step).kind != "sqp" and out["states_at_the_cap"] == 0:  # its QP solver's iterations, none at the cap
        out["cap_from_measurement"] = chosen_cap(capped["iterations"]["max"])
    return out, capped["per_state"]


def build_cap(model: ELM, cfg: MPCConfig, solver: str) -> int:
    """The iteration cap per QP the build writes for this configuration (HCCI_QP_MAX_ITER)."""
    from hcci_mpc.embedded.build import config_header, step_functions

    header = config_header(model, cfg, step_functions(model, cfg), solver=solver)
    return int(next(line.split()[2] for line in header.splitlines() if line.startswith("#define HCCI_QP_MAX_ITER ")))


def _stats(c: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(c)), "p99": float(np.percentile(c, 99)), "max": int(c.max()), "states": int(c.size)}


def measure_step(model: ELM, step: str, args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """One C step's host iterations and cap over the stress set, and its emulated instructions there and on its
    closed loop's states."""
    cfg = get_case(2).config()
    Z, U, R = stress_states(model, cfg, args.states, args.seed)
    row, iterations = _host_rows(model, cfg, step, Z, U, R)
    why = toolchain() or ("not asked for (--emulated-states 0)" if args.emulated_states == 0 else None)
    if why:
        return row | {"emulated": {"not_measured": why}}
    export_c(model, cfg, tmp / step, "single", case=2, cycles=2, step=step)
    pick = emulated_pick(iterations, min(args.emulated_states, args.states), args.seed)
    stress = emulated_cold(tmp / step, Z[pick], U[pick], R[pick])
    loop = emulated_cold(tmp / step, *closed_loop_states(model, cfg, step, args.cycles, args.seed), fresh=False)
    return row | {"emulated_m7_single_O2": {"stress_set_cold": _stats(stress), "closed_loop": _stats(loop)}}


def _print(row: dict[str, Any]) -> None:
    h = row["host_cold"]["iterations"]
    line = f"{row['controller']:<26} host, cold: iterations median {h['median']:.0f} p99 {h['p99']:.0f} max {h['max']}"
    line += f" (a cap from them {row.get('cap_from_measurement', '-')}, the build's {row['qp_cap']}, binds on "
    line += f"{row.get('states_where_the_cap_binds', '-')} states; {row['states_at_the_cap']} states at a cap)"
    e = row.get("emulated_m7_single_O2")
    if e:
        s, c = e["stress_set_cold"], e["closed_loop"]
        line += f"; M7 instructions stress set max {s['max']:,} (p99 {s['p99']:,.0f}), closed loop max {c['max']:,} (p99 {c['p99']:,.0f})"
    print(line, flush=True)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=10_000)
    ap.add_argument("--emulated-states", type=int, default=400, help="of the stress set, emulated (the slow part)")
    ap.add_argument("--cycles", type=int, default=300, help="closed-loop states emulated beside the stress set")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", default=",".join(s.name for _, s in STEPS.items() if s.emulated))
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    try:
        steps = [c_step(name).name for name in args.steps.split(",")]
    except HcciMpcError as exc:
        ap.error(f"--steps: {exc}")
    if args.out and (problem := output_file_problem(Path(args.out))) is not None:
        ap.error(f"--out: {problem}")
    if not (1 <= args.states <= 1_000_000 and 0 <= args.emulated_states and 2 <= args.cycles <= 100_000 and 0 <= args.seed < 2**32):
        ap.error("--states in [1, 1e6], --emulated-states >= 0, --cycles in [2, 1e5], --seed in [0, 2^32)")
    model = load_default_model()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for step in steps:
            rows.append(measure_step(model, step, args, Path(tmp)))
            _print(rows[-1])
    doc = {"what": __doc__.split("\n\n")[1].replace("\n", " "), "states": args.states, "seed": args.seed, "rows": rows}
    if args.out:
        atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    return doc


if __name__ == "__main__":
    main()
