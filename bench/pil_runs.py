"""Processor in the loop for every C step on cases 1-3 (issue 27's acceptance table; a benchmark).

Run: ``python -m hcci_mpc.bench.pil_runs [--cycles 600] [--double-cycles 120] [--out results/pil.json]``.

Per C step and case: ``hcci-mpc pil``'s loop (``hcci_mpc.bench.pil``) on the virtual engine, the firmware on the
emulated Cortex-M7 in single precision over ``--cycles`` and in double (software double on the single-precision
FPU, some 20x the instructions) over ``--double-cycles``; the loss of each loop against IPOPT's NMPC on the same
plant, seed and cycles (one NMPC loop per case and cycle count, shared by the steps). The per-cycle records are
left out of the saved file (``hcci-mpc pil --out`` keeps them).
"""

from __future__ import annotations

import argparse
import json
from functools import lru_cache
from pathlib import Path
from typing import Any

from hcci_mpc.embedded.steps import STEPS, c_step
from hcci_mpc.exceptions import HcciMpcError
from hcci_mpc.io import atomic_write_text, output_file_problem
from hcci_mpc.model.identify import load_default_model
from hcci_mpc.problem.cases import get_case
from hcci_mpc.sim.closed_loop import run_closed_loop
from hcci_mpc.sim.metrics import closed_loop_cost
from hcci_mpc.sim.plants import make_plant, plant_names

from .pil import MAX_CYCLES, PilRequest, run_pil, summary_lines


@lru_cache(maxsize=16)
def nmpc_cost(case: int, plant: str, cycles: int, seed: int) -> float:
    """IPOPT's NMPC closed-loop cost on the plant (once per case, plant, cycles and seed)."""
    from .methods import get_method

    model, cfg = load_default_model(), get_case(case).config()
    ref = get_case(case).reference(cycles, seed)
    res = run_closed_loop(make_plant(plant, model, cfg, seed), get_method("nmpc-ipopt").controller(model, cfg), ref)
    return closed_loop_cost(res.z, res.u, ref, cfg)


def one(step: str, case: int, precision: str, cycles: int, plant: str, seed: int, target: str = "m7") -> dict[str, Any]:
    """One PIL loop with its loss against NMPC, without its per-cycle records."""
    doc = run_pil(load_default_model(), PilRequest(step, case, plant, target, precision, cycles, seed))
    if "not_measured" in doc:
        return doc
    j_ref = nmpc_cost(case, plant, cycles, seed)
    doc["loss_vs_nmpc"] = {k: (doc[k]["closed_loop_cost"] - j_ref) / j_ref for k in ("pil", "host")}
    doc.pop("per_cycle")
    return doc


def _checked(ap: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[list[str], list[int]]:
    """Every argument checked before any work (a long run never fails at its end): the steps and the cases."""
    try:
        steps = [c_step(s).name for s in args.steps.split(",")]
        cases = [get_case(int(c)).number for c in args.cases.split(",")]
    except (HcciMpcError, ValueError) as exc:
        ap.error(f"--steps / --cases: {exc}")
    if not (2 <= args.cycles <= MAX_CYCLES and 2 <= args.double_cycles <= MAX_CYCLES):
        ap.error(f"--cycles and --double-cycles must be in [2, {MAX_CYCLES}], got {args.cycles}, {args.double_cycles}")
    if set(args.precisions.split(",")) - {"single", "double"}:
        ap.error(f"--precisions: single and/or double, got {args.precisions!r}")
    if args.out and (problem := output_file_problem(Path(args.out))) is not None:
        ap.error(f"--out: {problem}")
    return steps, cases


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=600)
    ap.add_argument("--double-cycles", type=int, default=120)
    ap.add_argument("--cases", default="1,2,3")
    ap.add_argument("--steps", default=",".join(s.name for _, s in STEPS.items() if s.emulated))
    ap.add_argument("--plant", default="engine", choices=plant_names())
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--precisions", default="single,double")
    ap.add_argument("--target", default="m7", choices=("m7", "m4"), help="the emulated core (default m7)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    steps, cases = _checked(ap, args)
    rows = []
    for step in steps:
        for case in cases:
            for precision in args.precisions.split(","):
                n = args.cycles if precision == "single" else args.double_cycles
                rows.append(one(step, case, precision, n, args.plant, args.seed, args.target))
                for line in summary_lines(rows[-1]):
                    print(line, flush=True)
                if args.out:  # written as it goes: a long run keeps what it finished
                    atomic_write_text(args.out, json.dumps({"rows": rows}, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()
