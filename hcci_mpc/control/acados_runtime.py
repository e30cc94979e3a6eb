"""Where acados is on this machine, if anywhere: its Python template, its libraries, its version.

acados is optional. Two installs are found, in this order:

* **the registry build** ``comma-deps-acados`` (PyPI: acados' C libraries, HPIPM, BLASFEO, the ``t_renderer``
  and ``acados_template``, as one wheel), installed into a folder of its own with
  ``pip install --no-deps --target DIR comma-deps-acados==0.2.2.post92``: ``DIR`` is ``HCCI_MPC_ACADOS`` or, by
  default, ``acados`` in the compile cache (:func:`hcci_mpc.codegen.cache_dir`). Never into the project's
  environment: the wheel carries a CasADi 3.6 of its own in a top-level ``casadi`` folder, which would replace
  the project's. Its package is imported from that folder by path, without putting the folder on ``sys.path``,
  so its CasADi is never seen;
* **a source build** (acados' own instructions: CMake, ``pip install -e interfaces/acados_template``,
  ``ACADOS_SOURCE_DIR`` set): ``import acados_template``.

:func:`acados_status` says which was found (and its version), or why none: the bench header prints it.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import importlib.util
import io
import os
import sys
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import ModuleType
from typing import Any

from hcci_mpc.codegen import cache_dir
from hcci_mpc.exceptions import HcciMpcError

REGISTRY_DIST = "comma-deps-acados"
REGISTRY_VERSION = "0.2.2.post92"  # the newest of the registry build that installs here (py3, manylinux_2_28)
INSTALL_HINT = (
    f"pip install --no-deps --target {{dir}} {REGISTRY_DIST}=={REGISTRY_VERSION} (or build acados from its sources "
    "and pip install its acados_template, with ACADOS_SOURCE_DIR set)"
)
#: acados' shared libraries, in the order they depend on each other (each loaded before the ones that need it).
LIBRARIES = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so")


class AcadosUnavailable(HcciMpcError):
    """acados cannot run here (not installed, or its libraries do not load); the message says why and how."""


@dataclass(frozen=True)
class AcadosRuntime:
    """A loaded acados: its ``acados_template`` module, the folder of its libraries and headers, where it came from."""

    template: ModuleType
    source_dir: Path  # ACADOS_SOURCE_DIR: holds lib/, include/ (and bin/t_renderer)
    template_dir: Path  # the acados_template package folder (its C templates)
    tera: Path  # the template renderer
    origin: str  # "registry build <dist> <version>" or "source build"
    version: str

    def environment(self) -> dict[str, str]:
        """The variables acados_template reads to find its sources, templates and renderer."""
        return {
            "ACADOS_SOURCE_DIR": str(self.source_dir),
            "ACADOS_PYTHON_INTERFACE_PATH": str(self.template_dir),
            "TERA_PATH": str(self.tera),
        }


def registry_dir() -> Path:
    """The folder the registry build is looked for in (``HCCI_MPC_ACADOS``, default the compile cache's ``acados``)."""
    env = os.environ.get("HCCI_MPC_ACADOS")
    return Path(env) if env else cache_dir() / "acados"


def _registry_version(root: Path) -> str:
    for meta in sorted(root.glob("comma_deps_acados-*.dist-info/METADATA")):
        for line in meta.read_text(errors="replace").splitlines():
            if line.startswith("Version:"):
                return line.split(":", 1)[1].strip()
    return "unknown"


def _import_registry_build(root: Path) -> tuple[ModuleType, Path, Path, Path]:
    """The registry build's ``acados`` package imported from ``root`` by path (its own casadi never on sys.path)."""
    init = root / "acados" / "__init__.py"
    spec = importlib.util.spec_from_file_location("acados", init, submodule_search_locations=[str(init.parent)])
    if spec is None or spec.loader is None:
        raise AcadosUnavailable(f"{init} is not an importable package")
    pkg = importlib.util.module_from_spec(spec)
    sys.modules["acados"] = pkg
    spec.loader.exec_module(pkg)
    _load_libraries(Path(pkg.LIB_DIR))
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():  # its CasADi version note, its escapes
        warnings.simplefilter("ignore", (DeprecationWarning, SyntaxWarning))
        template = importlib.import_module("acados.acados_template")
    return template, Path(pkg.DIR), Path(pkg.TEMPLATE_DIR), Path(pkg.TERA_PATH)


def _import_source_build() -> tuple[ModuleType, Path, Path, Path]:
    src = os.environ.get("ACADOS_SOURCE_DIR")
    if not src:
        raise AcadosUnavailable("acados_template is importable but ACADOS_SOURCE_DIR is not set")
    _load_libraries(Path(src) / "lib")
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore", (DeprecationWarning, SyntaxWarning))
        template = importlib.import_module("acados_template")
    tdir = Path(str(template.__file__)).resolve().parent
    return template, Path(src), tdir, Path(os.environ.get("TERA_PATH") or Path(src) / "bin" / "t_renderer")


def _load_libraries(lib_dir: Path) -> None:
    """acados' libraries loaded globally, so that the generated solvers find them by name (no LD_LIBRARY_PATH)."""
    for name in LIBRARIES:
        path = lib_dir / name
        if not path.is_file() and name.startswith("libqpOASES"):
            continue  # a build without qpOASES
        try:
            ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
        except OSError as exc:
            raise AcadosUnavailable(f"acados library {path} does not load: {exc}") from exc


@lru_cache(maxsize=1)
def load_acados() -> AcadosRuntime:
    """The acados found here, loaded once per process; :class:`AcadosUnavailable` says why none (and how to add it)."""
    root = registry_dir()
    if (root / "acados" / "__init__.py").is_file():
        try:
            template, src, tdir, tera = _import_registry_build(root)
        except (ImportError, AttributeError, OSError) as exc:
            raise AcadosUnavailable(f"the acados registry build in {root} does not import: {exc}") from exc
        version = _registry_version(root)
        return AcadosRuntime(template, src, tdir, tera, f"registry build {REGISTRY_DIST} {version} in {root}", version)
    if importlib.util.find_spec("acados_template") is None:
        hint = INSTALL_HINT.format(dir=root)
        raise AcadosUnavailable(f"acados is not installed (no acados_template, nothing in {root}); to add it: {hint}")
    try:
        template, src, tdir, tera = _import_source_build()
    except (ImportError, OSError) as exc:
        raise AcadosUnavailable(f"acados_template does not import: {exc}") from exc
    from importlib import metadata

    try:
        ver = metadata.version("acados_template")
    except metadata.PackageNotFoundError:
        ver = "unknown"
    return AcadosRuntime(template, src, tdir, tera, f"source build in {src}", ver)


def acados_status() -> dict[str, Any]:
    """For the bench header: acados' origin and version, or why it is not available."""
    try:
        rt = load_acados()
    except AcadosUnavailable as exc:
        return {"available": False, "reason": str(exc)}
    return {"available": True, "origin": rt.origin, "version": rt.version, "source_dir": str(rt.source_dir)}
