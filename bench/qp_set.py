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

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hcci_mpc import solvers
from hcci_mpc.closed_loop import ELMPlant, EnginePlant, run_closed_loop
from hcci_mpc.condense import QPBuilder
from hcci_mpc.elm import ELM
from hcci_mpc.experiments import atomic_write_bytes
from hcci_mpc.mpc import LinearMPC
from hcci_mpc.mpc_config import MPCConfig
from hcci_mpc.qp import QP
from hcci_mpc.signals import INPUT_NAMES, OUTPUT_NAMES, U_NOMINAL

from .scenarios import case_reference


@dataclass
class QPCase:
    """One QP with the closed-loop state it came from and its exact solution."""

    qp: QP
    z: np.ndarray
    u_prev: np.ndarray
    reference: np.ndarray
    x_star: np.ndarray | None
    status_star: str


def exact_solve(qp: QP) -> tuple[np.ndarray | None, str]:
    """DAQP to tight tolerance, cross-checked against quadprog through qpsolvers when it is available."""
    ref = solvers.solve(qp, "daqp-direct", primal_tol=1e-10)
    if ref.status != solvers.SOLVED:
        return None, ref.status
    if "qpsolvers-quadprog" in solvers.available():
        chk = solvers.solve(qp, "qpsolvers-quadprog")
        if chk.x is not None and np.max(np.abs(chk.x - ref.x)) > 1e-6 * max(1.0, np.max(np.abs(ref.x))):
            return ref.x, "solved-disputed"
    return ref.x, solvers.SOLVED


def closed_loop_qps(
    model: ELM,
    case: int,
    n_cycles: int,
    *,
    mode: str = "hard",
    plant: str = "elm",
    seed: int = 0,
    config: MPCConfig | None = None,
) -> list[QPCase]:
    """Run the case's closed loop with DAQP and return every QP met, with its exact solution.

    The QP kept for a cycle is the controller's primary (``mode``) QP, so infeasible hard
    QPs (where the loop fell back to the soft re-solve) are kept and labelled too.
    """
    cfg = config or MPCConfig.paper(case, mode=mode)
    ref = case_reference(case, n_cycles, seed)
    ctrl = LinearMPC(model, cfg, solver="daqp-direct", keep_qp=True)
    pl = ELMPlant(model, seed=seed) if plant == "elm" else EnginePlant(seed=seed)
    res = run_closed_loop(pl, ctrl, ref)
    out = []
    Ny = cfg.n_y
    padded = np.vstack([ref, np.repeat(ref[-1:], Ny, axis=0)])
    for k, info in enumerate(res.infos):
        qp = info["qp"]
        x_star, st = exact_solve(qp)
        u_prev = res.u[k - 1] if k else U_NOMINAL
        out.append(QPCase(qp, res.z[k].copy(), np.array(u_prev), padded[k + 1 : k + 1 + Ny].copy(), x_star, st))
    return out


def build_qp_at(model: ELM, cfg: MPCConfig, z: np.ndarray, u_prev: np.ndarray, reference: np.ndarray) -> QP:
    """The controller's QP at a given state (same linearization as ``LinearMPC.step``)."""
    f0, A, B = model.linearize(z, u_prev)
    return QPBuilder(cfg, model.n_outputs_).build(A, B, f0 - A @ z - B @ u_prev, z, u_prev, reference)


def export_qps(cases: list[QPCase], path, meta: dict) -> None:
    """Write QP cases in the NPZ layout of this module's docstring (atomically)."""
    if not cases:
        raise ValueError("no QPs to export")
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
        "meta_json": np.array(json.dumps({**meta, "n": n, "m": m, "z_columns": list(OUTPUT_NAMES),
                                          "u_columns": list(INPUT_NAMES), "layout": __doc__})),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_qps(path) -> tuple[list[QP], dict]:
    """Read an exported file back into QP objects (and its metadata)."""
    from hcci_mpc.qp import RowBlock

    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["meta_json"]))
        blocks = []
        for name, a, b in zip(f["block_names"], f["block_starts"], f["block_stops"]):
            a, b = int(a), int(b)
            stages = meta["n_y"] if name not in ("du_max", "du_min", "u_max", "u_min") else meta["n_u"]
            blocks.append(RowBlock(str(name), a, b, stages if b > a else stages, (b - a) // stages))
        qps = [
            QP(f["P"][i], f["q"][i], f["G"][i], f["h"][i], tuple(blocks), meta["n_u"] * 3, float(f["const"][i]), meta["n_u"])
            for i in range(f["P"].shape[0])
        ]
        meta["x_star"] = f["x_star"]
        meta["status_star"] = f["status_star"].tolist()
    return qps, meta
