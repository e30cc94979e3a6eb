"""The ECU answer, built only from saved results: which C step fits which ECU at which engine speed.

Run: ``python -m hcci_mpc.bench.ecu_answer results/ecu_in_the_loop`` (reads ``pil.json`` from
``python -m hcci_mpc.bench.pil_runs``, ``stress.json`` from ``python -m hcci_mpc.bench.stress`` and, where present,
``profile.json`` from ``python -m hcci_mpc.bench.ecu_profile``; writes ``README.md`` and ``ecu_fit.png`` there).

Per C step the worst case is the largest instruction count seen in its processor-in-the-loop runs (the engine
plant, cases 1-3, single precision, emulated M7) and over the stress set's cold states; the fit per ECU profile is
that worst case at the profile's worst CPI against its share of the engine cycle, 120/rpm s.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from hcci_mpc.embedded.profiles import RPM_RANGE, load_profiles, speed_text
from hcci_mpc.exceptions import DataFileError
from hcci_mpc.io import atomic_write_text

from .ecu_fit import plot_ecu_fit


def _load(folder: Path, name: str, required: bool = True) -> dict[str, Any] | None:
    path = folder / name
    if not path.exists() and not required:
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataFileError(f"{path}: cannot read it as the JSON its benchmark writes ({exc})") from exc


def _pil_table(pil: dict[str, Any]) -> list[str]:
    lines = [
        "| C step | case | core | precision | cycles | instructions median / p99 / max | moves vs the host build | loops together "
        "| RMSE IMEP [bar] / CA50 [deg] (PIL; host) | loss vs NMPC (PIL; host) | statuses |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in pil["rows"]:
        q, i, p, h = r["request"], r["instructions"], r["pil"], r["host"]
        loss = r.get("loss_vs_nmpc", {})
        lines.append(
            f"| {q['controller']} | {q['case']} | {q['target']} | {q['precision']} | {q['cycles']} | "
            f"{i['median']:,.0f} / {i['p99']:,.0f} / {i['max']:,} | {r['largest_move_difference_vs_host_build']:.1e} | "
            f"{'yes' if r['loops_stay_together'] else 'NO'} "
            f"({r['largest_move_difference_pil_loop_vs_host_loop']:.1e}) | {p['rmse_imep']:.4f} / {p['rmse_ca50']:.3f}; "
            f"{h['rmse_imep']:.4f} / {h['rmse_ca50']:.3f} | {100 * loss.get('pil', float('nan')):+.2f} %; "
            f"{100 * loss.get('host', float('nan')):+.2f} % | {p['statuses']} |"
        )
    return lines


def worst_cases(pil: dict[str, Any], stress: dict[str, Any]) -> dict[str, dict[str, dict[str, int]]]:
    """{target: {C step: {"closed loop": max over its single PIL runs, "stress set": max over its cold states}}} (the
    stress set is emulated on the M7 only)."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    for r in pil["rows"]:
        if r["request"]["precision"] == "single":
            w = out.setdefault(r["request"]["target"], {}).setdefault(r["request"]["controller"], {})
            w["closed loop"] = max(w.get("closed loop", 0), int(r["instructions"]["max"]))
    for r in stress["rows"]:
        e = r.get("emulated_m7_single_O2", {}).get("stress_set_cold")
        if e:
            out.setdefault("m7", {}).setdefault(r["controller"], {})["stress set"] = int(e["max"])
    return out


def _fit_table(worst: dict[str, dict[str, dict[str, int]]]) -> list[str]:
    """Per C step: its worst cases and the highest speed each profile fits it at (the profile's core's counts)."""
    profiles = list(load_profiles().values())
    head = " | ".join(f"{p.name} up to [rpm]" for p in profiles)
    lines = [
        f"| C step | M7 worst case: closed loop; stress set | M4: closed loop | {head} |",
        "|---|---|---|" + "---|" * len(profiles),
    ]
    kinds = ("closed loop", "stress set")
    for step in sorted({s for by_step in worst.values() for s in by_step}):
        m7, m4 = worst.get("m7", {}).get(step, {}), worst.get("m4", {}).get(step, {})
        cells = []
        for p in profiles:
            w = worst.get(p.target, {}).get(step, {})
            cells.append("; ".join(speed_text(p.max_rpm(w[k])) for k in kinds if k in w) or "not emulated")
        counts = "; ".join(f"{m7[k]:,}" if k in m7 else "-" for k in kinds)
        m4_text = f"{m4['closed loop']:,}" if "closed loop" in m4 else "-"
        lines.append(f"| {step} | {counts} | {m4_text} | " + " | ".join(cells) + " |")
    return lines


def write_answer(folder: Path) -> Path:
    """README.md and ecu_fit.png of the folder's saved results (read whole before anything is written)."""
    pil, stress = _load(folder, "pil.json"), _load(folder, "stress.json")
    pil_m4 = _load(folder, "pil_m4.json", required=False)
    profile = _load(folder, "profile.json", required=False)
    provenance = _load(folder, "provenance.json", required=False)
    assert pil is not None and stress is not None
    pil = {"rows": [*pil["rows"], *(pil_m4 or {"rows": []})["rows"]]}
    worst = worst_cases(pil, stress)
    figs: dict[str, Any] = {}
    for target, by_step in worst.items():
        for s, w in by_step.items():
            figs.setdefault(s, {"emulated_by_target": {}})["emulated_by_target"][target] = {"instructions": {"max": max(w.values())}}
    lines = [
        "# The ECU answer: the firmware drives the engine",
        "",
        "Built by `python -m hcci_mpc.bench.ecu_answer` from the files beside it; emulated instruction counts (unicorn), "
        f"not silicon. One engine cycle is 120/rpm s; an ECU profile gives the MPC a share of it ({RPM_RANGE[0]:,.0f}-"
        f"{RPM_RANGE[1]:,.0f} rpm). Toolchain: {pil['rows'][0].get('toolchain', '?')}.",
        "",
        "## Which C step fits which ECU (the worst case at the worst CPI)",
        "",
        *_fit_table(worst),
        "",
        "![fit across engine speeds](ecu_fit.png)",
        "",
        "## Processor in the loop: the firmware on the emulated core closes the loop with the virtual engine",
        "",
        *_pil_table(pil),
        "",
        "## The stress set: 10,000 cold states across the ELM's envelope",
        "",
        *_stress_lines(stress),
        "",
        *_profile_lines(profile),
        *_provenance_lines(provenance),
    ]
    plot_ecu_fit(figs, folder / "ecu_fit.png")
    path = folder / "README.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _stress_lines(stress: dict[str, Any]) -> list[str]:
    lines = [
        "| C step | host QP iterations (cold) median / p99 / max | the build's cap | binds on | states at a cap "
        "| M7 instructions, stress set: median / p99 / max (states) | M7, its closed loop: max |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in stress["rows"]:
        h, e = r["host_cold"]["iterations"], r.get("emulated_m7_single_O2", {})
        s, c = e.get("stress_set_cold", {}), e.get("closed_loop", {})
        lines.append(
            f"| {r['controller']} | {h['median']:.0f} / {h['p99']:.0f} / {h['max']} | {r.get('qp_cap', '-')} | "
            f"{r.get('states_where_the_cap_binds', '-')} | {r['states_at_the_cap']} | "
            f"{s.get('median', 0):,.0f} / {s.get('p99', 0):,.0f} / {s.get('max', 0):,} ({s.get('states', 0)}) | {c.get('max', 0):,} |"
        )
    return lines


def _provenance_lines(provenance: dict[str, Any] | None) -> list[str]:
    if not provenance:
        return []
    lines = ["## Where these files come from", ""]
    lines += [f"- `{name}`: commit {f['commit']}, `{f['command']}`" for name, f in provenance["files"].items()]
    return [*lines, *([f"- Since: {provenance['since']}"] if provenance.get("since") else []), ""]


def _profile_lines(profile: dict[str, Any] | None) -> list[str]:
    if not profile:
        return []
    lines = ["## Where the instructions go (M7 single -O2, case 2's recorded loop)", ""]
    for r in profile["rows"]:
        parts = ", ".join(f"{k} {100 * v / r['instructions_per_step']:.0f} %" for k, v in r["parts"].items())
        lines.append(f"- {r['controller']}: {r['instructions_per_step']:,.0f} per step: {parts}.")
    return [*lines, ""]


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    args = ap.parse_args(argv)
    path = write_answer(args.folder)
    print(path)
    return path


if __name__ == "__main__":
    main()
