"""Static checks of an exported step for its README: the worst-case stack over the call graph and a MISRA C:2012
report of our sources.

Stack: every C file is compiled for the Cortex-M7 with GCC's ``-fstack-usage -fcallgraph-info=su`` (each function's
frame and its calls, VCG files); the worst case is the deepest path from ``hcci_step`` (and ``hcci_init``) through
the call graph, the step's indirect calls (its QP solver's table) resolved to the functions of the solver's file
(conservatively: the largest of them). Library functions (``memcpy``, ``expf`` ...) and DAQP's own indirect calls
have no frame in the graph: they are listed, not counted; so is recursion (DAQP's pivoting recurses).
MISRA: cppcheck's misra addon (a Debian package) on our hand-written files; the counts per rule.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

NODE = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')
FRAME = re.compile(r"\\n(\d+) bytes \((static|dynamic|bounded|dynamic,bounded)\)")
STEP_FILES = ("hcci_step",)  # whose indirect calls are the QP solver table's
OURS = ("hcci_step.c", "hcci_qp.c", "hcci_qp_daqp.c", "hcci_qp_dual.c", "hcci_libm.c", "pil.c")


def _graph(ci_files: list[Path]) -> tuple[dict[str, int], dict[str, set[str]], dict[str, str]]:
    """(frame bytes per function, its callees, its file) from GCC's callgraph-info files."""
    frames: dict[str, int] = {}
    calls: dict[str, set[str]] = {}
    files: dict[str, str] = {}
    for ci in ci_files:
        text = ci.read_text()
        for title, label in NODE.findall(text):
            m = FRAME.search(label)
            if m:
                frames[title] = int(m.group(1))
                files[title] = ci.stem
        for src, dst in EDGE.findall(text):
            calls.setdefault(src, set()).add(dst)
    return frames, calls, files


def _resolve(name: str, frames: dict[str, int]) -> str:
    """A call's target as the graph names it: an extern function by its name, a static one as "file:name"."""
    if name in frames:
        return name
    plain = [t for t in frames if t.split(":")[-1] == name]
    return plain[0] if len(plain) == 1 else name


def worst_stack(ci_files: list[Path], solver_file: str, roots: tuple[str, ...] = ("hcci_step", "hcci_init")) -> dict[str, Any]:
    """The deepest stack from the roots [bytes], its path, and the library calls not counted."""
    frames, calls, files = _graph(ci_files)
    indirect = [t for t, f in files.items() if f == Path(solver_file).stem]
    external: set[str] = set()

    memo: dict[str, tuple[int, tuple[str, ...]]] = {}
    cycles: set[tuple[str, ...]] = set()

    def deepest(fn: str, on_path: tuple[str, ...] = ()) -> tuple[int, tuple[str, ...]]:
        if fn not in memo:
            best: tuple[int, tuple[str, ...]] = (0, ())
            for callee in sorted(calls.get(fn, ())):
                if callee == "__indirect_call" and files.get(fn) not in STEP_FILES:
                    external.add(f"an indirect call in {fn.split(':')[-1]}")  # DAQP's own function pointers
                    continue
                for t in indirect if callee == "__indirect_call" else [_resolve(callee, frames)]:
                    if t not in frames:
                        external.add(t)
                    elif t in (*on_path, fn):  # recursion: its depth is not in the graph; reported, not followed
                        cycles.add(tuple(n.split(":")[-1] for n in (*on_path[on_path.index(t) :], fn, t)) if t in on_path else (fn, t))
                    else:
                        best = max(best, deepest(t, (*on_path, fn)))
            memo[fn] = (frames.get(fn, 0) + best[0], (fn, *best[1]))
        return memo[fn]

    worst = max((deepest(_resolve(r, frames)) for r in roots), key=lambda v: v[0])
    path = [p.split(":")[-1] for p in worst[1]]
    return {"bytes": worst[0], "path": path, "not_counted": sorted(external), "recursion": sorted(cycles)}


def stack_report(folder: Path, arm_gcc: str, flags: list[str], daqp_flags: list[str], solver_file: str) -> dict[str, Any]:
    """Compile the export's sources with stack and call-graph output (M7 single flags) and find the worst case."""
    with tempfile.TemporaryDirectory() as tmp:
        ours = [p for p in folder.glob("*.c") if p.name not in ("replay.c", "hcci_trace.c", "hcci_model_gen.c", "hcci_libm.c")]
        daqp = sorted((folder / "daqp" / "src").glob("*.c")) if (folder / "daqp").exists() else []
        info = ["-fstack-usage", "-fcallgraph-info=su", f"-I{folder}", f"-I{folder / 'daqp' / 'include'}", "-c"]
        for src, extra in [*((p, flags) for p in ours), *((p, daqp_flags) for p in daqp)]:
            subprocess.run([arm_gcc, *extra, *info, str(src)], cwd=tmp, check=True, capture_output=True, text=True)
        graphs = sorted(Path(tmp).glob("*.ci"))
        if len(graphs) < len(ours):
            raise ValueError(f"the compiler wrote {len(graphs)} call graphs for {len(ours) + len(daqp)} files (no -fcallgraph-info?)")
        return worst_stack(graphs, solver_file)


def misra_report(folder: Path) -> dict[str, Any]:
    """cppcheck's MISRA C:2012 addon on our files of the export: violations per rule (or why not run)."""
    cppcheck = shutil.which("cppcheck")
    if cppcheck is None:
        return {"not_run": "no cppcheck here (Debian: apt-get install cppcheck; its misra addon comes with it)"}
    files = [str(folder / f) for f in OURS if (folder / f).exists()]
    cmd = [cppcheck, "--addon=misra", "--std=c99", "--quiet", f"-I{folder}", "--suppress=missingIncludeSystem", *files]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    rules = Counter(m.group(1) for m in re.finditer(r"\[misra-c2012-([\d.]+)\]", done.stderr))
    version = subprocess.run([cppcheck, "--version"], capture_output=True, text=True).stdout.strip()
    return {
        "tool": version,
        "files": [Path(f).name for f in files],
        "violations": sum(rules.values()),
        "by_rule": dict(sorted(rules.items())),
    }
