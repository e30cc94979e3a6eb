"""The bench's ECU answer: which C step fits which ECU profile at which engine speed (built from saved results).

A C step's worst case on a profile is the largest instruction count of its emulated firmware on the profile's core
(the states the bench emulated; ``hcci-mpc pil`` and the stress set give longer runs) at the profile's worst CPI
and clock. It fits at a speed when that is within the profile's share of the engine cycle, 120/rpm seconds
(``hcci_mpc.embedded.profiles``). The host budgets (48 ms, 1 ms, 100 us) stay the report's second axis.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hcci_mpc.embedded.profiles import RPM_RANGE, load_profiles, speed_text  # noqa: E402


def worst_by_target(c_step: dict[str, Any] | None) -> dict[str, dict[str, int]]:
    """{method: {target: its largest emulated instruction count}} from the header's C-step figures."""
    out: dict[str, dict[str, int]] = {}
    for method, f in (c_step or {}).items():
        if not isinstance(f, dict):
            continue
        by_target = f.get("emulated_by_target") or ({"m7": f["emulated"]} if "instructions" in f.get("emulated", {}) else {})
        worst = {t: int(e["instructions"]["max"]) for t, e in by_target.items() if isinstance(e, dict) and "instructions" in e}
        if worst:
            out[method] = worst
    return out


def fit_section(c_step: dict[str, Any] | None, losses: dict[str, float]) -> list[str]:
    """The answer per ECU profile (the best C step at the highest speed, by closed-loop loss) and the fit table;
    ``losses``: {method: closed-loop loss vs NMPC}. Empty when nothing was emulated."""
    worst = worst_by_target(c_step)
    if not worst:
        return []
    profiles = list(load_profiles().values())
    lines = [
        f"On an engine control unit (one engine cycle is 120/rpm s; the MPC gets the profile's share of it; {RPM_RANGE[0]:,.0f}"
        f"-{RPM_RANGE[1]:,.0f} rpm; emulated instruction counts, worst over the emulated states, at the worst CPI):",
        "",
    ]
    for p in profiles:
        fits = {m: p.max_rpm(w[p.target]) for m, w in worst.items() if p.target in w}
        top = [m for m, r in fits.items() if r >= RPM_RANGE[1]]
        pool = top or [m for m, r in fits.items() if r >= RPM_RANGE[0]]
        head = f"- **{p.name}** ({p.core} at {p.clock_mhz:g} MHz, CPI {p.cpi[0]:g}-{p.cpi[1]:g}, share {p.mpc_share:g}): "
        if not pool:
            lines.append(head + f"no C step fits even at {RPM_RANGE[0]:,.0f} rpm.")
            continue
        best = min(pool, key=lambda m: (losses.get(m, np.inf), -fits[m]))
        n = worst[best][p.target]
        lines.append(
            head + f"**{best}** fits up to {speed_text(fits[best])} rpm (worst case {n:,} instructions, {p.step_us(n)[1]:,.0f} us, "
            f"against {p.deadline_us(RPM_RANGE[1]):,.0f} us at {RPM_RANGE[1]:,.0f} rpm); {len(top)} of {len(fits)} C steps fit every speed."
        )
    lines += ["", "| C step | " + " | ".join(f"{p.name}: up to [rpm]" for p in profiles) + " |", "|---|" + "---|" * len(profiles)]
    for m, w in worst.items():
        cells = [speed_text(p.max_rpm(w[p.target])) if p.target in w else "not emulated" for p in profiles]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines + ["", "![ECU fit](plots/ecu_fit.png)", ""]


def plot_ecu_fit(c_step: dict[str, Any] | None, path: Path) -> Path | None:
    """Per profile: the MPC's deadline across the engine speeds and each C step's worst case (at the worst CPI)."""
    worst = worst_by_target(c_step)
    if not worst:
        return None
    profiles = list(load_profiles().values())
    rpm = np.linspace(*RPM_RANGE, 101)
    fig, axes = plt.subplots(1, len(profiles), figsize=(4.2 * len(profiles), 3.6), sharey=True)
    for ax, p in zip(np.atleast_1d(axes), profiles):
        ax.plot(rpm, [p.deadline_us(r) for r in rpm], "k-", lw=2, label=f"deadline ({p.mpc_share:g} of 120/rpm)")
        for m, w in worst.items():
            if p.target in w:
                ax.axhline(p.step_us(w[p.target])[1], lw=1, ls="--", label=m)
        ax.set_yscale("log")
        ax.set_xlabel("engine speed [rpm]")
        ax.set_title(f"{p.name}: {p.core} {p.clock_mhz:g} MHz", fontsize=9)
    np.atleast_1d(axes)[0].set_ylabel("time [us] (worst case at the worst CPI)")
    np.atleast_1d(axes)[-1].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.subplots_adjust(left=0.07, right=0.8, bottom=0.15, top=0.9, wspace=0.08)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return path
