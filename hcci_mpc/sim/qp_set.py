"""The QPs met along a closed-loop run, as a test set (and the ``qp-export`` file layout).

NPZ layout written by :func:`export_qps` (K problems of n variables and m rows; all of one
case and mode share n and m):

    P (K, n, n), q (K, n), G (K, m, n), h (K, m)    min 1/2 x'Px + q'x  s.t.  Gx <= h
    const (K,)                                     constant term: J = 1/2 x'Px + q'x + const
    x_star (K, n)                                  exact solution (DAQP, cross-checked; NaN if infeasible)
    status_star (K,)                               "solved" / "infeasible" of the exact solver
    z (K, 6), u_prev (K, 3), reference (K, Ny, 2)  the cycle's measurement, previous input, reference
    block_names, block_starts, block_stops         row blocks of G (du_max, du_min, u_max, ...)
    meta_json                                      JSON: case, mode, seed, MPC config, columns, units

This is qpbenchmark's dense-problem form (P, q, G, h per problem, no equalities, no box),
so an outside solver or NMPC can be checked at the same states.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.constants import INPUT_NAMES, OUTPUT_NAMES, U_NOMINAL
from hcci_mpc.control.contract import SessionFactory
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.io import atomic_write_npz
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.qp import QP, RowBlock
from hcci_mpc.sim.closed_loop import horizon_windows, run_closed_loop
from hcci_mpc.sim.plants import make_plant

#: An exact QP solver: QP -> (x* or None, status); e.g. ``hcci_mpc.solvers.exact_solve``.
ExactSolver = Callable[[QP], tuple["np.ndarray | None", str]]
INPUT_BLOCKS = ("du_max", "du_min", "u_max", "u_min")  # row blocks with Nu stages (the rest have Ny)


@dataclass
class QPCase:
    """One QP with the closed-loop state it came from and its exact solution."""

    qp: QP
    z: np.ndarray
    u_prev: np.ndarray
    reference: np.ndarray
    x_star: np.ndarray | None
    status_star: str


def closed_loop_qps(
    model: ELM,
    case: int,
    n_cycles: int,
    *,
    session: SessionFactory,
    exact: ExactSolver,
    plant: str = "elm",
    seed: int = 0,
    config: MPCConfig | None = None,
) -> list[QPCase]:
    """Run the case's closed loop with the given solver sessions; every QP met, with its exact solution.

    The QP kept for a cycle is the controller's primary QP, so infeasible hard QPs (where the
    loop fell back to the soft re-solve) are kept and labelled too.
    """
    cfg = config or get_case(case).config()
    ref = get_case(case).reference(n_cycles, seed)
    ctrl = LinearMPC(model, cfg, session, keep_qp=True)
    res = run_closed_loop(make_plant(plant, model, cfg, seed), ctrl, ref)
    windows = horizon_windows(ref, cfg.n_y)
    out = []
    for k, info in enumerate(res.infos):
        qp = info["qp"]
        if qp is None:  # the problem data were not finite: there is no QP of this cycle to export
            raise InputRangeError(f"cycle {k} of case {case} built no QP ({info['message'] or info['status']}); nothing exported")
        x_star, st = exact(qp)
        u_prev = res.u[k - 1] if k else U_NOMINAL
        out.append(QPCase(qp, res.z[k].copy(), np.array(u_prev), windows[k].copy(), x_star, st))
    return out


def export_qps(cases: list[QPCase], path: Path | str, meta: dict[str, Any]) -> None:
    """Write QP cases in the NPZ layout of this module's docstring (atomically)."""
    if not cases:
        raise InputRangeError("no QPs to export")
    qp0 = cases[0].qp
    n, m = qp0.n, qp0.m
    nan = np.full(n, np.nan)
    arrays = {
        "P": np.stack([c.qp.P for c in cases]),
        "q": np.stack([c.qp.q for c in cases]),
        "G": np.stack([c.qp.G for c in cases]),
        "h": np.stack([c.qp.h for c in cases]),
        "const": np.array([c.qp.const for c in cases]),
        "x_star": np.stack([nan if c.x_star is None else c.x_star for c in cases]),
        "status_star": np.array([c.status_star for c in cases]),
        "z": np.stack([c.z for c in cases]),
        "u_prev": np.stack([c.u_prev for c in cases]),
        "reference": np.stack([c.reference for c in cases]),
        "block_names": np.array([b.name for b in qp0.blocks]),
        "block_starts": np.array([b.start for b in qp0.blocks]),
        "block_stops": np.array([b.stop for b in qp0.blocks]),
        "meta_json": np.array(
            json.dumps({**meta, "n": n, "m": m, "z_columns": list(OUTPUT_NAMES), "u_columns": list(INPUT_NAMES), "layout": __doc__})
        ),
    }
    atomic_write_npz(path, arrays, compressed=True)


def load_qps(path: Path | str) -> tuple[list[QP], dict[str, Any]]:
    """Read an exported file back into QP objects (and its metadata)."""
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["meta_json"]))
        blocks = []
        for name, a, b in zip(f["block_names"], f["block_starts"], f["block_stops"]):
            a, b = int(a), int(b)
            stages = meta["n_u"] if name in INPUT_BLOCKS else meta["n_y"]
            blocks.append(RowBlock(str(name), a, b, stages, (b - a) // stages))
        n_du = meta["n_u"] * len(INPUT_NAMES)
        qps = [
            QP(f["P"][i], f["q"][i], f["G"][i], f["h"][i], tuple(blocks), n_du, float(f["const"][i]), meta["n_u"])
            for i in range(f["P"].shape[0])
        ]
        meta["x_star"] = f["x_star"]
        meta["status_star"] = f["status_star"].tolist()
    return qps, meta
