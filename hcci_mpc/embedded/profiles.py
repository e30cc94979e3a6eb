"""ECU profiles (``hcci_mpc/data/ecu_profiles.json``): the engine cycle's deadline at a speed, and whether a step of a
given instruction count fits it.

One engine cycle is 720 crank degrees, 120/rpm seconds (66.7 ms at 1800 rpm, 48 ms at 2500 rpm, 20 ms at 6000 rpm);
the MPC gets a share of it. A step of ``n`` instructions takes ``n`` x CPI / clock on a profile's core (a CPI
range: an assumption per core, stated in the file). It fits at a speed when its worst case (the largest count, the
highest CPI) is within the share of the cycle.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.exceptions import InputRangeError

PROFILES_FILE = Path(__file__).parent.parent / "data" / "ecu_profiles.json"
RPM_RANGE = (1000.0, 6000.0)  # the speeds the answer and its figure cover [rpm]


def cycle_ms(rpm: float) -> float:
    """One engine cycle (720 crank degrees) at ``rpm`` [ms]."""
    rpm = float(rpm)
    if not (np.isfinite(rpm) and rpm > 0):
        raise InputRangeError(f"rpm must be a finite speed above 0, got {rpm:g}")
    return 120e3 / rpm


def speed_text(rpm: float) -> str:
    """A highest fitting speed as the answer states it, rounded down (a speed it states, it fits): past the range
    ">= 6,000", below it "< 1,000" [rpm]."""
    lo, hi = RPM_RANGE
    return f">= {hi:,.0f}" if rpm >= hi else f"< {lo:,.0f}" if rpm < lo else f"{math.floor(rpm):,}"


def check_share(share: float) -> float:
    """The MPC's share of the cycle, in (0, 1]."""
    share = float(share)
    if not (0.0 < share <= 1.0):
        raise InputRangeError(f"share must be in (0, 1] (the part of one engine cycle given to the MPC), got {share:g}")
    return share


@dataclass(frozen=True)
class EcuProfile:
    """One ECU class: its core, the emulated target whose instruction counts apply (m7, m4), its clock [MHz], its
    cycles per instruction (best, worst) and the share of the engine cycle given to the MPC."""

    name: str
    core: str
    target: str
    clock_mhz: float
    cpi: tuple[float, float]
    mpc_share: float
    example: str = ""
    cpi_basis: str = ""

    def step_us(self, instructions: float) -> tuple[float, float]:
        """A step of ``instructions`` on this core, at its best and worst CPI [us]."""
        return (instructions * self.cpi[0] / self.clock_mhz, instructions * self.cpi[1] / self.clock_mhz)

    def deadline_us(self, rpm: float, share: float | None = None) -> float:
        """The MPC's share of one engine cycle at ``rpm`` [us]."""
        return check_share(self.mpc_share if share is None else share) * cycle_ms(rpm) * 1e3

    def fits(self, worst_instructions: float, rpm: float, share: float | None = None) -> bool:
        """Whether the worst case (``worst_instructions`` at the worst CPI) is within the deadline at ``rpm``."""
        return self.step_us(worst_instructions)[1] <= self.deadline_us(rpm, share)

    def max_rpm(self, worst_instructions: float, share: float | None = None) -> float:
        """The highest speed at which the worst case fits [rpm] (inf for a step of no instructions)."""
        t_s = self.step_us(worst_instructions)[1] * 1e-6
        s = check_share(self.mpc_share if share is None else share)
        if t_s <= 0:
            return float("inf")
        rpm = 120.0 * s / t_s
        while not self.fits(worst_instructions, rpm, share):  # the float rounding of the division: step down to a fit
            rpm = float(np.nextafter(rpm, 0.0))
        return rpm

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _profile(d: dict[str, Any]) -> EcuProfile:
    try:
        p = EcuProfile(
            str(d["name"]),
            str(d["core"]),
            str(d["target"]),
            float(d["clock_mhz"]),
            (float(d["cpi"][0]), float(d["cpi"][1])),
            float(d["mpc_share"]),
            str(d.get("example", "")),
            str(d.get("cpi_basis", "")),
        )
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputRangeError(f"{PROFILES_FILE.name}: a profile lacks or mistypes a field ({exc!r}): {d}") from exc
    if not (p.clock_mhz > 0 and 0 < p.cpi[0] <= p.cpi[1] and p.target in ("m7", "m4")):
        raise InputRangeError(f"{PROFILES_FILE.name}: profile {p.name!r} needs clock_mhz > 0, 0 < cpi[0] <= cpi[1], target m7 or m4")
    check_share(p.mpc_share)
    return p


@lru_cache(maxsize=2)
def load_profiles(path: Path = PROFILES_FILE) -> dict[str, EcuProfile]:
    """The ECU profiles by name (the file's order)."""
    doc = json.loads(Path(path).read_text())
    return {p.name: p for p in map(_profile, doc["profiles"])}


def get_profile(name: str) -> EcuProfile:
    """The profile called ``name``; an unknown name is an error listing the known ones."""
    profiles = load_profiles()
    if name not in profiles:
        raise InputRangeError(f"unknown ECU profile {name!r}; known: {', '.join(profiles)}")
    return profiles[name]


def fit_table(worst: dict[str, dict[str, float]], share: float | None = None) -> list[dict[str, Any]]:
    """Per method and profile: the worst case's time (at the worst CPI) and the highest speed it fits, from
    ``worst`` = {method: {target: worst-case instructions}} (a target not measured for a method is left out)."""
    rows = []
    for method, by_target in worst.items():
        for p in load_profiles().values():
            n = by_target.get(p.target)
            if n is None:
                continue
            rpm = p.max_rpm(n, share)
            rows.append(
                {
                    "method": method,
                    "profile": p.name,
                    "worst_instructions": n,
                    "worst_us": p.step_us(n)[1],
                    "max_rpm": rpm,
                    "fits_1800_rpm": p.fits(n, 1800.0, share),
                    "fits_6000_rpm": p.fits(n, 6000.0, share),
                }
            )
    return rows
