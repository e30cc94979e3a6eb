"""``hcci-mpc bench``: every method on one common set of closed-loop states, then in closed loop.

For each (case, plant):

1. Reference closed loop with NMPC (IPOPT, tol 1e-10) on the seeded plant: the visited states
   z(k), u(k-1), R(k) and the NMPC optimum dU*_NL, J_NL* at each (NMPC solved once per state).
2. At each state, the linear MPC's QP (same linearization as the controller) and its exact
   optimum dU*_QP (DAQP, cross-checked), J_QP*.
3. Every method x setting solves the same states in order (warm-started from its own previous,
   shifted solution, as in the loop): QP suboptimality and violation, J_NL of its moves,
   nonlinear suboptimality split into linearization loss and solver inexactness, first-move error
   against NMPC, status and whether it was truthful, iterations, solver time, whole-step time
   (linearize + build + solve) and a calibration kernel timed in the same loop.
4. Every method at its default setting runs its own closed loop on the same noise sequence.

Timing: perf_counter_ns, a warm-up pass, garbage collector off in the timed loops, BLAS threads
set to 1 by the CLI. Truthful: a cycle is untruthful when the solver says ``solved`` but its
violation exceeds 1e-5 (constraint units) or its QP suboptimality exceeds 1e-4; reporting a
failure is never untruthful.
"""

from __future__ import annotations

import gc
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hcci_mpc import solvers
from hcci_mpc.solvers.base import SOLVED, WarmStart

from hcci_mpc import __version__
from hcci_mpc.closed_loop import ClosedLoopResult, ELMPlant, EnginePlant, run_closed_loop
from hcci_mpc.condense import QPBuilder
from hcci_mpc.elm import ELM
from hcci_mpc.mpc import LinearMPC
from hcci_mpc.mpc_config import MPCConfig
from hcci_mpc.nmpc import NMPCProblem, NonlinearMPC, multistart
from hcci_mpc.signals import U_NOMINAL

from . import methods as M
from .closed_loop_run import settle_cycles
from .qp_set import exact_solve
from .results import CYCLE_BUDGET_MS, assemble, group_name, summarize, write_json, write_rows
from .scenarios import case_reference, step_starts

TRUTH_VIOLATION = 1e-5
TRUTH_SUBOPT = 1e-4
SHIFT_US = 0.01 * CYCLE_BUDGET_MS * 1e3  # shifted geometric mean: s = 1 % of the 48 ms budget


@dataclass
class BenchSettings:
    cases: tuple[int, ...] = (1, 2, 3)
    plants: tuple[str, ...] = ("elm", "engine")
    methods: tuple[str, ...] = ()
    quick: bool = False
    seed: int = 0
    budget_ms: float = 1.0
    n_cycles: int | None = None  # default: 180 quick (3 reference steps), 600 full (10 steps)
    closed_loop: bool = True
    ladder: bool = True

    @property
    def cycles(self) -> int:
        return self.n_cycles or (180 if self.quick else 600)


def _kernel_setup():
    rng = np.random.default_rng(12345)
    A = rng.normal(size=(9, 9))
    P = A @ A.T + 9 * np.eye(9)
    G = rng.normal(size=(51, 9))
    return P, G


def kernel(P, G) -> float:
    """Calibration kernel: a fixed small solve and products of the QP's size; returns microseconds."""
    t0 = time.perf_counter_ns()
    for _ in range(5):
        X = np.linalg.solve(P, G.T)
        (G @ X).sum()
    return (time.perf_counter_ns() - t0) / 1e3


def header(st: BenchSettings, out: Path) -> dict:
    """Machine, CPU, library versions, commit, budget and shift."""
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {"python": platform.python_version(), "hcci-mpc": __version__}
    from importlib.metadata import PackageNotFoundError, version

    for dist in ("numpy", "casadi", "qpsolvers", "osqp", "clarabel", "proxsuite", "daqp", "quadprog", "piqp", "scipy"):
        try:
            versions[dist] = version(dist)
        except PackageNotFoundError:
            pass
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    return {
        "machine": {"platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count()},
        "versions": versions, "commit": commit, "budget_ms": st.budget_ms, "cycle_budget_ms": CYCLE_BUDGET_MS,
        "shift_us": SHIFT_US, "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
        "quick": st.quick, "seed": st.seed, "cases": list(st.cases), "plants": list(st.plants),
        "cycles": st.cycles, "truthful": {"violation": TRUTH_VIOLATION, "subopt_qp": TRUTH_SUBOPT},
    }


class Progress:
    """One-line progress bar on stderr: what runs, how many are done and left."""

    def __init__(self, total: int, quiet: bool = False) -> None:
        self.total, self.done, self.t0, self.quiet = total, 0, time.perf_counter(), quiet

    def show(self, what: str) -> None:
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        bar = "#" * int(30 * self.done / max(1, self.total))
        print(f"\r[{bar:30s}] {self.done}/{self.total} {el:6.0f} s  {what[:60]:60s}", end="", file=sys.stderr, flush=True)

    def tick(self) -> None:
        self.done += 1

    def close(self) -> None:
        if not self.quiet:
            print(file=sys.stderr)


def _plant(name: str, model: ELM, seed: int):
    return ELMPlant(model, seed=seed) if name == "elm" else EnginePlant(seed=seed)


def reference(model: ELM, case: int, plant: str, st: BenchSettings, out: Path) -> dict:
    """The NMPC reference closed loop, its states and optima (cached in DIR/reference for resume)."""
    path = out / "reference" / f"case{case}-{plant}.npz"
    if path.exists():
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    cfg = MPCConfig.paper(case)
    ref = case_reference(case, st.cycles, st.seed)
    ctrl = NonlinearMPC(model, cfg)
    res = run_closed_loop(_plant(plant, model, st.seed), ctrl, ref)
    K, Ny = st.cycles, cfg.n_y
    padded = np.vstack([ref, np.repeat(ref[-1:], Ny, axis=0)])
    R = np.stack([padded[k + 1 : k + 1 + Ny] for k in range(K)])
    u_prev = np.vstack([U_NOMINAL, res.u[:-1]])
    prob = ctrl.problem
    # NMPC's optimal moves (the soft re-solve where the hard NLP failed; zero moves where it held its input)
    du_nl = np.stack([i["du_full"] if i["du_full"] is not None and i["fallback"] != "hold" else np.zeros(prob.n_du)
                      for i in res.infos])
    J_nl = np.array([prob.objective(du_nl[k], res.z[k], u_prev[k], R[k]) for k in range(K)])
    builder = QPBuilder(cfg, model.n_outputs_)
    du_qp, J_qp, J_nl_qp = [], [], []
    for k in range(K):
        f0, A, B = model.linearize(res.z[k], u_prev[k])
        qp = builder.build(A, B, f0 - A @ res.z[k] - B @ u_prev[k], res.z[k], u_prev[k], R[k])
        x, _ = exact_solve(qp)
        du_qp.append(x)
        J_qp.append(qp.objective(x) - qp.const)
        J_nl_qp.append(prob.objective(x[: prob.n_du], res.z[k], u_prev[k], R[k]))
    data = {
        "z": res.z[:K], "u_prev": u_prev, "R": R, "du_nl": du_nl, "J_nl": J_nl, "du_qp": np.stack(du_qp),
        "J_qp": np.array(J_qp), "J_nl_qp": np.array(J_nl_qp), "z_cl": res.z, "u_cl": res.u, "ref": ref,
        "cl_cost": np.array(closed_loop_cost(res.z, res.u, ref, cfg)),
        "cl_step_us": res.times_us(),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    import io

    from hcci_mpc.experiments import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, **data)
    atomic_write_bytes(path, buf.getvalue())
    return data


def multistart_sample(model: ELM, case: int, plant: str, ref: dict, st: BenchSettings, out: Path) -> dict:
    """On a sample of the reference states, multistart IPOPT: did any start beat the reference optimum?"""
    path = out / "reference" / f"case{case}-{plant}-multistart.json"
    if path.exists():
        import json

        return json.loads(path.read_text())
    prob = NMPCProblem(model, MPCConfig.paper(case))
    K = ref["z"].shape[0]
    idx = np.unique(np.linspace(0, K - 1, 4 if st.quick else 12).astype(int))
    n_better, gains = 0, []
    for k in idx:
        ms = multistart(prob, ref["z"][k], ref["u_prev"][k], ref["R"][k], n_starts=8, seed=int(k))
        J_ref = float(ref["J_nl"][k])
        gain = (J_ref - ms["best_objective"]) / max(abs(J_ref), 1e-9)
        gains.append(gain)
        n_better += int(gain > 1e-8)
    doc = {"case": case, "plant": plant, "sampled_cycles": [int(k) for k in idx], "starts_per_cycle": 8,
           "cycles_with_a_better_start": n_better, "max_relative_gain": float(max(gains))}
    write_json(path, doc)
    return doc


def closed_loop_cost(z, u, ref, cfg: MPCConfig) -> float:
    """Sum over the run of ||y(k+1) - r(k+1)||^2_Q1 + ||du(k)||^2_Q2 (measured outputs)."""
    q1, q2 = np.asarray(cfg.q1), np.asarray(cfg.q2)
    e = z[1:, list(cfg.tracked)] - ref[1:]
    du = np.diff(np.vstack([[22.0, -110.0, 320.0], u]), axis=0)
    return float(np.sum(e**2 * q1) + np.sum(du**2 * q2))


def run_group(model: ELM, case: int, plant: str, method: str, setting: str, settings: dict,
              ref: dict, st: BenchSettings) -> list[dict]:
    """Per-cycle rows of one method x setting on the reference states."""
    cfg = MPCConfig.paper(case)
    K = ref["z"].shape[0]
    builder = QPBuilder(cfg, model.n_outputs_)
    nl = NMPCProblem(model, cfg) if method != M.NMPC else NMPCProblem(model, cfg, **settings)
    Pk, Gk = _kernel_setup()
    if method == M.NMPC:
        prob = nl
        solve = lambda z, u, R, qp, warm: prob.solve(z, u, R, warm)  # noqa: E731
    else:
        session_factory = lambda: solvers.get(method).session(**settings)  # noqa: E731
    rows = []
    for timed in (False, True):  # warm-up pass, then the timed pass
        if method != M.NMPC:
            session = session_factory()
            solve = lambda z, u, R, qp, warm, s=session: s.solve(qp, warm)  # noqa: E731
        warm = None
        n = min(K, 5) if not timed else K
        gc.disable()
        try:
            for k in range(n):
                z, u_prev, R = ref["z"][k], ref["u_prev"][k], ref["R"][k]
                t0 = time.perf_counter_ns()
                f0, A, B = model.linearize(z, u_prev)
                qp = builder.build(A, B, f0 - A @ z - B @ u_prev, z, u_prev, R)
                t1 = time.perf_counter_ns()
                sol = solve(z, u_prev, R, qp, warm)
                t2 = time.perf_counter_ns()
                kern = kernel(Pk, Gk)
                if method == M.NMPC:  # NMPC needs no linearization: its step is the NLP solve
                    warm = WarmStart(prob.shift(sol.x), sol.y) if sol.x is not None else None
                    step_us = (t2 - t1) / 1e3
                else:
                    warm = (WarmStart(qp.shift_primal(sol.x), None if sol.y is None else qp.shift_duals(sol.y))
                            if sol.x is not None else None)
                    step_us = (t2 - t0) / 1e3
                if not timed:
                    continue
                rows.append(_row(case, plant, method, setting, k, z, u_prev, R, qp, sol, ref, nl, step_us, kern))
        finally:
            gc.enable()
    return rows


def _row(case, plant, method, setting, k, z, u_prev, R, qp, sol, ref, nl, step_us, kern) -> dict:
    n_du = qp.n_du
    J_qp_star, J_nl_star, J_nl_qp = float(ref["J_qp"][k]), float(ref["J_nl"][k]), float(ref["J_nl_qp"][k])
    du_star_nl = ref["du_nl"][k]
    if sol.x is not None:
        du = np.zeros(qp.n)
        du[:n_du] = sol.x[:n_du]
        J_qp = qp.objective(du) - qp.const
        viol = qp.primal_residual(du)
        J_nl = nl.objective(du[:n_du], z, u_prev, R)
        nl_viol = nl.violation(du[:n_du], z, u_prev, R)
    else:
        du = np.zeros(qp.n)
        J_qp = J_nl = viol = nl_viol = float("nan")
    den_qp, den_nl = max(abs(J_qp_star), 1e-9), max(abs(J_nl_star), 1e-9)
    sub_qp = (J_qp - J_qp_star) / den_qp
    sub_nl = (J_nl - J_nl_star) / den_nl
    accurate = np.isfinite(sub_qp) and viol <= TRUTH_VIOLATION and sub_qp <= TRUTH_SUBOPT
    if method == M.NMPC:  # NMPC's own accuracy is judged on the nonlinear problem
        accurate = np.isfinite(sub_nl) and nl_viol <= TRUTH_VIOLATION and sub_nl <= TRUTH_SUBOPT
    fm = np.abs(du[:3] - du_star_nl[:3]) if sol.x is not None else np.full(3, np.nan)
    return {
        "case": case, "plant": plant, "method": method, "setting": setting, "cycle": k,
        **dict(zip(("IMEP", "CA50", "Pmax", "Rmax", "torque", "lambda"), map(float, z))),
        **dict(zip(("FM_prev", "EVC_prev", "SOI_prev"), map(float, u_prev))),
        "IMEP_ref": float(R[0, 0]), "CA50_ref": float(R[0, 1]),
        **dict(zip(("dFM", "dEVC", "dSOI"), map(float, du[:3]))),
        "J_NL": J_nl, "J_NL_star": J_nl_star, "J_QP": J_qp, "J_QP_star": J_qp_star,
        "subopt_qp": sub_qp, "subopt_nl": sub_nl,
        "lin_loss": (J_nl_qp - J_nl_star) / den_nl, "solver_inexactness": (J_nl - J_nl_qp) / den_nl,
        "violation": viol, "nl_violation": nl_viol,
        "first_move_err_FM": float(fm[0]), "first_move_err_EVC": float(fm[1]), "first_move_err_SOI": float(fm[2]),
        "status": sol.status, "truthful": int(not (sol.status == SOLVED and not accurate)),
        "iterations": int(sol.iterations), "solve_us": sol.solve_time * 1e6, "step_us": step_us, "kernel_us": kern,
    }


def closed_loop_metrics(model: ELM, case: int, plant: str, method: str, ref: dict, st: BenchSettings,
                        out: Path) -> dict:
    """The method's own closed loop (default setting) on the same noise sequence."""
    cfg = MPCConfig.paper(case)
    if method == M.NMPC:
        z, u, r = ref["z_cl"], ref["u_cl"], ref["ref"]
        counters = {"fallback_soft": 0, "fallback_hold": 0}
    else:
        res = run_closed_loop(_plant(plant, model, st.seed), LinearMPC(model, cfg, solver=method), ref["ref"])
        z, u, r, counters = res.z, res.u, res.reference, res.counters
        from .closed_loop_run import write_run

        write_run(out / "closed_loop", f"case{case}-{plant}-{method}", res, {"case": case, "plant": plant, "method": method})
    J = closed_loop_cost(z, u, r, cfg)
    J_ref = float(ref["cl_cost"])
    e = z[1:, :2] - r[1:]

    view = ClosedLoopResult(z, u, r)
    starts = step_starts(r) if case in (1, 2) else []
    settled = [settle_cycles(view, int(s)) for s in starts]
    return {
        "rmse_imep": float(np.sqrt(np.mean(e[:, 0] ** 2))), "rmse_ca50": float(np.sqrt(np.mean(e[:, 1] ** 2))),
        "closed_loop_cost": J, "closed_loop_loss_vs_nmpc": (J - J_ref) / J_ref,
        "steps": len(starts), "steps_settled": sum(s is not None for s in settled),
        "rmax_excursions": int(np.sum(z[1:, 3] > 3.5)),
        "fallbacks": int(counters.get("fallback_soft", 0) + counters.get("fallback_hold", 0)),
    }


def run_bench(model: ELM, out: Path, st: BenchSettings, quiet: bool = False) -> dict:
    """Run (or resume) the bench into ``out``; returns the assembled summary."""
    out = Path(out)
    (out / "rows").mkdir(parents=True, exist_ok=True)
    (out / "groups").mkdir(parents=True, exist_ok=True)
    hdr = header(st, out)
    methods = list(st.methods) or M.all_methods()
    plan = []
    for case in st.cases:
        for plant in st.plants:
            for method in methods:
                lad = M.ladder(method, st.quick) if st.ladder else {"default": {}}
                for setting, settings in lad.items():
                    plan.append((case, plant, method, setting, settings))
    bar = Progress(len(plan), quiet)
    refs: dict = {}
    for case, plant, method, setting, settings in plan:
        name = group_name(case, plant, method, setting)
        gpath = out / "groups" / f"{name}.json"
        bar.show(f"case{case}-{plant} {method} {setting}")
        if gpath.exists():  # finished in an earlier (interrupted) run
            bar.tick()
            continue
        if (case, plant) not in refs:
            bar.show(f"case{case}-{plant} NMPC reference closed loop")
            refs[(case, plant)] = reference(model, case, plant, st, out)
            bar.show(f"case{case}-{plant} NMPC multistart check")
            hdr.setdefault("multistart", []).append(multistart_sample(model, case, plant, refs[(case, plant)], st, out))
        ref = refs[(case, plant)]
        rows = run_group(model, case, plant, method, setting, settings, ref, st)
        write_rows(out / "rows" / f"{name}.csv", rows)
        summary = summarize(rows, st.budget_ms)
        summary["settings"] = settings
        if setting == "default" and st.closed_loop:
            summary.update(closed_loop_metrics(model, case, plant, method, ref, st, out))
        write_json(gpath, summary)
        bar.tick()
    bar.show("done")
    bar.close()
    hdr["multistart"] = [json.loads(p.read_text()) for p in sorted((out / "reference").glob("*-multistart.json"))]
    return assemble(out, hdr)
