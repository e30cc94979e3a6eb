"""The single-precision C step against the double one in closed loop (a benchmark, issue 16 item 3).

Run: ``python -m hcci_mpc.bench.single_precision [--cycles 600] [--out results/single_precision.json]``.

Each case's configuration (the default offset-free one) is exported in single precision (``export-c``) and built
as a host shared library (``make lib``); its closed loop on the ELM plant with the paper's noise (seed 0) runs
beside the double C step's on the same noise: the closed-loop cost, the first move's largest difference from
the double step's at the same state, and the counters (verification rejections, fallbacks).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.control.contract import COUNTERS
from hcci_mpc.embedded.export import export_c
from hcci_mpc.embedded.steps import STEPS, c_step
from hcci_mpc.io import atomic_write_text
from hcci_mpc.model.identify import load_default_model
from hcci_mpc.problem.cases import get_case
from hcci_mpc.sim.closed_loop import horizon_windows
from hcci_mpc.sim.metrics import closed_loop_cost
from hcci_mpc.sim.plants import make_plant

UNCOUNTED = ("overruns", "audit_failed")  # timed in Python / compiled controllers only: not the C step's counters


class SingleStep:
    """An exported step as a host library (``make lib``): one call per cycle on float32 buffers (``single``, the
    default) or float64 ones (a double export)."""

    def __init__(self, folder: Path, single: bool = True) -> None:
        self.dtype = np.float32 if single else np.float64
        subprocess.run(["make", "-s", "lib"], cwd=folder, check=True, capture_output=True, text=True)
        self.lib = ctypes.CDLL(str(folder / "libhcci_step.so"))
        self.lib.hcci_workspace_size.restype = ctypes.c_size_t
        self.lib.hcci_counter.restype = ctypes.c_long
        self.ws = ctypes.create_string_buffer(int(self.lib.hcci_workspace_size()))
        self.info = ctypes.create_string_buffer(int(self.lib.hcci_info_size()))
        self.lib.hcci_init(self.ws)

    def step(self, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, int]:
        zf, uf, rf = (np.ascontiguousarray(a, dtype=self.dtype).ravel() for a in (z, u_prev, R))
        out = np.zeros(3, dtype=self.dtype)
        rc = self.lib.hcci_step(self.ws, *(ctypes.c_void_p(a.ctypes.data) for a in (zf, uf, rf, out)), self.info)
        return out.astype(float), int(rc)

    def counters(self) -> dict[str, int]:
        return {k: int(self.lib.hcci_counter(self.ws, i)) for i, k in enumerate(COUNTERS) if k not in UNCOUNTED}


def loop(model: Any, case: int, folder: Path, cycles: int, step: str = "c-step-daqp") -> dict[str, Any]:
    cfg = get_case(case).config()
    ref = get_case(case).reference(cycles, 0)
    windows = horizon_windows(ref, cfg.n_y)
    runs: dict[str, dict[str, Any]] = {}
    for name in ("double", "single"):
        plant, double, single = make_plant("elm", model, cfg, 0), c_step(step).make(model, cfg), SingleStep(folder)
        z, u_prev = plant.reset(U_NOMINAL), np.asarray(U_NOMINAL, float)
        Z, U, first = [z], [], []
        for k in range(cycles):
            u_d, _ = double.step(z, u_prev, windows[k])
            u_s, _ = single.step(z, u_prev, windows[k])
            first.append(float(np.max(np.abs(u_s - u_d))))
            u = u_d if name == "double" else u_s
            z = plant.step(u)
            Z.append(z)
            U.append(u)
            u_prev = u
        counters = double.counters if name == "double" else single.counters()
        runs[name] = {"cost": closed_loop_cost(np.array(Z), np.array(U), ref, cfg), "first_move": max(first), "counters": counters}
    d, s = runs["double"]["cost"], runs["single"]["cost"]
    return {
        "controller": step,
        "case": case,
        "cycles": cycles,
        "cost_double": d,
        "cost_single": s,
        "cost_change": (s - d) / d,
        "largest_first_move_difference": max(runs["double"]["first_move"], runs["single"]["first_move"]),
        "counters_double": {k: v for k, v in runs["double"]["counters"].items() if k not in UNCOUNTED},
        "counters_single": runs["single"]["counters"],
    }


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=600)
    ap.add_argument("--steps", default=",".join(s.name for _, s in STEPS.items() if s.emulated), help=f"the C steps, of {list(STEPS)}")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    model, rows = load_default_model(), []
    with tempfile.TemporaryDirectory() as tmp:
        for step in args.steps.split(","):
            for case in (1, 2, 3):
                rows.append(_one(model, step, case, Path(tmp) / f"{step}-case{case}", args.cycles))
    if args.out:
        atomic_write_text(args.out, json.dumps({"plant": "elm", "seed": 0, "rows": rows}, indent=1) + "\n")
    return rows


def _one(model: Any, step: str, case: int, folder: Path, cycles: int) -> dict[str, Any]:
    export_c(model, get_case(case).config(), folder, "single", case=case, cycles=2, step=step)
    r = loop(model, case, folder, cycles, step)
    print(
        f"{step} case {case}: closed-loop cost double {r['cost_double']:.6g}, single {r['cost_single']:.6g} "
        f"({100 * r['cost_change']:+.2e} %), "
        f"first move <= {r['largest_first_move_difference']:.2g}; single counters {r['counters_single']}"
    )
    return r


if __name__ == "__main__":
    main()
