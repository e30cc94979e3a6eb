"""Markdown report of an identification run, built from its summary dict only."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hcci_mpc.io import atomic_write_text


def _f(x: float, nd: int = 4) -> str:
    return f"{x:.{nd}f}"


def _accuracy(s: dict[str, Any]) -> list[str]:
    """Title, model and the prediction-accuracy table beside the paper's figures."""
    hp = s["hyperparameters"]
    return [
        "# ELM identification of the virtual HCCI engine",
        "",
        f"Package {s['package_version']}; protocol **{s['protocol']}**; sizes {s['sizes']} cycles; "
        f"data seeds {s['seeds']['datasets']}; ELM random_state {s['seeds']['elm_random_state']}.",
        f"Model: n_hidden {hp['n_hidden']}, ridge {hp['ridge']:g}, order {hp['order']}, {hp['activation']} "
        f"(selected by: {hp['selected_by']}); **{s['n_params']} parameters** "
        f"((n+m) n_h + n_h + n_h n; paper: {s['paper']['n_params']}).",
        "",
        "## Prediction accuracy (the paper's RMSE: outputs scaled to [-1, 1], summed over the 6 outputs)",
        "",
        f"| model | one-step (test, {s['sizes']['test']} cycles) | {s['horizon']}-step (MSAP, {s['sizes']['msap']} cycles) |",
        "|---|---|---|",
        f"| ELM, ours | {_f(s['rmse_one_step'])} | {_f(s['rmse_600_step'])} |",
        f"| ELM, paper (real engine) | {_f(s['paper']['rmse_one_step'])} | {_f(s['paper']['rmse_600_step'])} |",
        f"| linear ARX, same order and data | {_f(s['rmse_arx_one_step'])} | {_f(s['rmse_arx_600_step'])} |",
        f"| measurement-noise floor | {_f(s['noise_floor'])} | {_f(s['noise_floor'])} |",
        "",
        f"Ratio {s['horizon']}-step / one-step: {s['rmse_ratio_600_to_one_step']:.3f} (required <= 1.2). "
        "The noise floor is the RMSE that a perfect model of the noise-free engine would score "
        "against measured data; process noise (cycle-to-cycle variability) is unpredictable too, "
        "so the reachable floor lies above it. The paper's figures are on real-engine data with its "
        "own scaling ranges, so they are reference points, not targets.",
        "",
    ]


def _tables(s: dict[str, Any]) -> list[str]:
    """Protocol comparison, cross-validation table and scaling bounds."""
    lines = [
        "## Protocols compared (same hyper-parameters; scaled with the default model's training ranges)",
        "",
        "| trained on | tested on | one-step | multi-step |",
        "|---|---|---|---|",
    ]
    for r in s["protocol_comparison"]:
        lines.append(f"| {r['trained_on']} | {r['tested_on']} | {_f(r['rmse_one_step'])} | {_f(r['rmse_600_step'])} |")
    lines += [
        "",
        "## Cross-validation (blocked folds of the training set, one-step RMSE)",
        "",
        "| order | n_hidden | ridge | RMSE (mean) | std over folds | parameters |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(s["cv_table"], key=lambda r: r["rmse_cv"]):
        mark = " **(best)**" if r["best"] else (" (paper)" if (r["n_hidden"], r["ridge"], r["order"]) == (20, 1e-3, 1) else "")
        lines.append(
            f"| {r['order']} | {r['n_hidden']} | {r['ridge']:g} | {_f(r['rmse_cv'])}{mark} | {_f(r['rmse_cv_std'])} | {r['n_params']} |"
        )
    lines += [
        "",
        "## Scaling bounds (training min / max, physical units)",
        "",
        "| signal | min | max |",
        "|---|---|---|",
    ]
    for n, lo, hi in zip(s["input_names"], s["u_min"], s["u_max"]):
        lines.append(f"| {n} | {lo:.4g} | {hi:.4g} |")
    for n, lo, hi in zip(s["output_names"], s["z_min"], s["z_max"]):
        lines.append(f"| {n} | {lo:.4g} | {hi:.4g} |")
    return lines


def write_report(s: dict[str, Any], path: Path | str, with_plots: bool = True) -> None:
    """Write ``report.md`` from an :func:`hcci_mpc.model.identify.identify` summary."""
    lines = _accuracy(s) + _tables(s)
    if with_plots:
        lines += ["", "## Figures", "", "![identification data](plots/aprbs_data.png)", ""]
        n_windows = s["sizes"]["msap"] // s["horizon"]
        lines += [f"![multi-step prediction {i}](plots/msap_{i}.png)" for i in range(1, n_windows + 1)]
    atomic_write_text(path, "\n".join(lines) + "\n")
