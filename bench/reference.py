"""The NMPC reference of a (case, plant): its closed loop, the states every method is scored at, the exact QP
optima there, and the multistart check of NMPC's local minima (each cached under its key, for resume)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.control.nmpc import NMPCProblem, NonlinearMPC, multistart
from hcci_mpc.io import atomic_write_npz, write_json
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.condense import LinearizedQP
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.closed_loop import ClosedLoopResult, horizon_windows, run_closed_loop
from hcci_mpc.sim.metrics import closed_loop_cost
from hcci_mpc.sim.plants import make_plant
from hcci_mpc.solvers import exact_solve

from .settings import BenchSettings, RunContext
from .store import array_digest, digest, load_json, load_npz, reuse

MULTISTART_STARTS = 8  # random starts per sampled cycle of the NMPC local-minimum check


def _exact_optima(model: ELM, cfg: MPCConfig, prob: NMPCProblem, states: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The linear MPC's QP at each state: its exact optimum, J_QP* and the J_NL of that optimum."""
    qp_at = LinearizedQP(model, cfg)
    du_qp, J_qp, J_nl_qp, status = [], [], [], []
    for z, u_prev, R in zip(states["z"], states["u_prev"], states["R"]):
        qp = qp_at.build(z, u_prev, R)
        x, st = exact_solve(qp)
        status.append(st)
        if x is None:  # an infeasible hard QP: no exact optimum to compare against
            du_qp.append(np.full(qp.n, np.nan))
            J_qp.append(np.nan)
            J_nl_qp.append(np.nan)
            continue
        du_qp.append(x)
        J_qp.append(qp.objective(x) - qp.const)
        J_nl_qp.append(prob.objective(x[: prob.n_du], z, u_prev, R))
    return {"du_qp": np.stack(du_qp), "J_qp": np.array(J_qp), "J_nl_qp": np.array(J_nl_qp), "exact_status": np.array(status)}


def reference_key(ctx: RunContext, case: int, plant: str, st: BenchSettings) -> dict[str, Any]:
    """Every setting the NMPC reference of a (case, plant) depends on."""
    c = get_case(case)
    return {
        "case": case,
        "plant": plant,
        "cycles": st.cycles,
        "seed": st.seed,
        "reference_sha256": array_digest(c.reference(st.cycles, st.seed)),
        "config": st.config(case).to_dict(),
        "model_sha256": ctx.model_sha256,
        "versions": ctx.versions,
        "code": ctx.code,
    }


def reference_path(out: Path, ctx: RunContext, case: int, plant: str, st: BenchSettings) -> Path:
    return out / "reference" / f"case{case}-{plant}-{digest(reference_key(ctx, case, plant, st))}.npz"


def _truth(res: ClosedLoopResult) -> np.ndarray:
    assert res.z_true is not None  # run_closed_loop records the plant's truth
    return res.z_true


#: What a reference file holds (a file without them is damaged, computed again).
REFERENCE_KEYS = ("z", "u_prev", "R", "du_nl", "J_nl", "z_cl", "u_cl", "ref", "z_true_cl", "cl_cost", "cl_step_us")


def reference(model: ELM, case: int, plant: str, st: BenchSettings, path: Path) -> dict[str, np.ndarray]:
    """The NMPC reference closed loop, its states and optima (cached at ``path``, keyed, for resume)."""
    done = reuse(path, load_npz, lambda d: all(k in d for k in REFERENCE_KEYS))
    if done is not None:
        return done
    cfg = st.config(case)
    ref = get_case(case).reference(st.cycles, st.seed)
    ctrl = NonlinearMPC(model, cfg)
    res = run_closed_loop(make_plant(plant, model, cfg, st.seed), ctrl, ref)
    K = st.cycles
    states = {"z": res.z[:K], "u_prev": np.vstack([U_NOMINAL, res.u[:-1]]), "R": horizon_windows(ref, cfg.n_y)}
    prob = ctrl.problems[False]
    # NMPC's optimal moves (the soft re-solve where the hard NLP failed; zero moves where it held its input)
    du_nl = np.stack([i["du_full"] if i["du_full"] is not None else np.zeros(prob.n_du) for i in res.infos])
    J_nl = np.array([prob.objective(du_nl[k], states["z"][k], states["u_prev"][k], states["R"][k]) for k in range(K)])
    data = {
        **states,
        "du_nl": du_nl,
        "J_nl": J_nl,
        **_exact_optima(model, cfg, prob, states),
        "z_cl": res.z,
        "u_cl": res.u,
        "ref": ref,
        "z_true_cl": _truth(res),
        "cl_cost": np.array(closed_loop_cost(res.z, res.u, ref, cfg)),
        "cl_step_us": res.times_us(),
        "cl_fallbacks": np.array(res.counters["fallback_soft"] + res.counters["fallback_hold"]),
        "cl_rejected": np.array(res.counters["rejected"]),
        "cl_overruns": np.array(res.counters["overruns"]),
    }
    atomic_write_npz(path, data)
    return data


def multistart_sample(model: ELM, case: int, plant: str, ref: dict[str, np.ndarray], st: BenchSettings, path: Path) -> dict[str, Any]:
    """On a sample of the reference states, multistart IPOPT: did any start beat the reference optimum?"""
    done: dict[str, Any] | None = reuse(path, load_json, lambda d: isinstance(d, dict) and "cycles_with_a_better_start" in d)
    if done is not None:
        return done
    prob = NMPCProblem(model, st.config(case))
    K = ref["z"].shape[0]
    idx = np.unique(np.linspace(0, K - 1, 4 if st.quick else 12).astype(int))
    n_better, gains = 0, []
    for k in idx:
        ms = multistart(prob, ref["z"][k], ref["u_prev"][k], ref["R"][k], n_starts=MULTISTART_STARTS, seed=int(k))
        J_ref = float(ref["J_nl"][k])
        gain = (J_ref - ms["best_objective"]) / max(abs(J_ref), 1e-9)
        gains.append(gain)
        n_better += int(gain > 1e-8)
    doc = {
        "case": case,
        "plant": plant,
        "sampled_cycles": [int(k) for k in idx],
        "starts_per_cycle": MULTISTART_STARTS,
        "cycles_with_a_better_start": n_better,
        "max_relative_gain": float(max(gains)),
    }
    write_json(path, doc)
    return doc
