"""Soak: one long closed loop, to show a controller lasts (a benchmark, not a unit test).

``python -m hcci_mpc.bench.soak --cycles 1000000 --controller c-step-rti-daqp [--plant engine] [--case 2]``

One closed loop of a registered controller method (its default settings, the bench's problem) on the plant with the
paper's noise and a reference that keeps changing (the case's random steps, a new level every 60 cycles, drawn
from the seed for the whole run), streamed: nothing per cycle is kept but the current window. Per window of
``--window`` cycles (default 10,000): the step time [us] p50 / p99 / max (the controller's own ``t_step_us``),
the resident memory at its end (``/proc/self/statm``), the counters' growth (fallbacks, holds, rejected
measurements, verification failures, overruns), non-finite outputs or inputs, and applied inputs outside the hard
bounds. Writes ``--out`` (JSON; default ``results/soak_<controller>.json``) and a plot beside it.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.io import output_file_problem, write_json
from hcci_mpc.model.identify import load_default_model
from hcci_mpc.problem.cases import case_numbers, get_case
from hcci_mpc.sim.plants import make_plant, plant_names

from . import methods as M
from .settings import bench_config

SEED_LIMIT = 2**32  # numpy's SeedSequence takes any non-negative int; the results record 32-bit seeds

COUNTED = ("fallback_soft", "fallback_hold", "rejected", "overruns")
CHUNK = 100_000  # reference cycles drawn at a time (a long reference is drawn in pieces, seeded per piece)


def rss_bytes() -> int:
    """The process's resident memory [bytes] (Linux ``/proc/self/statm``; 0 where unavailable)."""
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def reference_windows(case: int, cycles: int, n_y: int, seed: int) -> Any:
    """The reference window r(k+1 .. k+Ny) cycle by cycle, the reference drawn CHUNK cycles at a time (piece i from
    seed + i), every piece drawn before the first cycle (16 MB for a million cycles), so that nothing the harness
    allocates during the loop shows in the controller's resident memory; the windows are views."""
    pieces = []
    for i, start in enumerate(range(0, cycles, CHUNK)):
        n = min(CHUNK, cycles - start)
        ref = get_case(case).reference(max(n, 2), seed + i)
        pieces.append((n, np.vstack([ref, np.repeat(ref[-1:], n_y, axis=0)])))
    for n, padded in pieces:
        for k in range(n):
            yield padded[k + 1 : k + 1 + n_y]


def _window_row(t: np.ndarray, start: int, counters: dict[str, int], before: dict[str, int], extra: dict[str, int]) -> dict[str, Any]:
    return {
        "first_cycle": start,
        "cycles": int(t.size),
        "step_us": {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99)), "max": float(t.max())},
        "rss_bytes": rss_bytes(),
        **{k: counters.get(k, 0) - before.get(k, 0) for k in COUNTED},
        **extra,
    }


def soak(name: str, cycles: int, plant: str, case: int, window: int, seed: int, quiet: bool = False) -> dict[str, Any]:
    """The soak of one controller (see the module docstring); returns what the JSON holds."""
    model = load_default_model()
    cfg = bench_config(case)
    ctrl = M.get_method(name).controller(model, cfg)
    sim = make_plant(plant, model, cfg, seed)
    lo, hi = np.asarray(cfg.u_min, float), np.asarray(cfg.u_max, float)
    z, u_prev = sim.reset(U_NOMINAL), np.asarray(U_NOMINAL, dtype=float)
    ctrl.reset()
    rows, t, start, before = [], np.empty(window), 0, dict(ctrl.counters)
    bad = {"non_finite": 0, "outside_bounds": 0, "unverified_applied": 0}
    windows = reference_windows(case, cycles, cfg.n_y, seed)
    first = next(windows)  # draws every piece of the reference now, before the loop
    gc.collect()
    t0 = time.perf_counter()
    for k, R in enumerate(itertools.chain([first], windows)):
        u, info = ctrl.step(z, u_prev, R)
        t[k - start] = info["t_step_us"]
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(z))):
            bad["non_finite"] += 1
        if np.any(u < lo - 1e-9) or np.any(u > hi + 1e-9):
            bad["outside_bounds"] += 1
        if info["fallback"] is None and not info["verified"]:
            bad["unverified_applied"] += 1
        z, u_prev = sim.step(u), u
        if k + 1 - start == window or k + 1 == cycles:
            rows.append(_window_row(t[: k + 1 - start], start, dict(ctrl.counters), before, dict(bad)))
            before, start, bad = dict(ctrl.counters), k + 1, dict.fromkeys(bad, 0)
            if not quiet:
                r = rows[-1]
                print(
                    f"\r{k + 1:>9,} cycles  p99 {r['step_us']['p99']:7.1f} us  rss {r['rss_bytes'] / 2**20:6.1f} MB",
                    end="",
                    file=sys.stderr,
                )
    wall = time.perf_counter() - t0
    return _summary(name, plant, case, seed, cycles, window, rows, wall, getattr(ctrl, "ran_as", ""))


def _summary(
    name: str, plant: str, case: int, seed: int, cycles: int, window: int, rows: list[dict[str, Any]], wall: float, ran_as: str
) -> dict[str, Any]:
    full = [r for r in rows if r["cycles"] == window] or rows
    rss0 = full[0]["rss_bytes"]
    totals = {k: sum(r[k] for r in rows) for k in (*COUNTED, "non_finite", "outside_bounds", "unverified_applied")}
    return {
        "controller": name,
        "ran_as": ran_as,
        "plant": plant,
        "case": case,
        "seed": seed,
        "cycles": cycles,
        "window": window,
        "wall_s": wall,
        "totals": totals,
        "rss_growth_after_first_window_bytes": max(r["rss_bytes"] for r in full) - rss0,
        "p99_last_over_first": full[-1]["step_us"]["p99"] / full[0]["step_us"]["p99"],
        "windows": rows,
    }


def plot(doc: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = doc["windows"]
    k = [r["first_cycle"] + r["cycles"] for r in w]
    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for q, style in (("p50", "-"), ("p99", "--"), ("max", ":")):
        a.plot(k, [r["step_us"][q] for r in w], style, lw=1, label=q)
    a.set(yscale="log", ylabel="step [us] per window")
    a.legend(fontsize=8)
    b.plot(k, [r["rss_bytes"] / 2**20 for r in w], lw=1)
    b.set(xlabel="cycle", ylabel="resident memory [MB]")
    a.set_title(f"soak: {doc['controller']} on the {doc['plant']} plant, case {doc['case']}, {doc['cycles']:,} cycles", fontsize=9)
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.09, top=0.94, hspace=0.1)
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--controller", default="c-step-rti-daqp", choices=M.all_methods())
    p.add_argument("--cycles", type=int, default=1_000_000)
    p.add_argument("--window", type=int, default=10_000)
    p.add_argument("--plant", default="engine", choices=plant_names())
    p.add_argument("--case", type=int, default=2, choices=case_numbers())
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    if not (a.cycles >= 2 and 1 <= a.window <= a.cycles):
        p.error(f"--cycles must be >= 2 and --window in [1, cycles]; got {a.cycles}, {a.window}")
    if not 0 <= a.seed < SEED_LIMIT:
        p.error(f"--seed: expected an integer seed in [0, {SEED_LIMIT - 1}], got {a.seed}")
    out = a.out or Path("results") / f"soak_{a.controller}.json"
    for path in (out, out.with_suffix(".png")):  # checked before the run: a long soak never loses its results at the end
        if (problem := output_file_problem(path)) is not None:
            p.error(f"--out: {problem}")
    doc = soak(a.controller, a.cycles, a.plant, a.case, a.window, a.seed, a.quiet)
    write_json(out, doc)
    plot(doc, out.with_suffix(".png"))
    print(f"\n{out}: {doc['totals']}, rss growth {doc['rss_growth_after_first_window_bytes'] / 2**20:.2f} MB, "
          f"p99 last/first {doc['p99_last_over_first']:.2f}, {doc['wall_s']:.0f} s")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
