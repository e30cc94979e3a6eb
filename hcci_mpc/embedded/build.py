"""Build the one-call C step (``hcci_step.c``) for one model and configuration, with DAQP from its own sources.

The step is C99 written once: ``hcci_step.c`` (the controller contract), ``hcci_qp.c`` (the condensed QP, its
check and warm start, as loops over the horizon) and one QP solver behind ``hcci_qp_solver.h``
(:mod:`hcci_mpc.embedded.qp_solvers`), each file its own translation unit. What depends on the model is generated: the CasADi functions of
the ELM alone (one step and its Jacobians, one step, the observer update), whose size does not depend on the
horizon; what depends on the configuration is data, ``hcci_step_config.h`` (sizes, the predicted signals, weights,
bounds, the bound rows of one stage, the gate's numbers, a checksum), written from the Python package's own
description of the QP (:class:`hcci_mpc.problem.condense.QPBuilder`).
DAQP is compiled from the source distribution of the pinned release on the package registry (downloaded once
into the compile cache, its SHA-256 checked; never copied into this repository), with DAQP's own flags, its
allocations drawn from an arena inside the step's workspace (``hcci_qp_daqp.c``).
"""

from __future__ import annotations

import contextlib
import hashlib
import html
import os
import re
import subprocess
import sys
import tarfile
import tempfile
import urllib.parse
import urllib.request
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.codegen import CompilerUnavailable, Library, build_library, cache_dir, compiler, file_sha256, run_compiler
from hcci_mpc.control.contract import COUNTERS, ROUND_OFF
from hcci_mpc.control.estimation import WARMUP, GateRule
from hcci_mpc.io import atomic_write_text
from hcci_mpc.model.elm import ELM
from hcci_mpc.problem.condense import QPBuilder
from hcci_mpc.problem.config import HardBounds, MPCConfig
from hcci_mpc.problem.symbolic import SymbolicQP

from .qp_solvers import PRIMAL_TOL, PRIMAL_TOL_SINGLE, QPSolverC, qp_solver

#: The DAQP release the C step is built with, and the SHA-256 of its source distribution on PyPI.
DAQP_VERSION = "0.11.0"
DAQP_SDIST_SHA256 = "2f27baf18d2acca14186498e651b34e0bed455627e777d3fd8ba655e7e40f920"
#: DAQP's own compile flags (its setup.py) without its timer; its allocations go to the workspace's arena.
DAQP_FLAGS = ("-fassociative-math", "-fno-signed-zeros", "-fno-trapping-math")
ARENA_DEFINES = tuple(f"-D{f}=hcci_daqp_{f}" for f in ("malloc", "calloc", "free", "realloc"))
DAQP_SOURCES = ("api", "auxiliary", "avi", "bnb", "daqp", "daqp_prox", "eq_elim", "factorization", "hierarchical", "presolve", "utils")


HERE = Path(__file__).parent


def _download_sdist(dest: Path) -> None:
    """DAQP's source distribution into ``dest``: from the package index's simple API (PEP 503; ``PIP_INDEX_URL`` or
    PyPI) directly, well under a second, else by ``pip download`` (some 8 s: pip prepares the sdist's metadata in a
    build environment first; it honours all of pip's configuration). The caller checks the file's SHA-256."""
    index = os.environ.get("PIP_INDEX_URL", "https://pypi.org/simple").rstrip("/")
    try:
        with urllib.request.urlopen(f"{index}/daqp/", timeout=20) as resp:
            page = resp.read().decode("utf-8", "replace")
        href = re.search(rf'href="([^"]*/{re.escape(dest.name)}[^"]*)"', page)
        if href is not None:
            url = urllib.parse.urljoin(f"{index}/daqp/", html.unescape(href.group(1)).split("#", 1)[0])
            with urllib.request.urlopen(url, timeout=60) as resp:
                dest.write_bytes(resp.read())
            return
    except (OSError, ValueError):
        pass  # no direct route to the index here: ask pip
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "download",
        f"daqp=={DAQP_VERSION}",
        "--no-binary",
        ":all:",
        "--no-deps",
        "-q",
        "-d",
        str(dest.parent),
    ]
    try:
        subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.SubprocessError) as exc:
        raise CompilerUnavailable(f"cannot download DAQP {DAQP_VERSION}'s sources from the package registry: {exc}") from exc


def daqp_sources() -> Path:
    """DAQP's ``csrc`` folder of the pinned release, from the compile cache or downloaded once (SHA-256 checked)."""
    root = cache_dir() / f"daqp-{DAQP_VERSION}-src"
    done = root / "csrc" / ".complete"
    if done.exists() and (root / "csrc" / "LICENSE").exists():
        return root / "csrc"
    with tempfile.TemporaryDirectory() as tmp:
        sdist = Path(tmp) / f"daqp-{DAQP_VERSION}.tar.gz"
        _download_sdist(sdist)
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


FLOAT = "float"  # the real format of a single-precision build: float literals, each the double's float rounding


def c_real(v: float, fmt: str) -> str:
    """A real as C: "{:.17g}" (double), or FLOAT: a float literal of the same value the cast would give."""
    return f"{float(np.float32(v))!r}f" if fmt == FLOAT else fmt.format(float(v))


def _c_array(values: Any, fmt: str = "{:.17g}") -> str:
    vals = [c_real(v, fmt) if fmt else str(int(v)) for v in np.ravel(values)]
    return "{" + ", ".join(vals) + "}"


def _c_bound(v: float, fmt: str = "{:.17g}") -> str:
    return "INFINITY" if v == np.inf else "-INFINITY" if v == -np.inf else c_real(v, fmt)


def _qp_tables(b: QPBuilder, real: str = "{:.17g}") -> dict[str, Any]:
    """The soft builder's description of one stage's bound rows, as the C tables of ``hcci_qp.c``."""
    sets = [(keep, vals, sign) for _name, keep, vals, sign in b.row_sets if len(keep)]
    pos = {s: k for k, s in enumerate(b.slack_signals)}
    rows = [(i, sign, float(v), pos[i]) for keep, vals, sign in sets for i, v in zip(keep, vals)]
    out: dict[str, Any] = {"HCCI_N_SETS": len(sets), "HCCI_K": len(rows), "HCCI_NSL": len(b.slack_signals)}
    if rows:
        out |= {
            "HCCI_SET_SIZE": _c_array([len(keep) for keep, _, _ in sets], ""),
            "HCCI_ROW_SIG": _c_array([r[0] for r in rows], ""),
            "HCCI_ROW_SIGN": _c_array([r[1] for r in rows], real),
            "HCCI_ROW_BOUND": _c_array([r[2] for r in rows], real),
            "HCCI_ROW_SLACK": _c_array([r[3] for r in rows], ""),
        }
    return out


def _sqp_options(single: bool, caps: dict[str, int]) -> dict[str, str]:
    """The SQP's stopping rule (:class:`hcci_mpc.control.sqp.SQPOptions`); the float build's is float-sized (its
    round-off is about 1e-7: a step or a decrease below that, or the rows met to 1e-8, is not measurable there); its
    budget per cycle from ``caps`` (``sqp_max_iter``, ``sqp_change_max_iter``; default the SQP's own, and 0)."""
    from hcci_mpc.control.sqp import ROUND_OFF as SQP_ROUND_OFF
    from hcci_mpc.control.sqp import SQPOptions

    o = SQPOptions()
    step, decrease, violation = (3e-4, 1e-6, PRIMAL_TOL_SINGLE) if single else (o.step_tol, o.decrease_tol, o.violation_tol)
    primal = max(violation, PRIMAL_TOL_SINGLE if single else PRIMAL_TOL)  # the solution's tolerance (sqp._sqp_solution)
    values = {
        "MAX_ITER": caps.get("sqp_max_iter", o.max_iter),
        "CHANGE_MAX_ITER": caps.get("sqp_change_max_iter", 0),
        "STEP_TOL": step,
        "DECREASE_TOL": decrease,
        "VIOLATION_TOL": violation,
    }
    values |= {"ROUND_OFF": 1e-6 if single else SQP_ROUND_OFF, "PRIMAL_TOL": primal}
    return {f"HCCI_SQP_{k}": f"{v:.17g}" if isinstance(v, float) else str(v) for k, v in values.items()}


def _bound_arrays(model: ELM, config: MPCConfig, real: str = "{:.17g}") -> dict[str, str]:
    """The weights, the bounds, the input check's box and the gate's plausible range, as C arrays."""
    c, bounds, rule = config, HardBounds.of(config), GateRule.of(model, config)

    def inf_ok(values: Any) -> str:
        return "{" + ", ".join(_c_bound(v, real) for v in values) + "}"

    out = {f"HCCI_{k.upper()}": _c_array(getattr(c, k), real) for k in ("q1", "q2", "du_min", "du_max", "u_min", "u_max")}
    out |= {"HCCI_U_LO": _c_array(bounds.u_lo, real), "HCCI_U_HI": _c_array(bounds.u_hi, real)}
    out |= {"HCCI_Y_MIN": inf_ok(c.y_min), "HCCI_Y_MAX": inf_ok(c.y_max), "HCCI_Z_LO": inf_ok(rule.lo), "HCCI_Z_HI": inf_ok(rule.hi)}
    return out


def _solver_defines(qs: QPSolverC, nv: int, na: int, nr: int, single: bool, max_iter: int | None) -> dict[str, Any]:
    """The QP solver's part of the header: which table the step calls, its iteration cap, its scratch size."""
    return {
        "HCCI_QP_SOLVER": qs.table,
        "HCCI_QP_MAX_ITER": qs.cap(nv, na) if max_iter is None else int(max_iter),
        "HCCI_ARENA_BYTES": qs.arena_bytes(nv, na, nr, 4 if single else 8),
        **qs.defines(single),
    }


def config_header(
    model: ELM,
    config: MPCConfig,
    functions: list[Any],
    single: bool = False,
    kind: str = "linear",
    solver: str = "daqp",
    caps: dict[str, int] | None = None,
) -> str:
    """``hcci_step_config.h`` for one model and configuration: sizes, the QP's description, bounds, constants, the
    checksum; ``single``: the float build (its tolerance ``PRIMAL_TOL_SINGLE``); ``solver``: a row of
    :data:`~hcci_mpc.embedded.qp_solvers.QP_SOLVERS`; ``caps``: the iteration caps ``hcci_init`` sets
    (``qp_max_iter``, ``sqp_max_iter``, ``sqp_change_max_iter``; default the solver's and the SQP's own)."""
    caps = caps or {}
    soft = config.pair(lambda cfg: QPBuilder(cfg, n_states=model.n_outputs_))[True]
    c, nd = config, soft.n_du
    real = FLOAT if single else "{:.17g}"  # the arrays' literals in the build's precision (no conversion warnings)
    tables = _qp_tables(soft, real)
    nv = nd + c.n_y * tables["HCCI_NSL"]
    na = nd + c.n_y * tables["HCCI_K"]
    nr = 4 * nd + c.n_y * (tables["HCCI_NSL"] + tables["HCCI_K"])  # one-sided rows: both sides of the moves' and inputs'
    slack = ROUND_OFF * max(1.0, float(np.max(np.abs(np.concatenate([config.u_min, config.u_max])))))
    defines = {
        "HCCI_NZ": model.n_outputs_,
        "HCCI_NU": len(config.u_min),
        "HCCI_P": len(config.tracked),
        "HCCI_N_Y": config.n_y,
        "HCCI_N_U": config.n_u,
        "HCCI_ND": nd,
        "HCCI_NS": len(soft.signal_index),
        "HCCI_NV": nv,
        "HCCI_NA": na,
        **tables,
        **_mode_flags(config, single, kind),
        "HCCI_NR": nr,
        **_solver_defines(qp_solver(solver), nv, na, nr, single, caps.get("qp_max_iter")),
        **_sqp_options(single, caps),
        "HCCI_NFREE": config.n_y * len(soft.signal_index),
        "HCCI_PRIMAL_TOL": f"{PRIMAL_TOL_SINGLE if single else PRIMAL_TOL:.17g}",
        "HCCI_SLACK": f"{slack:.17g}",
        "HCCI_INF": "1e30",  # DAQP's infinity (a bound at or past it is absent)
        "HCCI_SOFT_L1": f"{c.soft_l1:.17g}",
        "HCCI_SOFT_L2": f"{c.soft_l2:.17g}",
        **_work_sizes(functions),
        "HCCI_N_COUNTERS": len(COUNTERS),
        "HCCI_SIG": _c_array(soft.signal_index, ""),
        **_bound_arrays(model, config, real),
    }
    defines |= {f"HCCI_C_{name.upper()}": i for i, name in enumerate(COUNTERS)}
    body = "\n".join(f"#define {k} {v}" for k, v in defines.items())
    defines["HCCI_CHECKSUM"] = f"{zlib.crc32(body.encode()) & 0x7FFFFFFF}UL"
    return "/* hcci_step_config.h: generated by hcci_mpc.embedded.build for one model and configuration */\n" + "\n".join(
        f"#define {k} {v}" for k, v in defines.items()
    )


def _mode_flags(config: MPCConfig, single: bool, kind: str) -> dict[str, int]:
    """The build's switches: the observer, back-off, soft mode, the gate's numbers, the precision, the kind."""
    return {
        "HCCI_OFFSET": int(config.disturbance == "output"),
        "HCCI_BACKOFF": int(config.backoff_kappa > 0),
        "HCCI_SOFT_MODE": int(config.mode == "soft"),
        "HCCI_WARMUP": WARMUP,
        "HCCI_MAX_IN_ROW": config.gate_max_in_row,
        "HCCI_SINGLE": int(single),
        "HCCI_RTI": int(kind == "rti"),
        "HCCI_SQP": int(kind == "sqp"),
    }


def _work_sizes(functions: list[Any]) -> dict[str, int]:
    """CasADi's work and argument array sizes of the generated functions (the largest of each)."""
    return {
        "HCCI_SZ_W": max(int(f.sz_w()) for f in functions) + 1,
        "HCCI_SZ_IW": max(int(f.sz_iw()) for f in functions) + 1,
        "HCCI_SZ_ARG": max(int(f.sz_arg()) for f in functions),
        "HCCI_SZ_RES": max(int(f.sz_res()) for f in functions),
    }


def step_functions(model: ELM, config: MPCConfig) -> list[Any]:
    """The generated functions the C step calls: the model's alone (CasADi; their size does not depend on the
    horizon): one ELM step and its Jacobians and one ELM step (SX, straight-line), and with an output-disturbance
    model the observer update (MX, calling the ELM step)."""
    S = SymbolicQP(model, config)
    # the observer on MX: its model prediction is a call of the ELM step (its code once, not inlined a second time)
    observer = [SymbolicQP(model, config, "MX").observer()] if config.disturbance == "output" else []
    return [S.elm_lin(), S.elm_f(), *observer]


#: The C step's own sources, each compiled on its own (the QP solver's come from its row of QP_SOLVERS).
STEP_SOURCES = ("hcci_qp.c", "hcci_step.c")
#: The headers: the public API, the workspace's layout, what the step's files share, the QP-solver interface.
STEP_HEADERS = ("hcci_step.h", "hcci_workspace.h", "hcci_internal.h", "hcci_qp_solver.h")


def step_sources(solver: str) -> list[Path]:
    """The C files of a step with ``solver``, in compile order: the step's own (this folder), then the solver's."""
    return [*(HERE / name for name in STEP_SOURCES), *qp_solver(solver).paths()]


def _daqp_object_path() -> tuple[Path, tuple[str, ...]]:
    """(where DAQP's relocatable object for this compiler lives in the compile cache, the arguments it is built with)."""
    cc, version = compiler()
    args = ("-O3", "-fPIC", *DAQP_FLAGS, *ARENA_DEFINES, "-include", str(HERE / "hcci_daqp_build.h"))
    key = hashlib.sha256("\n".join([DAQP_SDIST_SHA256, cc, version, *args]).encode()).hexdigest()[:16]
    return cache_dir() / f"daqp-{DAQP_VERSION}-{key}.o", args


def daqp_object() -> tuple[Path, str]:
    """(DAQP's sources compiled once into one relocatable object, its SHA-256), from the compile cache or built now:
    its files compiled in parallel with DAQP's own flags and the arena's allocators, linked with ``cc -r``, renamed
    into place (atomic) with the object's hash beside it; every C step links it, so a step compiles only its own C."""
    path, args = _daqp_object_path()
    sidecar = path.with_name(path.name + ".sha256")
    with contextlib.suppress(OSError):
        if sidecar.read_text() == file_sha256(path):
            return path, sidecar.read_text()
    csrc, cc = daqp_sources(), compiler()[0]
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".daqp-") as tmp:

        def one(src: str) -> None:
            cmd = [cc, *args, f"-I{csrc / 'include'}", "-c", str(csrc / "src" / f"{src}.c"), "-o", f"{tmp}/{src}.o"]
            run_compiler(cmd, f"DAQP's {src}.c")

        with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            list(pool.map(one, DAQP_SOURCES))
        run_compiler([cc, "-r", "-nostdlib", *(f"{tmp}/{s}.o" for s in DAQP_SOURCES), "-o", f"{tmp}/daqp-all.o"], "DAQP's object")
        digest = file_sha256(Path(tmp) / "daqp-all.o")
        os.replace(f"{tmp}/daqp-all.o", path)
    atomic_write_text(sidecar, digest)
    return path, digest


def staged_header(config_h: str) -> Path:
    """The folder in the compile cache that holds this ``hcci_step_config.h`` (named by its hash, written once,
    atomically): the include folder the step's own files compile against."""
    folder = cache_dir() / f"hcci-step-config-{hashlib.sha256(config_h.encode()).hexdigest()[:16]}"
    header = folder / "hcci_step_config.h"
    with contextlib.suppress(OSError):
        if header.read_text() == config_h:
            return folder
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(header, config_h)
    return folder


def step_spec(model: ELM, config: MPCConfig, kind: str = "linear", solver: str = "daqp") -> tuple[str, list[Any], str, tuple[str, ...]]:
    """(name, functions, extra C, compiler arguments) of the C step's library, for :func:`step_library` and
    :func:`hcci_mpc.codegen.compile_ahead`: the step's own files and its QP solver's, each its own translation unit
    against the configuration's header (no fast-math flags: it computes as the Python package does), linked with
    DAQP's object where the solver is DAQP. The extra C is a stamp naming every input's hash (the sources, the
    header, DAQP's object), so that the library's cache key covers them."""
    qs, functions = qp_solver(solver), step_functions(model, config)
    config_h = config_header(model, config, functions, kind=kind, solver=solver)
    sources = step_sources(solver)
    args: list[str] = [f"-I{staged_header(config_h)}", f"-I{HERE}", "-DHCCI_HOST_TIMER"]
    stamp = [f"config {hashlib.sha256(config_h.encode()).hexdigest()}"]
    stamp += [f"{src.name} {file_sha256(src)}" for src in [*sources, *(HERE / h for h in STEP_HEADERS)]]
    if qs.vendored == "daqp":
        obj, obj_sha = daqp_object()
        args = [f"-I{daqp_sources() / 'include'}", *args]
        sources.append(obj)
        stamp.append(f"DAQP {DAQP_VERSION} sdist sha256 {DAQP_SDIST_SHA256}, object sha256 {obj_sha}")
    args += [str(src) for src in sources]
    key = hashlib.sha256(repr([model.to_dict(), config.to_dict(), kind, solver]).encode()).hexdigest()[:12]
    extra_c = "\n/* the C step's inputs: " + "; ".join(stamp) + " */\n"
    return f"hcci_step_{kind}_{solver}_{key}", functions, extra_c, tuple(args)


def step_library(model: ELM, config: MPCConfig, kind: str = "linear", solver: str = "daqp") -> Library:
    """The compiled C step of ``kind`` with ``solver`` (one shared library: the model's generated functions, the step,
    its QP solver), cached."""
    key = hashlib.sha256(repr([model.to_dict(), config.to_dict(), kind, solver]).encode()).hexdigest()
    if key not in _LOADED:  # generating the source (to key the cache) costs some 50 ms: once per process
        name, functions, extra_c, args = step_spec(model, config, kind, solver)
        _LOADED[key] = build_library(name, functions, extra_c, extra_args=args)
    return _LOADED[key]


_LOADED: dict[str, Library] = {}  # the step libraries this process built or loaded, by model, configuration, kind, solver
