"""Experiment design on the virtual engine: A-PRBS signals, two protocols, data sets.

Data convention (one row per engine cycle k): ``u[k]`` is the input applied in
cycle k and ``z[k]`` the output measured *before* it (the previous cycle's
combustion), so the model learns z[k+1] = f(z[k], u[k]) exactly as the paper's
z(k+1) = f(z(k), u(k)). A closed-loop controller sees z[k] and chooses u[k].

Protocols
---------
``open-loop``  A-PRBS on FM, EVC and SOI over the whole actuator box.
``closed-loop`` (default, the paper's protocol): A-PRBS references of IMEP and CA50
    given to a PI controller (FM for IMEP, EVC for CA50) while SOI is an A-PRBS
    dither. It keeps the engine where the MPC will run it (the paper's reference
    ranges), spends few cycles in the misfire corner of the box, and still excites
    all three actuators.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from hcci_mpc import __version__
from hcci_mpc.constants import (
    CA50,
    EVC,
    FM,
    IMEP,
    INPUT_NAMES,
    INPUT_UNITS,
    N_INPUTS,
    N_OUTPUTS,
    OUTPUT_NAMES,
    OUTPUT_UNITS,
    U_MAX,
    U_MIN,
    U_NOMINAL,
)
from hcci_mpc.engine.virtual import EngineParams, VirtualEngine
from hcci_mpc.exceptions import DataFileError, InputRangeError
from hcci_mpc.io import atomic_write_npz, atomic_write_text

PROTOCOLS = ("closed-loop", "open-loop")
DEFAULT_PROTOCOL = "closed-loop"
#: Paper sizes (section III-C): training, test and multi-step (MSAP) test cycles.
PAPER_SIZES = {"train": 16000, "test": 7000, "msap": 2400}


def aprbs(
    n_cycles: int,
    lo: ArrayLike,
    hi: ArrayLike,
    hold_min: int,
    hold_max: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Amplitude-modulated PRBS, shape (n_cycles, d).

    Per channel, levels uniform in [lo, hi] held for a uniform random number of
    cycles in [hold_min, hold_max] (inclusive).
    """
    lo = np.atleast_1d(np.asarray(lo, dtype=float))
    hi = np.atleast_1d(np.asarray(hi, dtype=float))
    if lo.shape != hi.shape or np.any(hi < lo):
        raise InputRangeError("aprbs: lo and hi must have the same shape with lo <= hi")
    if not (1 <= hold_min <= hold_max):
        raise InputRangeError(f"aprbs: need 1 <= hold_min <= hold_max, got {hold_min}, {hold_max}")
    if n_cycles < 1:
        raise InputRangeError(f"aprbs: n_cycles must be >= 1, got {n_cycles}")
    out = np.empty((n_cycles, lo.size))
    for j in range(lo.size):
        k = 0
        while k < n_cycles:
            h = int(rng.integers(hold_min, hold_max + 1))
            out[k : k + h, j] = rng.uniform(lo[j], hi[j])
            k += h
    return out


@dataclass(frozen=True)
class ProtocolSettings:
    """Settings of both protocols (units of the signals)."""

    hold_min: int = 5  # cycles
    hold_max: int = 25
    # closed loop: reference ranges and PI gains
    imep_ref: tuple[float, float] = (2.5, 3.3)  # bar
    ca50_ref: tuple[float, float] = (-12.0, -3.5)  # deg
    ref_hold: tuple[int, int] = (10, 40)  # cycles
    kp_fm: float = 2.0  # mg per bar
    ki_fm: float = 3.0  # mg per bar per cycle
    kp_evc: float = -0.3  # deg EVC per deg CA50
    ki_evc: float = -0.6  # deg EVC per deg CA50 per cycle
    soi_dither: tuple[float, float] = (272.0, 375.0)  # deg aCTDC


@dataclass
class Dataset:
    """One experiment: aligned inputs u (K, 3) and pre-cycle outputs z (K, 6)."""

    u: np.ndarray
    z: np.ndarray
    meta: dict = field(default_factory=dict)
    reference: np.ndarray | None = None  # (K, 2) IMEP, CA50 for closed loop

    def __len__(self) -> int:
        return self.u.shape[0]

    def content_hash(self) -> str:
        """SHA-256 of the float64 bytes of u then z."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.u, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(self.z, dtype=np.float64).tobytes())
        return h.hexdigest()

    def segment(self, start: int, stop: int) -> Dataset:
        """Rows [start, stop) as a new data set (same metadata)."""
        ref = None if self.reference is None else self.reference[start:stop]
        return Dataset(self.u[start:stop], self.z[start:stop], dict(self.meta), ref)


def run_experiment(
    protocol: str,
    n_cycles: int,
    seed: int,
    *,
    params: EngineParams | None = None,
    settings: ProtocolSettings | None = None,
    process_noise: bool = True,
    measurement_noise: bool = True,
    warmup: int = 200,
) -> Dataset:
    """Run one protocol on a fresh virtual engine; every random draw comes from ``seed``."""
    if protocol not in PROTOCOLS:
        raise InputRangeError(f"protocol must be one of {list(PROTOCOLS)}, got {protocol!r}")
    params = params or EngineParams()
    st = settings or ProtocolSettings()
    ss_engine, ss_signal = np.random.SeedSequence(seed).spawn(2)
    engine_seed = int(ss_engine.generate_state(1)[0])
    rng = np.random.default_rng(ss_signal)
    eng = VirtualEngine(params, process_noise=process_noise, measurement_noise=measurement_noise, seed=engine_seed)
    z = eng.step(U_NOMINAL)
    for _ in range(max(1, warmup) - 1):
        z = eng.step(U_NOMINAL)
    if protocol == "open-loop":
        U, Z, ref = _open_loop(eng, z, n_cycles, st, rng)
    else:
        U, Z, ref = _closed_loop(eng, z, n_cycles, st, rng)
    meta = {
        "protocol": protocol,
        "seed": int(seed),
        "n_cycles": int(n_cycles),
        "process_noise": bool(process_noise),
        "measurement_noise": bool(measurement_noise),
        "warmup": int(warmup),
        "engine_params": params.to_dict(),
        "protocol_settings": _settings_dict(st),
    }
    return Dataset(U, Z, meta, ref)


def _open_loop(
    eng: VirtualEngine, z: np.ndarray, n_cycles: int, st: ProtocolSettings, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, None]:
    """A-PRBS on all three actuators over the box."""
    U = aprbs(n_cycles, U_MIN, U_MAX, st.hold_min, st.hold_max, rng)
    Z = np.empty((n_cycles, N_OUTPUTS))
    for k in range(n_cycles):
        Z[k] = z
        z = eng.step(U[k])
    return U, Z, None


def _closed_loop(
    eng: VirtualEngine, z: np.ndarray, n_cycles: int, st: ProtocolSettings, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A-PRBS references of IMEP and CA50 to PI loops (FM, EVC; anti-windup), SOI an A-PRBS dither."""
    ref = aprbs(n_cycles, [st.imep_ref[0], st.ca50_ref[0]], [st.imep_ref[1], st.ca50_ref[1]], st.ref_hold[0], st.ref_hold[1], rng)
    soi = aprbs(n_cycles, st.soi_dither[0], st.soi_dither[1], st.hold_min, st.hold_max, rng)[:, 0]
    U = np.empty((n_cycles, N_INPUTS))
    Z = np.empty((n_cycles, N_OUTPUTS))
    integ = np.array(U_NOMINAL[:2], dtype=float)  # integrator states, FM and EVC
    for k in range(n_cycles):
        Z[k] = z
        e_imep = ref[k, 0] - z[IMEP]
        e_ca50 = ref[k, 1] - z[CA50]
        u = np.array([integ[0] + st.kp_fm * e_imep, integ[1] + st.kp_evc * e_ca50, soi[k]])
        u_sat = np.clip(u, U_MIN, U_MAX)
        # conditional integration (anti-windup): integrate only while unsaturated
        if u_sat[FM] == u[FM]:
            integ[0] = np.clip(integ[0] + st.ki_fm * e_imep, U_MIN[FM], U_MAX[FM])
        if u_sat[EVC] == u[EVC]:
            integ[1] = np.clip(integ[1] + st.ki_evc * e_ca50, U_MIN[EVC], U_MAX[EVC])
        U[k] = u_sat
        z = eng.step(u_sat)
    return U, Z, ref


def _settings_dict(st: ProtocolSettings) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in st.__dict__.items()}


def make_datasets(
    protocol: str,
    seed: int,
    sizes: dict[str, int] | None = None,
    **kwargs,
) -> dict[str, Dataset]:
    """Training, test and MSAP sets from separate seeded runs (seeds seed, seed+1, seed+2)."""
    sizes = dict(PAPER_SIZES if sizes is None else sizes)
    return {name: run_experiment(protocol, int(n), seed + i, **kwargs) for i, (name, n) in enumerate(sizes.items())}


# ---------------------------------------------------------------- file I/O
def save_dataset(ds: Dataset, path: Path | str) -> tuple[Path, Path]:
    """Save as ``path.npz`` (arrays) plus ``path.json`` (seed, protocol, columns, hash)."""
    base = Path(path).with_suffix("")
    arrays = {"u": ds.u, "z": ds.z}
    if ds.reference is not None:
        arrays["reference"] = ds.reference
    atomic_write_npz(base.with_suffix(".npz"), arrays)
    sidecar = {
        "format": "hcci-mpc/dataset",
        "format_version": 1,
        "package_version": __version__,
        "convention": "row k: u[k] applied in cycle k, z[k] measured before it; model z[k+1] = f(z[k], u[k])",
        "columns": {
            "u": [f"{n} [{s}]" for n, s in zip(INPUT_NAMES, INPUT_UNITS)],
            "z": [f"{n} [{s}]" for n, s in zip(OUTPUT_NAMES, OUTPUT_UNITS)],
            "reference": ["IMEP [bar]", "CA50 [deg]"] if ds.reference is not None else [],
        },
        "n_rows": len(ds),
        "sha256": ds.content_hash(),
        **ds.meta,
    }
    atomic_write_text(base.with_suffix(".json"), json.dumps(sidecar, indent=1))
    return base.with_suffix(".npz"), base.with_suffix(".json")


def load_dataset(path: Path | str) -> Dataset:
    """Load a data set saved by :func:`save_dataset`, checking shapes and the hash."""
    base = Path(path).with_suffix("")
    try:
        meta = json.loads(base.with_suffix(".json").read_text())
        with np.load(base.with_suffix(".npz"), allow_pickle=False) as f:
            u, z = f["u"], f["z"]
            ref = f["reference"] if "reference" in f.files else None
    except (OSError, ValueError, KeyError) as exc:
        raise DataFileError(f"cannot read data set {base}: {exc}") from exc
    if meta.get("format") != "hcci-mpc/dataset":
        raise DataFileError(f"{base}.json is not an hcci-mpc data set (format={meta.get('format')!r})")
    if u.ndim != 2 or u.shape[1] != 3 or z.shape != (u.shape[0], 6):
        raise DataFileError(f"{base}.npz: expected u (K, 3) and z (K, 6), got {u.shape} and {z.shape}")
    ds = Dataset(u, z, meta, ref)
    if ds.content_hash() != meta.get("sha256"):
        raise DataFileError(f"{base}: content hash does not match its sidecar (file changed or corrupt)")
    return ds
