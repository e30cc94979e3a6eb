"""The structure the code promises: imports point one way, registries extend by one entry, short functions."""

import ast
import graphlib
import subprocess
import sys
from pathlib import Path

import pytest

from hcci_mpc import solvers
from hcci_mpc.bench.run import BenchSettings, run_bench
from hcci_mpc.solvers import Backend

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {"hcci_mpc": ROOT / "hcci_mpc", "solvers": ROOT / "solvers", "bench": ROOT / "bench"}
MAX_FUNCTION_LINES = 60


def _sources(folder: Path) -> list[Path]:
    """Every module of a layer, its subpackages included (the symlinked solvers/ and bench/ are their own layers)."""
    return sorted(p for p in folder.rglob("*.py") if not any(part in ("solvers", "bench") for part in p.relative_to(folder).parts[:-1]))


def _module(path: Path, package: str, folder: Path) -> str:
    """The dotted package a file's relative imports resolve in."""
    rel = path.relative_to(folder).parts[:-1]
    return ".".join([package, *rel])


def _imports(path: Path, package: str) -> set[str]:
    """Absolute names of the modules a file imports (relative imports resolved within ``package``)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            folder = ROOT.joinpath(*base.split("."))
            subs = {a.name for a in node.names if (folder / f"{a.name}.py").exists() or (folder / a.name).is_dir()}
            out |= {f"{base}.{a.name}" for a in node.names}
            if len(subs) < len(node.names):  # a name defined in the package itself, not only its submodules
                out.add(base)
    return out


def test_imports_point_one_way():
    """The package imports neither solvers nor bench, except its CLI (the composition root); the solvers
    never import the bench. So hcci_mpc (core) <- solvers <- bench, and only the CLI sees all three."""
    bad = []
    for layer, folder in LAYERS.items():
        package = "hcci_mpc" if layer == "hcci_mpc" else f"hcci_mpc.{layer}"
        for path in _sources(folder):
            names = _imports(path, _module(path, package, folder))
            if layer == "hcci_mpc" and path.relative_to(folder).parts[0] != "cli":
                bad += [f"{path.name} -> {n}" for n in names if n.startswith(("hcci_mpc.solvers", "hcci_mpc.bench"))]
            if layer == "solvers":
                bad += [f"solvers/{path.name} -> {n}" for n in names if n.startswith("hcci_mpc.bench")]
    assert bad == []


def test_solvers_import_nothing_but_the_core_types():
    allowed = ("hcci_mpc.qp", "hcci_mpc.exceptions", "hcci_mpc.registry", "hcci_mpc.codegen", "hcci_mpc.solvers")
    for path in _sources(LAYERS["solvers"]):
        for name in _imports(path, "hcci_mpc.solvers"):
            if name.startswith("hcci_mpc") and name != "hcci_mpc":
                assert name.startswith(allowed), f"{path.name} imports {name}"


def test_no_generic_top_level_names_are_installed(tmp_path):
    code = (
        "import importlib.util as u; import hcci_mpc.solvers, hcci_mpc.bench.run; "
        "print(u.find_spec('solvers') is None, u.find_spec('bench') is None)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"], out.stdout + out.stderr


def test_functions_are_short():
    long = []
    for folder in LAYERS.values():
        for path in _sources(folder):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if n > MAX_FUNCTION_LINES:
                        long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert long == []


def test_the_report_renders_when_a_method_fails_on_every_cycle(model, tmp_path):
    from hcci_mpc.bench.report import write_report

    broken = Backend("always-error", lambda qp, **kw: (_ for _ in ()).throw(RuntimeError("down")))
    with solvers.registry().temporary(broken.name, broken):
        run_bench(
            model,
            tmp_path,
            BenchSettings(cases=(1,), plants=("elm",), methods=(broken.name, "daqp-direct"), n_cycles=20, quick=True, ladder=False),
            quiet=True,
        )
        text = write_report(tmp_path).read_text()
    assert (
        "| always-error | linear-mpc | numpy QP build + solve | no (no solution on any cycle) | n/a (0 claims) |" in text
        and "| 20 of 20 | - | 20 |" in text
    )  # zero `solved` claims are not "100 % truthful" (issue 26 item 1), and the report lists it as not run as declared
    assert "- always-error: **no solution on any cycle** (`error` on 20 of 20 cycles)" in text


def _module_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (anywhere in the file, lazy imports included)."""
    graph: dict[str, set[str]] = {}
    for layer, folder in LAYERS.items():
        package = "hcci_mpc" if layer == "hcci_mpc" else f"hcci_mpc.{layer}"
        for path in _sources(folder):
            pkg = _module(path, package, folder)
            name = pkg if path.name == "__init__.py" else f"{pkg}.{path.stem}"
            graph[name] = _imports(path, pkg)
    return {m: {n for n in deps if n in graph and n != m} for m, deps in graph.items()}


def test_no_import_cycles():
    """No two modules import each other, directly or through others (``from pkg import submodule`` imports the
    submodule, not the package's own names)."""
    graph = _module_graph()
    assert len(graph) > 60  # the scan sees the subpackages
    try:
        order = list(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        pytest.fail(f"import cycle: {' -> '.join(exc.args[1])}")
    assert len(order) == len(graph)
