"""The one-call C steps' own figures for the bench header (methods that declare ``Capabilities.c_step``).

Per such method, on the states of its own closed loop (case 2, the bench's problem, the ELM plant with the
paper's noise, the bench's cycles and seed): the step timed inside C over the states (``hcci_time_steps``:
Python out of it) and called from Python, each alone with the garbage collector off, the least disturbed of three
repeats (medians, p99); the footprint (the workspace, the host library); and, when the ECU toolchain is here, the
emulated Cortex-M7 and Cortex-M4 figures of the step's single-precision firmware build (``-O2``; the step's own settings, such as
the adaptive SQP's budget, are the firmware's defaults: ``hcci_mpc.embedded.steps``) on the first states of the
trace: instructions per step, flash, RAM. Without the toolchain: a "not measured" line with the reason.
"""

from __future__ import annotations

import ctypes
import gc
import hashlib
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.codegen import cache_dir
from hcci_mpc.io import write_json
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.config import MPCConfig

from . import methods as M
from .settings import bench_config
from .store import load_json, reuse

EMULATED_STATES = 40  # states of the emulated replay (instruction counts do not vary with the machine's load)
REPEATS = 3


def _timed(ctrl: Any, Z: np.ndarray, UP: np.ndarray, R: np.ndarray) -> dict[str, Any]:
    from .c_step_timing import best_of, time_from_python, time_in_c

    runs: dict[str, list[np.ndarray]] = {"in_c_us": [], "from_python_us": []}
    gc.disable()
    try:
        time_in_c(ctrl, Z, UP, R)  # warm-up
        for _ in range(REPEATS):
            runs["in_c_us"].append(time_in_c(ctrl, Z, UP, R))
            runs["from_python_us"].append(time_from_python(ctrl, Z, UP, R))
    finally:
        gc.enable()
    return {k: best_of(v) for k, v in runs.items()}


def _emulated(model: ELM, step: str, tmp: Path, cfg: MPCConfig) -> dict[str, Any]:
    """The step's single-precision firmware on the emulated cores: {target: figures} for the M7 and the M4 (the
    cores of the ECU profiles, ``hcci_mpc.embedded.profiles``), or one "not measured" reason."""
    from hcci_mpc.embedded.export import export_c, record_trace

    from .ecu import toolchain

    why = toolchain()
    if why:
        return {"not_measured": why}
    expected = record_trace(model, cfg, 2, EMULATED_STATES, step=step)["u"]
    export_c(model, cfg, tmp / step, "single", case=2, cycles=EMULATED_STATES, step=step)
    return {target: _on_target(tmp / step, target, expected) for target in EMULATED_TARGETS}


EMULATED_TARGETS = {"m7": "Cortex-M7", "m4": "Cortex-M4"}


def _on_target(folder: Path, target: str, expected: np.ndarray) -> dict[str, Any]:
    """One core's figures: from the cache (instruction counts are deterministic: measured once per firmware source,
    toolchain, trace and core) or measured now."""
    from .ecu import measure

    cached = _cached_path(folder, expected, target)
    doc = reuse(cached, load_json, lambda d: isinstance(d, dict) and "instructions" in d)
    if doc is None:
        r = measure(folder, target, "-O2", True, expected, EMULATED_STATES)
        keep = ("instructions", "est_time_us_480MHz", "flash_bytes", "ram_bytes", "stack_bytes", "largest_move_difference_vs_host_double")
        what = f"{EMULATED_TARGETS[target]} -O2 single (unicorn; emulated, not silicon)"
        doc = {"target": what, "states": EMULATED_STATES, **{k: r[k] for k in keep}}
        write_json(cached, doc)
    return doc


def _cached_path(folder: Path, expected: np.ndarray, target: str) -> Path:
    """Where the emulated figures of this exported firmware are kept in the compile cache: keyed by every file of the
    export, the host's moves, the toolchain's and the emulator's versions."""
    from .ecu import toolchain_id

    h = hashlib.sha256(expected.tobytes())
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            h.update(f.relative_to(folder).as_posix().encode() + f.read_bytes())
    h.update(f"{toolchain_id()}|{target} -O2 single|{EMULATED_STATES}".encode())
    return cache_dir() / "emulated" / f"{h.hexdigest()[:24]}.json"


def c_step_figures(
    model: ELM, methods: list[str], cycles: int, seed: int, cfg: MPCConfig | None = None, emulate: bool = True
) -> dict[str, Any]:
    """{method: its figures} for the planned methods that are one-call C steps (see the module docstring)."""
    from hcci_mpc.constants import U_NOMINAL
    from hcci_mpc.problem.cases import get_case
    from hcci_mpc.sim.closed_loop import horizon_windows, run_closed_loop
    from hcci_mpc.sim.plants import make_plant

    out: dict[str, Any] = {}
    emulated: dict[str, Any] = {}
    cfg = cfg or bench_config(2)
    with tempfile.TemporaryDirectory() as tmp:
        for name in methods:
            caps = M.get_method(name).capabilities
            step = caps.c_step
            if not step:
                continue
            ctrl = M.get_method(name).controller(model, cfg)
            if not hasattr(ctrl, "lib"):
                out[name] = {"not_measured": f"no C step here: ran as {getattr(ctrl, 'ran_as', 'its numpy twin')}"}
                continue
            ref = get_case(2).reference(cycles, seed)
            res = run_closed_loop(make_plant("elm", model, cfg, seed), ctrl, ref)
            Z, UP, R = res.z[:cycles].copy(), np.vstack([U_NOMINAL, res.u[:-1]]), horizon_windows(ref, cfg.n_y)
            h = ctrl.lib.handle
            h.hcci_workspace_size.restype = ctypes.c_size_t
            if step not in emulated:
                emulated[step] = _emulated(model, step, Path(tmp), cfg) if emulate else {"not_measured": "not asked for in this run"}
            on = emulated[step]
            out[name] = {
                "step": step,
                "states": cycles,
                **_timed(ctrl, Z, UP, R),
                "workspace_bytes": int(h.hcci_workspace_size()),
                "library_bytes": ctrl.lib.path.stat().st_size,
                "emulated": on.get("m7", on),  # the M7's figures (or why there are none)
                "emulated_by_target": {t: on[t] for t in EMULATED_TARGETS if t in on},
            }
    return out


__all__ = ["c_step_figures"]
