"""The C step on an emulated ECU core: instruction counts, flash and RAM (a benchmark, not a unit test).

Run: ``python -m hcci_mpc.bench.ecu [--cycles 300] [--steps c-step-daqp,...] [--horizons 3,12,48] [--out results/ecu.json]``.

Per precision (double, single) the step is exported (``hcci-mpc export-c``, case 2, the default offset-free
configuration, a recorded closed loop of ``--cycles`` states on the ELM plant), cross-compiled with
``arm-none-eabi-gcc`` + newlib for Cortex-M7 (``fpv5-sp-d16``) and Cortex-M4 (``fpv4-sp-d16``) at -O2 and -Os,
and run state by state in unicorn (its Cortex-M7 / M4 model, FPU enabled): the instructions of each step
(counted per executed basic block from the Thumb-2 encodings), flash (text + rodata, the trace excluded), RAM
(data + bss + the stack's high-water mark, found by painting the stack), and the moves against the host's.
These are emulated instruction counts, not measurements on silicon: the time at 480 MHz assumes 1.0-1.5 cycles
per instruction (the M7's dual issue at best, its branch and memory stalls at worst: an assumption, stated).
unicorn 2.1's Cortex-M7 does not execute double-precision FPU instructions, so the double build runs with
double arithmetic in software on the single-precision FPU (what an M4-class or SP-only M7 part would do), on
the M7 at -O2 only and over the first ``--double-cycles`` states (it is some 20x slower to emulate); a build for
the M7's double-precision FPU (``fpv5-d16``) is not measured. ``--horizons`` builds (not runs) the
single-precision M7 step at Ny = Nu = N: flash and static RAM per N, and the host library's build time.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import tempfile
import threading
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.codegen import CompilerUnavailable
from hcci_mpc.embedded.steps import STEPS, c_step
from hcci_mpc.embedded.toolchain import ArmToolchain, find_arm_toolchain
from hcci_mpc.io import atomic_write_text
from hcci_mpc.model.identify import load_default_model
from hcci_mpc.problem.cases import get_case

FLASH, RAM, RAM_SIZE = 0x00000000, 0x20000000, 512 * 1024
STOP = 0x00F00000  # a mapped address the calls return to (the emulation stops there)
CLOCK = 0x40000000  # a memory-mapped tick counter: a read returns the instructions run so far in this call (pil.c)
PAINT = 0xA5
MHZ, CPI = 480.0, (1.0, 1.5)
TARGETS = {"m7": "UC_CPU_ARM_CORTEX_M7", "m4": "UC_CPU_ARM_CORTEX_M4"}


@lru_cache(maxsize=1)
def arm_toolchain() -> ArmToolchain | str:
    """The ARM cross compiler (found, or fetched once from the package index), or why there is none."""
    try:
        return find_arm_toolchain()
    except CompilerUnavailable as exc:
        return f"not measured: {exc}"


def toolchain() -> str | None:
    """Why the emulated figures cannot be measured here, or None."""
    try:
        import elftools  # noqa: F401
        import unicorn  # noqa: F401
    except ImportError:
        return "not measured: unicorn and pyelftools are not installed (pip install unicorn pyelftools)"
    found = arm_toolchain()
    return found if isinstance(found, str) else None


def toolchain_id() -> str:
    """What the emulated counts depend on: the compiler's version line, its C library, the emulator's version."""
    from importlib.metadata import version

    found = arm_toolchain()
    return found if isinstance(found, str) else f"{found.version} | libc {found.libc} | unicorn {version('unicorn')}"


class Emulated:
    """One ELF in unicorn: its functions callable, instructions counted per call, the stack painted."""

    def __init__(self, elf: Path, target: str) -> None:
        import unicorn
        import unicorn.arm_const as A
        from elftools.elf.elffile import ELFFile

        self.A, self.uc_mod = A, unicorn
        with open(elf, "rb") as fh:
            f = ELFFile(fh)
            symtab = f.get_section_by_name(".symtab")
            syms = list(symtab.iter_symbols()) if symtab is not None else []  # type: ignore[attr-defined]
            self.symbols = {s.name: s["st_value"] for s in syms if s.name}
            self.sizes = {s.name: s["st_size"] for s in syms if s.name}
            sections = {s.name: (s["sh_addr"], s["sh_size"]) for s in f.iter_sections()}
            loads = [(seg["p_vaddr"], seg.data()) for seg in f.iter_segments() if seg["p_type"] == "PT_LOAD"]
        uc = unicorn.Uc(unicorn.UC_ARCH_ARM, unicorn.UC_MODE_THUMB | unicorn.UC_MODE_MCLASS)
        uc.ctl_set_cpu_model(getattr(A, TARGETS[target]))
        uc.mem_map(FLASH, 2 * 1024 * 1024)
        uc.mem_map(RAM, RAM_SIZE)
        uc.mem_map(STOP, 0x1000)
        uc.mem_map(CLOCK, 0x1000)
        for addr, data in loads:
            uc.mem_write(addr, data)
        uc.reg_write(A.UC_ARM_REG_FPEXC, 0x40000000)  # the FPU on
        self.uc, self.sections = uc, sections
        bss_addr, bss_size = sections.get(".bss", (RAM, 0))
        self.stack_floor = (bss_addr + bss_size + 7) & ~7
        uc.mem_write(self.stack_floor, bytes([PAINT]) * (RAM + RAM_SIZE - self.stack_floor))
        self.count, self._interrupted = 0, False
        self._widths: dict[tuple[int, int], int] = {}
        uc.hook_add(unicorn.UC_HOOK_BLOCK, self._block)
        uc.hook_add(unicorn.UC_HOOK_MEM_READ, self._clock, begin=CLOCK, end=CLOCK + 3)

    def _clock(self, uc: Any, access: int, address: int, size: int, value: int, _: Any) -> None:
        """The firmware reads its clock: the instructions counted so far in this call (to the current block's end)."""
        try:
            uc.mem_write(CLOCK, (self.count & 0xFFFFFFFF).to_bytes(4, "little"))
        except KeyboardInterrupt:
            self._interrupted = True
            uc.emu_stop()

    def write_uint(self, name: str, value: int) -> None:
        """Write a 32-bit unsigned integer into the firmware's variable ``name``."""
        self.uc.mem_write(self.symbols[name], int(value).to_bytes(4, "little"))

    def _block(self, uc: Any, address: int, size: int, _: Any) -> None:
        try:
            self._count_block(uc, address, size)
        except KeyboardInterrupt:  # unicorn's callback would swallow it: stop the emulation, re-raised by call()
            self._interrupted = True
            uc.emu_stop()

    def _count_block(self, uc: Any, address: int, size: int) -> None:
        n = self._widths.get((address, size))
        if n is None:
            code, i, n = bytes(uc.mem_read(address, size)), 0, 0
            while i < size:  # Thumb-2: a halfword 0b11101 / 0b11110 / 0b11111 ... starts a 32-bit instruction
                hw = code[i] | (code[i + 1] << 8)
                i += 4 if (hw >> 11) in (0b11101, 0b11110, 0b11111) else 2
                n += 1
            self._widths[(address, size)] = n
        self.count += n

    def block_instructions(self, address: int, size: int) -> int:
        """The instructions of an executed basic block (counted when the block first ran; 0 if it never did)."""
        return self._widths.get((address, size), 0)

    def pil_step(self, z: np.ndarray, u_prev: np.ndarray, window: np.ndarray, single: bool) -> int:
        """One cycle of the PIL firmware (pil.c): its inputs written, ``hcci_pil_step`` run; returns its status."""
        for name, value in (("hcci_pil_z", z), ("hcci_pil_u_prev", u_prev), ("hcci_pil_R", window)):
            self.write_reals(name, np.ravel(value), single)
        return self.call("hcci_pil_step")

    def call(self, name: str, *args: int) -> int:
        """Call a function (integer arguments), return r0; ``self.count`` = its instructions."""
        A = self.A
        for reg, v in zip((A.UC_ARM_REG_R0, A.UC_ARM_REG_R1, A.UC_ARM_REG_R2, A.UC_ARM_REG_R3), args):
            self.uc.reg_write(reg, v)
        self.uc.reg_write(A.UC_ARM_REG_SP, RAM + RAM_SIZE - 64)
        self.uc.reg_write(A.UC_ARM_REG_LR, STOP | 1)
        self.count, self._interrupted = 0, False
        old = None
        if threading.current_thread() is threading.main_thread():  # a Ctrl-C stops the emulation, then is raised
            old = signal.signal(signal.SIGINT, self._on_sigint)
        try:
            self.uc.emu_start(self.symbols[name] | 1, STOP, timeout=0, count=0)
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
        if self._interrupted:
            raise KeyboardInterrupt
        return int(self.uc.reg_read(A.UC_ARM_REG_R0))

    def _on_sigint(self, signum: int, frame: Any) -> None:
        """SIGINT while emulating: unicorn's callbacks would swallow a KeyboardInterrupt, so stop and raise after."""
        self._interrupted = True
        self.uc.emu_stop()

    def read_reals(self, name: str, n: int, single: bool) -> np.ndarray:
        raw = bytes(self.uc.mem_read(self.symbols[name], n * (4 if single else 8)))
        return np.frombuffer(raw, dtype=np.float32 if single else np.float64).astype(float)

    def write_reals(self, name: str, values: np.ndarray, single: bool) -> None:
        """Write ``values`` into the firmware's array ``name`` (float32 or float64, as the build's hcci_real)."""
        self.uc.mem_write(self.symbols[name], np.ascontiguousarray(values, dtype=np.float32 if single else np.float64).tobytes())

    def read_ints(self, name: str, n: int) -> list[int]:
        """The first ``n`` 32-bit integers at symbol ``name`` (e.g. a struct's int fields)."""
        return np.frombuffer(bytes(self.uc.mem_read(self.symbols[name], 4 * n)), dtype=np.int32).tolist()

    def stack_used(self) -> int:
        """Bytes of stack ever written (the painted region's untouched part is the rest)."""
        top = RAM + RAM_SIZE - 64
        mem = bytes(self.uc.mem_read(self.stack_floor, top - self.stack_floor))
        untouched = len(mem) - len(mem.lstrip(bytes([PAINT])))
        return top - (self.stack_floor + untouched)


def build_elf(folder: Path, target: str, opt: str, fpu: str = "fpv5-sp-d16", entry: str = "", tc: ArmToolchain | None = None) -> Path:
    """Build an exported folder's ELF for ``target`` (m7, m4) at ``opt``: the replay firmware, or with ``entry="pil"``
    the processor-in-the-loop one (pil.c), with the machine's ARM compiler or ``tc``; returns its path (named by
    target and optimization)."""
    name = f"{entry}-{target}" if entry else target
    found = tc or arm_toolchain()
    if isinstance(found, str):
        raise CompilerUnavailable(found)
    tc = found
    if tc.libc == "none" and "#define HCCI_SINGLE 0" in (folder / "hcci_step_config.h").read_text():
        raise CompilerUnavailable(
            f"{tc.origin}'s compiler has no C library: its freestanding firmware is single precision only (a double build "
            "needs libm and libgcc's soft double: Debian's gcc-arm-none-eabi with libnewlib-arm-none-eabi)"
        )
    cmd = ["make", "-s", name, f"OPT={opt}", f"M7_FPU={fpu}", *tc.make_args()]
    done = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
    stem = f"hcci_{entry}_{target}" if entry else f"hcci_{target}"
    if done.returncode != 0 or not (folder / f"{stem}.elf").is_file():
        why = done.stderr.strip()[-800:] or f"it wrote no {stem}.elf"
        raise CompilerUnavailable(f"building the firmware ({' '.join(cmd)}) failed: {why}")
    dest = folder / f"{stem}{opt}.elf"
    (folder / f"{stem}.elf").rename(dest)
    shutil.rmtree(folder / f"build_{entry}_{target}" if entry else folder / f"build_{target}", ignore_errors=True)
    return dest


def _footprint(em: Emulated, elf: Path) -> dict[str, int]:
    sec = _sections(elf)
    trace = sum(em.sizes.get(f"HCCI_TRACE_{k}", 0) for k in ("Z", "U_PREV", "R", "U"))
    return {
        "flash_bytes": sec.get(".text", 0) + sec.get(".ARM.exidx", 0) + sec.get(".data", 0) - trace,
        "trace_bytes_excluded": trace,
        "ram_static_bytes": sec.get(".data", 0) + sec.get(".bss", 0),
        "workspace_bytes": em.sizes.get("ws", 0),
    }


def measure(
    folder: Path, target: str, opt: str, single: bool, expected: np.ndarray, n: int, tc: ArmToolchain | None = None
) -> dict[str, Any]:
    """One build's instruction counts per step, footprint and moves against the host's."""
    elf = build_elf(folder, target, opt, "fpv5-sp-d16", tc=tc)
    em = Emulated(elf, target)
    em.call("hcci_replay_init")
    counts, worst, statuses = [], 0.0, []
    for k in range(n):
        statuses.append(em.call("hcci_replay_one", k))
        counts.append(em.count)
        worst = max(worst, float(np.max(np.abs(em.read_reals("hcci_replay_u", 3, single) - expected[k]))))
    c = np.asarray(counts)
    fp = _footprint(em, elf)
    stack = em.stack_used()
    med = float(np.median(c))
    return {
        "target": target,
        "opt": opt,
        "precision": "single" if single else "double (in software on the SP FPU)",
        "instructions": {"median": med, "p99": float(np.percentile(c, 99)), "max": int(c.max())},
        "est_time_us_480MHz": [med * cpi / MHZ for cpi in CPI],
        "stack_bytes": stack,
        "ram_bytes": fp["ram_static_bytes"] + stack,
        **fp,
        "largest_move_difference_vs_host_double": worst,
        "statuses": {str(s): statuses.count(s) for s in sorted(set(statuses))},
    }


def _print_row(r: dict[str, Any]) -> None:
    i, t = r["instructions"], r["est_time_us_480MHz"]
    print(
        f"{r['controller']:<16} case {r['case']} {r['target']} {r['opt']} {r['precision']:<36} "
        f"instructions median {i['median']:>9,.0f} "
        f"p99 {i['p99']:>9,.0f} max {i['max']:>9,} flash {r['flash_bytes'] / 1024:6.1f} KB RAM {r['ram_bytes'] / 1024:5.1f} KB "
        f"(stack {r['stack_bytes']} B) ~{t[0]:.0f}-{t[1]:.0f} us at 480 MHz, "
        f"moves vs host {r['largest_move_difference_vs_host_double']:.2g}"
    )


def _step_rows(model: Any, case: int, step: str, tmp: Path, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every (precision, target, optimization) of one C step, on the recorded trace of ``case``."""
    from hcci_mpc.embedded.export import export_c, record_trace

    cfg = get_case(case).config()
    expected = record_trace(model, cfg, case, args.cycles, step=step)["u"]
    rows = []
    for prec in args.precisions.split(","):
        folder = tmp / f"{step}-{prec}-case{case}"
        export_c(model, cfg, folder, prec, case=case, cycles=args.cycles, step=step)
        single = prec == "single"  # double runs in software here: one core and flag set, its own trace length
        n = args.cycles if single else min(args.cycles, args.double_cycles)
        for target in args.targets.split(",") if single else ["m7"]:
            for opt in args.opts.split(",") if single else ["-O2"]:
                r = {"controller": step, "case": case}
                r |= measure(folder, target, opt, single, expected, n)
                _print_row(r)
                rows.append(r)
    return rows


def _sections(elf: Path) -> dict[str, int]:
    """Section sizes of an ELF [bytes] (its section headers, read with pyelftools)."""
    from elftools.elf.elffile import ELFFile

    with open(elf, "rb") as fh:
        return {s.name: int(s["sh_size"]) for s in ELFFile(fh).iter_sections() if s.name}


def symbol_sizes(elf: Path) -> dict[str, int]:
    """Every named symbol's size in an ELF [bytes]."""
    from elftools.elf.elffile import ELFFile

    with open(elf, "rb") as fh:
        symtab = ELFFile(fh).get_section_by_name(".symtab")
        return {s.name: int(s["st_size"]) for s in symtab.iter_symbols() if s.name} if symtab is not None else {}  # type: ignore[attr-defined]


def _fresh_build_s(model: Any, cfg: Any, step: str) -> float:
    """How long the host library of the C step takes to build with nothing cached [s]."""
    import os
    import time

    from hcci_mpc.codegen import cache_dir
    from hcci_mpc.embedded.build import daqp_sources, step_library
    from hcci_mpc.embedded.steps import c_step

    row = c_step(step)
    src = daqp_sources().parent  # DAQP's sources downloaded once, not timed
    with tempfile.TemporaryDirectory(dir=cache_dir()) as fresh:
        old = os.environ.get("HCCI_MPC_CACHE")
        os.environ["HCCI_MPC_CACHE"] = fresh
        try:
            (Path(fresh) / src.name).symlink_to(src.resolve())
            t0 = time.perf_counter()
            step_library(model, cfg, row.kind, row.solver)
            return time.perf_counter() - t0
        finally:
            os.environ.pop("HCCI_MPC_CACHE") if old is None else os.environ.__setitem__("HCCI_MPC_CACHE", old)


def flash_by_horizon(model: Any, step: str, horizons: list[int], tmp: Path, opt: str = "-O2") -> list[dict[str, Any]]:
    """Flash and static RAM of the single-precision M7 build of the C step at Ny = Nu = N for each N (built, not run:
    past some N its arrays no longer fit the emulator's RAM), and the host library's build time there [s]."""
    from hcci_mpc.embedded.export import export_c

    rows: list[dict[str, Any]] = []
    for n in horizons:
        cfg = get_case(2).config(n_y=n, n_u=n)
        folder = tmp / f"{step}-N{n}"
        export_c(model, cfg, folder, "single", case=2, cycles=3, step=step)
        ld = folder / "link.ld"  # built, not run: a RAM region as large as the horizon's arrays need
        ld.write_text(ld.read_text().replace("LENGTH = 512K", "LENGTH = 64M"))
        elf = build_elf(folder, "m7", opt, "fpv5-sp-d16")
        sec = _sections(elf)
        trace = sum(size for name, size in symbol_sizes(elf).items() if name.startswith("HCCI_TRACE_"))
        flash = sec.get(".text", 0) + sec.get(".ARM.exidx", 0) + sec.get(".data", 0) - trace
        ram = sec.get(".data", 0) + sec.get(".bss", 0)
        build_s = _fresh_build_s(model, cfg, step)
        rows.append({"controller": step, "N": n, "opt": opt, "flash_bytes": flash, "ram_static_bytes": ram, "host_build_s": build_s})
        print(
            f"{step:<16} N = {n:>2}: flash {flash / 1024:6.1f} KB, static RAM {ram / 1024:8.1f} KB, host library built in {build_s:.1f} s"
        )
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=120)
    ap.add_argument("--out", default=None)
    ap.add_argument("--targets", default="m7,m4")
    ap.add_argument("--opts", default="-O2,-Os")
    ap.add_argument("--steps", default=",".join(s.name for _, s in STEPS.items() if s.emulated), help=f"the C steps, of {list(STEPS)}")
    ap.add_argument("--precisions", default="single,double")
    ap.add_argument("--double-cycles", type=int, default=60, help="states of the double build (M7 -O2 only; slow in software)")
    ap.add_argument("--cases", default="2", help="the cases whose recorded closed loops are replayed (e.g. 1,2,3)")
    ap.add_argument("--horizons", default="3,12,48", help="Ny = Nu = N of the flash-by-horizon builds ('' for none)")
    args = ap.parse_args(argv)
    why = toolchain()
    if why:
        print(why)
        return {"not_measured": why}
    model, cases = load_default_model(), [int(c) for c in args.cases.split(",")]
    steps = [c_step(name).name for name in args.steps.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for step in steps:
            for case in cases:
                rows += _step_rows(model, case, step, Path(tmp), args)
        horizons = [int(v) for v in args.horizons.split(",") if v]
        by_n = [r for step in steps for r in flash_by_horizon(model, step, horizons, Path(tmp))]
    doc = {
        "what": "emulated instruction counts (unicorn), not measurements on silicon",
        "cases": cases,
        "configuration": "each case's default offset-free (disturbance=output, backoff 1)",
        "cycles": args.cycles,
        "double_cycles": min(args.cycles, args.double_cycles),
        "cpi_assumed": CPI,
        "mhz": MHZ,
        "rows": rows,
        "flash_by_horizon": by_n,
    }
    if args.out:
        atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    return doc


if __name__ == "__main__":
    main()
