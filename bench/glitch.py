"""What one glitched measurement costs the closed loop, with the measurement gate and without it (a benchmark).

Run: ``python -m hcci_mpc.bench.glitch [--methods daqp-direct,compiled-rti-daqp] [--out results/glitch.json]``.

Case 2 (the offset-free default configuration, ``disturbance="output"``) on the virtual engine with its noise,
seed 0: one IMEP sample replaced by a value (10, 1e3, 1e6 bar, ..., and values inside the plausible range) at
one of several cycles in the middle of a reference hold; the same loop without the glitch (the same seeds, so
the same noise) is the reference. Per glitch: the cycles after it where the engine's true IMEP is more than 0.1
bar (or true CA50 more than 1 deg) away from the unglitched loop's (``lost``), the last such cycle (``back_after``),
the holds it added, and the gate's verdict. ``gate off`` is the controller without the gate (its margins and
innovation test set to inf, i.e. the behaviour before the gate). Then the false-rejection rate: the gated
controller on 10,000 cycles of the case's changing reference with the engine's noise, samples rejected / cycles.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hcci_mpc.constants import CA50, IMEP, U_NOMINAL
from hcci_mpc.io import atomic_write_text
from hcci_mpc.model.elm import ELM
from hcci_mpc.model.identify import load_default_model
from hcci_mpc.problem.cases import get_case
from hcci_mpc.sim.closed_loop import ClosedLoopResult, run_closed_loop
from hcci_mpc.sim.plants import N_SETTLE, Plant, make_plant

from .methods import get_method

GATE_OFF = {"gate_margin": math.inf, "gate_sigmas": math.inf}
VALUES_BAR = (1e6, 1e3, 10.0, 6.0, -1e6, 0.0)  # replaced IMEP samples [bar]
OFFSETS_BAR = (0.1, 0.2, 0.3, 0.5, 1.0, 2.0, -0.5, -1.0)  # samples off the true value by this [bar]
CYCLES = (90, 150, 270)  # glitch cycles (each 30 cycles into a reference hold of case 2)
TOL_IMEP_BAR, TOL_CA50_DEG = 0.1, 1.0


@dataclass
class GlitchedPlant:
    """A plant whose measurement at cycle ``at`` (the z the controller sees there) is IMEP = value, or true + offset."""

    plant: Plant
    at: int
    value: float | None = None
    offset: float | None = None

    def __post_init__(self) -> None:
        self.k = 0

    @property
    def z_true(self) -> np.ndarray:
        return self.plant.z_true

    def reset(self, u0: np.ndarray = U_NOMINAL, n_settle: int = N_SETTLE) -> np.ndarray:
        self.k = 0
        return self.plant.reset(u0, n_settle)

    def step(self, u: np.ndarray) -> np.ndarray:
        z = self.plant.step(u).copy()
        self.k += 1
        if self.k == self.at:
            z[IMEP] = self.value if self.value is not None else self.plant.z_true[IMEP] + (self.offset or 0.0)
        return z


def _loop(model: ELM, method: str, plant: Plant, n_cycles: int, changes: dict[str, Any]) -> ClosedLoopResult:
    case = get_case(2)
    controller = get_method(method).controller(model, case.config(**changes))
    return run_closed_loop(plant, controller, case.reference(n_cycles, 0))


def cost_of(base: ClosedLoopResult, glitched: ClosedLoopResult, at: int) -> dict[str, Any]:
    """Cycles the glitch at ``at`` cost: true outputs off the unglitched loop's beyond the tolerances."""
    assert base.z_true is not None and glitched.z_true is not None
    dev_imep = np.abs(glitched.z_true[at:, IMEP] - base.z_true[at:, IMEP])
    dev_ca50 = np.abs(glitched.z_true[at:, CA50] - base.z_true[at:, CA50])
    off = np.flatnonzero((dev_imep > TOL_IMEP_BAR) | (dev_ca50 > TOL_CA50_DEG))
    holds = sum(i["fallback"] == "hold" for i in glitched.infos) - sum(i["fallback"] == "hold" for i in base.infos)
    return {
        "lost": int(off.size),
        "back_after": int(off[-1]) if off.size else 0,
        "max_dev_imep_bar": float(dev_imep.max()),
        "max_dev_ca50_deg": float(dev_ca50.max()),
        "holds_added": int(holds),
        "verdict": glitched.infos[at]["measurement"],
    }


def glitch_table(model: ELM, method: str, n_cycles: int) -> list[dict[str, Any]]:
    """One row per (gate on/off, glitch cycle, value or offset)."""
    rows = []
    for gate, changes in (("on", {}), ("off", GATE_OFF)):
        base = _loop(model, method, make_plant("engine", model, get_case(2).config(), 0), n_cycles, changes)
        for at in CYCLES:
            glitches = [{"value": v} for v in VALUES_BAR] + [{"offset": o} for o in OFFSETS_BAR]
            for g in glitches:
                plant = GlitchedPlant(make_plant("engine", model, get_case(2).config(), 0), at, **g)
                res = _loop(model, method, plant, n_cycles, changes)
                rows.append({"method": method, "gate": gate, "cycle": at, **g, **cost_of(base, res, at)})
    return rows


def false_rejections(model: ELM, method: str, n_cycles: int) -> dict[str, Any]:
    """The gated controller on the engine's noise, no glitch: how often it rejects a sample."""
    res = _loop(model, method, make_plant("engine", model, get_case(2).config(), 0), n_cycles, {})
    verdicts = [i["measurement"] for i in res.infos]
    kinds = {v: verdicts.count(v) for v in sorted(set(verdicts))}
    rejected = n_cycles - kinds.get("accepted", 0)
    return {"method": method, "cycles": n_cycles, "rejected": rejected, "rate": rejected / n_cycles, "verdicts": kinds}


def _print(rows: list[dict[str, Any]], fr: list[dict[str, Any]]) -> None:
    print(f"{'method':<20} {'gate':<4} {'glitch':<16} {'worst lost':>10} {'worst back after':>16} {'max dIMEP':>10} {'holds':>5}")
    keys = sorted({(r["method"], r["gate"], r.get("value"), r.get("offset")) for r in rows}, key=str)
    for method, gate, value, offset in keys:
        sel = [r for r in rows if (r["method"], r["gate"], r.get("value"), r.get("offset")) == (method, gate, value, offset)]
        what = f"IMEP = {value:g}" if value is not None else f"true {offset:+g}"
        print(
            f"{method:<20} {gate:<4} {what:<16} {max(r['lost'] for r in sel):>10} {max(r['back_after'] for r in sel):>16} "
            f"{max(r['max_dev_imep_bar'] for r in sel):>10.3g} {max(r['holds_added'] for r in sel):>5}"
        )
    for f in fr:
        print(f"false rejections, {f['method']}: {f['rejected']} of {f['cycles']} cycles ({100 * f['rate']:.3f} %) {f['verdicts']}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="daqp-direct,compiled-rti-daqp")
    ap.add_argument("--cycles", type=int, default=400, help="cycles per glitch loop (default 400)")
    ap.add_argument("--noise-cycles", type=int, default=10_000, help="cycles of the false-rejection loop (default 10000)")
    ap.add_argument("--out", default=None, help="JSON file for the results")
    args = ap.parse_args(argv)
    model = load_default_model()
    methods = args.methods.split(",")
    rows = [r for m in methods for r in glitch_table(model, m, args.cycles)]
    fr = [false_rejections(model, m, args.noise_cycles) for m in methods]
    _print(rows, fr)
    doc = {"case": 2, "plant": "engine", "seed": 0, "tolerances": {"IMEP_bar": TOL_IMEP_BAR, "CA50_deg": TOL_CA50_DEG}}
    doc |= {"glitches": rows, "false_rejections": fr}
    if args.out:
        atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    return doc


if __name__ == "__main__":
    main()
