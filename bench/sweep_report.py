"""The report of a sweep (``hcci-mpc report DIR`` on a sweep folder): intervals per method, distribution plots."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hcci_mpc.io import atomic_write_text  # noqa: E402
from hcci_mpc.sim.metrics import labels, sweep_keys  # noqa: E402
from hcci_mpc.sim.plots import method_style  # noqa: E402

SHOWN = (
    ("closed_loop_loss_vs_nmpc", "closed-loop loss vs NMPC", 100.0, "%"),
    ("rmse_imep", "RMSE IMEP", 1.0, "bar"),
    ("rmse_ca50", "RMSE CA50", 1.0, "deg"),
    ("tail_err_imep", "IMEP error, last 30 cycles of each step", 1.0, "bar"),
    ("tail_err_ca50", "CA50 error, last 30 cycles of each step", 1.0, "deg"),
    ("rmax_share_true", "true Rmax above the limit", 100.0, "% of cycles"),
    ("rmax_window_share_true", "20-cycle windows above the limit", 100.0, "%"),
    ("fallbacks", "fallbacks", 1.0, "cycles"),
)


def shown() -> tuple[tuple[str, str, float, str], ...]:
    """The built-in columns, then every registered metric's labelled sweep key."""
    extra = [(k, *lab) for k, lab in labels().items() if k in sweep_keys() and k not in {c[0] for c in SHOWN}]
    return (*SHOWN, *extra)


def _cell(stats: dict[str, Any], scale: float) -> str:
    if not stats or stats.get("mean") is None:
        return "-"
    m, lo, hi = (stats.get(k) for k in ("mean", "ci95_low", "ci95_high"))
    assert m is not None
    if lo is None or hi is None:
        return f"{scale * m:.3g} (n = 1, no interval)"
    return f"{scale * m:.3g} [{scale * lo:.3g}, {scale * hi:.3g}]"


HOLDS = (0.05, 0.02)  # a method holds the Rmax limit: true Rmax above it on <= 5 % of cycles, <= 2 % of windows


def _holds(a: dict[str, Any]) -> str:
    """Whether a constrained case held its Rmax limit (mean over seeds), said plainly either way."""
    share, windows = a["rmax_share_true"].get("mean"), a["rmax_window_share_true"].get("mean")
    if a["case"] != 2 or share is None or windows is None:
        return "-"
    return "yes" if share <= HOLDS[0] and windows <= HOLDS[1] else "**no: loses the constraint**"


def _table(agg: list[dict[str, Any]]) -> list[str]:
    columns = shown()
    head = " | ".join(f"{label} [{unit}]" for _, label, _, unit in columns)
    lines = [f"| case | plant | method | disturbance | n | holds Rmax | {head} |", "|---|---|---|---|---|---|" + "---|" * len(columns)]
    for a in agg:
        cells = " | ".join(_cell(a.get(k) or {}, scale) for k, _, scale, _ in columns)
        lines.append(f"| {a['case']} | {a['plant']} | {a['method']} | {a['disturbance']} | {a['rmse_imep']['n']} | {_holds(a)} | {cells} |")
    return lines


def _box(rows: list[dict[str, Any]], metric: str, label: str, scale: float, path: Path) -> Path:
    """One box per (method, disturbance), one panel per plant, the metric's spread across seeds and cases."""
    plants = sorted({r["plant"] for r in rows})
    keys = sorted({(r["method"], r["disturbance"]) for r in rows})
    style = method_style(sorted({k[0] for k in keys}))
    fig, axes = plt.subplots(1, len(plants), figsize=(5 * len(plants), 0.4 * len(keys) + 2), squeeze=False)
    for ax, plant in zip(axes[0], plants):
        data = [
            [scale * r[metric] for r in rows if (r["method"], r["disturbance"]) == k and r["plant"] == plant and r.get(metric) is not None]
            for k in keys
        ]
        parts = ax.boxplot([d or [float("nan")] for d in data], orientation="horizontal", patch_artist=True)
        for patch, k in zip(parts["boxes"], keys):
            patch.set_facecolor(style[k[0]]["color"])
        ax.set_yticks(range(1, len(keys) + 1), [f"{m} ({d})" for m, d in keys], fontsize=7)
        ax.set_xlabel(label, fontsize=8)
        ax.set_title(f"plant {plant}", fontsize=9)
    fig.suptitle(f"{label}: spread across seeds and cases", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return path


def write_sweep_report(out: Path, summary: dict[str, Any]) -> Path:
    """DIR/report.md and DIR/plots from a sweep's saved summary: its aggregate, and its rows for the plots."""
    from .sweep import with_loss_vs_nmpc

    rows = with_loss_vs_nmpc(summary["rows"])
    hdr = summary["header"]
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    lines = [
        "# hcci-mpc sweep report",
        "",
        f"Code `{hdr['code']}`; {hdr['tasks']} closed loops; {hdr['timing']}.",
        "",
        "Each cell: mean [95 % t-interval of the mean] across seeds. Holds Rmax (case 2): the true Rmax above "
        f"the limit on at most {100 * HOLDS[0]:g} % of cycles and {100 * HOLDS[1]:g} % of 20-cycle windows.",
        "",
        *_table(summary["aggregate"]),
        "",
        "## Plots",
        "",
    ]
    for metric, label, scale, unit in (SHOWN[0], SHOWN[5]):
        p = _box([r for r in rows if r.get(metric) is not None], metric, f"{label} [{unit}]", scale, plots / f"sweep_{metric}.png")
        lines += [f"![{label}]({p.relative_to(out)})", ""]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
