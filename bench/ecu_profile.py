"""Where a C step's instructions go on the emulated core (issue 27 item 4's breakdown; a benchmark).

Run: ``python -m hcci_mpc.bench.ecu_profile [--steps c-step-daqp,...] [--cycles 60] [--out results/ecu_profile.json]``.

Each executed basic block's instructions are charged to the function that holds it (the ELF's symbol table), and
the functions to the step's parts: the linearization and prediction along the horizon (``hcci_predict_*``), the
model's generated code (CasADi: the ELM step and its Jacobians, the observer's update), the QP's matrices and
vectors, the QP solver (DAQP or the dual method, its arena), the verification of the candidate, the C library
(``expf``, ``sqrtf``, ``mem*``) and the step's own logic (the gate, the policy, the warm start). Single precision,
Cortex-M7 -O2, the recorded closed loop of case 2 (the bench's problem).
"""

from __future__ import annotations

import argparse
import bisect
import json
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

from hcci_mpc.embedded.steps import STEPS, c_step
from hcci_mpc.io import atomic_write_text

#: The step's parts, by the functions' names (the first rule that matches; the rest is the step's own logic).
PARTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("linearization and prediction", ("hcci_predict_", "rti_linearize", "predict")),
    ("model (generated: ELM, Jacobians, observer)", ("elm_lin", "elm_f", "observer", "casadi_", "hcci_model_gen_")),
    ("QP build", ("hcci_qp_matrices", "hcci_qp_vectors")),
    ("verification", ("hcci_qp_check", "hcci_hard_and_input", "hcci_nl_eval")),
    ("C library", ("expf", "sqrtf", "__ieee754", "memcpy", "memset", "memmove", "memcmp", "fabsf", "fmaxf", "fminf")),
    ("QP solver", ("daqp", "hcci_daqp", "update_", "ldp", "eq_", "setup_daqp", "allocate_daqp", "free_daqp", "reset_daqp")),
    ("QP solver", ("dual_", "hcci_dual", "cholesky", "chol_solve", "trace_bound", "row_dot", "primal", "converged", "setup")),
)


def part_of(function: str) -> str:
    """The step's part a function belongs to (see PARTS)."""
    for part, prefixes in PARTS:
        if function.startswith(prefixes):
            return part
    return "the step's own logic (gate, policy, warm start)"


def profile_elf(elf: Path, target: str, calls: list[tuple[str, tuple[int, ...]]]) -> dict[str, Any]:
    """Run ``calls`` (function name, integer arguments) in the emulator, charging every block's instructions to
    its function; returns the instructions per part and per function, per call of the last name in ``calls``."""
    import unicorn
    from elftools.elf.elffile import ELFFile

    from .ecu import Emulated

    em = Emulated(elf, target)
    with open(elf, "rb") as fh:
        symtab = ELFFile(fh).get_section_by_name(".symtab")
        funcs = sorted(
            (s["st_value"] & ~1, s.name)
            for s in symtab.iter_symbols()  # type: ignore[union-attr]
            if s["st_info"]["type"] == "STT_FUNC" and s["st_size"] > 0
        )
    starts = [a for a, _ in funcs]
    per: Counter[str] = Counter()

    def charge(uc: Any, address: int, size: int, _: Any) -> None:
        i = bisect.bisect_right(starts, address) - 1
        per[funcs[i][1] if i >= 0 else "?"] += em.block_instructions(address, size)

    em.uc.hook_add(unicorn.UC_HOOK_BLOCK, charge)  # after the counting hook: its block widths are cached first
    steps, total = 0, 0
    for name, args in calls:
        em.call(name, *args)
        if name == calls[-1][0]:
            steps, total = steps + 1, total + em.count
        else:
            per.clear()  # the set-up calls are not charged
    parts: Counter[str] = Counter()
    for fn, n in per.items():
        parts[part_of(fn)] += n
    return {
        "instructions_per_step": total / max(steps, 1),
        "parts": {k: round(v / max(steps, 1)) for k, v in parts.most_common()},
        "functions": {k: round(v / max(steps, 1)) for k, v in per.most_common(20)},
    }


def profile_step(model: Any, step: str, cycles: int, tmp: Path) -> dict[str, Any]:
    """One C step's breakdown over its recorded closed loop (single, M7 -O2)."""
    from hcci_mpc.embedded.export import export_c
    from hcci_mpc.problem.cases import get_case

    from .ecu import build_elf

    export_c(model, get_case(2).config(), tmp / step, "single", case=2, cycles=cycles, step=step)
    elf = build_elf(tmp / step, "m7", "-O2")
    calls = [("hcci_replay_init", ()), *(("hcci_replay_one", (k,)) for k in range(cycles))]
    return {"controller": step, "cycles": cycles, **profile_elf(elf, "m7", calls)}


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    from hcci_mpc.model.identify import load_default_model

    from .ecu import toolchain

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", default=",".join(s.name for _, s in STEPS.items() if s.emulated))
    ap.add_argument("--cycles", type=int, default=60)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    steps = [c_step(s).name for s in args.steps.split(",")]
    if not 2 <= args.cycles <= 5000:
        ap.error("--cycles must be in [2, 5000]")
    why = toolchain()
    if why:
        print(why)
        return []
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for step in steps:
            rows.append(profile_step(load_default_model(), step, args.cycles, Path(tmp)))
            r = rows[-1]
            parts = ", ".join(f"{k} {v:,} ({100 * v / r['instructions_per_step']:.0f} %)" for k, v in r["parts"].items())
            print(f"{step}: {r['instructions_per_step']:,.0f} instructions per step: {parts}", flush=True)
    if args.out:
        atomic_write_text(args.out, json.dumps({"rows": rows}, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()
