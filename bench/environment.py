"""What a bench run records about where it ran: the calibration kernel, versions, CPU, commit, plants and the
generated C (compiled ahead of any timing)."""

from __future__ import annotations

import contextlib
import os
import platform
import subprocess
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc import __version__, codegen
from hcci_mpc.codegen import CompilerUnavailable, compiler_status
from hcci_mpc.constants import OUTPUT_NAMES
from hcci_mpc.model.elm import ELM
from hcci_mpc.sim.plants import PLANTS

from . import methods as M
from . import realtime_methods
from .results import CYCLE_BUDGET_MS
from .settings import SHIFT_US, TRUTH_SUBOPT, TRUTH_VIOLATION, BenchSettings, bench_config

CORE_DISTRIBUTIONS = ("numpy", "scipy", "casadi")  # whose versions every header records


def kernel_setup() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(12345)
    A = rng.normal(size=(9, 9))
    P = A @ A.T + 9 * np.eye(9)
    G = rng.normal(size=(51, 9))
    return P, G


def kernel(P: np.ndarray, G: np.ndarray) -> float:
    """Calibration kernel: a fixed small solve and products of the QP's size; returns microseconds."""
    t0 = time.perf_counter_ns()
    for _ in range(5):
        X = np.linalg.solve(P, G.T)
        (G @ X).sum()
    return (time.perf_counter_ns() - t0) / 1e3


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _versions(method_names: list[str]) -> dict[str, str]:
    """Python, this package and every distribution the core and the chosen methods use."""
    dists = list(CORE_DISTRIBUTIONS)
    for name in method_names:
        dists += [d for d in M.get_method(name).distributions if d not in dists]
    out = {"python": platform.python_version(), "hcci-mpc": __version__}
    for dist in dists:
        with contextlib.suppress(PackageNotFoundError):
            out[dist] = version(dist)
    for lib, st in M.optional_status().items():  # an optional library outside the environment (acados' own folder)
        if st["available"] and any(n in method_names for n in st["methods"]):
            out[lib] = str(st["version"])
    return out


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def commit() -> str:
    """The code's commit, with ``+dirty`` when tracked files differ from it (so results of edited code never mix)."""
    commit = _git("rev-parse", "HEAD") or "unknown"
    return commit + ("+dirty" if _git("status", "--porcelain", "--untracked-files=no") else "")


def header(st: BenchSettings) -> dict[str, Any]:
    """Machine, CPU, library versions, commit, budget and shift."""
    return {
        "machine": {"platform": platform.platform(), "cpu": _cpu_name(), "cores": os.cpu_count()},
        "versions": _versions(list(st.methods) or M.all_methods()),
        "commit": commit(),
        "budget_ms": st.budget_ms,
        "cycle_budget_ms": CYCLE_BUDGET_MS,
        "shift_us": SHIFT_US,
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
        "quick": st.quick,
        "seed": st.seed,
        "cases": list(st.cases),
        "plants": list(st.plants),
        "cycles": st.cycles,
        "horizons": {"n_y": st.n_y, "n_u": st.n_u},  # None: the case's (the paper's Ny = Nu = 3)
        "truthful": {"violation": TRUTH_VIOLATION, "subopt_qp": TRUTH_SUBOPT},
        "optional": M.optional_status(),  # optional libraries (acados): what they give here, or why not
    }


def plant_info(model: ELM, names: list[str]) -> dict[str, dict[str, Any]]:
    """Each plant's description and its noise-free outputs at the nominal input (FM 22, EVC -110, SOI 320)."""
    out = {}
    for name in names:
        spec = PLANTS.get(name)
        z = spec.nominal(model) if spec.nominal is not None else None
        out[name] = {"description": spec.description, "nominal_outputs": None if z is None else dict(zip(OUTPUT_NAMES, map(float, z)))}
    return out


def compile_ahead(model: ELM, method_cases: list[tuple[str, int]], st: BenchSettings | None = None) -> dict[str, Any] | None:
    """Compile every generated library the planned (method, case) pairs need, in parallel, before any timing."""
    specs: dict[str, M.Spec] = {}
    try:
        for method, case in method_cases:
            libs = M.get_method(method).libraries
            for spec in [] if libs is None else libs(model, st.config(case) if st else bench_config(case)):
                specs.setdefault(spec[0], spec)
        return codegen.compile_ahead(list(specs.values())) if specs else None
    except CompilerUnavailable as exc:  # no compiler, a failed or overlong compile, a horizon too long for it
        return {"error": str(exc)}


def compiled_info(ahead: dict[str, Any] | None) -> dict[str, Any]:
    """The compiler (or why the compiled methods ran their numpy twins), the compile-ahead step (libraries
    compiled in parallel before the timed runs, wall time [s]) and the libraries this run loaded: static work
    memory [bytes], instruction counts, library size."""
    status = compiler_status()
    reason = c_unavailable(ahead)
    if reason is not None:
        status.update(
            available=False,
            reason=reason,
            note=f"{reason}: the methods that need generated C ran their numpy twins, or did not run without one",
        )
    return {**status, "compile_ahead": ahead, "libraries": realtime_methods.built_libraries()}


def c_unavailable(ahead: dict[str, Any] | None) -> str | None:
    """Why generated C cannot run here (no working compiler, or compiling this run's libraries failed), or None."""
    status = compiler_status()
    if not status["available"]:
        return str(status["reason"])
    if ahead is not None and "error" in ahead:
        return f"compiling the generated C failed ({ahead['error']})"
    return None


def without_c_only(todo: list[Any], reason: str | None) -> tuple[list[Any], dict[str, str]]:
    """The planned groups without the methods that need generated C and have no numpy twin, when it cannot run;
    and those methods with the reason (the header and the report say it: they are not run, never run as something
    else)."""
    if reason is None:
        return todo, {}
    skipped = {}
    for key, _ in todo:
        cap = M.get_method(key.method).capabilities
        if cap.needs_compiler and not cap.numpy_fallback:
            skipped[key.method] = reason
    return [(k, s) for k, s in todo if k.method not in skipped], skipped
