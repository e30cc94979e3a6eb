"""``hcci-mpc export-c`` (issue 16, items 2-4): a folder that builds with -Wall -Wextra -Werror -std=c99, whose replay
program reproduces the recorded moves, in double and single precision, and on an emulated Cortex-M7."""

import shutil
import subprocess

import numpy as np
import pytest

from hcci_mpc.cli.main import main
from hcci_mpc.embedded.export import SQP_SINGLE_REPLAY_TOL
from hcci_mpc.embedded.steps import STEPS

pytestmark = [pytest.mark.needs_compiler, pytest.mark.usefixtures("daqp_csrc")]
NO_MAKE = shutil.which("make") is None


def test_export_refuses_a_folder_that_is_not_empty_and_changes_nothing(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["export-c", "--out", str(tmp_path), "--cycles", "5"]) == 2
    assert "exists and is not an empty folder" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


#: every exported C step in both precisions; a step that is another's code with its own settings (the adaptive SQP)
#: in single only: what differs from its parent is its settings, the same in both precisions
EXPORTS = [
    (c, p)
    for c in (s.name for _, s in STEPS.items() if s.exported)
    for p in ("double", "single")
    if p == "single" or not STEPS.get(c).settings
]


@pytest.mark.slow
@pytest.mark.skipif(NO_MAKE, reason="needs make to build the exported folder")
@pytest.mark.parametrize(("controller", "precision"), EXPORTS)
def test_the_exported_folder_builds_warning_free_and_replays_the_recorded_moves(tmp_path, precision, controller):
    out = tmp_path / "step"
    analysed = (controller, precision) == ("c-step-rti-daqp", "single")  # the README's stack and MISRA report: once
    args = ["export-c", "--controller", controller, "--precision", precision, "--cycles", "40", "--out", str(out)]
    assert main([*args, *([] if analysed else ["--no-analysis"])]) == 0
    step = STEPS.get(controller)
    vendored = ["daqp/LICENSE"] if step.qp_solver.vendored == "daqp" else []
    for name in ("hcci_step.c", "hcci_step.h", "hcci_step_config.h", "hcci_model.c", "Makefile", "replay.c", *step.sources, *vendored):
        assert (out / name).exists(), name
    assert (out / "daqp").exists() == bool(vendored)  # DAQP's sources only where the step links DAQP
    for target in ("host", "lib"):  # -Werror on our files in both: no warning
        subprocess.run(["make", "-s", target], cwd=out, check=True, capture_output=True, text=True)
    run = subprocess.run(["./replay"], cwd=out, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    worst = float(run.stdout.split("largest move difference ")[1].split()[0])
    assert worst <= (1e-9 if precision == "double" else SQP_SINGLE_REPLAY_TOL if step.iterative else 2e-3)
    text = (out / "README.md").read_text()
    assert f"`{controller}`" in text and "HCCI_QP_MAX_ITER" in text and "./replay" in text
    if analysed and shutil.which("arm-none-eabi-gcc") and shutil.which("cppcheck"):
        assert "Worst-case stack over the call graph" in text and "MISRA C:2012 (Cppcheck" in text
    if analysed and shutil.which("cmake"):  # the CMake build beside the Makefile: the same replay
        subprocess.run(["cmake", "-S", str(out), "-B", str(out / "cb")], check=True, capture_output=True, text=True)
        subprocess.run(["cmake", "--build", str(out / "cb")], check=True, capture_output=True, text=True)
        assert subprocess.run([str(out / "cb" / "replay")], cwd=out, capture_output=True).returncode == 0


#: What the firmware build must not contain: an allocator, the heap's system call, stdio, file I/O.
FORBIDDEN = ("malloc", "calloc", "realloc", "free", "_malloc_r", "_free_r", "_sbrk", "_sbrk_r", "printf", "puts", "fopen", "fwrite")


@pytest.mark.slow
@pytest.mark.parametrize("step", [name for name, step in STEPS.items() if step.emulated])
def test_the_step_runs_on_an_emulated_cortex_m7_with_the_host_moves_and_links_no_allocator(tmp_path, step):
    from elftools.elf.elffile import ELFFile

    from hcci_mpc.bench import ecu
    from hcci_mpc.embedded.export import REPLAY_TOL, SQP_SINGLE_REPLAY_TOL, export_c, record_trace
    from hcci_mpc.model.identify import load_default_model
    from hcci_mpc.problem.cases import get_case

    why = ecu.toolchain()
    if why:
        pytest.skip(why)
    model, cfg = load_default_model(), get_case(2).config()
    expected = record_trace(model, cfg, 2, 8, step=step)["u"]
    export_c(model, cfg, tmp_path / "single", "single", case=2, cycles=8, step=step)
    r = ecu.measure(tmp_path / "single", "m7", "-O2", True, expected, 8)
    assert set(r["statuses"]) <= {"0", "1"}  # solved, or (the SQP in float) its iteration budget reached
    assert r["largest_move_difference_vs_host_double"] <= (SQP_SINGLE_REPLAY_TOL if STEPS.get(step).iterative else REPLAY_TOL["single"])
    assert 1_000 < r["instructions"]["median"] < 1_000_000 and r["stack_bytes"] > 0
    assert np.isfinite(r["est_time_us_480MHz"]).all()
    with open(tmp_path / "single" / "hcci_m7-O2.elf", "rb") as fh:  # nothing allocated: no allocator is linked at all
        names = {s.name for s in ELFFile(fh).get_section_by_name(".symtab").iter_symbols()}
    assert "hcci_step" in names and not names & set(FORBIDDEN), sorted(names & set(FORBIDDEN))
    soft_double = {n for n in names if n.startswith("__aeabi_d") or n in ("__aeabi_f2d", "__aeabi_l2d", "__aeabi_i2d")}
    assert not soft_double, sorted(soft_double)  # the float firmware runs no double arithmetic (no promotion)


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler for the host build of hcci_libm.c")
def test_the_freestanding_libm_is_within_2_ulp_and_its_mem_functions_are_right(tmp_path):
    """hcci_libm.c (the firmware's own expf and mem* for a toolchain without a C library) built for the host, its
    names prefixed: expf within 2 ulp of the correctly rounded value on [-87, 88] in steps of 2^-10; the memory
    functions as the C library's, overlapping moves included."""
    import ctypes

    from hcci_mpc.embedded import export

    names = ("expf", "sqrtf", "fabsf", "fmaxf", "fminf", "memcpy", "memmove", "memset", "memcmp")
    lib = tmp_path / "libm_test.so"
    cmd = ["cc", "-O2", "-std=c99", "-fPIC", "-shared", "-fno-builtin", *(f"-D{n}=t_{n}" for n in names)]
    subprocess.run([*cmd, str(export.HERE / "hcci_libm.c"), "-o", str(lib)], check=True, capture_output=True, text=True)
    h = ctypes.CDLL(str(lib))
    h.t_expf.restype, h.t_expf.argtypes = ctypes.c_float, [ctypes.c_float]
    x = np.arange(-87 * 1024, 88.72 * 1024, dtype=np.float64) / 1024
    x = np.concatenate([x, np.nextafter(np.float32(88.72283935546875), np.float32(0)) - np.arange(50, dtype=np.float32) * 1e-5])
    x = x.astype(np.float32).astype(np.float64)  # float arguments
    ours = np.array([h.t_expf(float(v)) for v in x], dtype=np.float32)
    exact = np.exp(x).astype(np.float32)
    assert np.isfinite(ours).all()  # up to the last float below the overflow (e^88.7228 = 3.4e38)
    ulps = np.abs(ours.view(np.int32).astype(np.int64) - exact.view(np.int32).astype(np.int64))
    assert ulps.max() <= 2, (x[np.argmax(ulps)], ulps.max())
    assert h.t_expf(float("nan")) != h.t_expf(float("nan")) and h.t_expf(100.0) == float("inf") and h.t_expf(-120.0) == 0.0
    buf = (ctypes.c_ubyte * 16)(*range(16))
    h.t_memmove(ctypes.byref(buf, 2), buf, 10)  # overlapping, forwards
    assert list(buf) == [0, 1, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 13, 14, 15]
    h.t_memmove(buf, ctypes.byref(buf, 3), 5)  # overlapping, backwards
    assert list(buf)[:6] == [1, 2, 3, 4, 5, 3]
    h.t_memset(ctypes.byref(buf, 1), 7, 9)
    assert list(buf)[:11] == [1] + [7] * 9 + [8]
    assert h.t_memcmp(b"abc", b"abd", 3) < 0 and h.t_memcmp(b"abc", b"abc", 3) == 0


@pytest.mark.slow
def test_a_freestanding_firmware_has_the_newlib_builds_moves_and_counts_within_2_percent(tmp_path, model):
    """The same export built with newlib-nano (LIBC=newlib) and freestanding with hcci_libm.c (LIBC=none, what the
    package index's ARM compiler builds): the same moves to float round-off, instruction counts within 2 %."""
    from dataclasses import replace

    from hcci_mpc.bench import ecu
    from hcci_mpc.embedded.export import export_c, record_trace
    from hcci_mpc.problem.cases import get_case

    tc = ecu.arm_toolchain()
    if isinstance(tc, str) or tc.libc != "newlib":
        pytest.skip(f"needs an ARM compiler with newlib to compare against: {tc if isinstance(tc, str) else tc.origin}")
    cfg = get_case(2).config()
    expected = record_trace(model, cfg, 2, 8, step="c-step-rti-daqp")["u"]
    export_c(model, cfg, tmp_path / "fw", "single", case=2, cycles=8, step="c-step-rti-daqp")
    with_newlib = ecu.measure(tmp_path / "fw", "m7", "-O2", True, expected, 8)
    free = ecu.measure(tmp_path / "fw", "m7", "-O2", True, expected, 8, tc=replace(tc, libc="none"))  # the same compiler
    assert abs(free["largest_move_difference_vs_host_double"] - with_newlib["largest_move_difference_vs_host_double"]) <= 1e-5
    ratio = free["instructions"]["median"] / with_newlib["instructions"]["median"]
    assert 0.98 <= ratio <= 1.02, ratio
    assert free["flash_bytes"] < with_newlib["flash_bytes"]  # no newlib: its own few functions only


@pytest.fixture(scope="module")
def single_export(tmp_path_factory):
    """One single-precision export of the default step, shared by the wrong-build cases (each builds it anew)."""
    out = tmp_path_factory.mktemp("wrong") / "step"
    assert main(["export-c", "--precision", "single", "--cycles", "5", "--no-analysis", "--out", str(out)]) == 0
    return out


@pytest.mark.slow
@pytest.mark.skipif(NO_MAKE, reason="needs make to build the exported folder")
@pytest.mark.parametrize(
    ("variables", "message"),
    [
        ({"DAQP_FLAGS": "-std=c99 -w -include hcci_daqp_build.h"}, "hcci_daqp_single_needs_fsingle_precision_constant"),
        ({"DEFS": "-DDAQP_SINGLE_PRECISION"}, "compile DAQP's sources with the Makefile's DEFS"),
        ({"DAQP_FLAGS": "-std=c99 -w -fsingle-precision-constant"}, "hcci_daqp_built_in_single_precision_with_the_makefiles_flags"),
        (
            {"DEFS": "-Dmalloc=hcci_daqp_malloc -Dcalloc=hcci_daqp_calloc -Dfree=hcci_daqp_free -Drealloc=hcci_daqp_realloc"},
            "needs -DDAQP_SINGLE_PRECISION",
        ),
    ],
)
def test_a_wrong_build_of_the_single_export_is_refused_with_a_message_naming_the_flag(single_export, variables, message):
    """Issue 27 item 6: DAQP without the single-precision flags, without the allocator redirection, without the build
    header, or the step in single and DAQP in double: a compile or link error that names the fault, never a build
    that silently runs software double or reaches the heap."""
    out = single_export
    run = subprocess.run(["make", "-s", "-B", "host", *(f"{k}={v}" for k, v in variables.items())], cwd=out, capture_output=True, text=True)
    assert run.returncode != 0 and message in run.stderr, run.stderr[-2000:]
    assert not (out / "replay").exists()


def test_the_worst_stack_follows_the_deepest_path_resolves_the_solver_table_and_reports_recursion(tmp_path):
    from hcci_mpc.embedded.analysis import worst_stack

    (tmp_path / "hcci_step.ci").write_text(
        'graph: { title: "hcci_step.c"\\n'
        'node: { title: "hcci_step" label: "hcci_step\\\\nhcci_step.c:1:1\\\\n100 bytes (static)" }\\n'
        'node: { title: "hcci_step.c:attempt" label: "attempt\\\\nhcci_step.c:2:1\\\\n40 bytes (static)" }\\n'
        'edge: { sourcename: "hcci_step" targetname: "hcci_step.c:attempt" }\\n'
        'edge: { sourcename: "hcci_step.c:attempt" targetname: "__indirect_call" }\\n'
        'edge: { sourcename: "hcci_step" targetname: "memcpy" }\\n}\\n'
    )
    (tmp_path / "hcci_qp_daqp.ci").write_text(
        'graph: { title: "hcci_qp_daqp.c"\\n'
        'node: { title: "hcci_qp_daqp.c:solve" label: "solve\\\\nx.c:1:1\\\\n300 bytes (static)" }\\n'
        'node: { title: "hcci_qp_daqp.c:tolerance" label: "tolerance\\\\nx.c:2:1\\\\n8 bytes (static)" }\\n'
        'edge: { sourcename: "hcci_qp_daqp.c:solve" targetname: "pivot" }\\n}\\n'
    )
    (tmp_path / "daqp.ci").write_text(
        'graph: { title: "daqp.c"\\n'
        'node: { title: "pivot" label: "pivot\\\\nd.c:1:1\\\\n50 bytes (static)" }\\n'
        'edge: { sourcename: "pivot" targetname: "pivot" }\\n'
        'edge: { sourcename: "pivot" targetname: "__indirect_call" }\\n}\\n'
    )
    r = worst_stack(sorted(tmp_path.glob("*.ci")), "hcci_qp_daqp.c")
    assert r["bytes"] == 100 + 40 + 300 + 50 and r["path"] == ["hcci_step", "attempt", "solve", "pivot"]
    assert r["recursion"] == [("pivot", "pivot")] and "memcpy" in r["not_counted"]
    assert "an indirect call in pivot" in r["not_counted"]  # DAQP's own pointers are not the step's solver table
