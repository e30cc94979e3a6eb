"""Speed of the virtual engine: cycles/s for one engine and cylinder-cycles/s batched.

Run: ``python -m hcci_mpc.bench.engine_speed [--out results/engine_speed.json]``. Timing uses
``perf_counter_ns`` after a warm-up, with the garbage collector off; the median of
several repeats is reported (the machines here are shared and noisy).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import time

import numpy as np

from hcci_mpc.constants import U_MAX, U_MIN
from hcci_mpc.engine.virtual import VirtualEngine
from hcci_mpc.io import atomic_write_text
from hcci_mpc.model.experiments import aprbs


def measure(batch: int, n_cycles: int, repeats: int = 5, seed: int = 0) -> dict:
    """Median throughput of ``repeats`` runs of ``n_cycles`` A-PRBS cycles on ``batch`` cylinders."""
    rng = np.random.default_rng(seed)
    U = aprbs(n_cycles * batch, U_MIN, U_MAX, 5, 25, rng).reshape(n_cycles, batch, 3)
    if batch == 1:
        U = U[:, 0, :]
    eng = VirtualEngine(batch=batch, seed=seed)
    for u in U[:50]:
        eng.step(u)
    rates = []
    gc.disable()
    try:
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            for u in U:
                eng.step(u)
            dt = (time.perf_counter_ns() - t0) * 1e-9
            rates.append(n_cycles * batch / dt)
    finally:
        gc.enable()
    return {
        "batch": batch,
        "cycles_per_run": n_cycles,
        "repeats": repeats,
        "median_cylinder_cycles_per_s": float(np.median(rates)),
        "min_cylinder_cycles_per_s": float(np.min(rates)),
        "max_cylinder_cycles_per_s": float(np.max(rates)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--batches", default="1,16,64,256", help="comma-separated batch sizes")
    args = ap.parse_args(argv)
    rows = []
    for b in (int(x) for x in args.batches.split(",")):
        n = 3000 if b == 1 else max(20, 60000 // b)
        r = measure(b, n)
        rows.append(r)
        print(f"batch {b:4d}: {r['median_cylinder_cycles_per_s']:10.0f} cylinder-cycles/s (median of {r['repeats']})")
    result = {
        "benchmark": "engine_speed",
        "machine": {"cpu_count": os.cpu_count(), "processor": platform.processor(), "python": platform.python_version()},
        "numpy": np.__version__,
        "targets": {"single_cycles_per_s": 3000, "batched_cylinder_cycles_per_s": 30000},
        "rows": rows,
    }
    if args.out:
        atomic_write_text(args.out, json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
