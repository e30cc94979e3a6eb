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
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc import __version__, codegen
from hcci_mpc.cases import get_case
from hcci_mpc.closed_loop import ClosedLoopResult, horizon_windows, run_closed_loop
from hcci_mpc.codegen import CompilerUnavailable, compiler_status
from hcci_mpc.condense import LinearizedQP
from hcci_mpc.elm import ELM
from hcci_mpc.io import atomic_write_npz, write_json
from hcci_mpc.metrics import closed_loop_cost, closed_loop_metrics
from hcci_mpc.mpc_config import MPCConfig
from hcci_mpc.nmpc import NMPCProblem, NonlinearMPC, multistart
from hcci_mpc.plants import PLANTS, make_plant
from hcci_mpc.qp import QP, SOLVED, Solution
from hcci_mpc.signals import INPUT_NAMES, OUTPUT_NAMES, U_NOMINAL
from hcci_mpc.solvers import exact_solve

from . import methods as M
from . import realtime_methods
from .closed_loop_run import write_run
from .results import CYCLE_BUDGET_MS, assemble, group_name, summarize, write_rows
from .store import array_digest, digest, locked

TRUTH_VIOLATION = 1e-5
TRUTH_SUBOPT = 1e-4
SHIFT_US = 0.01 * CYCLE_BUDGET_MS * 1e3  # shifted geometric mean: s = 1 % of the 48 ms budget
CORE_DISTRIBUTIONS = ("numpy", "scipy", "casadi")
MULTISTART_STARTS = 8


def bench_config(case: int) -> MPCConfig:
    """The MPC problem the bench compares methods on: the paper's (linearized at the measurement, no
    disturbance estimate), so that every method and NMPC solve the same problem at the same states."""
    return get_case(case).config(disturbance="none", backoff_kappa=0.0)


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


@dataclass(frozen=True)
class GroupKey:
    """One (case, plant, method, setting) group of the long-format results."""

    case: int
    plant: str
    method: str
    setting: str


def _kernel_setup() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(12345)
    A = rng.normal(size=(9, 9))
    P = A @ A.T + 9 * np.eye(9)
    G = rng.normal(size=(51, 9))
    return P, G


def kernel(P: np.ndarray, G: np.ndarray) -> float:
    """Calibration kernel: a fixed small solve and products of the QP's size; returns microseconds."""
    t0 = time.perf_counter_ns()
    for _ in range(5):
        X = np.linalg.solve(P, G.T)
        (G @ X).sum()
    return (time.perf_counter_ns() - t0) / 1e3


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _versions(method_names: list[str]) -> dict[str, str]:
    """Python, this package and every distribution the core and the chosen methods use."""
    dists = list(CORE_DISTRIBUTIONS)
    for name in method_names:
        dists += [d for d in M.get_method(name).distributions if d not in dists]
    out = {"python": platform.python_version(), "hcci-mpc": __version__}
    for dist in dists:
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            pass
    return out


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=Path(__file__).resolve().parent,
                              timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _commit() -> str:
    """The code's commit, with ``+dirty`` when tracked files differ from it (so results of edited code never mix)."""
    commit = _git("rev-parse", "HEAD") or "unknown"
    return commit + ("+dirty" if _git("status", "--porcelain", "--untracked-files=no") else "")


def header(st: BenchSettings) -> dict[str, Any]:
    """Machine, CPU, library versions, commit, budget and shift."""
    return {
        "machine": {"platform": platform.platform(), "cpu": _cpu_name(), "cores": os.cpu_count()},
        "versions": _versions(list(st.methods) or M.all_methods()), "commit": _commit(),
        "budget_ms": st.budget_ms, "cycle_budget_ms": CYCLE_BUDGET_MS,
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


def _exact_optima(model: ELM, case: int, prob: NMPCProblem, states: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The linear MPC's QP at each state: its exact optimum, J_QP* and the J_NL of that optimum."""
    qp_at = LinearizedQP(model, bench_config(case))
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
    return {"du_qp": np.stack(du_qp), "J_qp": np.array(J_qp), "J_nl_qp": np.array(J_nl_qp),
            "exact_status": np.array(status)}


@dataclass(frozen=True)
class RunContext:
    """What every key of one run shares: the model's hash and the package versions."""

    model_sha256: str
    versions: dict[str, str]
    code: str  # the commit (the code is a setting too)


def reference_key(ctx: RunContext, case: int, plant: str, st: BenchSettings) -> dict[str, Any]:
    """Every setting the NMPC reference of a (case, plant) depends on."""
    c = get_case(case)
    return {"case": case, "plant": plant, "cycles": st.cycles, "seed": st.seed,
            "reference_sha256": array_digest(c.reference(st.cycles, st.seed)), "config": bench_config(case).to_dict(),
            "model_sha256": ctx.model_sha256, "versions": ctx.versions, "code": ctx.code}


def group_key(ctx: RunContext, key: GroupKey, settings: dict[str, Any], st: BenchSettings) -> dict[str, Any]:
    """Every setting a group's rows and summary depend on (the reference's key included)."""
    return {**reference_key(ctx, key.case, key.plant, st), "method": key.method, "setting": key.setting,
            "settings": settings, "budget_ms": st.budget_ms, "closed_loop": st.closed_loop}


def reference_path(out: Path, ctx: RunContext, case: int, plant: str, st: BenchSettings) -> Path:
    return out / "reference" / f"case{case}-{plant}-{digest(reference_key(ctx, case, plant, st))}.npz"


def _truth(res: ClosedLoopResult) -> np.ndarray:
    assert res.z_true is not None  # run_closed_loop records the plant's truth
    return res.z_true


def reference(model: ELM, case: int, plant: str, st: BenchSettings, path: Path) -> dict[str, np.ndarray]:
    """The NMPC reference closed loop, its states and optima (cached at ``path``, keyed, for resume)."""
    if path.exists():
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    cfg = bench_config(case)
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
        **states, "du_nl": du_nl, "J_nl": J_nl, **_exact_optima(model, case, prob, states),
        "z_cl": res.z, "u_cl": res.u, "ref": ref, "z_true_cl": _truth(res),
        "cl_cost": np.array(closed_loop_cost(res.z, res.u, ref, cfg)),
        "cl_step_us": res.times_us(),
        "cl_fallbacks": np.array(res.counters["fallback_soft"] + res.counters["fallback_hold"]),
        "cl_rejected": np.array(res.counters["rejected"]), "cl_overruns": np.array(res.counters["overruns"]),
    }
    atomic_write_npz(path, data)
    return data


def multistart_sample(model: ELM, case: int, plant: str, ref: dict[str, np.ndarray], st: BenchSettings,
                      path: Path) -> dict[str, Any]:
    """On a sample of the reference states, multistart IPOPT: did any start beat the reference optimum?"""
    if path.exists():
        doc: dict[str, Any] = json.loads(path.read_text())
        return doc
    prob = NMPCProblem(model, bench_config(case))
    K = ref["z"].shape[0]
    idx = np.unique(np.linspace(0, K - 1, 4 if st.quick else 12).astype(int))
    n_better, gains = 0, []
    for k in idx:
        ms = multistart(prob, ref["z"][k], ref["u_prev"][k], ref["R"][k], n_starts=MULTISTART_STARTS, seed=int(k))
        J_ref = float(ref["J_nl"][k])
        gain = (J_ref - ms["best_objective"]) / max(abs(J_ref), 1e-9)
        gains.append(gain)
        n_better += int(gain > 1e-8)
    doc = {"case": case, "plant": plant, "sampled_cycles": [int(k) for k in idx], "starts_per_cycle": MULTISTART_STARTS,
           "cycles_with_a_better_start": n_better, "max_relative_gain": float(max(gains))}
    write_json(path, doc)
    return doc


def run_group(model: ELM, key: GroupKey, settings: dict[str, Any], ref: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """Per-cycle rows of one method x setting on the reference states (a warm-up pass, then the timed pass)."""
    cfg = bench_config(key.case)
    method = M.get_method(key.method)
    nl = NMPCProblem(model, cfg)
    solver = method.state_solver(model, cfg, settings)
    Pk, Gk = _kernel_setup()
    K = ref["z"].shape[0]
    rows = []
    for timed in (False, True):
        solver.reset()
        gc.disable()
        try:
            for k in range(K if timed else min(K, 5)):
                qp, sol, step_us = solver.solve_at(ref["z"][k], ref["u_prev"][k], ref["R"][k])
                kern = kernel(Pk, Gk)
                if timed:
                    rows.append(cycle_row(key, k, ref, qp, sol, nl, step_us, kern, method.capabilities.judged_on == "nlp"))
        finally:
            gc.enable()
    return rows


def _moves(qp: QP, sol: Solution, nl: NMPCProblem, z: np.ndarray, u_prev: np.ndarray,
           R: np.ndarray) -> tuple[np.ndarray, float, float, float, float]:
    """(du padded to the QP's size, J_QP, QP violation, J_NL, NL violation) of a solution's moves."""
    du = np.zeros(qp.n)
    if sol.x is None:
        return du, float("nan"), float("nan"), float("nan"), float("nan")
    du[: qp.n_du] = sol.x[: qp.n_du]
    J_nl = nl.objective(du[: qp.n_du], z, u_prev, R)
    return du, qp.objective(du) - qp.const, qp.primal_residual(du), J_nl, nl.violation(du[: qp.n_du], z, u_prev, R)


def cycle_row(key: GroupKey, k: int, ref: dict[str, np.ndarray], qp: QP, sol: Solution, nl: NMPCProblem,
              step_us: float, kernel_us: float, judged_on_nlp: bool = False) -> dict[str, Any]:
    """One long-format row: a method's solution at reference state k, scored (bench_metrics definitions)."""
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
        "case": key.case, "plant": key.plant, "method": key.method, "setting": key.setting, "cycle": k,
        **dict(zip(OUTPUT_NAMES, map(float, z))),
        **dict(zip((f"{n}_prev" for n in INPUT_NAMES), map(float, u_prev))),
        "IMEP_ref": float(R[0, 0]), "CA50_ref": float(R[0, 1]),
        **dict(zip((f"d{n}" for n in INPUT_NAMES), map(float, du[:3]))),
        "J_NL": J_nl, "J_NL_star": J_nl_star, "J_QP": J_qp, "J_QP_star": J_qp_star,
        "subopt_qp": sub_qp, "subopt_nl": sub_nl,
        "lin_loss": (J_nl_qp - J_nl_star) / den_nl, "solver_inexactness": (J_nl - J_nl_qp) / den_nl,
        "violation": viol, "nl_violation": nl_viol,
        **{f"first_move_err_{n}": float(e) for n, e in zip(INPUT_NAMES, fm)},
        "status": sol.status, "truthful": int(not (sol.status == SOLVED and not accurate)),
        "iterations": int(sol.iterations), "solve_us": sol.solve_time * 1e6, "step_us": step_us,
        "prepare_us": float(sol.extras.get("t_prepare_us", 0.0)), "kernel_us": kernel_us,
        "exact_status": str(exact),
    }


def own_closed_loop(model: ELM, key: GroupKey, ref: dict[str, np.ndarray], st: BenchSettings,
                    out: Path, name: str) -> dict[str, Any]:
    """The method's own closed loop (default setting) on the same noise sequence, scored against NMPC's."""
    case = get_case(key.case)
    cfg = bench_config(key.case)
    if key.method == M.NMPC:  # NMPC's own loop is the reference loop
        z, u, r = ref["z_cl"], ref["u_cl"], ref["ref"]
        z_true = ref["z_true_cl"] if "z_true_cl" in ref else None
        fallbacks = int(ref["cl_fallbacks"]) if "cl_fallbacks" in ref else 0
        counters = {k: int(ref[f"cl_{k}"]) for k in ("rejected", "overruns") if f"cl_{k}" in ref}
    else:
        ctrl = M.get_method(key.method).controller(model, cfg)
        res = run_closed_loop(make_plant(key.plant, model, cfg, st.seed), ctrl, ref["ref"])
        z, u, r, z_true = res.z, res.u, res.reference, res.z_true
        fallbacks = res.counters["fallback_soft"] + res.counters["fallback_hold"]
        counters = {k: res.counters[k] for k in ("rejected", "overruns")}
        write_run(out / "closed_loop", name, res, {"case": key.case, "plant": key.plant, "method": key.method})
    m = closed_loop_metrics(z, u, r, cfg, stepwise=case.stepwise, z_true=z_true)
    J, J_ref = m["closed_loop_cost"], float(ref["cl_cost"])
    keep = ("rmse_imep", "rmse_ca50", "closed_loop_cost", "steps", "steps_settled", "rmax_excursions",
            "rmax_excursions_true", "rmax_window_share", "rmax_window_share_true")
    return {**{k: m[k] for k in keep}, "closed_loop_loss_vs_nmpc": (J - J_ref) / J_ref, "fallbacks": int(fallbacks),
            **counters}


def plant_info(model: ELM, names: list[str]) -> dict[str, dict[str, Any]]:
    """Each plant's description and its noise-free outputs at the nominal input (FM 22, EVC -110, SOI 320)."""
    out = {}
    for name in names:
        spec = PLANTS.get(name)
        z = spec.nominal(model) if spec.nominal is not None else None
        out[name] = {"description": spec.description,
                     "nominal_outputs": None if z is None else dict(zip(OUTPUT_NAMES, map(float, z)))}
    return out


def plan(st: BenchSettings) -> list[tuple[GroupKey, dict[str, Any]]]:
    """Every (group, solver settings) the settings ask for, in run order."""
    out = []
    for case in st.cases:
        for plant in st.plants:
            for name in list(st.methods) or M.all_methods(quick=st.quick):
                lad = M.get_method(name).ladder.settings(st.quick) if st.ladder else {"default": {}}
                out += [(GroupKey(case, plant, name, setting), settings) for setting, settings in lad.items()]
    return out


def _run_group_files(model: ELM, ctx: RunContext, key: GroupKey, settings: dict[str, Any], st: BenchSettings,
                     out: Path, refs: dict[Path, dict[str, np.ndarray]], bar: Progress) -> Path:
    """The group's summary file, computed unless a file of the same key exists (resume)."""
    gkey = group_key(ctx, key, settings, st)
    name = f"{group_name(key.case, key.plant, key.method, key.setting)}-{digest(gkey)}"
    gpath = out / "groups" / f"{name}.json"
    if gpath.exists():  # finished in an earlier run with exactly these settings
        return gpath
    rpath = reference_path(out, ctx, key.case, key.plant, st)
    if rpath not in refs:
        bar.show(f"case{key.case}-{key.plant} NMPC reference closed loop")
        refs[rpath] = reference(model, key.case, key.plant, st, rpath)
        bar.show(f"case{key.case}-{key.plant} NMPC multistart check")
        multistart_sample(model, key.case, key.plant, refs[rpath], st, rpath.with_suffix(".multistart.json"))
    rows = [{**r, "key_hash": digest(gkey)} for r in run_group(model, key, settings, refs[rpath])]
    write_rows(out / "rows" / f"{name}.csv", rows)
    summary = summarize(rows, st.budget_ms)
    summary["settings"] = settings
    summary["capabilities"] = M.get_method(key.method).capabilities.to_dict()  # what the check and report read
    files = {"rows": f"rows/{name}.csv", "reference": str(rpath.relative_to(out))}
    if key.setting == "default" and st.closed_loop:
        summary.update(own_closed_loop(model, key, refs[rpath], st, out, name))
        if key.method != M.NMPC:
            files["closed_loop"] = f"closed_loop/{name}.csv"
    summary.update({"key": gkey, "key_hash": digest(gkey), "files": files})
    write_json(gpath, summary)
    return gpath


def run_bench(model: ELM, out: Path, st: BenchSettings, quiet: bool = False) -> dict[str, Any]:
    """Run (or resume) the bench into ``out``; returns the assembled summary of exactly these settings."""
    out = Path(out)
    with locked(out):
        (out / "rows").mkdir(parents=True, exist_ok=True)
        (out / "groups").mkdir(parents=True, exist_ok=True)
        hdr = header(st)
        ctx = RunContext(digest(model.to_dict()), hdr["versions"], hdr["commit"])
        todo = plan(st)
        bar = Progress(len(todo), quiet)
        bar.show("generating and compiling C (in parallel, before any timing)")
        ahead = compile_ahead(model, sorted({(k.method, k.case) for k, _ in todo}))
        refs: dict[Path, dict[str, np.ndarray]] = {}
        groups = []
        for key, settings in todo:
            bar.show(f"case{key.case}-{key.plant} {key.method} {key.setting}")
            groups.append(_run_group_files(model, ctx, key, settings, st, out, refs, bar))
            bar.tick()
        bar.show("done")
        bar.close()
        multistarts = sorted({reference_path(out, ctx, k.case, k.plant, st).with_suffix(".multistart.json")
                              for k, _ in todo})
        hdr["multistart"] = [json.loads(p.read_text()) for p in multistarts if p.exists()]
        hdr["plant_info"] = plant_info(model, sorted({k.plant for k, _ in todo}))
        hdr["compiled"] = compiled_info(ahead)
        return assemble(out, hdr, groups)


def compile_ahead(model: ELM, method_cases: list[tuple[str, int]]) -> dict[str, Any] | None:
    """Compile every generated library the planned (method, case) pairs need, in parallel, before any timing."""
    specs: dict[str, M.Spec] = {}
    for method, case in method_cases:
        libs = M.get_method(method).libraries
        for spec in [] if libs is None else libs(model, bench_config(case)):
            specs.setdefault(spec[0], spec)
    if not specs:
        return None
    try:
        return codegen.compile_ahead(list(specs.values()))
    except CompilerUnavailable as exc:
        return {"error": str(exc)}


def compiled_info(ahead: dict[str, Any] | None) -> dict[str, Any]:
    """The compiler (or why the compiled methods ran their numpy twins), the compile-ahead step (libraries
    compiled in parallel before the timed runs, wall time [s]) and the libraries this run loaded: static work
    memory [bytes], instruction counts, library size."""
    status = compiler_status()
    if not status["available"]:
        status["note"] = "no C compiler: the methods that need one ran their numpy twins"
    return {**status, "compile_ahead": ahead, "libraries": realtime_methods.built_libraries()}
