"""Figures (PNG, matplotlib Agg): identification data, multi-step predictions, closed loops."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hcci_mpc.constants import INPUT_NAMES, INPUT_UNITS, OUTPUT_NAMES, OUTPUT_UNITS, RMAX, RMAX_LIMIT, U_MAX, U_MIN  # noqa: E402

MARKERS = ("o", "s", "^", "v", "D", "P", "X", "<", ">", "h", "*", "p", "d", "8")


def method_style(methods: list[str]) -> dict[str, dict[str, Any]]:
    """A distinct colour and marker per method (tab20 colours, 14 markers), stable for a set of methods."""
    cmap = plt.get_cmap("tab20")
    return {m: {"color": cmap(i % 20), "marker": MARKERS[i % len(MARKERS)]} for i, m in enumerate(sorted(methods))}


def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)


def _finish(fig: Any, axes: Any, title: str, path: Path, legend: dict[str, Any] | None = None) -> Path:
    """The common end of every figure: tick size, legend (``legend=None``: none), title, cycle axis, PNG."""
    for ax in axes:
        ax.tick_params(labelsize=7)
    if legend is not None:
        axes[0].legend(fontsize=7, loc="upper right", **legend)
    axes[0].set_title(title, fontsize=9)
    axes[-1].set_xlabel("cycle")
    fig.subplots_adjust(left=0.13, right=0.98, top=0.96, bottom=0.07, hspace=0.12)  # fixed: tight_layout costs ~0.3 s a figure
    _save(fig, path)
    return path


def _ylabel(ax: Any, name: str, unit: str) -> None:
    ax.set_ylabel(f"{name}\n[{unit}]", fontsize=8)


def plot_multistep(windows: list, out_dir: Path | str, order: int = 1) -> list[Path]:
    """One figure per multi-step window: measured (blue) and predicted (red) outputs, like the paper's Fig. 5."""
    paths = []
    for i, (zt, zp) in enumerate(windows):
        fig, axes = plt.subplots(len(OUTPUT_NAMES), 1, figsize=(8, 9), sharex=True)
        k = np.arange(order, order + len(zt))
        for j, ax in enumerate(axes):
            ax.plot(k, zt[:, j], color="tab:blue", lw=0.7, label="data")
            ax.plot(k, zp[:, j], color="tab:red", lw=0.9, label=f"{len(zt)}-step prediction")
            _ylabel(ax, OUTPUT_NAMES[j], OUTPUT_UNITS[j])
        title = f"Multi-step prediction of the ELM, unseen MSAP set {i + 1}"
        paths.append(_finish(fig, axes, title, Path(out_dir) / f"msap_{i + 1}.png", legend={}))
    return paths


def plot_identification_data(ds, path: Path | str, n: int = 1000) -> Path:
    """A-PRBS inputs and measured outputs of the first ``n`` training cycles (the paper's Fig. 2)."""
    n = min(n, len(ds))
    fig, axes = plt.subplots(len(INPUT_NAMES) + len(OUTPUT_NAMES), 1, figsize=(8, 11), sharex=True)
    k = np.arange(n)
    for j, name in enumerate(INPUT_NAMES):
        axes[j].plot(k, ds.u[:n, j], color="tab:green", lw=0.8)
        _ylabel(axes[j], name, INPUT_UNITS[j])
    for j, name in enumerate(OUTPUT_NAMES):
        ax = axes[len(INPUT_NAMES) + j]
        ax.plot(k, ds.z[:n, j], color="tab:blue", lw=0.6)
        if ds.reference is not None and j < 2:
            ax.plot(k, ds.reference[:n, j], color="k", lw=0.8, ls="--", label="reference")
        _ylabel(ax, name, OUTPUT_UNITS[j])
    title = f"Identification data ({ds.meta.get('protocol', '?')} protocol), first {n} cycles"
    return _finish(fig, axes, title, Path(path))


#: Closed-loop series by label: (z (K+1, 6) measured outputs, u (K, 3) applied inputs).
Series = dict[str, tuple[np.ndarray, np.ndarray]]
COLORS = ("k", "tab:orange", "tab:blue", "tab:green", "tab:purple")


def plot_closed_loop(
    series: Series,
    reference: np.ndarray,
    states_path: Path | str,
    inputs_path: Path | str,
    title: str,
    rmax_limit: float | None = RMAX_LIMIT,
    u_min: Any = U_MIN,
    u_max: Any = U_MAX,
) -> tuple[Path, Path]:
    """The paper's closed-loop figures (Fig. 8a states with references, Fig. 8b inputs with limits)."""
    return (
        _plot_states(series, reference, Path(states_path), title, rmax_limit),
        _plot_inputs(series, Path(inputs_path), title, u_min, u_max),
    )


def _plot_states(series: Series, reference: np.ndarray, path: Path, title: str, rmax_limit: float | None) -> Path:
    fig, axes = plt.subplots(len(OUTPUT_NAMES), 1, figsize=(8, 10), sharex=True)
    for (label, (z, _)), color in zip(series.items(), COLORS):
        for j, ax in enumerate(axes):
            ax.plot(np.arange(len(z)), z[:, j], lw=0.7, color=color, label=label, alpha=0.8)
    k = np.arange(reference.shape[0])
    for j in range(reference.shape[1]):
        axes[j].plot(k, reference[:, j], "g--", lw=1.0, label="reference")
    if rmax_limit is not None:
        axes[RMAX].axhline(rmax_limit, color="red", ls=":", lw=1.2, label=f"Rmax limit {rmax_limit:g}")
    for j, ax in enumerate(axes):
        _ylabel(ax, OUTPUT_NAMES[j], OUTPUT_UNITS[j])
    return _finish(fig, axes, f"{title}: states", path, legend={"ncol": 3})


def _plot_inputs(series: Series, path: Path, title: str, u_min: Any, u_max: Any) -> Path:
    fig, axes = plt.subplots(len(INPUT_NAMES), 1, figsize=(8, 6), sharex=True)
    for (label, (_, u)), color in zip(series.items(), COLORS):
        for j, ax in enumerate(axes):
            ax.plot(np.arange(len(u)), u[:, j], lw=0.8, color=color, label=label, alpha=0.8)
    for j, ax in enumerate(axes):
        ax.axhline(u_min[j], color="red", ls=":", lw=1.2)
        ax.axhline(u_max[j], color="red", ls=":", lw=1.2)
        _ylabel(ax, INPUT_NAMES[j], INPUT_UNITS[j])
    return _finish(fig, axes, f"{title}: inputs (actuator limits dotted red)", path, legend={})
