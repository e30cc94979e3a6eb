"""The ECU commands: ``pil`` (the exported firmware on the emulated core drives the engine) and ``ecu-fit`` (which
methods fit which ECU profile at which engine speed)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import hcci_mpc.cli.args as A
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.problem.cases import case_numbers
from hcci_mpc.sim.plants import plant_names

RPM_LIMITS = (100.0, 20_000.0)  # an engine that turns, up to past any road engine's speed [rpm]


def _rpm(value: str) -> float:
    """An engine speed in RPM_LIMITS [rpm]."""
    try:
        v = float(value)
    except ValueError:
        v = float("nan")
    if not (RPM_LIMITS[0] <= v <= RPM_LIMITS[1]):
        raise argparse.ArgumentTypeError(f"expected an engine speed in [{RPM_LIMITS[0]:g}, {RPM_LIMITS[1]:g}] rpm, got {value!r}")
    return v


def add_pil(sub: Any) -> None:
    from hcci_mpc.embedded.profiles import load_profiles
    from hcci_mpc.embedded.steps import STEPS

    p = sub.add_parser("pil", help="processor in the loop: the exported C step on the emulated ECU core drives the engine")
    p.add_argument("--controller", choices=[s.name for _, s in STEPS.items() if s.exported], default="c-step-rti-daqp")
    p.add_argument("--case", choices=[str(c) for c in case_numbers()], default="2", help="default 2")
    p.add_argument("--plant", choices=plant_names(), default="engine", help="default engine (the virtual engine)")
    p.add_argument("--target", choices=("m7", "m4"), default="m7", help="the emulated core (default m7)")
    p.add_argument("--precision", choices=("single", "double"), default="single", help="default single")
    p.add_argument("--opt", choices=("-O2", "-Os"), default="-O2", help="default -O2")
    p.add_argument("--cycles", type=A.int_at_least(2, 100_000), default=600, help="engine cycles (default 600)")
    p.add_argument("--seed", type=A.seed, default=0, help="the plant's noise and the reference (default 0)")
    p.add_argument("--rpm", type=_rpm, default=1800.0, help="the engine speed whose cycle is the deadline (default 1800)")
    p.add_argument("--profile", choices=list(load_profiles()), default=None, help="ECU profile (default: the first of the target's core)")
    p.add_argument("--share", type=float, default=None, help="the MPC's share of the engine cycle, in (0, 1] (default: the profile's)")
    p.add_argument("--nmpc", action="store_true", help="also run IPOPT's NMPC on the same plant for the closed-loop loss")
    p.add_argument("--model", type=A.in_dir, default=None, help="model folder (default: the shipped model)")
    p.add_argument("--out", type=A.out_file, default=None, help="write the run (per cycle and summary) as JSON here")


def cmd_pil(args: argparse.Namespace) -> int:
    from hcci_mpc.bench.pil import PilRequest, run_pil, summary_lines
    from hcci_mpc.io import atomic_write_text
    from hcci_mpc.model.identify import load_default_model

    fields = ("controller", "plant", "target", "precision", "cycles", "seed", "rpm", "profile", "opt", "nmpc", "share")
    req = PilRequest(case=int(args.case), **{k: getattr(args, k) for k in fields})
    req.ecu_profile()  # every field checked before the model loads or anything is built
    doc = run_pil(load_default_model(args.model), req)
    if "not_measured" in doc:  # nothing is written: an earlier --out file stays as it was
        raise InputRangeError(f"{doc['not_measured']}: the firmware cannot run here")
    for line in summary_lines(doc):
        print(line)
    if args.out is not None:
        atomic_write_text(Path(args.out), json.dumps(doc, indent=1) + "\n")
    return 0
