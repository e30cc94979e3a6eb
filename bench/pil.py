"""Processor in the loop: the exported firmware on the emulated ECU core drives the virtual engine, cycle by cycle.

``hcci-mpc pil --controller c-step-rti-daqp --case 2 --plant engine --target m7 --cycles 600``: the C step is
exported (``export-c``) in the asked precision and built as the PIL firmware (``make pil-m7``: the step and
``pil.c``, no trace, no replay) for the emulated Cortex-M7 or M4 (unicorn; its single-precision FPU, double in
software). Every engine cycle the plant's measured outputs, the input applied last cycle and the reference window
are written into the firmware's buffers, ``hcci_pil_step`` runs (its instructions counted), and the move it
returns is applied to the plant: the firmware, not the host, closes the loop.

Beside it, on the same outputs, the host build of the same export (``make lib``: the same sources, the same
precision) steps in lockstep: the largest move difference is the firmware's own error. And the host build's own
closed loop on a fresh plant of the same seed shows whether the two loops stay together. The closed-loop figures
are the bench's (IMEP/CA50 RMSE, Rmax windows, the closed-loop cost; the loss against NMPC with ``nmpc=True``).
Each cycle's emulated time is its instructions at the ECU profile's worst CPI and clock, against the profile's
share of the engine cycle at ``rpm`` (``hcci_mpc.embedded.profiles``).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from hcci_mpc.embedded.controller import FALLBACKS, STATUSES, VERDICTS
from hcci_mpc.embedded.export import export_c
from hcci_mpc.embedded.profiles import EcuProfile, get_profile, speed_text
from hcci_mpc.embedded.steps import c_step
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.closed_loop import ClosedLoopResult, run_closed_loop
from hcci_mpc.sim.metrics import closed_loop_cost, closed_loop_metrics
from hcci_mpc.sim.plants import make_plant

from .ecu import Emulated, build_elf, toolchain, toolchain_id
from .single_precision import SingleStep

TARGETS = ("m7", "m4")
PRECISIONS = ("single", "double")
MAX_CYCLES = 100_000
#: the bench's closed-loop figures kept per loop (hcci_mpc.sim.metrics)
KEPT_METRICS = ("rmse_imep", "rmse_ca50", "rmax_excursions", "rmax_window_share", "rmax_excursions_true", "closed_loop_cost")
TOGETHER = 1e-2  # two closed loops stay together when no move differs by more [FM mg/cycle, EVC and SOI deg]


@dataclass(frozen=True)
class PilRequest:
    """What one PIL run is: the C step, the case and plant, the emulated core, the precision, the cycles, the seed,
    the engine speed [rpm] and ECU profile (default: the first of the target's core), the optimization, and whether
    to run NMPC for the loss."""

    controller: str = "c-step-rti-daqp"
    case: int = 2
    plant: str = "engine"
    target: str = "m7"
    precision: str = "single"
    cycles: int = 600
    seed: int = 0
    rpm: float = 1800.0
    profile: str | None = None
    opt: str = "-O2"
    nmpc: bool = False
    share: float | None = None  # the MPC's share of the engine cycle (default: the profile's)

    def ecu_profile(self) -> EcuProfile:
        """Every field checked (before any work); the ECU profile."""
        from hcci_mpc.embedded.profiles import check_share, cycle_ms, load_profiles
        from hcci_mpc.sim.plants import PLANTS

        c_step(self.controller), get_case(self.case), PLANTS.get(self.plant)
        for name, value, allowed in (
            ("target", self.target, TARGETS),
            ("precision", self.precision, PRECISIONS),
            ("opt", self.opt, ("-O2", "-Os")),
        ):
            if value not in allowed:
                raise InputRangeError(f"--{name} must be one of {list(allowed)}, got {value!r}")
        if not 2 <= self.cycles <= MAX_CYCLES:
            raise InputRangeError(f"--cycles must be in [2, {MAX_CYCLES}], got {self.cycles}")
        cycle_ms(self.rpm)
        if self.share is not None:
            check_share(self.share)
        chosen = get_profile(self.profile) if self.profile else next(p for p in load_profiles().values() if p.target == self.target)
        if chosen.target != self.target:
            raise InputRangeError(f"--profile {chosen.name} is a {chosen.core} (target {chosen.target}), not --target {self.target}")
        return chosen

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class PilStep:
    """The firmware as a controller of :func:`~hcci_mpc.sim.closed_loop.run_closed_loop`: each step runs
    ``hcci_pil_step`` on the emulated core, and the host build of the same export on the same inputs."""

    em: Emulated
    host: SingleStep
    config: MPCConfig
    single: bool
    profile: EcuProfile
    deadline_us: float
    nz: int = 6
    instructions: list[int] = field(default_factory=list)
    host_diff: list[float] = field(default_factory=list)
    step_ticks: list[int] = field(default_factory=list)  # hcci_step's own duration on the firmware's clock
    status_differs: list[int] = field(default_factory=list)  # cycles whose status differs from the host build's

    def __post_init__(self) -> None:
        self.check = SimpleNamespace(z_shape=(self.nz,))

    @property
    def deadline_instructions(self) -> int:
        """The deadline in the firmware clock's ticks (instructions at the profile's worst CPI)."""
        return max(1, int(self.deadline_us * self.profile.clock_mhz / self.profile.cpi[1]))  # 0 would switch it off

    def reset(self) -> None:
        self.em.write_uint("hcci_pil_deadline", self.deadline_instructions)  # the step counts its own overruns
        self.em.call("hcci_pil_init")
        self.host.lib.hcci_init(self.host.ws)
        for kept in (self.instructions, self.host_diff, self.step_ticks, self.status_differs):
            kept.clear()

    @property
    def counters(self) -> dict[str, int]:
        """The firmware's own counters (its overruns against the deadline included)."""
        from hcci_mpc.control.contract import COUNTERS

        return {k: self.em.call("hcci_pil_counter", i) for i, k in enumerate(COUNTERS) if k != "audit_failed"}

    def harness_overruns(self) -> int:
        """The overruns the harness counts from the step's own durations on the firmware's clock (read after each
        step: ``hcci_last_step_ticks``); the firmware's counter must agree."""
        return sum(t > self.deadline_instructions for t in self.step_ticks)

    def step(self, z: np.ndarray, u_prev: np.ndarray, window: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        rc = self.em.pil_step(z, u_prev, window, self.single)
        n = self.em.count
        u = self.em.read_reals("hcci_pil_u", len(u_prev), self.single)
        status, fallback, verified, measurement, iterations = self.em.read_ints("hcci_pil_info", 5)
        self.step_ticks.append(self.em.call("hcci_pil_last_ticks"))
        u_host, rc_host = self.host.step(z, u_prev, window)
        self.instructions.append(n)
        self.host_diff.append(float(np.max(np.abs(u - u_host))))
        if rc not in range(len(STATUSES)):
            raise InputRangeError(f"the firmware's step returned {rc}, not a status, at cycle {len(self.instructions) - 1}")
        if rc_host != rc:  # a float decision taken the other way (e.g. the SQP's stop): counted, not fatal
            self.status_differs.append(len(self.instructions) - 1)
        t_us = self.profile.step_us(n)[1]
        info: dict[str, Any] = {"status": STATUSES[status], "fallback": FALLBACKS[fallback], "verified": bool(verified)}
        info |= {"measurement": VERDICTS[measurement], "iterations": iterations, "instructions": n}
        return u, info | {"t_step_us": t_us, "overrun": t_us > self.deadline_us}


@dataclass
class HostLoop:
    """The host build of the export as a controller: its own closed loop beside the firmware's."""

    host: SingleStep
    config: MPCConfig
    nz: int = 6

    def __post_init__(self) -> None:
        self.check = SimpleNamespace(z_shape=(self.nz,))

    def reset(self) -> None:
        self.host.lib.hcci_init(self.host.ws)

    @property
    def counters(self) -> dict[str, int]:
        return self.host.counters()

    def step(self, z: np.ndarray, u_prev: np.ndarray, window: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        u, rc = self.host.step(z, u_prev, window)
        return u, {"status": STATUSES[rc] if rc in range(len(STATUSES)) else "error", "t_step_us": float("nan")}


def _summary(res: ClosedLoopResult, cfg: MPCConfig, stepwise: bool) -> dict[str, Any]:
    m = closed_loop_metrics(res.z, res.u, res.reference, cfg, stepwise, res.z_true)
    return {k: m.get(k) for k in KEPT_METRICS if k in m} | {"statuses": res.statuses(), "counters": res.counters}


def _loops(model: ELM, req: PilRequest, prof: EcuProfile, tmp: Path) -> tuple[PilStep, ClosedLoopResult, ClosedLoopResult]:
    """(the firmware's controller, its closed loop, the host build's own closed loop) of one request."""
    cfg, single = get_case(req.case).config(), req.precision == "single"
    ref = get_case(req.case).reference(req.cycles, req.seed)
    folder = tmp / "export"
    export_c(model, cfg, folder, req.precision, case=req.case, cycles=2, step=req.controller)
    em = Emulated(build_elf(folder, req.target, req.opt, entry="pil"), req.target)
    pil = PilStep(em, SingleStep(folder, single), cfg, single, prof, prof.deadline_us(req.rpm, req.share), model.n_outputs_)
    res = run_closed_loop(make_plant(req.plant, model, cfg, req.seed), pil, ref)
    host = run_closed_loop(make_plant(req.plant, model, cfg, req.seed), HostLoop(SingleStep(folder, single), cfg, model.n_outputs_), ref)
    return pil, res, host


def run_pil(model: ELM, req: PilRequest) -> dict[str, Any]:
    """The PIL loop and its host twins (see the module docstring): per cycle and over the loop."""
    prof = req.ecu_profile()
    why = toolchain()
    if why:
        return {"not_measured": why, "request": req.to_dict()}
    with tempfile.TemporaryDirectory() as tmp:
        pil, res, host = _loops(model, req, prof, Path(tmp))
    cfg, stepwise = get_case(req.case).config(), get_case(req.case).stepwise
    n, apart = np.asarray(pil.instructions), float(np.max(np.abs(res.u - host.u)))
    out: dict[str, Any] = {
        "what": "processor in the loop: emulated instruction counts (unicorn), not measurements on silicon",
        "request": req.to_dict(),
        "precision": req.precision if req.precision == "single" else "double (in software on the single-precision FPU)",
        "profile": prof.to_dict(),
        "toolchain": toolchain_id(),
        "deadline_us": prof.deadline_us(req.rpm, req.share),
        "instructions": {"median": float(np.median(n)), "p99": float(np.percentile(n, 99)), "max": int(n.max())},
        "worst_us_at_worst_cpi": prof.step_us(int(n.max()))[1],
        "max_rpm_worst_case": prof.max_rpm(int(n.max()), req.share),
        "largest_move_difference_vs_host_build": float(max(pil.host_diff)),
        "largest_move_difference_pil_loop_vs_host_loop": apart,
        "loops_stay_together": bool(apart <= TOGETHER),
        "deadline_instructions": pil.deadline_instructions,
        "overruns": {"counted_by_the_firmware": res.counters["overruns"], "counted_by_the_harness": pil.harness_overruns()},
        "cycles_whose_status_differs_from_the_host_build": pil.status_differs,
        "pil": _summary(res, cfg, stepwise),
        "host": _summary(host, cfg, stepwise),
        "per_cycle": {
            "instructions": n.tolist(),
            "status": [i["status"] for i in res.infos],
            "fallback": [i["fallback"] for i in res.infos],
            "u": res.u.tolist(),
            "move_difference_vs_host_build": pil.host_diff,
        },
    }
    if req.nmpc:
        out["loss_vs_nmpc"] = _loss_vs_nmpc(model, req, out)
    return out


def _loss_vs_nmpc(model: ELM, req: PilRequest, out: dict[str, Any]) -> dict[str, float]:
    """The closed-loop cost of the PIL and host loops against IPOPT's NMPC on the same plant and seed."""
    from .methods import get_method

    cfg, ref = get_case(req.case).config(), get_case(req.case).reference(req.cycles, req.seed)
    nmpc = run_closed_loop(make_plant(req.plant, model, cfg, req.seed), get_method("nmpc-ipopt").controller(model, cfg), ref)
    j_ref = closed_loop_cost(nmpc.z, nmpc.u, ref, cfg)
    return {k: (out[k]["closed_loop_cost"] - j_ref) / j_ref for k in ("pil", "host")}


def summary_lines(doc: dict[str, Any]) -> list[str]:
    """What the command prints: one line per loop and the firmware's figures."""
    if "not_measured" in doc:
        return [doc["not_measured"]]
    r, i, p = doc["request"], doc["instructions"], doc["profile"]
    lines = [
        f"{r['controller']} case {r['case']} on the {r['plant']} plant, {r['cycles']} cycles, firmware on the emulated {p['core']} "
        f"({doc['precision']}, {r['opt']}): instructions median {i['median']:,.0f} p99 {i['p99']:,.0f} max {i['max']:,}",
        f"  {p['name']} ({p['clock_mhz']:g} MHz, CPI {p['cpi'][0]:g}-{p['cpi'][1]:g}): worst case {doc['worst_us_at_worst_cpi']:,.0f} us "
        f"vs {doc['deadline_us']:,.0f} us at {r['rpm']:g} rpm (share {r['share'] or p['mpc_share']:g}); "
        f"fits up to {speed_text(doc['max_rpm_worst_case'])} rpm",
        f"  moves vs the host build on the same outputs: {doc['largest_move_difference_vs_host_build']:.2g}; the PIL loop vs the host's "
        f"own loop: {doc['largest_move_difference_pil_loop_vs_host_loop']:.2g} ({'together' if doc['loops_stay_together'] else 'APART'})",
    ]
    for k in ("pil", "host"):
        s = doc[k]
        loss = f", loss vs NMPC {100 * doc['loss_vs_nmpc'][k]:+.2f} %" if "loss_vs_nmpc" in doc else ""
        lines.append(
            f"  {k:<4}: RMSE IMEP {s['rmse_imep']:.4f} bar, CA50 {s['rmse_ca50']:.3f} deg, Rmax excursions {s.get('rmax_excursions')}, "
            f"cost {s['closed_loop_cost']:.6g}{loss}, statuses {s['statuses']}"
        )
    return lines
