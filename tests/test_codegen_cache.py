"""The compile cache trusts only what it built: a truncated, replaced or foreign library is rebuilt before it is
ever opened, an incomplete one is a clear error, and a library replaced while loaded does not touch the loaded one."""

import shutil

import casadi as ca
import numpy as np
import pytest

from hcci_mpc import codegen

pytestmark = pytest.mark.needs_compiler


def _functions(scale: float) -> list:
    x = ca.SX.sym("x", 3)
    return [ca.Function("twice", [x], [scale * x], ["x"], ["y"])]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HCCI_MPC_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _run(lib, value=1.0):
    fn = lib.function("twice")
    fn.inputs[0][:] = value
    fn()
    return fn.outputs[0].copy()


def test_a_second_build_loads_the_trusted_copy(cache):
    first = codegen.build_library("hcci_cache_test", _functions(2.0))
    again = codegen.build_library("hcci_cache_test", _functions(2.0))
    assert not first.cached and again.cached and np.array_equal(_run(again), [2.0, 2.0, 2.0])


@pytest.mark.parametrize("damage", ["truncate", "garbage", "no-sidecar", "foreign"])
def test_a_damaged_or_foreign_library_is_rebuilt_not_opened(cache, damage):
    lib = codegen.build_library("hcci_cache_test", _functions(2.0))
    path = lib.path
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:100])
    elif damage == "garbage":
        path.write_bytes(b"\0" * path.stat().st_size)
    elif damage == "no-sidecar":
        (path.parent / (path.name + ".json")).unlink()
    else:  # another model's library (with its own sidecar) copied under this one's name
        other = codegen.build_library("hcci_cache_test", _functions(3.0))
        shutil.copyfile(other.path, path)
        shutil.copyfile(other.path.parent / (other.path.name + ".json"), path.parent / (path.name + ".json"))
    rebuilt = codegen.build_library("hcci_cache_test", _functions(2.0))
    assert not rebuilt.cached and np.array_equal(_run(rebuilt), [2.0, 2.0, 2.0])  # never the foreign 3x


def test_a_library_replaced_while_loaded_leaves_the_loaded_one_working(cache):
    lib = codegen.build_library("hcci_cache_test", _functions(2.0))
    fn = lib.function("twice")
    lib.path.write_bytes(b"\0" * 64)  # overwritten in place (not by rename) while in use
    fn.inputs[0][:] = 1.5
    fn()
    assert np.array_equal(fn.outputs[0], [3.0, 3.0, 3.0])


def test_a_library_without_its_functions_is_a_clear_error(cache):
    lib = codegen.build_library("hcci_cache_test", _functions(2.0))
    x = ca.SX.sym("x", 3)
    wanted = [*_functions(2.0), ca.Function("absent", [x], [x])]
    source, path = codegen.generate("hcci_cache_test", _functions(2.0))
    assert path == lib.path
    with pytest.raises(codegen.CompilerUnavailable, match="lacks absent"):
        codegen.open_library(path, wanted)  # the check build_library runs on every load


def test_temporaries_of_killed_compiles_are_cleaned_and_a_live_ones_kept(cache):
    import os
    import time

    cache.mkdir(parents=True)
    stale, live = cache / "a.so.tmp", cache / "b.so.tmp"
    stale.write_bytes(b"half a library")
    live.write_bytes(b"being written")
    old = time.time() - codegen.COMPILE_TIMEOUT_S - 120
    os.utime(stale, (old, old))
    codegen.clean_stale_temporaries.cache_clear()
    codegen.build_library("hcci_cache_test", _functions(2.0))
    assert not stale.exists() and live.exists()


_WRITER = """
import sys, casadi as ca, numpy as np
from hcci_mpc import codegen
x = ca.SX.sym("x", 3)
scale = float(sys.argv[1])
lib = codegen.build_library("hcci_cache_race", [ca.Function("twice", [x], [scale * x], ["x"], ["y"])])
fn = lib.function("twice")
fn.inputs[0][:] = 1.0
fn()
print(float(fn.outputs[0][0]))
"""


def test_concurrent_writers_of_two_models_each_load_their_own(cache):
    """Eight processes at once, two models under one library name: every one runs, each gets its own model's moves."""
    import subprocess
    import sys

    procs = [
        subprocess.Popen([sys.executable, "-c", _WRITER, str(2.0 + (i % 2))], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for i in range(8)
    ]
    outs = [(p.communicate(timeout=600), p.returncode) for p in procs]
    for i, ((out, err), code) in enumerate(outs):
        assert code == 0, err.decode()[-2000:]  # no crash (SIGBUS, traceback) in any writer
        assert float(out.decode().split()[-1]) == 2.0 + (i % 2)  # never the other model's library
    assert not list(cache.glob("*.tmp")) and not list(cache.glob("*.tmp.c"))  # every temporary renamed or removed


def test_a_writer_killed_while_compiling_leaves_a_cache_the_next_run_trusts(cache):
    import os
    import signal
    import subprocess
    import sys
    import time

    p = subprocess.Popen([sys.executable, "-c", _WRITER, "2.0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list(cache.glob("*.tmp.c")) and p.poll() is None:
        time.sleep(0.005)
    os.killpg(p.pid, signal.SIGKILL)  # the run and its compiler, mid-build
    p.wait()
    lib = codegen.build_library("hcci_cache_race", _functions_named(2.0))
    assert np.array_equal(_run(lib), [2.0, 2.0, 2.0])


def _functions_named(scale: float) -> list:
    x = ca.SX.sym("x", 3)
    return [ca.Function("twice", [x], [scale * x], ["x"], ["y"])]
