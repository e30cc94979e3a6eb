"""Closed-loop runs of the registered cases on the registered plants, and their trajectory files.

Used by ``hcci-mpc closed-loop`` and by the bench (each method's own closed loop). Metrics
come from :mod:`hcci_mpc.sim.metrics`; figures from :func:`hcci_mpc.sim.plots.plot_closed_loop`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hcci_mpc.constants import INPUT_NAMES, OUTPUT_NAMES
from hcci_mpc.io import atomic_write_text
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.cases import get_case
from hcci_mpc.sim.closed_loop import ClosedLoopResult, run_closed_loop
from hcci_mpc.sim.plants import make_plant

from .methods import get_method

CSV_COLUMNS = (
    "cycle",
    *OUTPUT_NAMES,
    *(f"{n}_true" for n in OUTPUT_NAMES),
    "IMEP_ref",
    "CA50_ref",
    *INPUT_NAMES,
    "status",
    "fallback",
    "verified",
    "violation",
    "step_us",
)


def run_case(
    model: ELM, case: int, plant: str, method: str, n_cycles: int, seed: int, **config_changes: Any
) -> tuple[ClosedLoopResult, str]:
    """One seeded closed loop of a case on a plant with a registered method's controller (``hcci-mpc solvers``), and
    what executed it (``Controller.ran_as``: a numpy twin standing in for generated C says so and why)."""
    c = get_case(case)
    cfg = c.config(**config_changes)
    controller = get_method(method).controller(model, cfg)
    return run_closed_loop(make_plant(plant, model, cfg, seed), controller, c.reference(n_cycles, seed)), controller.ran_as


def write_run(out: Path, name: str, res: ClosedLoopResult, meta: dict[str, Any]) -> None:
    """Trajectories as CSV (one row per cycle) and metadata/metrics as JSON."""
    out.mkdir(parents=True, exist_ok=True)
    lines = [",".join(CSV_COLUMNS)]
    for k in range(res.z.shape[0]):
        z = ",".join(f"{v:.6g}" for v in res.z[k])
        if res.z_true is not None:
            z += "," + ",".join(f"{v:.6g}" for v in res.z_true[k])
        else:
            z += "," * len(OUTPUT_NAMES)
        r = ",".join(f"{v:.6g}" for v in res.reference[k])
        if k < res.u.shape[0]:
            i = res.infos[k]
            u = ",".join(f"{v:.6g}" for v in res.u[k])
            tail = f"{u},{i['status']},{i['fallback'] or ''},{int(i['verified'])},{i['violation']:.3g},{i['t_step_us']:.1f}"
        else:
            tail = ",,,,,,,"
        lines.append(f"{k},{z},{r},{tail}")
    atomic_write_text(out / f"{name}.csv", "\n".join(lines) + "\n")
    atomic_write_text(out / f"{name}.json", json.dumps(meta, indent=1))
