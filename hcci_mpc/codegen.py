"""CasADi functions as generated C, compiled at first use, cached, called on preallocated buffers.

* :func:`build_library` writes the C of CasADi functions (``casadi.CodeGenerator``) plus optional
  hand-written C (a loop driver), compiles it with the machine's C compiler into a shared library
  and caches it under :func:`cache_dir` by a hash of the generated source, the compiler's version
  and its flags; a second build of the same source loads the cached library.
* :class:`CFunction` binds one generated function to numpy buffers allocated once (inputs, outputs
  and CasADi's integer and real work vectors) so that a call is one ctypes call, nothing allocated.
* No compiler: :class:`CompilerUnavailable` (a clear message); callers fall back to numpy.

Flags are ``-O3 -fPIC -shared`` (no ``-march=native``: a cached library may be shared between machines
of one CI pool, and timings stay comparable). ``HCCI_MPC_CC`` or ``CC`` choose the compiler,
``HCCI_MPC_CACHE`` the cache directory (default: ``$XDG_CACHE_HOME/hcci-mpc`` or ``~/.cache/hcci-mpc``).
"""

from __future__ import annotations

import atexit
import ctypes
import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.exceptions import HcciMpcError, InputRangeError

FLAGS = ("-O3", "-fPIC", "-shared")
TIMEOUT_VARIABLE = "HCCI_MPC_COMPILE_TIMEOUT"
COMPILE_TIMEOUT_S = 600.0  # one library, where HCCI_MPC_COMPILE_TIMEOUT does not say otherwise; then the numpy twin
MAX_COMPILE_TIMEOUT_S = 86_400.0


def compile_timeout_s() -> float:
    """The time one compile may take [s]: ``HCCI_MPC_COMPILE_TIMEOUT`` (checked here, where it is read: a number of
    seconds in (0, 86400]), else COMPILE_TIMEOUT_S."""
    text = os.environ.get(TIMEOUT_VARIABLE)
    if text is None or not text.strip():
        return COMPILE_TIMEOUT_S
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0 < value <= MAX_COMPILE_TIMEOUT_S):
        raise InputRangeError(
            f"{TIMEOUT_VARIABLE}={text!r}: expected a number of seconds in (0, {MAX_COMPILE_TIMEOUT_S:g}] (unset: {COMPILE_TIMEOUT_S:g})"
        )
    return value


class CompilerUnavailable(HcciMpcError):
    """No working C compiler: the compiled methods are not available (the numpy ones are)."""


def cache_dir() -> Path:
    """Where compiled libraries are kept (created on first use)."""
    env = os.environ.get("HCCI_MPC_CACHE")
    if env:
        if Path(env).exists() and not Path(env).is_dir():
            raise InputRangeError(f"HCCI_MPC_CACHE={env!r}: expected a folder (new or existing), not a file")
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hcci-mpc"


@lru_cache(maxsize=4)
def compiler(name: str | None = None) -> tuple[str, str]:
    """(path of the C compiler, its version line); raises :class:`CompilerUnavailable`."""
    name = name or os.environ.get("HCCI_MPC_CC") or os.environ.get("CC") or "cc"
    path = shutil.which(name)
    if path is None:
        raise CompilerUnavailable(f"no C compiler {name!r} on PATH (set HCCI_MPC_CC or CC); compiled methods disabled")
    try:
        out = subprocess.run([path, "--version"], capture_output=True, text=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError) as exc:
        raise CompilerUnavailable(f"C compiler {path} does not run: {exc}") from exc
    return path, (out.stdout.splitlines() or ["unknown"])[0]


def compiler_status() -> dict[str, Any]:
    """For the bench header: the compiler and flags, or why there is none."""
    try:
        path, ver = compiler()
    except CompilerUnavailable as exc:
        return {"available": False, "reason": str(exc)}
    return {"available": True, "compiler": path, "version": ver, "flags": " ".join(FLAGS), "cache": str(cache_dir())}


@dataclass
class Library:
    """A compiled shared library of generated functions, and what building it cost."""

    path: Path
    functions: dict[str, Any]  # name -> the CasADi Function (work sizes, instruction counts)
    compile_s: float  # 0 when loaded from the cache
    cached: bool
    handle: ctypes.CDLL = field(repr=False)

    def function(self, name: str, inputs: dict[str, np.ndarray] | None = None, outputs: dict[str, np.ndarray] | None = None) -> CFunction:
        """``name`` bound to buffers; ``inputs``/``outputs`` by argument name share buffers given by the caller."""
        return CFunction(self, name, inputs, outputs)

    def footprint(self) -> dict[str, Any]:
        """Static work memory [bytes] and instruction count of each function, and the library's size."""
        per = {
            name: {"work_bytes": 8 * int(f.sz_w()) + 8 * int(f.sz_iw()), "instructions": int(f.n_instructions())}
            for name, f in self.functions.items()
        }
        return {"library_bytes": self.path.stat().st_size, "functions": per}

    def describe(self) -> dict[str, Any]:
        """What the bench header records of a loaded library: name, compile seconds (0 when cached), footprint."""
        return {"library": self.path.name, "compile_s": self.compile_s, "cached": self.cached, **self.footprint()}


def _source_key(source: str, cc: str, version: str) -> str:
    """What a cached library must have been built from: the source, the compiler and its version, the flags."""
    return hashlib.sha256("\n".join([source, cc, version, *FLAGS]).encode()).hexdigest()


def generate(name: str, functions: list[Any], extra_c: str = "") -> tuple[str, Path]:
    """(the C source of ``functions`` plus ``extra_c``, the cached library's path for it on this compiler)."""
    import casadi as ca

    cc, version = compiler()
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False, "casadi_real": "double", "casadi_int": "long long int"})
        for f in functions:
            gen.add(f)
        gen.generate(tmp + os.sep)
        source = (Path(tmp) / f"{name}.c").read_text() + extra_c
    return source, cache_dir() / f"{name}-{_source_key(source, cc, version)[:16]}.so"


def _sidecar(lib_path: Path) -> Path:
    return lib_path.with_name(lib_path.name + ".json")


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def trusted(lib_path: Path, source: str) -> bool:
    """Whether the cached library at ``lib_path`` is the one this source builds: its sidecar (written when it was
    compiled) names this source, compiler and flags, and the file's bytes are those it recorded. A truncated,
    replaced or foreign library is not trusted (and is rebuilt; it is never opened)."""
    try:
        meta = json.loads(_sidecar(lib_path).read_text())
        cc, version = compiler()
        return bool(meta.get("source_sha256") == _source_key(source, cc, version) and meta.get("so_sha256") == file_sha256(lib_path))
    except (OSError, ValueError, AttributeError):
        return False


_PRIVATE: list[Path] = []  # this process's private copies of the libraries it opened
_PRIVATE_LOCK = threading.Lock()  # compile_ahead checks its libraries from several threads


def _private_copy(src: Path, name: str) -> Path:
    """This process's private copy of a library file, named ``name`` (made once): a cached file replaced, truncated or
    overwritten later cannot touch a copy that is loaded (a mapped file changed underneath is a SIGBUS)."""
    with _PRIVATE_LOCK:
        if not _PRIVATE:
            _PRIVATE.append(Path(tempfile.mkdtemp(prefix="hcci_mpc_libs_")))
            atexit.register(shutil.rmtree, _PRIVATE[0], True)
    copy = _PRIVATE[0] / name
    if not copy.exists():
        fd, tmp = tempfile.mkstemp(dir=_PRIVATE[0], suffix=".so.tmp")
        os.close(fd)
        shutil.copyfile(src, tmp)
        os.replace(tmp, copy)
    return copy


def _open_private(lib_path: Path) -> Any:
    """Open a private copy of the library (see :func:`_private_copy`)."""
    return ctypes.CDLL(str(_private_copy(lib_path, lib_path.name)))


def open_library(lib_path: Path, functions: list[Any]) -> Any:
    """The opened library, or a clear error when it lacks a generated function (an incomplete build)."""
    try:
        handle = _open_private(lib_path)
    except OSError as exc:
        if _PRIVATE:  # a copy that does not load is not kept: a rebuilt library gets a fresh copy
            (_PRIVATE[0] / lib_path.name).unlink(missing_ok=True)
        raise CompilerUnavailable(f"cannot load the generated library {lib_path.name}: {exc}") from exc
    missing = [f.name() for f in functions if not hasattr(handle, f.name())]
    if missing:
        raise CompilerUnavailable(f"the generated library {lib_path.name} lacks {', '.join(missing)}")
    return handle


@lru_cache(maxsize=8)
def clean_stale_temporaries(folder: Path) -> int:
    """Remove the temporary files (``*.so.tmp``, ``*.json.tmp``, ``*.tmp.c``) that runs killed while compiling left in the cache
    folder: those older than a compile may take, so a live compile's are kept. Once per folder and process;
    returns how many it removed."""
    removed, cutoff = 0, time.time() - compile_timeout_s() - 60.0
    for pattern in ("*.so.tmp", "*.json.tmp", "*.tmp.c"):
        for path in folder.glob(pattern):
            try:
                if path.stat().st_mtime < cutoff:
                    path.unlink()
                    removed += 1
            except OSError:
                pass  # gone already, or not ours to remove
    return removed


def build_library(name: str, functions: list[Any], extra_c: str = "", extra_args: tuple[str, ...] = ()) -> Library:
    """Generate, compile (or load a trusted cached copy) and open the library of ``functions``. ``extra_args``: more
    compiler arguments (include folders, defines, further source files); ``extra_c`` must name them, so that the
    source key covers them."""
    source, lib_path = generate(name, functions, extra_c)
    clean_stale_temporaries(lib_path.parent)
    t0, cached = time.perf_counter(), lib_path.exists() and trusted(lib_path, source)
    handle = None
    if cached:
        try:
            handle = open_library(lib_path, functions)
        except CompilerUnavailable:  # a cached file that does not load (an earlier compiler's junk) is rebuilt
            cached = False
    if handle is None:
        _compile(compiler()[0], source, lib_path, extra_args)
        handle = open_library(lib_path, functions)
    return Library(lib_path, {f.name(): f for f in functions}, 0.0 if cached else time.perf_counter() - t0, cached, handle)


def compile_ahead(specs: list[tuple[Any, ...]], jobs: int | None = None) -> dict[str, Any]:
    """Compile the libraries of ``specs`` (name, functions, extra C[, extra compiler arguments]) that are not cached
    yet, ``jobs`` at a time (default: one per core), so that the first use only loads them. Returns what it did
    and the wall time [s]."""
    cc = compiler()[0]
    clean_stale_temporaries(cache_dir())
    todo: dict[Path, tuple[str, tuple[str, ...]]] = {}
    for name, functions, extra_c, *extra_args in specs:
        source, path = generate(name, functions, extra_c)
        if not (path.exists() and trusted(path, source)):
            todo[path] = (source, tuple(extra_args[0]) if extra_args else ())
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=jobs or os.cpu_count() or 1) as pool:  # the compilers run as processes
        list(pool.map(lambda item: _compile(cc, item[1][0], item[0], item[1][1]), todo.items()))
    return {"libraries": len(specs), "compiled": len(todo), "wall_s": time.perf_counter() - t0}


def _run_compiler(cmd: list[str], what: str) -> tuple[int, str]:
    """(exit code, stderr) of one compile, in its own process group: past ``COMPILE_TIMEOUT_S`` the whole group
    (the driver and the compiler passes it started) is killed and the compile is a clear error."""
    timeout = compile_timeout_s()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise CompilerUnavailable(f"compiling {what} took over {timeout:g} s (stopped)") from None
    except BaseException:  # an interrupted run takes its compilers with it
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise
    return proc.returncode, err


def run_compiler(cmd: list[str], what: str) -> None:
    """Run one compiler command (killed past ``COMPILE_TIMEOUT_S``); a failure is :class:`CompilerUnavailable`."""
    returncode, stderr = _run_compiler(cmd, what)
    if returncode != 0:
        raise CompilerUnavailable(f"compiling {what} failed: {stderr.strip()[:500]}")


def _install(moves: tuple[tuple[str, Path], ...]) -> None:
    """Rename the compiled files into the cache; an entry in the way that is not a file (a folder where the library
    belongs) makes it a failed compile, said with the path, not a raw "Is a directory"."""
    for tmp, final in moves:
        try:
            os.replace(tmp, final)
        except OSError as exc:
            raise CompilerUnavailable(f"cannot put {final.name} into the compile cache {final.parent}: {exc.strerror} ({final})") from None


def _check_loadable(cc: str, lib: Path, final: Path, what: str) -> None:
    """A compiler that exits 0 must have written a shared library that loads; junk never enters the cache. Loaded as
    the private copy a later open of ``final`` uses (never the cache's file itself, which others may replace)."""
    try:
        ctypes.CDLL(str(_private_copy(lib, final.name)))
    except OSError as exc:
        (_PRIVATE[0] / final.name).unlink(missing_ok=True)
        raise CompilerUnavailable(f"compiling {what}: {cc} exited 0 but wrote no loadable shared library ({exc})") from None


def _compile(cc: str, source: str, lib_path: Path, extra_args: tuple[str, ...] = ()) -> None:
    """Compile into a temporary file in the cache folder, then rename (atomic: no half-written library), and record
    what it was built from and its bytes' hash beside it (what :func:`trusted` checks before any later load)."""
    lib_path.parent.mkdir(parents=True, exist_ok=True)
    src = lib_path.with_suffix(".c")
    # every file of this compile is its own (a concurrent writer of the same library never truncates the source
    # this compiler reads); the source is renamed beside the library afterwards, for reading
    tmps = [tempfile.mkstemp(dir=lib_path.parent, suffix=s) for s in (".tmp.c", ".so.tmp", ".json.tmp")]
    for fd, _ in tmps:
        os.close(fd)
    (_, tmp_src), (_, tmp), (_, tmp_meta) = tmps
    try:
        Path(tmp_src).write_text(source)
        returncode, stderr = _run_compiler([cc, *FLAGS, tmp_src, *extra_args, "-o", tmp, "-lm"], src.name)
        if returncode != 0:
            raise CompilerUnavailable(f"compiling {src.name} failed: {stderr.strip()[:500]}")
        _check_loadable(cc, Path(tmp), lib_path, src.name)
        meta = {"source_sha256": _source_key(source, cc, compiler()[1]), "so_sha256": file_sha256(Path(tmp))}
        Path(tmp_meta).write_text(json.dumps(meta))
        _install(((tmp, lib_path), (tmp_meta, _sidecar(lib_path)), (tmp_src, src)))
    finally:
        for _, path in tmps:
            if os.path.exists(path):
                os.unlink(path)


def _buffer(given: np.ndarray | None, size: int, what: str) -> np.ndarray:
    """A given buffer (checked: float64, contiguous, the right size; shared, not copied) or a new one."""
    if given is None:
        return np.zeros(size)
    if given.dtype != np.float64 or not given.flags.c_contiguous or given.size != size:
        raise ValueError(f"{what}: buffer must be contiguous float64 of size {size}, got {given.dtype} {given.shape}")
    return given


class CFunction:
    """One generated function bound to buffers allocated once: ``inputs[i]``, ``outputs[i]`` (numpy,
    column-major data of each CasADi argument, dense). ``__call__`` runs it on them; returns 0 on success."""

    def __init__(
        self, lib: Library, name: str, inputs: dict[str, np.ndarray] | None = None, outputs: dict[str, np.ndarray] | None = None
    ) -> None:
        f = lib.functions[name]
        self.name = name
        given_in, given_out = inputs or {}, outputs or {}
        self.inputs = [
            _buffer(given_in.get(f.name_in(i)), f.size1_in(i) * f.size2_in(i), f"{name}.{f.name_in(i)}") for i in range(f.n_in())
        ]
        self.outputs = [
            _buffer(given_out.get(f.name_out(i)), f.size1_out(i) * f.size2_out(i), f"{name}.{f.name_out(i)}") for i in range(f.n_out())
        ]
        self.input = {f.name_in(i): b for i, b in enumerate(self.inputs)}
        self.output = {f.name_out(i): b for i, b in enumerate(self.outputs)}
        for i in range(f.n_in()):
            if f.nnz_in(i) != self.inputs[i].size:
                raise ValueError(f"{name}: input {i} must be dense")
        for i in range(f.n_out()):
            if f.nnz_out(i) != self.outputs[i].size:
                raise ValueError(f"{name}: output {i} must be dense")
        self._iw = np.zeros(max(1, int(f.sz_iw())), dtype=np.int64)
        self._w = np.zeros(max(1, int(f.sz_w())))
        n_arg, n_res = max(int(f.sz_arg()), f.n_in()), max(int(f.sz_res()), f.n_out())
        self._arg = (ctypes.c_void_p * n_arg)(*[b.ctypes.data for b in self.inputs], *([None] * (n_arg - f.n_in())))
        self._res = (ctypes.c_void_p * n_res)(*[b.ctypes.data for b in self.outputs], *([None] * (n_res - f.n_out())))
        fn = getattr(lib.handle, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._fn, self._lib = fn, lib  # keep the library open while bound
        self._args = (ctypes.addressof(self._arg), ctypes.addressof(self._res), self._iw.ctypes.data, self._w.ctypes.data, 0)

    def __call__(self) -> int:
        return int(self._fn(*self._args))


__all__ = [
    "CFunction",
    "CompilerUnavailable",
    "Library",
    "build_library",
    "cache_dir",
    "compile_ahead",
    "compile_timeout_s",
    "compiler",
    "compiler_status",
    "file_sha256",
    "generate",
    "run_compiler",
]
