"""The build files of an exported C step: its Makefile, its CMakeLists.txt, its linker script and its README (what a
firmware engineer reads first: the API, what the caller provides, the flags that matter and why, memory, the worst
case, how to check a build)."""

from __future__ import annotations

from typing import Any

from .build import ARENA_DEFINES, DAQP_FLAGS, DAQP_SOURCES
from .steps import CStep

TARGETS = {  # name: (cpu flags, which precision the FPU has in hardware)
    "m7": "-mcpu=cortex-m7 -mthumb -mfloat-abi=hard -mfpu=$(M7_FPU)",
    "m4": "-mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16",
}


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


def _makefile_head(step: CStep, precision: str, m7_fpu: str) -> str:
    """The Makefile's opening comment: its targets and its flags."""
    return f"""# Makefile of the exported HCCI MPC step {step.name} ({precision} precision; QP solver {step.solver}). Targets:
#   make host   the replay program on this machine (./replay runs the recorded trace, exit 0 when the moves match)
#   make lib    the step as a shared library on this machine (libhcci_step.so)
#   make m7     Cortex-M7 ELF ({m7_fpu}), make m4: Cortex-M4 ELF (fpv4-sp-d16; double in software), with newlib
#   make pil-m7, make pil-m4   the step with the processor-in-the-loop entry points (pil.c) instead of the replay
# OPT=-Os for size; JOBS=n compilers at a time (ELF targets).
# Our sources build with -Wall -Wextra -Werror -std=c99 (every target; in single precision also
# -Wdouble-promotion -Wfloat-conversion: no double arithmetic); DAQP's with its own flags, and hcci_daqp_build.h
# refuses a DAQP build without the allocator redirection or, in single precision, without float constants.
"""


def makefile(precision: str, step: CStep) -> str:
    """The export's Makefile: our files (the step's, its QP solver's, the model, the trace, the replay) with strict
    warnings; DAQP's sources, where the solver is DAQP, with DAQP's own flags."""
    vendored = step.qp_solver.vendored == "daqp"
    srcs = " ".join(f"daqp/src/{s}.c" for s in DAQP_SOURCES) if vendored else ""
    single = precision == "single"
    m7_fpu = "fpv5-sp-d16" if single else "fpv5-d16"
    lib = " ".join((*step.sources, "hcci_model.c"))
    return (
        _makefile_head(step, precision, m7_fpu)
        + f"""OPT ?= -O2
JOBS ?= 4
M7_FPU ?= {m7_fpu}
DEFS = {"-DDAQP_SINGLE_PRECISION" if single else ""} {" ".join(ARENA_DEFINES[:2])} \
  {" ".join(ARENA_DEFINES[2:])}
WARN = -std=c99 -Wall -Wextra -Werror{" -Wdouble-promotion -Wfloat-conversion" if single else ""}
INC = -I. -Idaqp/include
LIB = {lib}
OURS = $(LIB) hcci_trace.c replay.c
PIL = $(LIB) pil.c
DAQP = {srcs}
DAQP_FLAGS = {" ".join(DAQP_FLAGS)}{" -fsingle-precision-constant" if single else ""} -include hcci_daqp_build.h -std=c99 -w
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
  -Wl,-u,hcci_pil_init -Wl,-u,hcci_pil_step -Wl,-u,hcci_pil_counter -Wl,-u,hcci_pil_last_ticks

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
    )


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


def cmakelists(precision: str, step: CStep) -> str:
    """CMakeLists.txt beside the Makefile: the step as a static library (our files with strict warnings, DAQP's with
    its own flags and hcci_daqp_build.h) and the replay program; cross-compile with a toolchain file of your own."""
    single = precision == "single"
    daqp = " ".join(f"daqp/src/{s}.c" for s in DAQP_SOURCES) if step.qp_solver.vendored == "daqp" else ""
    warn = "-Wall -Wextra -Werror" + (" -Wdouble-promotion -Wfloat-conversion" if single else "")
    defs = " ".join(d.removeprefix("-D") for d in ARENA_DEFINES) + (" DAQP_SINGLE_PRECISION" if single else "")
    daqp_flags = ";".join((*DAQP_FLAGS, *(("-fsingle-precision-constant",) if single else ()), "-w", "-include"))
    return f"""# CMakeLists.txt of the exported HCCI MPC step {step.name} ({precision} precision; QP solver {step.solver}).
#   cmake -S . -B build && cmake --build build && ./build/replay
# The library hcci_step is what firmware links; the replay program checks a build against the recorded moves.
cmake_minimum_required(VERSION 3.13)
project(hcci_step C)
set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(HCCI_OURS {" ".join((*step.sources, "hcci_model.c"))})
set(HCCI_DAQP {daqp})
add_library(hcci_step STATIC ${{HCCI_OURS}} ${{HCCI_DAQP}})
target_include_directories(hcci_step PUBLIC ${{CMAKE_CURRENT_SOURCE_DIR}} ${{CMAKE_CURRENT_SOURCE_DIR}}/daqp/include)
target_compile_definitions(hcci_step PUBLIC {defs})
set_source_files_properties(${{HCCI_OURS}} PROPERTIES COMPILE_OPTIONS "{warn.replace(" ", ";")}")
if(HCCI_DAQP)
  set_source_files_properties(${{HCCI_DAQP}} PROPERTIES COMPILE_OPTIONS "{daqp_flags};${{CMAKE_CURRENT_SOURCE_DIR}}/hcci_daqp_build.h")
endif()
find_library(HCCI_LIBM m)
if(HCCI_LIBM)
  target_link_libraries(hcci_step PUBLIC ${{HCCI_LIBM}})
endif()
add_executable(replay replay.c hcci_trace.c)
set_source_files_properties(replay.c hcci_trace.c PROPERTIES COMPILE_OPTIONS "{warn.replace(" ", ";")}")
target_link_libraries(replay hcci_step)
"""


def _analysis_lines(analysis: dict[str, Any] | None) -> list[str]:
    if not analysis:
        return [
            "Not analysed at this export (`hcci-mpc export-c` without `--no-analysis` adds the worst-case stack and a MISRA report).",
            "",
        ]
    st, mi = analysis.get("stack", {}), analysis.get("misra", {})
    lines = []
    if "bytes" in st:
        lines += [
            f"- Worst-case stack over the call graph (GCC `-fstack-usage -fcallgraph-info=su`, Cortex-M7 single): "
            f"**{st['bytes']:,} bytes**, along {' -> '.join(st['path'])}; not in the graph (add their frames): "
            f"{', '.join(st['not_counted']) or 'none'}; recursion, not followed: "
            f"{'; '.join(' -> '.join(c) for c in st['recursion']) or 'none'} (DAQP's pivoting and its AVI and "
            "branch-and-bound code: their depth is not bounded by this analysis; the measured high-water mark is "
            "the emulator's painted stack, `python -m hcci_mpc.bench.ecu`).",
        ]
    else:
        lines.append(f"- Worst-case stack: not measured ({st.get('not_run', 'no ARM compiler')}).")
    if "violations" in mi:
        rules = ", ".join(f"{r} ({n})" for r, n in mi["by_rule"].items())
        lines.append(
            f"- MISRA C:2012 ({mi['tool']}'s misra addon, on {', '.join(mi['files'])}): {mi['violations']} findings; by rule: "
            f"{rules or 'none'}. The report is a baseline to work from, not a claim of compliance."
        )
    else:
        lines.append(f"- MISRA C:2012: not run ({mi.get('not_run', 'no cppcheck')}).")
    return [*lines, ""]


def _api_lines(step: CStep, d: dict[str, str]) -> list[str]:
    """The README's API section: the calls, the arrays and units, the statuses, the worst case."""
    return [
        "## API (`hcci_step.h`)",
        "",
        "```c",
        "static hcci_workspace ws;                 /* one per controller; its layout: hcci_workspace.h */",
        "hcci_init(&ws);                            /* once: counters, warm starts, observer */",
        "int s = hcci_step(&ws, z, u_prev, R, u, &info);  /* every engine cycle */",
        "```",
        "",
        f"- `z[{d['HCCI_NZ']}]`: the cycle's measured IMEP [bar], CA50 [deg aTDC], Pmax [bar], Rmax [bar/deg], torque [N m], "
        f"lambda [-]; `u_prev[{d['HCCI_NU']}]`: the input applied last cycle, FM [mg/cycle], EVC [deg aTDC], SOI [deg aTDC]; "
        f"`R[{int(d['HCCI_N_Y']) * int(d['HCCI_P'])}]`: the reference of IMEP and CA50 over the horizon; `u[{d['HCCI_NU']}]`: "
        "the input to apply, inside the actuator box and the increment bounds.",
        "- Status: 0 solved, 1 max_iterations (the QP cap reached), 2 infeasible, 3 error, 4 bad input (nothing changed); "
        "`info.fallback`: 0 applied, 1 the verified soft re-solve, 2 the previous input held. Every applied move is "
        "verified against the QP's rows and the hard bounds first.",
        f"- Worst case: every QP is capped at `HCCI_QP_MAX_ITER` = {d['HCCI_QP_MAX_ITER']} iterations of {step.solver}"
        + (
            f", the SQP at {max(int(d['HCCI_SQP_MAX_ITER']), int(d['HCCI_SQP_CHANGE_MAX_ITER']))} QPs per cycle"
            if step.kind == "sqp"
            else ""
        )
        + "; `hcci_set_qp_budget(&ws, n, 0)` sets another cap. `hcci_set_deadline(&ws, clock, ticks)` gives the step "
        "your clock (e.g. a read of the DWT cycle counter): a step over `ticks` counts an overrun (`HCCI_C_OVERRUNS`).",
        "- One solve at a time: DAQP's memory pool is the workspace's, but it is reached through file statics while a solve "
        "runs; do not call `hcci_step` from two threads or an interrupt at once.",
        "",
    ]


def readme(step: CStep, precision: str, defines: dict[str, str], analysis: dict[str, Any] | None = None) -> str:
    """The export's README.md: what a firmware engineer needs (see the module docstring); ``defines``: the
    configuration header's values; ``analysis``: the worst-case stack and the MISRA report, where measured."""
    d = defines
    single = precision == "single"
    daqp = step.qp_solver.vendored == "daqp"
    lines = [
        f"# `{step.name}`: the HCCI engine's MPC as one C function per engine cycle ({precision} precision)",
        "",
        f"{step.description}; QP solver `{step.solver}` ({step.qp_solver.description}). Horizon Ny = {d['HCCI_N_Y']}, "
        f"Nu = {d['HCCI_N_U']}; {d['HCCI_NV']} QP variables, {d['HCCI_NA']} rows (soft QP); observer "
        f"{'on' if d['HCCI_OFFSET'] == '1' else 'off'}. Generated by `hcci-mpc export-c` for one model and configuration "
        f"(checksum {d['HCCI_CHECKSUM']}).",
        "",
        *_api_lines(step, d),
        "## What the caller provides",
        "",
        "The workspace (`hcci_workspace_size()` bytes; nothing is allocated), the inputs each cycle, and the C library's "
        + ("`expf`, `sqrtf`" if single else "`exp`, `sqrt`")
        + " and `memcpy`/`memset`/`memmove`/`memcmp` (newlib, or `hcci_libm.c` for a toolchain without a C library: "
        "`make m7 LIBC=none`).",
        "",
        "## Building, and the flags that matter",
        "",
        "- `make host && ./replay`: replays the recorded closed loop (`hcci_trace.c`) and exits 0 when the moves match "
        "the host's; `cmake -S . -B build && cmake --build build && ./build/replay` does the same with CMake; "
        "`make lib`, `make m7`, `make m4`, `make pil-m7` (the processor-in-the-loop entry points, `pil.c`).",
        "- Our files: `-std=c99 -Wall -Wextra -Werror`"
        + (" `-Wdouble-promotion -Wfloat-conversion` (the float build runs no double arithmetic)" if single else "")
        + "; no fast-math (the step computes as the Python package it was checked against).",
    ]
    if daqp:
        lines += [
            "- DAQP's files: its own flags (`-fassociative-math -fno-signed-zeros -fno-trapping-math`), the allocator "
            "redirection (`-Dmalloc=hcci_daqp_malloc` ...: the step allocates nothing)"
            + (
                ", `-DDAQP_SINGLE_PRECISION -fsingle-precision-constant` (without them DAQP runs in software double on a "
                "single-precision FPU: +19 % median, +67 % p99 instructions measured)"
                if single
                else ""
            )
            + "; `hcci_daqp_build.h`, included into each, refuses a build without them (a compile or link error that names "
            "the missing flag).",
        ]
    lines += ["- Firmware: `-ffunction-sections -fdata-sections -Wl,--gc-sections` (only what runs is linked).", ""]
    lines += ["## Static analysis", "", *_analysis_lines(analysis)]
    return "\n".join(lines) + "\n"
