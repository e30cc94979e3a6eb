"""Figures (PNG, matplotlib Agg) of the identification: data and multi-step predictions."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .signals import INPUT_NAMES, INPUT_UNITS, OUTPUT_NAMES, OUTPUT_UNITS  # noqa: E402


def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)


def plot_multistep(windows: list, out_dir: Path | str, order: int = 1) -> list[Path]:
    """One figure per multi-step window: measured (blue) and predicted (red) outputs, like the paper's Fig. 5."""
    paths = []
    for i, (zt, zp) in enumerate(windows):
        fig, axes = plt.subplots(len(OUTPUT_NAMES), 1, figsize=(8, 9), sharex=True)
        k = np.arange(order, order + len(zt))
        for j, ax in enumerate(axes):
            ax.plot(k, zt[:, j], color="tab:blue", lw=0.7, label="data")
            ax.plot(k, zp[:, j], color="tab:red", lw=0.9, label=f"{len(zt)}-step prediction")
            ax.set_ylabel(f"{OUTPUT_NAMES[j]}\n[{OUTPUT_UNITS[j]}]", fontsize=8)
            ax.tick_params(labelsize=7)
        axes[0].legend(fontsize=7, loc="upper right")
        axes[0].set_title(f"Multi-step prediction of the ELM, unseen MSAP set {i + 1}", fontsize=9)
        axes[-1].set_xlabel("cycle")
        fig.tight_layout()
        p = Path(out_dir) / f"msap_{i + 1}.png"
        _save(fig, p)
        paths.append(p)
    return paths


def plot_identification_data(ds, path: Path | str, n: int = 1000) -> Path:
    """A-PRBS inputs and measured outputs of the first ``n`` training cycles (the paper's Fig. 2)."""
    n = min(n, len(ds))
    fig, axes = plt.subplots(len(INPUT_NAMES) + len(OUTPUT_NAMES), 1, figsize=(8, 11), sharex=True)
    k = np.arange(n)
    for j, name in enumerate(INPUT_NAMES):
        axes[j].plot(k, ds.u[:n, j], color="tab:green", lw=0.8)
        axes[j].set_ylabel(f"{name}\n[{INPUT_UNITS[j]}]", fontsize=8)
    for j, name in enumerate(OUTPUT_NAMES):
        ax = axes[len(INPUT_NAMES) + j]
        ax.plot(k, ds.z[:n, j], color="tab:blue", lw=0.6)
        if ds.reference is not None and j < 2:
            ax.plot(k, ds.reference[:n, j], color="k", lw=0.8, ls="--", label="reference")
        ax.set_ylabel(f"{name}\n[{OUTPUT_UNITS[j]}]", fontsize=8)
    for ax in axes:
        ax.tick_params(labelsize=7)
    axes[0].set_title(f"Identification data ({ds.meta.get('protocol', '?')} protocol), first {n} cycles", fontsize=9)
    axes[-1].set_xlabel("cycle")
    fig.tight_layout()
    _save(fig, Path(path))
    return Path(path)


def plot_closed_loop_states(results: dict, path: Path | str, title: str, rmax_limit: float | None = 3.5) -> Path:
    """State trajectories (IMEP, CA50, Pmax, Rmax, torque, lambda) with references, like the paper's Fig. 8a.

    ``results`` maps a label (e.g. a solver) to a ClosedLoopResult; the first one's reference is drawn.
    """
    fig, axes = plt.subplots(len(OUTPUT_NAMES), 1, figsize=(8, 10), sharex=True)
    first = next(iter(results.values()))
    k = np.arange(first.z.shape[0])
    for (label, res), color in zip(results.items(), ("tab:blue", "tab:orange", "tab:green", "tab:purple")):
        for j, ax in enumerate(axes):
            ax.plot(k, res.z[:, j], lw=0.7, color=color, label=label)
    for j in range(2):
        axes[j].plot(k, first.reference[:, j], "k--", lw=1.0, label="reference")
    if rmax_limit is not None:
        axes[3].axhline(rmax_limit, color="red", ls=":", lw=1.2, label=f"Rmax limit {rmax_limit:g}")
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"{OUTPUT_NAMES[j]}\n[{OUTPUT_UNITS[j]}]", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7, loc="upper right", ncol=3)
    axes[3].legend(fontsize=7, loc="upper right")
    axes[0].set_title(title, fontsize=9)
    axes[-1].set_xlabel("cycle")
    fig.tight_layout()
    _save(fig, Path(path))
    return Path(path)


def plot_closed_loop_inputs(results: dict, path: Path | str, title: str, u_min, u_max) -> Path:
    """Control trajectories (FM, EVC, SOI) with the actuator limits dotted red, like the paper's Fig. 8b."""
    fig, axes = plt.subplots(len(INPUT_NAMES), 1, figsize=(8, 6), sharex=True)
    for (label, res), color in zip(results.items(), ("tab:blue", "tab:orange", "tab:green", "tab:purple")):
        k = np.arange(res.u.shape[0])
        for j, ax in enumerate(axes):
            ax.plot(k, res.u[:, j], lw=0.8, color=color, label=label)
    for j, ax in enumerate(axes):
        ax.axhline(u_min[j], color="red", ls=":", lw=1.2)
        ax.axhline(u_max[j], color="red", ls=":", lw=1.2)
        ax.set_ylabel(f"{INPUT_NAMES[j]}\n[{INPUT_UNITS[j]}]", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[0].set_title(title, fontsize=9)
    axes[-1].set_xlabel("cycle")
    fig.tight_layout()
    _save(fig, Path(path))
    return Path(path)
