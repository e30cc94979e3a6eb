"""One long-format row: a method's solution at one reference state, scored against the exact QP and NMPC optima."""

from __future__ import annotations

from typing import Any

import numpy as np

from hcci_mpc.constants import INPUT_NAMES, OUTPUT_NAMES
from hcci_mpc.control.nmpc import NMPCProblem
from hcci_mpc.qp import QP, SOLVED, Solution

from .settings import TRUTH_SUBOPT, TRUTH_VIOLATION, GroupKey


def _moves(
    qp: QP, sol: Solution, nl: NMPCProblem, z: np.ndarray, u_prev: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, float, float, float, float]:
    """(du padded to the QP's size, J_QP, QP violation, J_NL, NL violation) of a solution's moves."""
    du = np.zeros(qp.n)
    if sol.x is None:
        return du, float("nan"), float("nan"), float("nan"), float("nan")
    du[: qp.n_du] = sol.x[: qp.n_du]
    J_nl = nl.objective(du[: qp.n_du], z, u_prev, R)
    return du, qp.objective(du) - qp.const, qp.primal_residual(du), J_nl, nl.violation(du[: qp.n_du], z, u_prev, R)


def cycle_row(
    key: GroupKey,
    k: int,
    ref: dict[str, np.ndarray],
    qp: QP,
    sol: Solution,
    nl: NMPCProblem,
    step_us: float,
    kernel_us: float,
    judged_on_nlp: bool = False,
) -> dict[str, Any]:
    """One long-format row: a method's solution at reference state k, scored (the definitions in bench/results.py)."""
    z, u_prev, R = ref["z"][k], ref["u_prev"][k], ref["R"][k]
    J_qp_star, J_nl_star, J_nl_qp = float(ref["J_qp"][k]), float(ref["J_nl"][k]), float(ref["J_nl_qp"][k])
    du, J_qp, viol, J_nl, nl_viol = _moves(qp, sol, nl, z, u_prev, R)
    den_qp, den_nl = max(abs(J_qp_star), 1e-9), max(abs(J_nl_star), 1e-9)
    sub_qp = (J_qp - J_qp_star) / den_qp
    sub_nl = (J_nl - J_nl_star) / den_nl
    accurate = np.isfinite(sub_qp) and viol <= TRUTH_VIOLATION and sub_qp <= TRUTH_SUBOPT
    if judged_on_nlp:
        accurate = np.isfinite(sub_nl) and nl_viol <= TRUTH_VIOLATION and sub_nl <= TRUTH_SUBOPT
    elif "verified" in sol.extras:  # a controller (RTI) solves its own QP: its claim is judged by its own check
        accurate = bool(sol.extras["verified"])
    fm = np.abs(du[:3] - ref["du_nl"][k][:3]) if sol.x is not None else np.full(3, np.nan)
    exact = ref["exact_status"][k] if "exact_status" in ref else SOLVED
    return {
        "case": key.case,
        "plant": key.plant,
        "method": key.method,
        "setting": key.setting,
        "cycle": k,
        **dict(zip(OUTPUT_NAMES, map(float, z))),
        **dict(zip((f"{n}_prev" for n in INPUT_NAMES), map(float, u_prev))),
        "IMEP_ref": float(R[0, 0]),
        "CA50_ref": float(R[0, 1]),
        **dict(zip((f"d{n}" for n in INPUT_NAMES), map(float, du[:3]))),
        "J_NL": J_nl,
        "J_NL_star": J_nl_star,
        "J_QP": J_qp,
        "J_QP_star": J_qp_star,
        "subopt_qp": sub_qp,
        "subopt_nl": sub_nl,
        "subopt_own_qp": float(sol.extras.get("subopt_own_qp", float("nan"))),  # a trajectory-QP method's, on its own QP
        "lin_loss": (J_nl_qp - J_nl_star) / den_nl,
        "solver_inexactness": (J_nl - J_nl_qp) / den_nl,
        "violation": viol,
        "nl_violation": nl_viol,
        **{f"first_move_err_{n}": float(e) for n, e in zip(INPUT_NAMES, fm)},
        "status": sol.status,
        "truthful": int(not (sol.status == SOLVED and not accurate)),
        "iterations": int(sol.iterations),
        "solve_us": sol.solve_time * 1e6,
        "step_us": step_us,
        "prepare_us": float(sol.extras.get("t_prepare_us", 0.0)),
        "inner_us": float(sol.extras.get("t_inner_us", float("nan"))),
        "kernel_us": kernel_us,
        "exact_status": str(exact),
    }
