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
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.closed_loop import horizon_windows, run_closed_loop
from hcci_mpc.sim.plants import make_plant

from .build import ARENA_DEFINES, DAQP_FLAGS, DAQP_SOURCES, DAQP_VERSION, STEP_HEADERS, config_header, daqp_sources, step_functions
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


TARGETS = {  # name: (cpu flags, which precision the FPU has in hardware)
    "m7": "-mcpu=cortex-m7 -mthumb -mfloat-abi=hard -mfpu=$(M7_FPU)",
    "m4": "-mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16",
}


def _model_wrapper(single: bool) -> str:
    lines = ["/* hcci_model.c: CasADi's generated functions, their math in the build's precision */", "#include <math.h>"]
    if single:  # CasADi calls exp() etc.: in a float build they must be expf() etc. (6.7x cheaper on an SP FPU)
        lines += _float_math()
    lines += ['#include "hcci_step_config.h"', "#if HCCI_SINGLE", "#define casadi_real float", "#endif"]
    # CasADi's generated entry points keep parameters they do not use (mem, the work arrays of small functions)
    lines += ['#pragma GCC diagnostic ignored "-Wunused-parameter"', '#include "hcci_model_gen.c"']
    return "\n".join(lines) + "\n"


def _c_rows(a: np.ndarray) -> str:
    return ",\n".join("  " + ", ".join(f"{v:.17g}" for v in row) for row in np.atleast_2d(a))


def record_trace(model: ELM, config: MPCConfig, case: int, cycles: int, seed: int = 0, step: str = "c-step-daqp") -> dict[str, np.ndarray]:
    """A closed loop of the host's double C step ``step`` on the ELM plant: states (z, u_prev, R) and moves u."""
    ref = get_case(case).reference(cycles, seed)
    res = run_closed_loop(make_plant("elm", model, config, seed), c_step(step).make(model, config), ref)
    u_prev = np.vstack([np.asarray(U_NOMINAL, dtype=float), res.u[:-1]])
    return {"z": res.z[:cycles], "u_prev": u_prev, "R": horizon_windows(ref, config.n_y).reshape(cycles, -1), "u": res.u}


def trace_source(trace: dict[str, np.ndarray]) -> str:
    n = trace["z"].shape[0]
    parts = ["/* hcci_trace.c: a recorded closed loop (states and the host double step's moves) */", '#include "hcci_trace.h"']
    parts.append(f"const int HCCI_TRACE_N = {n};")
    for key in ("z", "u_prev", "R", "u"):
        parts.append(f"const hcci_real HCCI_TRACE_{key.upper()}[{trace[key].size}] = {{\n{_c_rows(trace[key])}\n}};")
    return "\n".join(parts) + "\n"


#: The firmware targets of the export's Makefile: the replay ELF (m7, m4) and the processor-in-the-loop one
#: (pil-m7, pil-m4), one canned recipe for both.
ARM_RULES = """# $(call arm_build,FOLDER,FILES,LINK): our FILES (a variable's name) and DAQP's into FOLDER, linked with LINK's flags
define arm_build
mkdir -p $(1)
cd $(1) && printf '%s\\n' $(addprefix ../,$($(2)) $(LIBM)) | xargs -r -P $(JOBS) -n 1 $(ARM_CC) $(OPT) $(WARN) $(DEFS) \
  $(ARM_FLAGS) $(TARGET_$*) -DHCCI_FIRMWARE -I.. -I../daqp/include -c
$(if $(DAQP),cd $(1) && printf '%s\\n' $(addprefix ../,$(DAQP)) | xargs -r -P $(JOBS) -n 1 $(ARM_CC) $(OPT) \
  $(DAQP_FLAGS) $(DEFS) $(ARM_FLAGS) $(TARGET_$*) -I.. -I../daqp/include -c)
$(ARM_CC) $(TARGET_$*) $(OPT) -o $@ $(1)/*.o $($(3)) $(LIBC_LINK)
endef

m7: hcci_m7.elf
m4: hcci_m4.elf
hcci_m7.elf hcci_m4.elf: hcci_%.elf: $(OURS) $(DAQP) *.h link.ld
\t$(call arm_build,build_$*,OURS,ARM_LINK)

pil-m7: hcci_pil_m7.elf
pil-m4: hcci_pil_m4.elf
hcci_pil_%.elf: $(PIL) $(DAQP) *.h link.ld
\t$(call arm_build,build_pil_$*,PIL,PIL_LINK)
"""


def _makefile(precision: str, step: CStep) -> str:
    """The export's Makefile: our files (the step's, its QP solver's, the model, the trace, the replay) with strict
    warnings; DAQP's sources, where the solver is DAQP, with DAQP's own flags."""
    vendored = step.qp_solver.vendored == "daqp"
    srcs = " ".join(f"daqp/src/{s}.c" for s in DAQP_SOURCES) if vendored else ""
    single = precision == "single"
    m7_fpu = "fpv5-sp-d16" if single else "fpv5-d16"
    lib = " ".join((*step.sources, "hcci_model.c"))
    return f"""# Makefile of the exported HCCI MPC step {step.name} ({precision} precision; QP solver {step.solver}). Targets:
#   make host   the replay program on this machine (./replay runs the recorded trace, exit 0 when the moves match)
#   make lib    the step as a shared library on this machine (libhcci_step.so)
#   make m7     Cortex-M7 ELF ({m7_fpu}), make m4: Cortex-M4 ELF (fpv4-sp-d16; double in software), with newlib
#   make pil-m7, make pil-m4   the step with the processor-in-the-loop entry points (pil.c) instead of the replay
# OPT=-Os for size; JOBS=n compilers at a time (ELF targets).
# Our sources build with -Wall -Wextra -Werror -std=c99 (every target); DAQP's with its own flags.
OPT ?= -O2
JOBS ?= 4
M7_FPU ?= {m7_fpu}
DEFS = {"-DDAQP_SINGLE_PRECISION" if single else ""} {" ".join(ARENA_DEFINES[:2])} \
  {" ".join(ARENA_DEFINES[2:])}
WARN = -std=c99 -Wall -Wextra -Werror
INC = -I. -Idaqp/include
LIB = {lib}
OURS = $(LIB) hcci_trace.c replay.c
PIL = $(LIB) pil.c
DAQP = {srcs}
DAQP_FLAGS = {" ".join(DAQP_FLAGS)}{" -fsingle-precision-constant -include daqp_single_math.h" if single else ""} -std=c99 -w
ARM_FLAGS = -ffunction-sections -fdata-sections -fno-common
# ARM_CC: the cross compiler; LIBC=newlib links newlib-nano's libm and mem* (Debian's gcc-arm-none-eabi with
# libnewlib-arm-none-eabi), LIBC=none a freestanding build with the firmware's own (hcci_libm.c: a toolchain without
# a C library, such as the ARM compiler wheel of the package index)
ARM_CC ?= arm-none-eabi-gcc
LIBC ?= newlib
LIBM = $(if $(filter none,$(LIBC)),hcci_libm.c)
LIBC_LINK = $(if $(filter none,$(LIBC)),-nostdlib,--specs=nano.specs -lm)
ARM_LINK = -nostartfiles -T link.ld -Wl,--gc-sections -Wl,-e,hcci_replay_entry \
  -Wl,-u,hcci_replay_init -Wl,-u,hcci_replay_one
PIL_LINK = -nostartfiles -T link.ld -Wl,--gc-sections -Wl,-e,hcci_pil_step \
  -Wl,-u,hcci_pil_init -Wl,-u,hcci_pil_step -Wl,-u,hcci_pil_counter

host: replay
replay: $(OURS) $(DAQP) *.h
\tmkdir -p build_host
\tcd build_host && $(CC) $(OPT) $(WARN) $(DEFS) -I.. -I../daqp/include -c $(addprefix ../,$(OURS))
\t$(if $(DAQP),cd build_host && $(CC) $(OPT) $(DAQP_FLAGS) $(DEFS) -I.. -I../daqp/include -c $(addprefix ../,$(DAQP)))
\t$(CC) -o $@ build_host/*.o -lm
\trm -rf build_host

lib: libhcci_step.so
libhcci_step.so: $(LIB) $(DAQP) *.h
\tmkdir -p build_lib
\tcd build_lib && $(CC) $(OPT) -fPIC $(WARN) $(DEFS) -I.. -I../daqp/include -c $(addprefix ../,$(LIB))
\t$(if $(DAQP),cd build_lib && $(CC) $(OPT) -fPIC $(DAQP_FLAGS) $(DEFS) -I.. -I../daqp/include -c $(addprefix ../,$(DAQP)))
\t$(CC) -shared -o $@ build_lib/*.o -lm
\trm -rf build_lib

{ARM_RULES}
TARGET_m7 = {TARGETS["m7"]}
TARGET_m4 = {TARGETS["m4"]}
.PHONY: host lib m7 m4 pil-m7 pil-m4
"""


LINK_LD = """/* link.ld: flash at 0x0, RAM at 0x20000000 (what the emulator maps; sizes generous, the footprint is measured) */
MEMORY { FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 1024K
         RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 512K }
SECTIONS {
  .text : { KEEP(*(.text.hcci_replay_entry)) *(.text*) *(.rodata*) . = ALIGN(8); } > FLASH
  .ARM.exidx : { *(.ARM.exidx*) } > FLASH
  .data : { _sdata = .; *(.data*) . = ALIGN(8); _edata = .; } > RAM AT > FLASH
  .bss (NOLOAD) : { _sbss = .; *(.bss*) *(COMMON) . = ALIGN(8); _ebss = .; } > RAM
  _stack_top = ORIGIN(RAM) + LENGTH(RAM);
}
"""


def _check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputRangeError(f"--out {out}: exists and is not an empty folder (export-c never overwrites or deletes)")


def export_c(
    model: ELM,
    config: MPCConfig,
    out: Path,
    precision: str = "double",
    case: int = 2,
    cycles: int = 120,
    step: str = "c-step-daqp",
) -> dict[str, Any]:
    """Write the folder of the C step called ``step`` (a row of :data:`hcci_mpc.embedded.steps.STEPS`; see the module
    docstring); ``out`` must be new or empty."""
    import casadi as ca

    if precision not in PRECISIONS:
        raise InputRangeError(f"--precision must be one of {list(PRECISIONS)}, got {precision!r}")
    out = Path(out)
    _check_out(out)
    single = precision == "single"
    row = c_step(step)
    functions = step_functions(model, config)
    trace = record_trace(model, config, case, cycles, step=step)
    with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmp:
        stage = Path(tmp) / "export"
        stage.mkdir()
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
        for path in (*row.source_paths(), *(HERE / name for name in (*STEP_HEADERS, "replay.c", "pil.c", "hcci_libm.c", "hcci_trace.h"))):
            shutil.copyfile(path, stage / path.name)
        (stage / "hcci_trace.c").write_text(trace_source(trace))
        (stage / "Makefile").write_text(_makefile(precision, row))
        if single:  # DAQP's sqrt, fabs ... in float (on a single-precision FPU a double call is done in software)
            lines = ["/* daqp_single_math.h: DAQP's math in single precision (included first by the Makefile) */", "#include <math.h>"]
            (stage / "daqp_single_math.h").write_text("\n".join([*lines, *_float_math()]) + "\n")
        (stage / "link.ld").write_text(LINK_LD)
        if row.qp_solver.vendored == "daqp":
            shutil.copytree(daqp_sources(), stage / "daqp", ignore=shutil.ignore_patterns(".complete", "CMakeLists.txt"))
        out.mkdir(parents=True, exist_ok=True)
        for item in stage.iterdir():
            shutil.move(str(item), out / item.name)
    daqp = DAQP_VERSION if row.qp_solver.vendored == "daqp" else None
    return {
        "out": str(out),
        "step": step,
        "kind": row.kind,
        "solver": row.solver,
        "precision": precision,
        "case": case,
        "trace_cycles": cycles,
        "daqp": daqp,
    }
