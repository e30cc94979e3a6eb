"""``hcci-mpc report DIR``: a Markdown report and PNG plots, built from saved results only.

Reads DIR/summary.json and, through each row's ``files``, its per-cycle rows (time distributions),
its NMPC reference and closed-loop CSVs (closed-loop figures); writes DIR/report.md and DIR/plots/*.png.
"""

from __future__ import annotations

import csv
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402

from hcci_mpc.constants import INPUT_NAMES, OUTPUT_NAMES, OUTPUT_UNITS, RMAX, RMAX_LIMIT  # noqa: E402
from hcci_mpc.exceptions import DataFileError  # noqa: E402
from hcci_mpc.io import atomic_write_text  # noqa: E402
from hcci_mpc.sim.metrics import bench_keys  # noqa: E402
from hcci_mpc.sim.metrics import labels as metric_labels  # noqa: E402
from hcci_mpc.sim.plots import Series, plot_closed_loop  # noqa: E402

from . import ecu_fit, frontier  # noqa: E402
from .frontier import clean_p99  # noqa: E402
from .methods import NMPC, capabilities_of  # noqa: E402
from .report_plots import plot_accuracy_vs_speed, plot_frontier, plot_time_distributions  # noqa: E402
from .results import CYCLE_BUDGET_MS, load_summary, shifted_geomean  # noqa: E402
from .store import DAMAGE  # noqa: E402

PAPER, FAST = "dual-gradient-paper", "dual-gradient-fast"
#: What a method's step time covers (``Capabilities.timing``): a QP solver is timed on the numpy linearization and QP
#: build plus its solve, IPOPT on its solve, a controller on its whole step (or its feedback phase).
TIMED = {"solve": "numpy QP build + solve", "step": "controller step", "feedback": "controller feedback phase"}


def _timed(rs: list[dict[str, Any]]) -> str:
    caps = capabilities_of(rs[0])
    return "NLP solve" if caps.family == "nmpc" else TIMED[caps.timing]


def _g(d, k, default=None):
    v = d.get(k) if isinstance(d, dict) else None
    return default if v is None else v


def _fmt(x, spec=".2e"):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def best_qp_method(rows: list[dict]) -> str | None:
    """The QP method (not the dual methods, not NMPC) with the lowest p99 step time among truthful, accurate defaults."""
    cands = [
        r
        for r in rows
        if r["setting"] == "default"
        and r["method"] not in (PAPER, FAST, NMPC)
        and r["truthful_rate"] == 1.0
        and (_g(r["subopt_qp"], "max", 1.0) or 0) <= 1e-4
    ]
    if not cands:
        return None
    agg: dict[str, list] = {}
    for r in cands:
        agg.setdefault(r["method"], []).append(clean_p99(r))
    return min(agg, key=lambda m: np.mean(agg[m]))


def _sweep_summary(out: Path) -> dict[str, Any] | None:
    """The folder's summary if it is a sweep's (``hcci-mpc sweep``), else None."""
    import json

    try:
        doc = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if isinstance(doc, dict) and isinstance(doc.get("header"), dict) and doc["header"].get("kind") == "sweep":
        return doc
    return None


def _intro(hdr: dict[str, Any]) -> list[str]:
    budget, machine = hdr["budget_ms"], hdr["machine"]
    versions = ", ".join(f"{k} {v}" for k, v in hdr["versions"].items())
    setup = f"{machine['cpu']}, {machine['cores']} cores, {machine['platform']}; BLAS threads {hdr['blas_threads']}"
    return [
        "# hcci-mpc bench report",
        "",
        f"Commit `{hdr['commit']}`; {setup}. Versions: {versions}.",
        f"Cases {hdr['cases']}, plants {hdr['plants']}, {hdr['cycles']} cycles each, seed {hdr['seed']}, "
        f"{'quick' if hdr['quick'] else 'full'} ladder. Budgets: {CYCLE_BUDGET_MS:g} ms (one cycle at 2500 rpm) and "
        f"{budget:g} ms (embedded). Shifted geometric means use s = {hdr['shift_us']:g} us (1 % of 48 ms).",
        "",
        "Suboptimality (J - J*)/max(|J*|, 1e-9): `subopt_qp` against the exact QP optimum (DAQP), `subopt_nl` against "
        "NMPC (IPOPT, tol 1e-10) on the nonlinear ELM at the same states; first-move error: largest |du(k) - du*_NMPC(k)| "
        "over the three actuators, in their units. Truthful: the share of cycles where a "
        f"`solved` claim is backed by violation <= {hdr['truthful']['violation']:g} and subopt_qp <= "
        f"{hdr['truthful']['subopt_qp']:g}. Loss vs NMPC: (J_cl - J_cl,NMPC)/J_cl,NMPC of the method's own closed loop.",
        "",
    ]


def _us(t: float) -> str:
    """A time in plain units: 87 us, 1.4 ms, 175 ms."""
    return f"{t:.0f} us" if t < 1e3 else (f"{t / 1e3:.1f} ms" if t < 1e4 else f"{t / 1e3:.0f} ms")


def _exact(method: str, rs: list[dict[str, Any]]) -> str:
    """Exact to 1e-4 on the problem the method declares it solves (``Capabilities.judged_on``): the paper's QP against
    its exact solution, the NLP against IPOPT, a QP along a trajectory against the exact solution of that QP (kept by
    the method's numpy twin in lockstep; where none was kept, its J_NL against IPOPT is shown)."""
    judged = capabilities_of(rs[0]).judged_on
    key, what = ("subopt_nl", "NLP, vs IPOPT") if judged == "nlp" else ("subopt_qp", "")
    worst = max((_g(r[key], "max", np.nan) for r in rs), default=np.nan)
    if method == NMPC:
        return "(the reference)"
    if judged == "trajectory-qp":
        own = [v for r in rs if (v := _g(r.get("subopt_own_qp") or {}, "max")) is not None]
        med = float(np.median([_g(r["subopt_nl"], "median", np.nan) for r in rs]))
        if not own:
            return f"own QP along the trajectory, not re-solved (J_NL vs IPOPT median {med:.1e})"
        return (
            f"{'yes' if max(own) <= 1e-4 else 'no'} (its own QP along the trajectory, max {max(own):.1e}; J_NL vs IPOPT median {med:.1e})"
        )
    if not np.isfinite(worst):
        return "no (no solution on any cycle)"
    label = f" ({what})" if what else ""
    return f"yes{label}" if worst <= 1e-4 else f"no (max {worst:.1e}{', ' + what if what else ''})"


def _truthful(rs: list[dict[str, Any]], share: bool = True) -> str:
    """The truthful column: the worst group's percentage (``share``) or the mean rate, over the groups that made
    ``solved`` claims; "n/a (0 claims)" where none did (a method that never claimed ``solved`` is not 100 % truthful)."""
    rates = [float(r["truthful_rate"]) for r in rs if r.get("truthful_rate") is not None]
    if not rates:
        return "n/a (0 claims)"
    return f"{100 * min(rates):.1f} %" if share else f"{float(np.mean(rates)):.3f}"


def _verdict_line(method: str, rs: list[dict[str, Any]], budget_ms: float, front: bool = False) -> str:
    p99 = max(clean_p99(r) for r in rs)
    loss = [r["closed_loop_loss_vs_nmpc"] for r in rs if r.get("closed_loop_loss_vs_nmpc") is not None]
    budgeted = bool(capabilities_of(rs[0]).budget)  # a budget reached is that method's design, not a failure
    stops = sum(r["status_counts"].get("max_iterations", 0) for r in rs) if budgeted else 0
    failures = sum(n for r in rs for st, n in r["status_counts"].items() if st != "solved") - stops
    cycles = sum(r["n_cycles"] for r in rs)
    return (
        f"| {'**' + method + '**' if front else method} | {capabilities_of(rs[0]).family} | {_timed(rs)} | "
        f"{_exact(method, rs)} | "
        f"{_truthful(rs)} | {_us(p99)} | "
        f"{'yes' if p99 <= CYCLE_BUDGET_MS * 1e3 else 'no'} | {'yes' if p99 <= budget_ms * 1e3 else 'no'} | "
        f"{'-' if not loss else f'{100 * float(np.mean(loss)):+.2f} %'} | {failures} of {cycles} | "
        f"{stops if budgeted else '-'} | {sum(r.get('fallbacks') or 0 for r in rs)} |"
    )


def _verdict(rows: list[dict[str, Any]], hdr: dict[str, Any]) -> list[str]:
    """One row per method at its default settings, over all cases and plants: the first thing to read."""
    budget = hdr["budget_ms"]
    pts = frontier.points(rows)
    front = frontier.pareto(pts)
    lines = [
        "## The answer",
        "",
        "Closed-loop loss vs NMPC against the clean p99 step, each method at its default settings over all cases and "
        f"plants; on the Pareto frontier (no other method better on both): {', '.join(sorted(front)) or '-'}.",
        "",
        *frontier.budget_sentences(pts),
        "",
        *ecu_fit.fit_section(hdr.get("c_step"), {p.method: p.loss for p in pts}),
        "![the frontier](plots/frontier.png)",
        "",
        "## Verdict (each method at its default settings, all cases and plants; by family, the frontier first, in bold)",
        "",
        "| method | family | timed | exact to 1e-4 (its problem) | truthful | p99 step (clean pass) | p99 within 48 ms | "
        f"p99 within {budget:g} ms | "
        "closed-loop loss vs NMPC | cycles not `solved` (its own failures) | budget reached | fallbacks |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    by_method: dict[str, list[dict[str, Any]]] = {}
    for r in (r for r in rows if r["setting"] == "default"):
        by_method.setdefault(r["method"], []).append(r)
    order = [p.method for p in frontier.ordered(pts)] + sorted(set(by_method) - {p.method for p in pts})
    lines += [_verdict_line(m, by_method[m], budget, m in front) for m in order]
    return lines + [
        "",
        "p99 step (clean pass): each method's own loop over the states with nothing between the steps (gc off, the "
        "least disturbed of 3 repeats interleaved across the methods, one pass above 0.5 ms a state; worst case and "
        "plant); the per-state times of the accuracy pass, with the "
        "metrics computed between steps, are the summary's 'per-state' column. "
        "Exact to 1e-4 on its problem: the paper's QP against its exact solution (DAQP), or for a method that solves "
        "the NLP (SQP) its J_NL against IPOPT's, for an RTI its moves on the QP along its own trajectory (that QP kept by "
        "its numpy twin stepped in lockstep, solved exactly by DAQP). "
        "Budget reached: cycles a budgeted method stopped at its declared budget (not counted as failures). "
        "Timed: what the step time covers; a QP solver's ('numpy QP build + solve') is the paper's linear MPC step with "
        "the linearization and condensing in numpy around that solver, a C controller's is its whole step. "
        "Truthful: the share of `solved` claims backed by the exact QP (violation <= 1e-5, "
        "suboptimality <= 1e-4). Loss vs NMPC: the method's own closed-loop cost against NMPC's on "
        "the same noise. Fallbacks: soft re-solves and held inputs of the method's own closed loop.",
        "",
    ]


def _clean_vs_own(rows: list[dict[str, Any]]) -> list[str]:
    """The clean pass's median step beside the same method's own closed loop (the plant between its steps, the
    same part of the step timed): how far the bench's headline is from the method's loop."""
    by: dict[str, list[tuple[float, float]]] = {}
    for r in rows:
        own, clean = (r.get("own_loop_us") or {}).get("median"), (r.get("clean_us") or {}).get("median")
        if r["setting"] == "default" and own and clean:
            by.setdefault(r["method"], []).append((float(clean), float(own)))
    if not by:
        return []
    lines = [
        "## Clean timing against each method's own closed loop",
        "",
        "| method | clean median [us] | own loop median [us] | ratio (median over cases) |",
        "|---|---|---|---|",
    ]
    for m, v in sorted(by.items(), key=lambda kv: float(np.median([c for c, _ in kv[1]]))):
        c, o = np.median([c for c, _ in v]), np.median([o for _, o in v])
        lines.append(f"| {m} | {c:,.1f} | {o:,.1f} | {float(np.median([c / o for c, o in v])):.2f} |")
    return lines + [
        "",
        "Own loop: the method's step in its closed loop on the plant (the same part timed: a QP solver's "
        "linearization, build and solve; a controller's step or feedback phase), gc on, nothing repeated.",
        "",
    ]


def _misses(r: dict[str, Any], budget_ms: float) -> int:
    return int(r["deadline_misses"].get(f"{budget_ms:g}ms", r["deadline_misses"]["48ms"]))


def _summary_line(method: str, setting: str, rs: list[dict[str, Any]], hdr: dict[str, Any]) -> str:
    """One row of the summary table: a method x setting aggregated over cases and plants."""
    p99 = shifted_geomean([r["step_us"]["p99"] for r in rs], hdr["shift_us"])
    clean = shifted_geomean([clean_p99(r) for r in rs], hdr["shift_us"])
    loss = [float(r["closed_loop_loss_vs_nmpc"]) for r in rs if r.get("closed_loop_loss_vs_nmpc") is not None]
    return (
        f"| {method} | {setting} | {_fmt(np.median([_g(r['subopt_qp'], 'median', np.nan) for r in rs]))} | "
        f"{_fmt(max(_g(r['subopt_qp'], 'max', np.nan) for r in rs))} | "
        f"{_fmt(np.median([_g(r['subopt_nl'], 'median', np.nan) for r in rs]))} | "
        f"{_fmt(max(_g(r['subopt_nl'], 'max', np.nan) for r in rs))} | "
        f"{_fmt(max(r['violation_max'] or 0 for r in rs))} | {_truthful(rs, share=False)} | "
        f"{np.median([r['solve_us']['median'] for r in rs]):.1f} | {clean:.1f} | {p99:.1f} | {max(r['step_us']['max'] for r in rs):.0f} | "
        f"{max(r['budget_share'] for r in rs):.4f} | {sum(r['deadline_misses']['48ms'] for r in rs)} | "
        f"{sum(_misses(r, hdr['budget_ms']) for r in rs)} | {_fmt(np.mean(loss) if loss else None, '+.3f')} |"
    )


def _summary_table(rows: list[dict[str, Any]], hdr: dict[str, Any]) -> list[str]:
    """Aggregate over cases and plants (shifted geometric mean of times, max of errors)."""
    lines = [
        "## Summary over all cases and plants",
        "",
        "| method | setting | subopt_qp med | subopt_qp max | subopt_nl med | subopt_nl max | violation max | truthful | "
        "solve med [us] | clean step p99 [us] (sgm) | per-state step p99 [us] (sgm) | per-state step max [us] | "
        f"budget share | misses 48 ms | misses {hdr['budget_ms']:g} ms | loss vs NMPC |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["method"], r["setting"]), []).append(r)
    return lines + [_summary_line(method, setting, rs, hdr) for (method, setting), rs in groups.items()]


def _plants_table(hdr: dict[str, Any]) -> list[str]:
    """The plants of the run and their noise-free outputs at the nominal input (a variant's mismatch)."""
    info = hdr.get("plant_info") or {}
    if not info:
        return []
    lines = [
        "## Plants (noise-free outputs at the nominal input FM 22 mg, EVC -110 deg, SOI 320 deg)",
        "",
        "| plant | what | " + " | ".join(f"{n} [{u}]" for n, u in zip(OUTPUT_NAMES, OUTPUT_UNITS)) + " |",
        "|---|---|" + "---|" * len(OUTPUT_NAMES),
    ]
    for name, d in info.items():
        z = d.get("nominal_outputs") or {}
        lines.append(f"| {name} | {d['description']} | " + " | ".join(_fmt(z.get(n), ".3g") for n in OUTPUT_NAMES) + " |")
    return lines + [""]


def _failed_everywhere(rows: list[dict[str, Any]]) -> dict[str, int]:
    """The methods whose every cycle, in every group, ended in ``error`` (a library that never loaded, a solver that
    cannot run here), with their cycle counts."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["method"], []).append(r)
    return {m: sum(r["n_cycles"] for r in rs) for m, rs in sorted(by.items()) if all(set(r["status_counts"]) == {"error"} for r in rs)}


def _how_they_ran(rows: list[dict[str, Any]], hdr: dict[str, Any]) -> list[str]:
    """Any method that did not run as it is declared: a numpy twin standing in for generated C, or not run at all."""
    twins = sorted({(r["method"], r["ran_as"]) for r in rows if str(r.get("ran_as", "")).startswith("numpy twin")})
    not_run = hdr.get("not_run") or {}
    absent = {lib: st for lib, st in (hdr.get("optional") or {}).items() if not st.get("available")}
    failed = _failed_everywhere(rows)
    if not twins and not not_run and not absent and not failed:
        return []
    lines = ["## Methods that did not run as declared", ""]
    lines += [f"- {m}: ran as its {ran.removeprefix('numpy ')}" for m, ran in twins]
    lines += [f"- {m}: **no solution on any cycle** (`error` on {n} of {n} cycles)" for m, n in failed.items()]
    lines += [f"- {m}: **not run** ({why}; it has no numpy twin)" for m, why in sorted(not_run.items())]
    lines += [f"- {', '.join(st.get('methods') or [])}: not available here ({st.get('reason')})" for st in absent.values()]
    return lines + [""]


def _realtime_section(rows: list[dict[str, Any]], hdr: dict[str, Any]) -> list[str]:
    """The real-time controllers (step = feedback phase, preparation apart) and the compiled code's footprint."""
    rt = [r for r in rows if r["setting"] == "default" and capabilities_of(r).controller_timed]
    comp = hdr.get("compiled") or {}
    if not rt and not comp.get("libraries"):
        return []
    lines = [
        "## Real-time controllers",
        "",
        "Step = `controller.step` (for RTI its feedback phase; the preparation for the next cycle is timed apart). "
        "Solver's own: the time the solver reports of its solve, where it reports one (acados' `time_tot`), against "
        "the step from Python around it.",
        "",
        "| method | case | plant | step median [us] | step p99 [us] | preparation median [us] | solver's own median [us] "
        "| J_NL subopt median | p95 | max |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rt:
        sn = r["subopt_nl"]
        inner = _g(r.get("inner_us") or {}, "median")
        lines.append(
            f"| {r['method']} | {r['case']} | {r['plant']} | {r['step_us']['median']:.1f} | {r['step_us']['p99']:.1f} | "
            f"{_g(r.get('prepare_us') or {}, 'median', 0.0):.1f} | {'-' if inner is None else f'{inner:.1f}'} | "
            f"{_fmt(_g(sn, 'median'))} | {_fmt(_g(sn, 'p95'))} | {_fmt(_g(sn, 'max'))} |"
        )
    if comp:
        lines += [
            "",
            "Compiled code: "
            + (
                f"{comp.get('version', '')} ({comp.get('compiler', '')}), flags `{comp.get('flags', '')}`"
                if comp.get("available")
                else str(comp.get("note") or comp.get("reason"))
            ),
            "",
        ]
    libs = comp.get("libraries") or []
    if libs:
        lines += [
            "| library | compile [s] | cached | size [bytes] | function: work memory [bytes] / instructions |",
            "|---|---|---|---|---|",
        ]
        for lib in libs:
            per = ", ".join(f"{n}: {f['work_bytes']} / {f['instructions']}" for n, f in lib["functions"].items())
            lines.append(f"| {lib['library']} | {lib['compile_s']:.2f} | {lib['cached']} | {lib['library_bytes']} | {per} |")
    return lines + [""]


def _c_step_section(hdr: dict[str, Any]) -> list[str]:
    """The one-call C steps: time inside C and from Python, footprint, the emulated ECU core's figures."""
    figs = hdr.get("c_step") or {}
    if not figs:
        return []
    lines = [
        "## The embedded C step (one C function per step)",
        "",
        "Case 2, the bench's problem, each method's own closed loop on the ELM plant: the step timed inside C over the "
        "states (Python out of it) and called once per state from Python (gc off, the least disturbed of 3 repeats); the "
        "workspace the caller allocates; the emulated Cortex-M7 (unicorn, -O2, single precision: emulated instruction "
        "counts, not silicon; the time assumes 1.0-1.5 cycles per instruction at 480 MHz).",
        "",
        "| method | in C median / p99 [us] | from Python median / p99 [us] | workspace [B] | M7 instructions median / p99 "
        "| M7 est. at 480 MHz [us] | flash [KB] | RAM [KB] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, f in figs.items():
        if "not_measured" in f:
            lines.append(f"| {name} | not measured: {f['not_measured']} | | | | | | |")
            continue
        c, py, e = f["in_c_us"], f["from_python_us"], f["emulated"]
        times = f"{c['median_us']:.1f} / {c['p99_us']:.1f} | {py['median_us']:.1f} / {py['p99_us']:.1f} | {f['workspace_bytes']:,}"
        if "not_measured" in e:
            lines.append(f"| {name} | {times} | {e['not_measured']} | | | |")
            continue
        i, t = e["instructions"], e["est_time_us_480MHz"]
        lines.append(
            f"| {name} | {times} | {i['median']:,.0f} / {i['p99']:,.0f} | {t[0]:.0f}-{t[1]:.0f} | "
            f"{e['flash_bytes'] / 1024:.1f} | {e['ram_bytes'] / 1024:.1f} |"
        )
    return lines + [""]


SQP_CROSS_CHECK = 1e-8  # relative J_NL disagreement between the SQP and IPOPT that the report names


def _sqp_cross_check(out: Path, rows: list[dict[str, Any]]) -> list[str]:
    """The SQP as a second nonlinear reference: the cycles where its J_NL and IPOPT's differ by more than 1e-8."""
    lines = []
    for r in rows:
        cap = capabilities_of(r)  # an SQP run to convergence at its default (not a real-time budget)
        if r["setting"] != "default" or cap.family != "sqp" or cap.budget:
            continue
        path = out / r["files"]["rows"]
        if not path.exists():
            continue
        with open(path) as fh:
            cyc = list(csv.DictReader(fh))
        bad = [(int(c["cycle"]), float(c["subopt_nl"]), c["status"]) for c in cyc if not abs(float(c["subopt_nl"])) <= SQP_CROSS_CHECK]
        named = ", ".join(f"cycle {k} ({v:+.1e}, {st})" for k, v, st in bad[:5]) + (" ..." if len(bad) > 5 else "")
        lines.append(
            f"- {r['method']}, case {r['case']}, {r['plant']}: {len(cyc) - len(bad)} of {len(cyc)} cycles agree with "
            f"IPOPT to {SQP_CROSS_CHECK:g} in J_NL" + (f"; disagree: {named}" if bad else "")
        )
    if not lines:
        return []
    return ["SQP against IPOPT, cycle by cycle (positive: the SQP's J_NL is higher, negative: IPOPT's is):", "", *lines, ""]


def _multistart_text(hdr: dict[str, Any]) -> list[str]:
    ms = hdr.get("multistart", [])
    if not ms:
        return []
    n = sum(len(m["sampled_cycles"]) for m in ms)
    better = sum(m["cycles_with_a_better_start"] for m in ms)
    starts = ms[0].get("starts_per_cycle", 8)
    return [
        f"NMPC local-minimum check: on {n} sampled cycles, {starts} random starts each in the increment box, "
        f"a start beat the reference NMPC optimum on {better} cycles (largest relative gain "
        f"{max(m['max_relative_gain'] for m in ms):.1e}).",
        "",
    ]


def _iterations(r: dict[str, Any]) -> str:
    it = r["iterations"]
    if not it.get("max"):  # the solver reports no iteration count (qpsolvers' active-set backends)
        return "n/a"
    return f"{it['median']:.0f}/{it['max']:.0f}"


def _defaults_table(rows: list[dict[str, Any]]) -> list[str]:
    """Default settings per case and plant, with the closed-loop figures."""
    lines = [
        "## Default settings per case and plant",
        "",
        "| case | plant | method | subopt_qp med/p95/max | subopt_nl med | first-move err p95 | iterations med/max | "
        f"solve med [us] | step p99 [us] | RMSE IMEP | RMSE CA50 | settled | Rmax>{RMAX_LIMIT:g} measured / true | "
        "fallbacks | loss vs NMPC |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in (r for r in rows if r["setting"] == "default"):
        sq = r["subopt_qp"]
        lines.append(
            f"| {r['case']} | {r['plant']} | {r['method']} | {_fmt(sq['median'])}/{_fmt(sq['p95'])}/{_fmt(sq['max'])} | "
            f"{_fmt(r['subopt_nl']['median'])} | {_fmt(r['first_move_err']['p95'], '.3g')} | "
            f"{_iterations(r)} | "
            f"{r['solve_us']['median']:.1f} | {r['step_us']['p99']:.1f} | {_fmt(r.get('rmse_imep'), '.3f')} | "
            f"{_fmt(r.get('rmse_ca50'), '.2f')} | {r.get('steps_settled', '-')}/{r.get('steps', '-')} | "
            f"{r.get('rmax_excursions', '-')} / {r.get('rmax_excursions_true', '-')} | {r.get('fallbacks', '-')} | "
            f"{_fmt(r.get('closed_loop_loss_vs_nmpc'), '+.3f')} |"
        )
    return lines


def _extension_metrics_table(rows: list[dict[str, Any]]) -> list[str]:
    """Every registered closed-loop metric with a report label that the bench keeps, beyond the defaults table."""
    fixed = {"rmse_imep", "rmse_ca50", "steps", "steps_settled", "rmax_excursions", "rmax_excursions_true"}
    keys = [k for k in bench_keys() if k in metric_labels() and k not in fixed]
    defaults = [r for r in rows if r["setting"] == "default" and any(k in r for k in keys)]
    if not keys or not defaults:
        return []
    head = " | ".join(f"{metric_labels()[k][0]} [{metric_labels()[k][2]}]" for k in keys)
    lines = ["", "## More closed-loop metrics", "", f"| case | plant | method | {head} |", "|---|---|---|" + "---|" * len(keys)]
    for r in defaults:
        cells = " | ".join(_fmt(None if r.get(k) is None else metric_labels()[k][1] * r[k], ".4g") for k in keys)
        lines.append(f"| {r['case']} | {r['plant']} | {r['method']} | {cells} |")
    return lines


def _plots_section(out: Path, rows: list[dict[str, Any]], hdr: dict[str, Any], best: str | None, plots: Path) -> list[str]:
    p1 = plot_accuracy_vs_speed(rows, plots / "accuracy_vs_speed.png", hdr["budget_ms"], hdr["shift_us"])
    p2 = plot_time_distributions(out, rows, plots / "time_distributions.png", hdr["budget_ms"])
    lines = ["", "## Plots", "", f"![accuracy vs speed]({p1.relative_to(out)})", "", f"![time distributions]({p2.relative_to(out)})", ""]
    paper = PAPER if any(r["method"] == PAPER for r in rows) else FAST  # the quick bench runs the improved variant
    for case, plant in sorted({(r["case"], r["plant"]) for r in rows}):
        name = f"case{case}-{plant}"
        shown = [
            r
            for r in rows
            if (r["case"], r["plant"]) == (case, plant)
            and r["setting"] == "default"
            and r["method"] in ([paper, best] if best else [paper])
        ]
        fig_paths = plot_case(out, name, _first(rows, case, plant), shown, plots)
        lines += [f"### {name}: NMPC, the paper's method and the best QP method", ""]
        lines += [f"![{p.stem}]({p.relative_to(out)})" for p in fig_paths] + [""]
    return lines


def _first(rows: list[dict[str, Any]], case: int, plant: str) -> dict[str, Any]:
    """The first row of a (case, plant): its reference and configuration are every row's of that pair."""
    return next(r for r in rows if (r["case"], r["plant"]) == (case, plant))


def write_report(out: Path | str) -> Path:
    """Build DIR/report.md and DIR/plots from the saved results of a bench or sweep run; a damaged file among
    them is a :class:`~hcci_mpc.exceptions.DataFileError` naming the folder (the report is not written)."""
    out = Path(out)
    try:
        return _write_report(out)
    except DataFileError:
        raise
    except DAMAGE as exc:  # a file the summary names is truncated, garbage or of another layout
        raise DataFileError(
            f"a results file under {out} is damaged ({type(exc).__name__}: {exc}); rerun the command that wrote the folder"
        ) from exc


def _write_report(out: Path) -> Path:
    sweep = _sweep_summary(out)
    if sweep is not None:
        from .sweep_report import write_sweep_report

        return write_sweep_report(out, sweep)
    s = load_summary(out)
    # every figure is drawn into a staging folder first: a damaged file met half-way replaces no earlier figure
    staging = Path(tempfile.mkdtemp(dir=out, prefix=".plots-"))
    try:
        text = _report_text(out, s, staging).replace(f"{staging.name}/", "plots/")
        (out / "plots").mkdir(exist_ok=True)
        for p in sorted(staging.iterdir()):
            os.replace(p, out / "plots" / p.name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    path = out / "report.md"
    atomic_write_text(path, text)
    return path


def _report_text(out: Path, s: dict[str, Any], plots: Path) -> str:
    """The bench report's Markdown, its figures drawn into ``plots``."""
    hdr, rows = s["header"], s["rows"]
    best = best_qp_method(rows)
    plot_frontier(rows, plots / "frontier.png")
    ecu_fit.plot_ecu_fit(hdr.get("c_step"), plots / "ecu_fit.png")
    lines = _intro(hdr) + _verdict(rows, hdr) + _how_they_ran(rows, hdr) + _summary_table(rows, hdr) + ["", *_clean_vs_own(rows)]
    lines += ["", f"Best QP method (lowest p99 step time among truthful, exact-to-1e-4 defaults): **{best}**.", ""]
    lines += _realtime_section(rows, hdr) + _c_step_section(hdr) + _sqp_cross_check(out, rows) + _multistart_text(hdr) + _plants_table(hdr)
    lines += _defaults_table(rows) + _extension_metrics_table(rows)
    lines += _plots_section(out, rows, hdr, best, plots)
    return "\n".join(lines) + "\n"


def _read_cl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    z = np.array([[float(r[n]) for n in OUTPUT_NAMES] for r in rows])
    u = np.array([[float(r[n]) for n in INPUT_NAMES] for r in rows if r[INPUT_NAMES[0]] != ""])
    return z, u


def plot_case(out: Path, name: str, first: dict[str, Any], rows: list[dict[str, Any]], plots: Path) -> list[Path]:
    """The paper's closed-loop figures for one case: NMPC (reference loop) and the given methods overlaid."""
    with np.load(out / first["files"]["reference"], allow_pickle=False) as f:
        series: Series = {"NMPC (IPOPT)": (f["z_cl"], f["u_cl"])}
        ref = f["ref"]
    for r in rows:
        p = out / r["files"].get("closed_loop", "")
        if p.is_file():
            series[r["method"]] = _read_cl(p)
    limit = RMAX_LIMIT if RMAX in first["key"]["config"]["constrained_states"] else None
    paths = plot_closed_loop(series, ref, plots / f"{name}_states.png", plots / f"{name}_inputs.png", name, rmax_limit=limit)
    return list(paths)
