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


@pytest.mark.slow
@pytest.mark.skipif(NO_MAKE, reason="needs make to build the exported folder")
@pytest.mark.parametrize("precision", ["double", "single"])
@pytest.mark.parametrize("controller", [name for name, step in STEPS.items() if step.exported])
def test_the_exported_folder_builds_warning_free_and_replays_the_recorded_moves(tmp_path, precision, controller):
    out = tmp_path / "step"
    assert main(["export-c", "--controller", controller, "--precision", precision, "--cycles", "40", "--out", str(out)]) == 0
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
    x = np.arange(-87 * 1024, 88 * 1024 + 1, dtype=np.float64) / 1024
    ours = np.array([h.t_expf(float(v)) for v in x], dtype=np.float32)
    exact = np.exp(x).astype(np.float32)  # float64 exp rounded to float: the correctly rounded value (to 1e-16)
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
