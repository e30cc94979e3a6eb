"""The one-call C step's time: inside C over the states, and from Python, beside compiled-daqp (a benchmark).

Run: ``python -m hcci_mpc.bench.c_step_timing [--cycles 300] [--methods c-step-daqp,...] [--out results/c_step_timing.json]``.

Case 2, the paper's problem (``disturbance="none"``, ``backoff_kappa=0``, as the bench compares methods) and the
default offset-free configuration, the ELM plant with the paper's noise, seed 0: the closed loop of ``c-step-daqp``
records its states; then, each alone and in turn, ``--repeats`` times (garbage collector off, a warm-up pass
first): the C step timed inside C over the states (``hcci_time_steps``, Python out of it), the C step called from
Python once per state, and ``compiled-daqp`` (the multi-call path) from Python on the same states. Medians and
p99 of the repeat with the lowest median; compare as ratios within one run.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
from typing import Any

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from hcci_mpc.constants import U_NOMINAL  # noqa: E402
from hcci_mpc.embedded.controller import EmbeddedLinearMPC  # noqa: E402
from hcci_mpc.embedded.steps import STEPS  # noqa: E402
from hcci_mpc.io import atomic_write_text  # noqa: E402
from hcci_mpc.model.identify import load_default_model  # noqa: E402
from hcci_mpc.problem.cases import get_case  # noqa: E402
from hcci_mpc.sim.closed_loop import horizon_windows, run_closed_loop  # noqa: E402
from hcci_mpc.sim.plants import make_plant  # noqa: E402

from .methods import get_method  # noqa: E402

CONFIGS = {"paper": {"disturbance": "none", "backoff_kappa": 0.0}, "offset-free": {}}


def _states(model: Any, cfg: Any, n: int, cls: Any = EmbeddedLinearMPC) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The states of a C step's closed loop (by default the linear one's: the same states for every method timed)."""
    ref = get_case(2).reference(n, 0)
    res = run_closed_loop(make_plant("elm", model, cfg, 0), cls(model, cfg), ref)
    return res.z[:n].copy(), np.vstack([U_NOMINAL, res.u[:-1]]), horizon_windows(ref, cfg.n_y)


def time_in_c(c: EmbeddedLinearMPC, Z: np.ndarray, UP: np.ndarray, R: np.ndarray) -> np.ndarray:
    fn = c.lib.handle.hcci_time_steps
    fn.restype = ctypes.c_int
    n = Z.shape[0]
    Zc, UPc, Rc = (np.ascontiguousarray(a, dtype=float) for a in (Z, UP, R.reshape(n, -1)))
    U, ns = np.zeros((n, UP.shape[1])), np.zeros(n, dtype=np.int64)
    c.reset()
    fn(c._ws, ctypes.c_int(n), *(ctypes.c_void_p(a.ctypes.data) for a in (Zc, UPc, Rc, U, ns)))  # noqa: SLF001
    return ns / 1e3


def time_from_python(ctrl: Any, Z: np.ndarray, UP: np.ndarray, R: np.ndarray) -> np.ndarray:
    ctrl.reset()
    return np.array([ctrl.step(Z[k], UP[k], R[k])[1]["t_step_us"] for k in range(Z.shape[0])])


def best_of(runs: list[np.ndarray]) -> dict[str, Any]:
    best = min(runs, key=lambda t: float(np.median(t)))
    return {
        "median_us": float(np.median(best)),
        "p99_us": float(np.percentile(best, 99)),
        "medians_of_repeats": [float(np.median(t)) for t in runs],
    }


#: The one-call C steps timed (the table's, each beside the multi-call compiled controller it is the twin of).
PAIRS = {step.name: (step.controller, step.twin) for _, step in STEPS.items() if not step.settings}


def measure(model: Any, name: str, changes: dict[str, Any], n: int, repeats: int, method: str = "c-step-daqp") -> dict[str, Any]:
    cls, twin_name = PAIRS[method]
    cfg = get_case(2).config(**changes)
    Z, UP, R = _states(model, cfg, n)
    c, twin = cls(model, cfg), get_method(twin_name).controller(model, cfg)
    keys = (f"{method} in C", f"{method} from Python", f"{twin_name} from Python")
    runs: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    gc.disable()
    try:
        time_in_c(c, Z, UP, R), time_from_python(c, Z, UP, R), time_from_python(twin, Z, UP, R)  # warm-up
        for _ in range(repeats):
            runs[keys[0]].append(time_in_c(c, Z, UP, R))
            runs[keys[1]].append(time_from_python(c, Z, UP, R))
            runs[keys[2]].append(time_from_python(twin, Z, UP, R))
    finally:
        gc.enable()
    return {"method": method, "configuration": name, "states": n, **{k: best_of(v) for k, v in runs.items()}}


def by_horizon(model: Any, horizons: list[int], n: int, repeats: int) -> list[dict[str, Any]]:
    """Each C step timed inside C at Ny = Nu = N (case 2, the paper's problem, its own closed loop's ``n`` states),
    and per step the log-log slope of its median between the second and the last N (how the step grows)."""
    rows: list[dict[str, Any]] = []
    for method, (cls, _twin) in PAIRS.items():
        for N in horizons:
            cfg = get_case(2).config(n_y=N, n_u=N, **CONFIGS["paper"])
            c = cls(model, cfg)
            Z, UP, R = _states(model, cfg, n, cls)
            gc.disable()
            try:
                time_in_c(c, Z, UP, R)
                best = best_of([time_in_c(c, Z, UP, R) for _ in range(repeats)])
            finally:
                gc.enable()
            rows.append({"method": method, "N": N, "states": n, "in_c": best})
            print(f"{method} N = {N:>2}: in C {best['median_us']:.1f} us (p99 {best['p99_us']:.1f})")
        mine = [r for r in rows if r["method"] == method]
        if len(mine) >= 3:
            a, b = mine[1], mine[-1]
            slope = float(np.log(b["in_c"]["median_us"] / a["in_c"]["median_us"]) / np.log(b["N"] / a["N"]))
            b["growth_exponent"] = {"from_N": a["N"], "to_N": b["N"], "slope": slope}
            print(f"{method}: median grows as N^{slope:.2f} from N = {a['N']} to {b['N']}")
    return rows


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--methods", default=",".join(PAIRS), help=f"comma-separated, of {list(PAIRS)}")
    ap.add_argument("--horizons", default="", help="instead: each C step in C at Ny = Nu = N for these N (e.g. 3,6,12,24,48)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    model = load_default_model()
    if args.horizons:
        rows = by_horizon(model, [int(v) for v in args.horizons.split(",")], min(args.cycles, 60), args.repeats)
        if args.out:
            atomic_write_text(args.out, json.dumps({"case": 2, "plant": "elm", "seed": 0, "by_horizon": rows}, indent=1) + "\n")
        return rows
    methods = args.methods.split(",")
    rows = [measure(model, name, ch, args.cycles, args.repeats, method) for method in methods for name, ch in CONFIGS.items()]
    for r in rows:
        cells = "  ".join(f"{k}: {v['median_us']:.1f} us (p99 {v['p99_us']:.1f})" for k, v in r.items() if isinstance(v, dict))
        print(f"case 2, {r['configuration']}, {r['states']} states: {cells}")
    if args.out:
        atomic_write_text(args.out, json.dumps({"case": 2, "plant": "elm", "seed": 0, "rows": rows}, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()
