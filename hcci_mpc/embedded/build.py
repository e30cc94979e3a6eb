"""Build the one-call C step (``hcci_step.c``) for one model and configuration, with DAQP from its own sources.

The step is C99 written once (``hcci_step.c``, the controller contract); what depends on the model and the
configuration is generated: the CasADi functions it calls (the condensed QP, the verification, the observer, one
model step) and ``hcci_step_config.h`` (sizes, bounds, the gate's numbers, the warm-start shifts, a checksum).
DAQP is compiled from the source distribution of the pinned release on the package registry (downloaded once
into the compile cache by ``pip download``, its SHA-256 checked; never copied into this repository), with DAQP's
own flags, its allocations drawn from an arena inside the step's workspace.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
import tarfile
import tempfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.codegen import CompilerUnavailable, Library, build_library, cache_dir
from hcci_mpc.control.contract import COUNTERS, ROUND_OFF
from hcci_mpc.control.estimation import WARMUP, GateRule
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.condense import QPBuilder
from hcci_mpc.problem.config import HardBounds, MPCConfig
from hcci_mpc.problem.symbolic import SymbolicQP
from hcci_mpc.qp import dual_shift_index

#: The DAQP release the C step is built with, and the SHA-256 of its source distribution on PyPI.
DAQP_VERSION = "0.11.0"
DAQP_SDIST_SHA256 = "2f27baf18d2acca14186498e651b34e0bed455627e777d3fd8ba655e7e40f920"
#: DAQP's own compile flags (its setup.py) without its timer; its allocations go to the workspace's arena.
DAQP_FLAGS = ("-fassociative-math", "-fno-signed-zeros", "-fno-trapping-math")
ARENA_DEFINES = tuple(f"-D{f}=hcci_daqp_{f}" for f in ("malloc", "calloc", "free", "realloc"))
DAQP_SOURCES = ("api", "auxiliary", "avi", "bnb", "daqp", "daqp_prox", "eq_elim", "factorization", "hierarchical", "presolve", "utils")
PRIMAL_TOL = 1e-6  # DAQP's default, what the Python DAQP sessions verify against
PRIMAL_TOL_SINGLE = 1e-4  # the float build's (about 1e-7 relative on bounds of size 100-400, with margin)


def arena_reals(n: int, m: int) -> int:
    """DAQP's allocations for a QP of n variables and m rows, in reals: n (m + 2 n) + 4 (m + n) + 512. Measured peaks
    (every cycle re-solved soft, the largest): 1,886 reals at N = 3 (n 18, m 60; bound 2,552), 9,067 at N = 12 (n 45,
    m 132; bound 11,210), 91,255 at N = 48 (n 153, m 420; bound 113,882). DAQP does not check its allocations, so the
    bound must hold: tests check the peak against it."""
    return n * (m + 2 * n) + 4 * (m + n) + 512


HERE = Path(__file__).parent


def daqp_sources() -> Path:
    """DAQP's ``csrc`` folder of the pinned release, from the compile cache or downloaded once (SHA-256 checked)."""
    root = cache_dir() / f"daqp-{DAQP_VERSION}-src"
    done = root / "csrc" / ".complete"
    if done.exists() and (root / "csrc" / "LICENSE").exists():
        return root / "csrc"
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "pip", "download", f"daqp=={DAQP_VERSION}", "--no-binary", ":all:", "--no-deps", "-q", "-d", tmp]
        try:
            subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.SubprocessError) as exc:
            raise CompilerUnavailable(f"cannot download DAQP {DAQP_VERSION}'s sources from the package registry: {exc}") from exc
        sdist = Path(tmp) / f"daqp-{DAQP_VERSION}.tar.gz"
        digest = hashlib.sha256(sdist.read_bytes()).hexdigest() if sdist.exists() else "missing"
        if digest != DAQP_SDIST_SHA256:
            raise CompilerUnavailable(f"DAQP {DAQP_VERSION}'s source distribution has SHA-256 {digest}, not the pinned {DAQP_SDIST_SHA256}")
        root.mkdir(parents=True, exist_ok=True)
        with tarfile.open(sdist) as tar:
            members = [m for m in tar.getmembers() if "/csrc/" in m.name and (m.isfile() or m.isdir())]
            for m in members:
                m.name = m.name.split("/csrc/", 1)[1]
            tar.extractall(root / "csrc", members=members, filter="data")
            lic = tar.extractfile(f"daqp-{DAQP_VERSION}/LICENSE")
            (root / "csrc" / "LICENSE").write_bytes(lic.read() if lic else b"MIT (see https://github.com/darnstrom/daqp)\n")
    done.write_text(DAQP_SDIST_SHA256)
    return root / "csrc"


def _c_array(values: Any, fmt: str = "{:.17g}") -> str:
    vals = [fmt.format(float(v)) if fmt else str(int(v)) for v in np.ravel(values)]
    return "{" + ", ".join(vals) + "}"


def _c_bound(v: float) -> str:
    return "INFINITY" if v == np.inf else "-INFINITY" if v == -np.inf else f"{v:.17g}"


def config_header(model: ELM, config: MPCConfig, functions: list[Any], single: bool = False, kind: str = "linear") -> str:
    """``hcci_step_config.h`` for one model and configuration: sizes, bounds, constants, the checksum; ``single``:
    the float build (its DAQP tolerance ``PRIMAL_TOL_SINGLE``)."""
    builders = config.pair(lambda cfg: QPBuilder(cfg, n_states=model.n_outputs_))
    b0, b1 = builders[False], builders[True]
    nv, nc = max(b0.n_vars, b1.n_vars), max(b0.n_rows, b1.n_rows)
    shifts = [np.pad(dual_shift_index(b.blocks, b.n_rows), (0, nc - b.n_rows)) for b in (b0, b1)]
    bounds, rule = HardBounds.of(config), GateRule.of(model, config)
    slack = ROUND_OFF * max(1.0, float(np.max(np.abs(np.concatenate([config.u_min, config.u_max])))))
    defines = {
        "HCCI_NZ": model.n_outputs_,
        "HCCI_NU": len(config.u_min),
        "HCCI_P": len(config.tracked),
        "HCCI_N_Y": config.n_y,
        "HCCI_N_U": config.n_u,
        "HCCI_NV": nv,
        "HCCI_NC": nc,
        "HCCI_NV_0": b0.n_vars,
        "HCCI_NC_0": b0.n_rows,
        "HCCI_NV_1": b1.n_vars,
        "HCCI_NC_1": b1.n_rows,
        "HCCI_OFFSET": int(config.disturbance == "output"),
        "HCCI_BACKOFF": int(config.backoff_kappa > 0),
        "HCCI_SOFT_MODE": int(config.mode == "soft"),
        "HCCI_WARMUP": WARMUP,
        "HCCI_MAX_IN_ROW": config.gate_max_in_row,
        "HCCI_SINGLE": int(single),
        "HCCI_RTI": int(kind == "rti"),
        "HCCI_NFREE": config.n_y * len(b0.signal_index),
        "HCCI_PRIMAL_TOL": f"{PRIMAL_TOL_SINGLE if single else PRIMAL_TOL:.17g}",
        "HCCI_SLACK": f"{slack:.17g}",
        "HCCI_SZ_W": max(int(f.sz_w()) for f in functions) + 1,
        "HCCI_SZ_IW": max(int(f.sz_iw()) for f in functions) + 1,
        "HCCI_SZ_ARG": max(int(f.sz_arg()) for f in functions),
        "HCCI_SZ_RES": max(int(f.sz_res()) for f in functions),
        "HCCI_ARENA_BYTES": arena_reals(nv, nc) * (4 if single else 8),
        "HCCI_N_COUNTERS": len(COUNTERS),
        "HCCI_U_MIN": _c_array(config.u_min),
        "HCCI_U_MAX": _c_array(config.u_max),
        "HCCI_U_LO": _c_array(bounds.u_lo),
        "HCCI_U_HI": _c_array(bounds.u_hi),
        "HCCI_Y_MIN": "{" + ", ".join(_c_bound(v) for v in config.y_min) + "}",
        "HCCI_Y_MAX": "{" + ", ".join(_c_bound(v) for v in config.y_max) + "}",
        "HCCI_Z_LO": "{" + ", ".join(_c_bound(v) for v in rule.lo) + "}",
        "HCCI_Z_HI": "{" + ", ".join(_c_bound(v) for v in rule.hi) + "}",
        "HCCI_DUAL_SHIFT_0": _c_array(shifts[0], ""),
        "HCCI_DUAL_SHIFT_1": _c_array(shifts[1], ""),
    }
    defines |= {f"HCCI_C_{name.upper()}": i for i, name in enumerate(COUNTERS)}
    body = "\n".join(f"#define {k} {v}" for k, v in defines.items())
    defines["HCCI_CHECKSUM"] = f"{zlib.crc32(body.encode()) & 0x7FFFFFFF}UL"
    return "/* hcci_step_config.h: generated by hcci_mpc.embedded.build for one model and configuration */\n" + "\n".join(
        f"#define {k} {v}" for k, v in defines.items()
    )


#: The controllers written as one C step: the paper's linear MPC, and the SQP-RTI (measurement embedding).
KINDS = ("linear", "rti")


#: How the model-dependent functions are generated: SX (straight-line code, its size grows with the horizon) or MX
#: (the model's linearization as one function called per stage, matrix products as loops).
SYMBOLS = ("SX", "MX")


def step_functions(model: ELM, config: MPCConfig, kind: str = "linear", symbols: str = "SX") -> list[Any]:
    """The generated functions the C step of ``kind`` calls (CasADi, one model and configuration)."""
    S = SymbolicQP(model, config, symbols)
    if kind == "rti":
        qp = [S.ltv_lin(), S.ltv_mat(False), S.ltv_mat(True), S.ltv_vec(False), S.ltv_vec(True)]
    else:
        qp = [S.paper_qp(False), S.paper_qp(True)]
    fns = [*qp, S.verify(False), S.verify(True), S.elm_f()]
    return fns + ([S.observer()] if config.disturbance == "output" else [])


def step_library(model: ELM, config: MPCConfig, kind: str = "linear", symbols: str = "SX") -> Library:
    """The compiled C step of ``kind`` (one shared library: generated functions, ``hcci_step.c``, DAQP), cached."""
    csrc = daqp_sources()
    functions = step_functions(model, config, kind, symbols)
    config_h = config_header(model, config, functions, kind=kind)
    header = (HERE / "hcci_step.h").read_text().replace('#include "hcci_step_config.h"', config_h)
    step = (HERE / "hcci_step.c").read_text().replace('#include "hcci_step.h"', header)
    args = (
        f"-I{csrc / 'include'}",
        "-DHCCI_HOST_TIMER",
        *DAQP_FLAGS,
        *ARENA_DEFINES,
        *(str(csrc / "src" / f"{s}.c") for s in DAQP_SOURCES),
    )
    stamp = f"\n/* DAQP {DAQP_VERSION} sdist sha256 {DAQP_SDIST_SHA256}; build args: {' '.join(args)} */\n"
    key = hashlib.sha256(repr([model.to_dict(), config.to_dict(), kind, symbols]).encode()).hexdigest()[:12]
    return build_library(f"hcci_step_{kind}_{symbols.lower()}_{key}", functions, "\n" + step + stamp, extra_args=args)
