"""Bench results: per-cycle rows (long format), summary rows, the header, atomic files, resume.

Layout of an output folder DIR:

    DIR/rows/<case>-<plant>-<method>-<setting>.csv     one row per cycle (long format)
    DIR/groups/<case>-<plant>-<method>-<setting>.json  the summary row of that group
    DIR/reference/<case>-<plant>.npz                   reference closed loop (NMPC) states and optima
    DIR/closed_loop/<case>-<plant>-<method>.csv        closed-loop trajectory of a method (default setting)
    DIR/summary.json                                   {"header": {...}, "rows": [summary rows]}
    DIR/summary.csv                                    the summary rows, flattened

Every file is written atomically (temporary file + rename), so an interrupted run loses nothing
it had finished, and a rerun with the same DIR skips the groups whose summary already exists.

Summary row fields (``summary.json``): case, plant, method, setting, n_cycles, subopt_qp,
subopt_nl, lin_loss, solver_inexactness, first_move_err (each {median, p95, max}), violation_max,
nl_violation_max, truthful_rate, iterations ({median, p95, max}), solve_us and step_us (each
{median, p95, p99, max}), budget_share (p99 step / 48 ms), deadline_misses ({"48ms": n, "<budget>ms": n}),
status_counts, kernel_us (median of the calibration kernel timed in the same loop), solve_ratio
(median solve_us / kernel_us), and for default settings the closed-loop figures rmse_imep,
rmse_ca50, closed_loop_cost, closed_loop_loss_vs_nmpc, steps_settled, steps, rmax_excursions,
fallbacks, rejected (false claims caught by the controller), overruns (steps over 48 ms).
Suboptimality: (J(dU) - J*) / max(|J*|, 1e-9). Per-cycle rows also carry ``exact_status``:
the exact reference solver's status at that state (``solved``, ``solved-disputed`` when DAQP and quadprog
disagree, or ``infeasible`` for a hard QP with no feasible point, where the QP metrics are empty).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from hcci_mpc.constants import CYCLE_BUDGET_MS
from hcci_mpc.exceptions import DataFileError
from hcci_mpc.io import atomic_write_text, write_json

ROW_FIELDS = [
    "case",
    "plant",
    "method",
    "setting",
    "cycle",
    "IMEP",
    "CA50",
    "Pmax",
    "Rmax",
    "torque",
    "lambda",
    "FM_prev",
    "EVC_prev",
    "SOI_prev",
    "IMEP_ref",
    "CA50_ref",
    "dFM",
    "dEVC",
    "dSOI",
    "J_NL",
    "J_NL_star",
    "J_QP",
    "J_QP_star",
    "subopt_qp",
    "subopt_nl",
    "subopt_own_qp",  # a method that solves its own QP (an RTI's): against that QP's exact solution (bench.methods)
    "lin_loss",
    "solver_inexactness",
    "violation",
    "nl_violation",
    "first_move_err_FM",
    "first_move_err_EVC",
    "first_move_err_SOI",
    "status",
    "truthful",
    "iterations",
    "solve_us",
    "step_us",
    "clean_us",  # the step in the clean timing pass (nothing between steps; bench.run.clean_pass)
    "prepare_us",
    "inner_us",  # the solver's own time of its solve, where it reports one (acados' time_tot)
    "kernel_us",
    "exact_status",
    "key_hash",  # the group's settings key (its full text is in the group's summary row, "key")
]


def group_name(case: int, plant: str, method: str, setting: str) -> str:
    return f"case{case}-{plant}-{method}-{setting}"


def stats(a, quantiles=(50, 95, 100), names=("median", "p95", "max")) -> dict:
    a = np.asarray([x for x in a if x is not None and np.isfinite(x)], dtype=float)
    if a.size == 0:
        return {n: None for n in names}
    return {n: float(np.percentile(a, q)) for n, q in zip(names, quantiles)}


def time_stats(a) -> dict:
    return stats(a, (50, 95, 99, 100), ("median", "p95", "p99", "max"))


def shifted_geomean(values, shift: float) -> float:
    """exp(mean(log(t + s))) - s (qpbenchmark's aggregate, with the shift stated by the caller)."""
    v = np.asarray(values, dtype=float)
    return float(np.exp(np.mean(np.log(v + shift))) - shift)


def write_rows(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=ROW_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.10g}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(path, buf.getvalue())


def read_rows(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def truthful_rate(rows: list[dict], claims: int) -> float | None:
    """The group's truthful rate (a cycle is untruthful when it claims ``solved`` and the exact QP says otherwise);
    None when the method made no ``solved`` claim at all: a share of zero claims is no evidence (the report shows n/a)."""
    return None if claims == 0 else float(np.mean([r["truthful"] for r in rows]))


def summarize(rows: list[dict], budget_ms: float) -> dict:
    """The summary row of one (case, plant, method, setting) group from its per-cycle rows."""
    col = lambda k: [r[k] for r in rows]  # noqa: E731
    step = np.array(col("step_us"), dtype=float)
    solve = np.array(col("solve_us"), dtype=float)
    kernel = float(np.median(col("kernel_us")))
    status_counts: dict[str, int] = {}
    for s in col("status"):
        status_counts[s] = status_counts.get(s, 0) + 1
    first = rows[0]
    ts = time_stats(step)
    return {
        "case": int(first["case"]),
        "plant": first["plant"],
        "method": first["method"],
        "setting": first["setting"],
        "n_cycles": len(rows),
        "subopt_qp": stats(col("subopt_qp")),
        "subopt_nl": stats(col("subopt_nl")),
        "subopt_own_qp": stats([r.get("subopt_own_qp", np.nan) for r in rows]),
        "lin_loss": stats(col("lin_loss")),
        "solver_inexactness": stats(col("solver_inexactness")),
        "first_move_err": stats([max(r["first_move_err_FM"], r["first_move_err_EVC"], r["first_move_err_SOI"]) for r in rows]),
        "violation_max": stats(col("violation"))["max"],
        "nl_violation_max": stats(col("nl_violation"))["max"],
        "solved_claims": status_counts.get("solved", 0),
        "truthful_rate": truthful_rate(rows, status_counts.get("solved", 0)),
        "iterations": stats(col("iterations")),
        "solve_us": time_stats(solve),
        "step_us": ts,
        "clean_us": time_stats(np.array([r.get("clean_us", np.nan) for r in rows], dtype=float)),
        "prepare_us": time_stats(np.array([r.get("prepare_us", 0.0) for r in rows], dtype=float)),
        "inner_us": time_stats(np.array([r.get("inner_us", np.nan) for r in rows], dtype=float)),
        "budget_share": ts["p99"] / (CYCLE_BUDGET_MS * 1e3),
        "deadline_misses": {"48ms": int(np.sum(step > CYCLE_BUDGET_MS * 1e3)), f"{budget_ms:g}ms": int(np.sum(step > budget_ms * 1e3))},
        "status_counts": status_counts,
        "kernel_us": kernel,
        "solve_ratio": float(np.median(solve)) / kernel if kernel > 0 else None,
        "step_ratio": float(np.median(step)) / kernel if kernel > 0 else None,
    }


SUMMARY_ROW_KEYS = ("case", "plant", "method", "setting", "subopt_qp", "step_us", "files")


def load_summary(out: Path) -> dict:
    """DIR/summary.json as written by the runner (header and rows); anything else is a clear error."""
    p = Path(out) / "summary.json"
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError as exc:
        raise DataFileError(f"no bench results in {out}: {p} is missing (run 'hcci-mpc bench --out {out}' first)") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataFileError(f"{p} is not a bench summary (not valid JSON: {exc})") from None
    rows = doc.get("rows") if isinstance(doc, dict) else None
    if not (
        isinstance(doc, dict)
        and isinstance(doc.get("header"), dict)
        and isinstance(rows, list)
        and rows
        and all(isinstance(r, dict) and all(k in r for k in SUMMARY_ROW_KEYS) for r in rows)
    ):
        raise DataFileError(
            f"{p} is not an hcci-mpc bench summary with rows (need 'header' and 'rows' with "
            f"{', '.join(SUMMARY_ROW_KEYS)}); rerun 'hcci-mpc bench --out {out}'"
        )
    return doc


def assemble(out: Path, header: dict, groups: list[Path]) -> dict:
    """DIR/summary.json and DIR/summary.csv from the given group files (this run's settings only).

    What describes the rows (cases, plants, methods, cycles, seed, budget) is taken from the rows' own
    keys, never from the request, so a summary cannot claim settings its rows were not made with.
    """
    rows = [json.loads(p.read_text()) for p in groups]
    rows.sort(key=lambda r: (r["case"], r["plant"], r["method"], r["setting"] != "default", r["setting"]))
    keys = [r["key"] for r in rows]
    for name in ("cycles", "seed", "budget_ms"):
        values = sorted({k[name] for k in keys})
        header[name] = values[0] if len(values) == 1 else values
    header.update(
        {
            "cases": sorted({k["case"] for k in keys}),
            "plants": sorted({k["plant"] for k in keys}),
            "methods": sorted({k["method"] for k in keys}),
            "model_sha256": sorted({k["model_sha256"] for k in keys}),
        }
    )
    summary = {"header": header, "rows": rows}
    write_json(Path(out) / "summary.json", summary)
    flat = [_flatten(r) for r in rows]
    keys = sorted({k for r in flat for k in r}, key=lambda k: (k not in ("case", "plant", "method", "setting"), k))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    for r in flat:
        w.writerow(r)
    atomic_write_text(Path(out) / "summary.csv", buf.getvalue())
    return summary


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out
