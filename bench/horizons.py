"""``hcci-mpc bench --horizon 3,6,12,24,48``: the bench at each prediction horizon, and how each method's step grows.

At every N (Ny = Nu = N, or Nu = min(``--control-horizon``, N)) the whole bench runs into ``out/N<n>/`` (a bench
folder of its own, resumable, keyed by the horizon like every other setting), each method at its default setting.
A method whose clean median step exceeded the cycle budget (48 ms) in some case at one N is not run at the longer
ones (said in the results). From the saved summaries: ``horizons.json`` and ``horizons.csv`` (long format, one row
per case x plant x method x N: clean median and p99 step, per-state median, closed-loop loss vs NMPC at that N),
the growth exponent per method (the least-squares slope of log median clean step against log N over the horizons
from 6 to 48 it ran at, on the geometric mean over the cases), ``horizons.md`` and ``plots/horizon_growth.png``.
"""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.io import write_json
from hcci_mpc.model.elm import ELM

from . import methods as M
from .frontier import clean_p99
from .results import CYCLE_BUDGET_MS
from .run import run_bench
from .settings import BenchSettings

GROWTH_FROM, GROWTH_TO = 6, 48  # the horizons the growth exponent is fitted over [cycles]
COLUMNS = (
    "case",
    "plant",
    "method",
    "family",
    "n_y",
    "n_u",
    "clean_median_us",
    "clean_p99_us",
    "step_median_us",
    "inner_median_us",  # the solver's own time of its solve, where it reports one (acados' time_tot)
    "loss_vs_nmpc",
)


def _row(r: dict[str, Any], n_y: int, n_u: int) -> dict[str, Any]:
    clean = r.get("clean_us") or {}
    return {
        "case": r["case"],
        "plant": r["plant"],
        "method": r["method"],
        "family": M.capabilities_of(r).family,
        "n_y": n_y,
        "n_u": n_u,
        "clean_median_us": clean.get("median"),
        "clean_p99_us": clean_p99(r),
        "step_median_us": r["step_us"]["median"],
        "inner_median_us": (r.get("inner_us") or {}).get("median"),
        "loss_vs_nmpc": r.get("closed_loop_loss_vs_nmpc"),
    }


def growth(rows: list[dict[str, Any]]) -> dict[str, float | None]:
    """{method: the log-log slope of its median clean step against N between GROWTH_FROM and GROWTH_TO} (None with
    fewer than two horizons there); the step at each N is the geometric mean over the cases it ran."""
    out: dict[str, float | None] = {}
    for m in sorted({r["method"] for r in rows}):
        by_n: dict[int, list[float]] = {}
        for r in rows:
            if r["method"] == m and GROWTH_FROM <= r["n_y"] <= GROWTH_TO and r["clean_median_us"]:
                by_n.setdefault(r["n_y"], []).append(float(r["clean_median_us"]))
        if len(by_n) < 2:
            out[m] = None
            continue
        n = np.array(sorted(by_n), dtype=float)
        t = np.array([np.exp(np.mean(np.log(by_n[int(k)]))) for k in n])
        out[m] = float(np.polyfit(np.log(n), np.log(t), 1)[0])
    return out


def over_budget(rows: list[dict[str, Any]], method: str, n_y: int) -> float | None:
    """The method's worst clean median over the cases at ``n_y`` [us] if it exceeds the cycle budget, else None."""
    med = [float(r["clean_median_us"]) for r in rows if r["method"] == method and r["n_y"] == n_y and r["clean_median_us"]]
    worst = max(med, default=0.0)
    return worst if worst > CYCLE_BUDGET_MS * 1e3 else None


def run_horizons(
    model: ELM, out: Path, st: BenchSettings, horizons: tuple[int, ...], control_horizon: int | None, quiet: bool = False
) -> dict[str, Any]:
    """The bench at every horizon (see the module docstring); returns what ``horizons.json`` holds."""
    methods = list(st.methods) or M.all_methods(quick=st.quick)
    rows: list[dict[str, Any]] = []
    dropped: dict[str, str] = {}
    for n in horizons:
        n_u = min(control_horizon or n, n)
        here = tuple(m for m in methods if m not in dropped)
        if not here:
            break
        summary = run_bench(model, out / f"N{n}", replace(st, n_y=n, n_u=n_u, methods=here, ladder=False, emulate=False), quiet)
        rows += [_row(r, n, n_u) for r in summary["rows"] if r["setting"] == "default"]
        for m in here:
            worst = over_budget(rows, m, n)
            if worst is not None:
                dropped[m] = (
                    f"not run past N = {n}: its clean median step there was {worst / 1e3:.1f} ms, over the {CYCLE_BUDGET_MS:g} ms cycle"
                )
    doc = {"horizons": list(horizons), "control_horizon": control_horizon, "rows": rows, "growth": growth(rows), "dropped": dropped}
    write_json(out / "horizons.json", doc)
    with open(out / "horizons.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    write_horizon_report(out, doc)
    return doc


def _cell(rows: list[dict[str, Any]], method: str, n: int) -> str:
    rs = [r for r in rows if r["method"] == method and r["n_y"] == n]
    if not rs:
        return "-"
    med = np.exp(np.mean(np.log([float(r["clean_median_us"]) for r in rs])))
    return f"{med:,.0f} / {max(float(r['clean_p99_us']) for r in rs):,.0f}"


def _inner_table(rows: list[dict[str, Any]], ns: list[int]) -> list[str]:
    """The solvers' own time of their solve (acados' ``time_tot``) beside their clean step from Python, per N."""
    own = sorted({r["method"] for r in rows if r.get("inner_median_us")})
    if not own:
        return []
    lines = [
        "",
        "Solver's own time of its solve, median [us] (geometric mean over the cases), beside the clean step from Python:",
        "",
        "| method | " + " | ".join(f"N = {n}" for n in ns) + " |",
        "|---|" + "---|" * len(ns),
    ]
    for m in own:
        cells = []
        for n in ns:
            rs = [r for r in rows if r["method"] == m and r["n_y"] == n and r.get("inner_median_us")]
            if not rs:
                cells.append("-")
                continue
            inner = np.exp(np.mean(np.log([float(r["inner_median_us"]) for r in rs])))
            clean = np.exp(np.mean(np.log([float(r["clean_median_us"]) for r in rs])))
            cells.append(f"{inner:,.0f} of {clean:,.0f}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines


def write_horizon_report(out: Path, doc: dict[str, Any]) -> Path:
    """``horizons.md`` and the growth plot, from ``doc`` (what ``horizons.json`` holds) alone."""
    rows, ns = doc["rows"], doc["horizons"]
    by_growth = sorted(doc["growth"], key=lambda m: (doc["growth"][m] is None, doc["growth"][m] or 0.0))
    nu = "Ny" if not doc["control_horizon"] else f"min({doc['control_horizon']}, Ny)"
    lines = [
        "# The bench across horizons",
        "",
        f"Ny = {', '.join(map(str, ns))}; Nu = {nu}. "
        "Clean median / p99 step [us] (median: geometric mean over the cases; p99: the worst case), each method at its "
        f"default setting; growth = log-log slope of the median between N = {GROWTH_FROM} and {GROWTH_TO}.",
        "",
        "| method | family | " + " | ".join(f"N = {n}" for n in ns) + " | growth |",
        "|---|---|" + "---|" * len(ns) + "---|",
    ]
    fam = {r["method"]: r["family"] for r in rows}
    for m in by_growth:
        g = doc["growth"][m]
        lines.append(f"| {m} | {fam[m]} | " + " | ".join(_cell(rows, m, n) for n in ns) + f" | {'-' if g is None else f'N^{g:.2f}'} |")
    lines += _inner_table(rows, ns)
    lines += ["", *(f"- {m}: {why}" for m, why in doc["dropped"].items())]
    plot = _plot_growth(out / "plots" / "horizon_growth.png", rows, fam)
    lines += ["", f"![growth]({plot.relative_to(out).as_posix()})", ""]
    path = out / "horizons.md"
    path.write_text("\n".join(lines))
    return path


def _plot_growth(path: Path, rows: list[dict[str, Any]], fam: dict[str, str]) -> Path:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hcci_mpc.sim.plots import MARKERS

    colors = dict(zip(M.FAMILIES, ("tab:blue", "tab:orange", "tab:green", "tab:red")))
    fig, ax = plt.subplots(figsize=(8, 5))
    for i, m in enumerate(sorted(fam)):
        ns = sorted({r["n_y"] for r in rows if r["method"] == m})
        t = [np.exp(np.mean(np.log([float(r["clean_median_us"]) for r in rows if r["method"] == m and r["n_y"] == n]))) for n in ns]
        ax.plot(ns, t, marker=MARKERS[i % len(MARKERS)], color=colors.get(fam[m], "k"), lw=1, label=f"{m} ({fam[m]})")
    ax.axhline(CYCLE_BUDGET_MS * 1e3, color="red", ls=":", lw=1, label=f"{CYCLE_BUDGET_MS:g} ms cycle")
    ax.set(xscale="log", yscale="log", xlabel="horizon N = Ny [cycles]", ylabel="clean median step [us]")
    ns_all = sorted({r["n_y"] for r in rows})
    ax.set_xticks(ns_all, [str(n) for n in ns_all])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.subplots_adjust(left=0.1, right=0.62, bottom=0.12, top=0.95)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return path


__all__ = ["growth", "run_horizons", "write_horizon_report"]
