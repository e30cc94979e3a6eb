"""``hcci-mpc export-c``: a folder a firmware engineer drops into a project (the one-call C step of one model and
configuration, in double or single precision).

Written: ``hcci_step.c`` / ``hcci_step.h`` (the step and its documented API), ``hcci_qp.c`` (the QP's loops),
the QP solver's file behind ``hcci_qp_solver.h`` (``hcci_qp_daqp.c`` or ``hcci_qp_dual.c``), the internal headers,
``hcci_step_config.h`` (sizes, the QP's description, bounds, constants), ``hcci_model_gen.c`` (CasADi's code for the
model: the ELM step and its Jacobians, the observer) and ``hcci_model.c``
(it, with the math functions following the precision), ``daqp/`` where the solver is DAQP (DAQP's C sources of
the pinned release and its license), ``hcci_trace.c`` (a recorded closed loop: states and the host's moves), ``replay.c`` (runs the
trace and compares the moves), ``link.ld`` and a ``Makefile`` (``make host``, ``make m7``, ``make m4``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.codegen import CompilerUnavailable
from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.closed_loop import horizon_windows, run_closed_loop
from hcci_mpc.sim.plants import make_plant

from .build import ARENA_DEFINES, DAQP_FLAGS, DAQP_VERSION, FLOAT, STEP_HEADERS, c_real, config_header, daqp_sources, step_functions
from .export_files import LINK_LD, cmakelists, makefile, readme
from .steps import CStep, c_step

HERE = Path(__file__).parent
PRECISIONS = ("double", "single")
#: Replay tolerance on the moves against the host's double step: double 1e-9 (round-off of another compiler and
#: target), single 2e-3 of a move's unit (FM mg/cycle, EVC and SOI deg) - float carries about 7 digits.
REPLAY_TOL = {"double": 1e-9, "single": 2e-3}
#: The iterative C steps (CStep.iterative) in float stop at their round-off floor (the SQP at a step that no longer
#: moves J_NL measurably, the dual method at its float tolerance 1e-4): their moves within 1e-2 (measured on the
#: emulated M7 over 600 states of each case: up to 5.6e-3 for the SQP, 3.5e-3 for the dual method;
#: results/ecu_cases.json).
SQP_SINGLE_REPLAY_TOL = 1e-2
MATH = ("exp", "log", "sqrt", "fabs", "fmax", "fmin", "tanh", "pow")


def _float_math() -> list[str]:
    """The math functions mapped to their float versions (a double call is done in software on an SP FPU)."""
    return [f"#define {f} {f}f" for f in MATH]


def _model_wrapper(single: bool) -> str:
    lines = ["/* hcci_model.c: CasADi's generated functions, their math in the build's precision */", "#include <math.h>"]
    if single:  # CasADi calls exp() etc.: in a float build they must be expf() etc. (6.7x cheaper on an SP FPU)
        lines += _float_math()
    lines += ['#include "hcci_step_config.h"', "#if HCCI_SINGLE", "#define casadi_real float", "#endif"]
    # CasADi's generated entry points keep parameters they do not use (mem, the work arrays of small functions)
    lines += ['#pragma GCC diagnostic ignored "-Wunused-parameter"']
    # CasADi writes double literals: its constants in float arrays (rounded once, at compile time) and exact ones such as
    # (2.*a) that the compiler keeps in float; that the float firmware runs no double arithmetic is checked on its ELF
    # (no soft-double routine is linked: tests/test_export_c.py)
    lines += ['#pragma GCC diagnostic ignored "-Wfloat-conversion"', '#pragma GCC diagnostic ignored "-Wdouble-promotion"']
    lines += ['#include "hcci_model_gen.c"']
    return "\n".join(lines) + "\n"


def _c_rows(a: np.ndarray, single: bool = False) -> str:
    """Rows of C reals: double literals, or float literals of the same values the casts would give (single)."""
    fmt = FLOAT if single else "{:.17g}"
    return ",\n".join("  " + ", ".join(c_real(v, fmt) for v in row) for row in np.atleast_2d(a))


def record_trace(model: ELM, config: MPCConfig, case: int, cycles: int, seed: int = 0, step: str = "c-step-daqp") -> dict[str, np.ndarray]:
    """A closed loop of the host's double C step ``step`` on the ELM plant: states (z, u_prev, R) and moves u."""
    ref = get_case(case).reference(cycles, seed)
    res = run_closed_loop(make_plant("elm", model, config, seed), c_step(step).make(model, config), ref)
    u_prev = np.vstack([np.asarray(U_NOMINAL, dtype=float), res.u[:-1]])
    return {"z": res.z[:cycles], "u_prev": u_prev, "R": horizon_windows(ref, config.n_y).reshape(cycles, -1), "u": res.u}


def trace_source(trace: dict[str, np.ndarray], single: bool = False) -> str:
    n = trace["z"].shape[0]
    parts = ["/* hcci_trace.c: a recorded closed loop (states and the host double step's moves) */", '#include "hcci_trace.h"']
    parts.append(f"const int HCCI_TRACE_N = {n};")
    for key in ("z", "u_prev", "R", "u"):
        parts.append(f"const hcci_real HCCI_TRACE_{key.upper()}[{trace[key].size}] = {{\n{_c_rows(trace[key], single)}\n}};")
    return "\n".join(parts) + "\n"


def _check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputRangeError(f"--out {out}: exists and is not an empty folder (export-c never overwrites or deletes)")


def _stage(stage: Path, model: ELM, config: MPCConfig, row: CStep, precision: str, trace: dict[str, np.ndarray]) -> str:
    """Write every file of the export into ``stage``; returns the configuration header."""
    import casadi as ca

    single, functions = precision == "single", step_functions(model, config)
    gen = ca.CodeGenerator(
        "hcci_model_gen.c", {"with_header": False, "casadi_real": "float" if single else "double", "casadi_int": "long long int"}
    )
    for f in functions:
        gen.add(f)
    gen.generate(str(stage) + os.sep)
    (stage / "hcci_model.c").write_text(_model_wrapper(single))
    tol = f"#define HCCI_REPLAY_TOL {SQP_SINGLE_REPLAY_TOL if single and row.iterative else REPLAY_TOL[precision]:g}\n"
    header = config_header(model, config, functions, single, row.kind, row.solver, row.caps())
    (stage / "hcci_step_config.h").write_text(header + "\n" + tol)
    for path in (*row.source_paths(), *(HERE / name for name in COPIED)):
        shutil.copyfile(path, stage / path.name)
    (stage / "hcci_trace.c").write_text(trace_source(trace, single))
    (stage / "Makefile").write_text(makefile(precision, row))
    (stage / "CMakeLists.txt").write_text(cmakelists(precision, row))
    if single:  # DAQP's sqrt, fabs ... in float (on a single-precision FPU a double call is done in software)
        lines = ["/* daqp_single_math.h: DAQP's math in single precision (included by hcci_daqp_build.h) */", "#include <math.h>"]
        (stage / "daqp_single_math.h").write_text("\n".join([*lines, *_float_math()]) + "\n")
    (stage / "link.ld").write_text(LINK_LD)
    if row.qp_solver.vendored == "daqp":
        shutil.copytree(daqp_sources(), stage / "daqp", ignore=shutil.ignore_patterns(".complete", "CMakeLists.txt"))
    return header


#: The package's files every export carries besides the step's and its solver's sources.
COPIED = (*STEP_HEADERS, "hcci_daqp_build.h", "replay.c", "pil.c", "hcci_libm.c", "hcci_trace.h")


def _analyse(stage: Path, row: CStep, precision: str) -> dict[str, Any]:
    """The worst-case stack (with the ARM compiler, the M7's flags of this precision) and the MISRA report."""
    from .analysis import misra_report, stack_report
    from .toolchain import find_arm_toolchain

    out: dict[str, Any] = {"misra": misra_report(stage)}
    try:
        tc = find_arm_toolchain(fetch=False)
    except CompilerUnavailable as exc:
        return out | {"stack": {"not_run": str(exc)}}
    fpu = "fpv5-sp-d16"  # the emulated M7's single-precision FPU (a double build: double in software)
    flags = ["-O2", "-std=c99", "-mcpu=cortex-m7", "-mthumb", "-mfloat-abi=hard", f"-mfpu={fpu}", "-ffunction-sections", "-DHCCI_FIRMWARE"]
    flags += [*(["-DDAQP_SINGLE_PRECISION"] if precision == "single" else []), *ARENA_DEFINES]
    daqp = [*flags, *DAQP_FLAGS, *(["-fsingle-precision-constant"] if precision == "single" else []), "-w", "-include", "hcci_daqp_build.h"]
    try:
        return out | {"stack": stack_report(stage, tc.gcc, flags, daqp, row.qp_solver.sources[0])}
    except (OSError, subprocess.SubprocessError, ValueError) as exc:  # a compiler that fails here: said, not raised
        return out | {"stack": {"not_run": f"{tc.gcc} could not compile the sources for the analysis: {exc}"}}


def export_c(
    model: ELM,
    config: MPCConfig,
    out: Path,
    precision: str = "double",
    case: int = 2,
    cycles: int = 120,
    step: str = "c-step-daqp",
    analyse: bool = False,
) -> dict[str, Any]:
    """Write the folder of the C step called ``step`` (a row of :data:`hcci_mpc.embedded.steps.STEPS`; see the module
    docstring); ``out`` must be new or empty. ``analyse``: the worst-case stack and the MISRA report into its README
    (some 15 s; where the tools are installed)."""
    if precision not in PRECISIONS:
        raise InputRangeError(f"--precision must be one of {list(PRECISIONS)}, got {precision!r}")
    out = Path(out)
    _check_out(out)
    row = c_step(step)
    trace = record_trace(model, config, case, cycles, step=step)
    with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmp:
        stage = Path(tmp) / "export"
        stage.mkdir()
        header = _stage(stage, model, config, row, precision, trace)
        defines = {ln.split()[1]: " ".join(ln.split()[2:]) for ln in header.splitlines() if ln.startswith("#define ")}
        analysis = _analyse(stage, row, precision) if analyse else None
        (stage / "README.md").write_text(readme(row, precision, defines, analysis))
        out.mkdir(parents=True, exist_ok=True)
        for item in stage.iterdir():
            shutil.move(str(item), out / item.name)
    daqp = DAQP_VERSION if row.qp_solver.vendored == "daqp" else None
    done = {"out": str(out), "step": step, "kind": row.kind, "solver": row.solver, "precision": precision, "case": case}
    return done | {"trace_cycles": cycles, "daqp": daqp, "analysis": analysis}
