"""The report's summary plots, from saved results only: the frontier, accuracy against speed, step times.

Colour is the method's family (linear MPC + QP solver, RTI, SQP, NMPC, from its declared capabilities), the
marker tells the methods of one family apart; legends sit outside the axes; a panel shows at most
``MAX_SERIES`` methods (the rest go to further panels, family by family); times are the clean timing pass's.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hcci_mpc.sim.plots import MARKERS  # noqa: E402

from . import frontier  # noqa: E402
from .frontier import clean_p99  # noqa: E402
from .methods import FAMILIES, NMPC, all_methods, capabilities_of, get_method  # noqa: E402
from .results import CYCLE_BUDGET_MS, shifted_geomean  # noqa: E402

MAX_SERIES = 10  # methods per panel
FAMILY_COLORS = dict(zip(FAMILIES, ("tab:blue", "tab:orange", "tab:green", "tab:red")))


def family_style(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """{method: colour of its family, a marker distinct within the family}."""
    fam = {r["method"]: capabilities_of(r).family for r in rows}
    style = {}
    for f in FAMILIES:
        for i, m in enumerate(sorted(m for m in fam if fam[m] == f)):
            style[m] = {"color": FAMILY_COLORS[f], "marker": MARKERS[i % len(MARKERS)]}
    return style


def panels_of(rows: list[dict[str, Any]]) -> list[list[str]]:
    """The methods in panels of at most MAX_SERIES, by family (a family larger than that spans several)."""
    fam = {r["method"]: capabilities_of(r).family for r in rows}
    ordered = [m for f in FAMILIES for m in sorted(m for m in fam if fam[m] == f)]
    out: list[list[str]] = []
    for m in ordered:
        if not out or len(out[-1]) == MAX_SERIES:
            out.append([])
        out[-1].append(m)
    return out


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return path


def plot_frontier(rows: list[dict[str, Any]], path: Path) -> Path:
    """Closed-loop loss vs NMPC against the clean p99 step per method (defaults, all cases), the Pareto frontier drawn;
    methods that failed a cycle or fell back are hollow (not eligible for the frontier)."""
    pts = [p for p in frontier.points(rows) if p.method != NMPC]
    front = sorted((p for p in pts if p.method in frontier.pareto(pts)), key=lambda p: p.p99_us)
    style = family_style(rows)
    fig, ax = plt.subplots(figsize=(9, 5))
    for p in pts:
        s = style[p.method]
        ax.plot(p.p99_us, 100 * p.loss, ls="none", ms=8, marker=s["marker"], mec=s["color"], mfc=s["color"] if p.eligible else "none")
        ax.plot([], [], ls="none", marker=s["marker"], color=s["color"], label=f"{p.method}{' *' if p in front else ''}")
    if front:
        ax.step([p.p99_us for p in front], [100 * p.loss for p in front], where="post", color="k", lw=1, label="Pareto frontier (*)")
    for us, name in ((CYCLE_BUDGET_MS * 1e3, "48 ms"), (1e3, "1 ms"), (100.0, "100 us")):
        ax.axvline(us, color="grey", ls=":", lw=1)
        ax.text(us, 1.0, f" {name}", transform=ax.get_xaxis_transform(), fontsize=7, va="top")
    ax.set(xscale="log", xlabel="clean p99 step [us] (worst case)", ylabel="closed-loop loss vs NMPC [%] (mean over cases)")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title("The frontier: loss against step time (hollow: failed a cycle or fell back)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.subplots_adjust(left=0.09, right=0.66, bottom=0.11, top=0.93)
    return _save(fig, path)


def _ladder_points(method: str, settings: dict[str, list[dict[str, Any]]], key: str, shift_us: float) -> list[tuple[float, float, str]]:
    """(clean p99 step [us], p95 suboptimality, setting) along the method's ladder, finite points only."""
    pts = []
    for setting, rs in settings.items():
        t = shifted_geomean([clean_p99(r) for r in rs], shift_us)
        e = max((float(v) if (v := (r.get(key) or {}).get("p95")) is not None else np.nan for r in rs), default=np.nan)
        pts.append((t, max(abs(e), 1e-16) if np.isfinite(e) else np.nan, setting))
    order = get_method(method).ladder.order() if method in set(all_methods()) else []
    pts.sort(key=lambda p: order.index(p[2]) if p[2] in order else len(order))  # along the ladder, numerically
    return [p for p in pts if np.isfinite(p[1])]  # a method that failed on every cycle has no point


def _accuracy_panel(ax: Any, methods: list[str], by_method: dict[str, Any], key: str, style: dict[str, Any], shift_us: float) -> None:
    for method in methods:
        first = next(iter(by_method[method].values()))[0]
        if key == "subopt_qp" and capabilities_of(first).judged_on != "paper-qp":
            continue  # NMPC, the RTI and the SQP do not solve the paper's QP: judged on the nonlinear panel
        pts = _ladder_points(method, by_method[method], key, shift_us)
        lad = [p for p in pts if p[2] != "default"] or pts
        if not lad:
            continue
        ax.plot([p[0] for p in lad], [p[1] for p in lad], ms=4, lw=1, label=method, **style[method])
        for p in (p for p in pts if p[2] == "default"):  # the method's own defaults: a large open marker
            ax.plot(p[0], p[1], ms=11, ls="none", mfc="none", mec=style[method]["color"], marker=style[method]["marker"])
    ax.set(xscale="log", yscale="log")
    ax.grid(True, which="both", alpha=0.3)


def plot_accuracy_vs_speed(rows: list[dict[str, Any]], path: Path, budget_ms: float, shift_us: float) -> Path:
    """Suboptimality (QP, nonlinear) against the clean p99 step along each method's ladder; one row of two panels per
    group of at most MAX_SERIES methods (by family), legend outside."""
    by_method: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for r in rows:
        by_method.setdefault(r["method"], {}).setdefault(r["setting"], []).append(r)
    style, groups = family_style(rows), panels_of(rows)
    height = 4.5 * len(groups) + 0.6
    fig, axes = plt.subplots(len(groups), 2, figsize=(14, height), squeeze=False)
    for row_axes, methods in zip(axes, groups):
        for ax, key in zip(row_axes, ("subopt_qp", "subopt_nl")):
            _accuracy_panel(ax, methods, by_method, key, style, shift_us)
            ax.axvline(CYCLE_BUDGET_MS * 1e3, color="red", ls="--", lw=1, label="48 ms (one cycle, 2500 rpm)")
            ax.axvline(budget_ms * 1e3, color="orange", ls="--", lw=1, label=f"{budget_ms:g} ms embedded budget")
            ax.set_xlabel("clean p99 step [us] (shifted geometric mean over cases)", fontsize=8)
        row_axes[0].set_ylabel("QP suboptimality p95 (vs the exact QP optimum)", fontsize=8)
        row_axes[1].set_ylabel("nonlinear suboptimality p95 (vs NMPC)", fontsize=8)
        row_axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    axes[0][0].set_title("the paper's QP: accuracy against speed (colour: family; large open marker: defaults)", fontsize=9)
    axes[0][1].set_title("nonlinear accuracy against speed (NMPC included)", fontsize=9)
    fig.subplots_adjust(left=0.06, right=0.8, bottom=0.7 / height, top=1 - 0.35 / height, wspace=0.22, hspace=0.3)
    return _save(fig, path)


def plot_time_distributions(out: Path, rows: list[dict[str, Any]], path: Path, budget_ms: float) -> Path:
    """The clean pass's step per method (defaults, all cases and plants), sorted by median, coloured by family; in
    panels of at most MAX_SERIES methods."""
    style, data = family_style(rows), {}
    for method in sorted({r["method"] for r in rows}):
        t: list[float] = []
        for row in (r for r in rows if r["method"] == method and r["setting"] == "default"):
            with open(out / row["files"]["rows"]) as fh:
                t += [float(r.get("clean_us") or r["step_us"]) for r in csv.DictReader(fh)]
        if t:
            data[method] = t
    order = sorted(data, key=lambda m: float(np.median(data[m])))
    chunks = [order[i : i + MAX_SERIES] for i in range(0, len(order), MAX_SERIES)] or [[]]
    height = 0.35 * sum(map(len, chunks)) + 2.2 * len(chunks)
    fig, axes = plt.subplots(len(chunks), 1, figsize=(9, height), squeeze=False)
    for ax, chunk in zip(axes[:, 0], chunks):
        if chunk:
            box = ax.boxplot(
                [data[m] for m in chunk], orientation="horizontal", whis=(1, 99), flierprops={"markersize": 2}, patch_artist=True
            )
            for patch, m in zip(box["boxes"], chunk):
                patch.set(facecolor=style[m]["color"], alpha=0.5)
            ax.set_yticks(range(1, len(chunk) + 1), chunk, fontsize=7)
        ax.axvline(CYCLE_BUDGET_MS * 1e3, color="red", ls="--", lw=1, label="48 ms")
        ax.axvline(budget_ms * 1e3, color="orange", ls="--", lw=1, label=f"{budget_ms:g} ms")
        ax.set_xscale("log")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[-1, 0].set_xlabel("step in the clean timing pass [us] (whiskers 1-99 %; colour: family)")
    axes[0, 0].set_title("step time per method at its default settings, all cases and plants, by median", fontsize=9)
    fig.subplots_adjust(left=0.25, right=0.85, bottom=0.6 / height, top=1 - 0.35 / height, hspace=0.25)
    return _save(fig, path)


__all__ = ["family_style", "panels_of", "plot_accuracy_vs_speed", "plot_frontier", "plot_time_distributions"]
