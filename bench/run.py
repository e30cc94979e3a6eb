"""``hcci-mpc bench``: every method on one common set of closed-loop states, then in closed loop.

For each (case, plant):

1. Reference closed loop with NMPC (IPOPT, tol 1e-10) on the seeded plant: the visited states
   z(k), u(k-1), R(k) and the NMPC optimum dU*_NL, J_NL* at each (NMPC solved once per state).
2. At each state, the linear MPC's QP (same linearization as the controller) and its exact
   optimum dU*_QP (DAQP, cross-checked), J_QP*.
3. Every method x setting solves the same states in order (warm-started from its own previous,
   shifted solution, as in the loop): QP suboptimality and violation, J_NL of its moves,
   nonlinear suboptimality split into linearization loss and solver inexactness, first-move error
   against NMPC, status and whether it was truthful, iterations, the per-state step time (with the
   metrics and a calibration kernel between the steps) and the kernel's time.
4. The clean timing pass: every method's own loop over the same states with nothing between the steps,
   three repeats interleaved across the (case, plant)'s methods, the least disturbed repeat kept
   (``clean_us``, the report's headline timing; a method above 0.5 ms per state is timed once).
5. Every method at its default setting runs its own closed loop on the same noise sequence.

Timing: perf_counter_ns, a warm-up pass, garbage collector off in the timed loops, BLAS threads
set to 1 by the CLI. Truthful: a cycle is untruthful when the solver says ``solved`` but its
violation exceeds 1e-5 (constraint units) or its QP suboptimality exceeds 1e-4; reporting a
failure is never untruthful. Resume: a finished group is reused; an interrupted (case, plant) block's
unfinished groups are computed again (their clean passes are interleaved with each other).
"""

from __future__ import annotations

import gc
import itertools
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.control.nmpc import NMPCProblem
from hcci_mpc.io import write_json
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.closed_loop import run_closed_loop
from hcci_mpc.sim.metrics import bench_keys, closed_loop_metrics
from hcci_mpc.sim.plants import make_plant

from . import methods as M
from .c_step_figures import c_step_figures
from .closed_loop_run import write_run
from .environment import c_unavailable, compile_ahead, compiled_info, header, kernel, kernel_setup, plant_info, without_c_only
from .progress import Progress
from .reference import REFERENCE_KEYS, multistart_sample, reference, reference_key, reference_path
from .results import SUMMARY_ROW_KEYS, assemble, group_name, summarize, time_stats, write_rows
from .scoring import cycle_row
from .settings import BenchSettings, GroupKey, RunContext, bench_config
from .store import claim, digest, load_csv, load_json, load_npz, load_table, locked, reuse


def group_key(ctx: RunContext, key: GroupKey, settings: dict[str, Any], st: BenchSettings) -> dict[str, Any]:
    """Every setting a group's rows and summary depend on (the reference's key included)."""
    return {
        **reference_key(ctx, key.case, key.plant, st),
        "method": key.method,
        "setting": key.setting,
        "settings": settings,
        "budget_ms": st.budget_ms,
        "closed_loop": st.closed_loop,
    }


CLEAN_REPEATS = 3  # repeats of the clean timing pass, interleaved across the methods of a (case, plant)
CLEAN_SLOW_US = 500.0  # a method slower than this per state [us] is timed clean once (a cache refill is small beside it)


def clean_once(solver: Any, ref: dict[str, np.ndarray]) -> np.ndarray:
    """The step [us] at every state with nothing between the steps (no metrics, no cache-evicting kernel): the
    method's own loop over the states from a reset, gc off."""
    K = ref["z"].shape[0]
    solver.reset()
    t = np.empty(K)
    gc.disable()
    try:
        for k in range(K):
            t[k] = M.time_at(solver, ref["z"][k], ref["u_prev"][k], ref["R"][k])
    finally:
        gc.enable()
    return t


@dataclass
class Pending:
    """A group whose accuracy pass is done and whose clean timing repeats are being taken."""

    key: GroupKey
    settings: dict[str, Any]
    solver: Any
    rows: list[dict[str, Any]]
    ran_as: str
    runs: list[np.ndarray] = field(default_factory=list)

    def wants_repeat(self) -> bool:
        return not self.runs or (len(self.runs) < CLEAN_REPEATS and float(np.median(self.runs[0])) <= CLEAN_SLOW_US)

    def clean_rows(self) -> list[dict[str, Any]]:
        """The rows with the least disturbed repeat's step (the lowest median) as ``clean_us``."""
        best = min(self.runs, key=lambda t: float(np.median(t)))
        return [{**row, "clean_us": float(t)} for row, t in zip(self.rows, best)]


def interleaved_clean(pending: list[Pending], ref: dict[str, np.ndarray]) -> None:
    """The clean timing pass of every pending group, repeats interleaved (A B C, A B C, ...: a slow stretch of the
    machine falls on every method, not on one), after all their accuracy passes."""
    for _ in range(CLEAN_REPEATS):
        for p in pending:
            if p.wants_repeat():
                p.runs.append(clean_once(p.solver, ref))


def accuracy_pass(
    model: ELM,
    key: GroupKey,
    settings: dict[str, Any],
    ref: dict[str, np.ndarray],
    nl: NMPCProblem | None = None,
    cfg: MPCConfig | None = None,
) -> Pending:
    """Per-cycle rows of one method x setting on the reference states (a warm-up pass, then the accuracy pass with
    the metrics and the kernel between the steps: its step times are the per-state ones), and what executed it
    (``StateSolver.ran_as``: numpy, generated C, or a numpy twin and why); the clean timing follows apart."""
    cfg = cfg or bench_config(key.case)
    method = M.get_method(key.method)
    nl = nl or NMPCProblem(model, cfg)  # J_NL of the moves (one per block: building IPOPT costs some 50 ms)
    solver = method.state_solver(model, cfg, settings)
    Pk, Gk = kernel_setup()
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
    return Pending(key, settings, solver, rows, solver.ran_as)


def own_closed_loop(model: ELM, key: GroupKey, ref: dict[str, np.ndarray], st: BenchSettings, out: Path, name: str) -> dict[str, Any]:
    """The method's own closed loop (default setting) on the same noise sequence, scored against NMPC's."""
    case = get_case(key.case)
    cfg = st.config(key.case)
    if key.method == M.NMPC:  # NMPC's own loop is the reference loop
        z, u, r = ref["z_cl"], ref["u_cl"], ref["ref"]
        z_true = ref.get("z_true_cl")
        fallbacks = int(ref["cl_fallbacks"]) if "cl_fallbacks" in ref else 0
        counters: dict[str, Any] = {k: int(ref[f"cl_{k}"]) for k in ("rejected", "overruns") if f"cl_{k}" in ref}
    else:
        ctrl = M.get_method(key.method).controller(model, cfg)
        res = run_closed_loop(make_plant(key.plant, model, cfg, st.seed), ctrl, ref["ref"])
        z, u, r, z_true = res.z, res.u, res.reference, res.z_true
        fallbacks = res.counters["fallback_soft"] + res.counters["fallback_hold"]
        counters = {k: res.counters[k] for k in ("rejected", "overruns")}
        counters["own_loop_us"] = time_stats(own_loop_times(res.infos, M.get_method(key.method).capabilities.timing))
        write_run(out / "closed_loop", name, res, {"case": key.case, "plant": key.plant, "method": key.method})
    m = closed_loop_metrics(z, u, r, cfg, stepwise=case.stepwise, z_true=z_true)
    J, J_ref = m["closed_loop_cost"], float(ref["cl_cost"])
    return {**{k: m.get(k) for k in bench_keys()}, "closed_loop_loss_vs_nmpc": (J - J_ref) / J_ref, "fallbacks": int(fallbacks), **counters}


def own_loop_times(infos: list[dict[str, Any]], timing: str) -> np.ndarray:
    """The method's step [us] in its own closed loop (the plant between steps), over what the clean pass times: a QP
    solver's linearization, build and solve; a controller's whole step (or its feedback phase)."""
    if timing == "solve":
        return np.array([i["t_linearize_us"] + i["t_build_us"] + i["t_solve_us"] for i in infos])
    return np.array([i.get("t_feedback_us", i["t_step_us"]) if timing == "feedback" else i["t_step_us"] for i in infos])


def plan(st: BenchSettings) -> list[tuple[GroupKey, dict[str, Any]]]:
    """Every (group, solver settings) the settings ask for, in run order."""
    out = []
    for case in st.cases:
        for plant in st.plants:
            for name in list(st.methods) or M.all_methods(quick=st.quick):
                lad = M.get_method(name).ladder.settings(st.quick) if st.ladder else {"default": {}}
                out += [(GroupKey(case, plant, name, setting), settings) for setting, settings in lad.items()]
    return out


def _is_group_of(doc: Any, gkey: dict[str, Any], out: Path) -> bool:
    """A saved group is reused only if it was written for exactly this key and the files it names are whole."""
    if not (isinstance(doc, dict) and doc.get("key") == gkey and all(k in doc for k in SUMMARY_ROW_KEYS)):
        return False
    files = doc["files"]
    ok = reuse(out / files["reference"], load_npz, lambda d: all(k in d for k in REFERENCE_KEYS)) is not None
    # its rows file must carry its key's hash on every row: another group's rows file put in its place is not its own
    own = digest(gkey)
    ok = ok and reuse(out / files["rows"], load_table, lambda t: bool(t) and all(r.get("key_hash") == own for r in t)) is not None
    if not (ok and all(reuse(out / files[k], load_csv, bool) is not None for k in ("closed_loop",) if k in files)):
        raise ValueError("a file it names is damaged, missing or another group's")
    return True


def _group_name(ctx: RunContext, key: GroupKey, settings: dict[str, Any], st: BenchSettings) -> tuple[dict[str, Any], str]:
    gkey = group_key(ctx, key, settings, st)
    return gkey, f"{group_name(key.case, key.plant, key.method, key.setting)}-{digest(gkey)}"


def _finished(ctx: RunContext, key: GroupKey, settings: dict[str, Any], st: BenchSettings, out: Path) -> Path | None:
    """The group's summary file if an earlier run finished it with exactly these settings and its files are whole."""
    gkey, name = _group_name(ctx, key, settings, st)
    gpath = out / "groups" / f"{name}.json"
    return gpath if reuse(gpath, load_json, lambda d: _is_group_of(d, gkey, out)) else None


def _write_group(model: ELM, ctx: RunContext, p: Pending, st: BenchSettings, out: Path, ref: dict[str, np.ndarray], rpath: Path) -> Path:
    """The group's rows, summary and own closed loop, written (the summary last: it marks the group finished)."""
    key = p.key
    gkey, name = _group_name(ctx, key, p.settings, st)
    rows = [{**r, "key_hash": digest(gkey)} for r in p.clean_rows()]
    write_rows(out / "rows" / f"{name}.csv", rows)
    summary = summarize(rows, st.budget_ms)
    summary["settings"] = p.settings
    summary["capabilities"] = M.get_method(key.method).capabilities.to_dict()  # what the check and report read
    summary["ran_as"] = p.ran_as  # as it executed, never as it was asked
    files = {"rows": f"rows/{name}.csv", "reference": str(rpath.relative_to(out))}
    if key.setting == "default" and st.closed_loop:
        summary.update(own_closed_loop(model, key, ref, st, out, name))
        if key.method != M.NMPC:
            files["closed_loop"] = f"closed_loop/{name}.csv"
    summary.update({"key": gkey, "key_hash": digest(gkey), "files": files})
    gpath = out / "groups" / f"{name}.json"
    write_json(gpath, summary)
    return gpath


def _reference_of(model: ELM, ctx: RunContext, key: GroupKey, st: BenchSettings, out: Path, refs: dict[Path, Any], bar: Progress) -> Path:
    """The (case, plant)'s NMPC reference and multistart check, computed once (or resumed from disk)."""
    rpath = reference_path(out, ctx, key.case, key.plant, st)
    if rpath not in refs:
        bar.show(f"case{key.case}-{key.plant} NMPC reference closed loop")
        refs[rpath] = reference(model, key.case, key.plant, st, rpath)
        bar.show(f"case{key.case}-{key.plant} NMPC multistart check")
        multistart_sample(model, key.case, key.plant, refs[rpath], st, rpath.with_suffix(".multistart.json"))
    return rpath


def _run_block(
    model: ELM, ctx: RunContext, block: list[tuple[GroupKey, dict[str, Any]]], st: BenchSettings, out: Path, bar: Progress
) -> list[Path]:
    """The groups of one (case, plant): those finished earlier reused; the others' accuracy passes, then their clean
    timing passes interleaved, then their files (an interrupted block is computed again on resume)."""
    done: dict[int, Path] = {}
    pending: list[Pending] = []
    refs: dict[Path, dict[str, np.ndarray]] = {}
    cfg = st.config(block[0][0].case)
    nl = NMPCProblem(model, cfg)
    for i, (key, settings) in enumerate(block):
        gpath = _finished(ctx, key, settings, st, out)
        if gpath is not None:
            done[i] = gpath
            bar.tick()
            continue
        rpath = _reference_of(model, ctx, key, st, out, refs, bar)
        bar.show(f"case{key.case}-{key.plant} {key.method} {key.setting}: accuracy")
        pending.append(accuracy_pass(model, key, settings, refs[rpath], nl, cfg))
    if pending:
        ref = next(iter(refs.values()))
        bar.show(f"case{block[0][0].case}-{block[0][0].plant}: clean timing of {len(pending)} groups, interleaved")
        interleaved_clean(pending, ref)
        rpath = next(iter(refs))
        todo = iter(pending)
        for i in range(len(block)):
            if i not in done:
                p = next(todo)
                bar.show(f"case{p.key.case}-{p.key.plant} {p.key.method} {p.key.setting}: own closed loop")
                done[i] = _write_group(model, ctx, p, st, out, ref, rpath)
                bar.tick()
    return [done[i] for i in range(len(block))]


def run_bench(model: ELM, out: Path, st: BenchSettings, quiet: bool = False) -> dict[str, Any]:
    """Run (or resume) the bench into ``out``; returns the assembled summary of exactly these settings."""
    out = Path(out)
    with locked(out):
        claim(out, "bench")
        (out / "rows").mkdir(parents=True, exist_ok=True)
        (out / "groups").mkdir(parents=True, exist_ok=True)
        hdr = header(st)
        ctx = RunContext(digest(model.to_dict()), hdr["versions"], hdr["commit"])
        todo = plan(st)
        bar = Progress(len(todo), quiet)
        bar.show("generating and compiling C (in parallel, before any timing)")
        ahead = compile_ahead(model, sorted({(k.method, k.case) for k, _ in todo}), st)
        todo, hdr["not_run"] = without_c_only(todo, c_unavailable(ahead))
        for method, why in hdr["not_run"].items():
            print(f"hcci-mpc bench: {method} not run: {why} (it has no numpy twin)", file=sys.stderr)
        groups = []
        for _, block in itertools.groupby(todo, key=lambda item: (item[0].case, item[0].plant)):
            groups += _run_block(model, ctx, list(block), st, out, bar)
        bar.show("done")
        bar.close()
        multistarts = sorted({reference_path(out, ctx, k.case, k.plant, st).with_suffix(".multistart.json") for k, _ in todo})
        hdr["multistart"] = [doc for p in multistarts if (doc := reuse(p, load_json, lambda d: isinstance(d, dict))) is not None]
        hdr["plant_info"] = plant_info(model, sorted({k.plant for k, _ in todo}))
        hdr["compiled"] = compiled_info(ahead)
        hdr["optional"] = M.optional_status()  # again after the run: the solvers the optional methods generated or loaded
        hdr["c_step"] = c_step_figures(model, sorted({k.method for k, _ in todo}), st.cycles, st.seed, st.config(2), st.emulate)
        return assemble(out, hdr, groups)


__all__ = ["BenchSettings", "GroupKey", "accuracy_pass", "bench_config", "plan", "run_bench"]
