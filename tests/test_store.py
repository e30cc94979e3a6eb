"""The result store: keyed by settings, never mixed, never lost; one writer; kill at any moment and resume."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hcci_mpc.bench.run import BenchSettings, run_bench
from hcci_mpc.bench.store import LOCK_NAME, OutputBusyError, locked

TIMING = {
    "solve_us",
    "step_us",
    "clean_us",
    "own_loop_us",
    "kernel_us",
    "solve_ratio",
    "step_ratio",
    "prepare_us",
    "budget_share",
    "deadline_misses",
}
SMALL = dict(cases=(1,), plants=("elm",), methods=("daqp-direct", "dual-gradient-fast"), quick=True, ladder=False)


def non_timing(summary):
    return [{k: v for k, v in r.items() if k not in TIMING and k != "files"} for r in summary["rows"]]


def test_a_rerun_with_other_settings_never_mixes_rows(model, tmp_path):
    first = run_bench(model, tmp_path, BenchSettings(**SMALL, n_cycles=40, seed=0), quiet=True)
    second = run_bench(model, tmp_path, BenchSettings(**{**SMALL, "methods": ("daqp-direct",)}, n_cycles=50, seed=3), quiet=True)
    assert {r["n_cycles"] for r in first["rows"]} == {40} and {r["n_cycles"] for r in second["rows"]} == {50}
    assert [r["method"] for r in second["rows"]] == ["daqp-direct"]  # a method not asked for is not in the table
    assert second["header"]["cycles"] == 50 and second["header"]["seed"] == 3  # the header says what the rows are
    assert {r["key"]["seed"] for r in second["rows"]} == {3}
    assert len(list((tmp_path / "groups").glob("*.json"))) == 3  # nothing overwritten or deleted
    for r in second["rows"]:  # every per-cycle row names the settings key of its group
        lines = (tmp_path / r["files"]["rows"]).read_text().splitlines()
        col = lines[0].split(",").index("key_hash")
        assert {line.split(",")[col] for line in lines[1:]} == {r["key_hash"]}
    third = run_bench(model, tmp_path, BenchSettings(**SMALL, n_cycles=40, seed=0), quiet=True)  # resumes the first
    assert non_timing(third) == non_timing(first) and third["rows"][0]["step_us"] == first["rows"][0]["step_us"]


HOLD = r"""import sys, time
from pathlib import Path
from hcci_mpc.bench.store import locked
with locked(Path(sys.argv[1])):
    time.sleep(60)
"""


def test_a_second_writer_is_refused_and_a_killed_writers_lock_taken_over(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)])
    try:
        deadline = time.monotonic() + 30
        while not ((tmp_path / LOCK_NAME).exists() and (tmp_path / LOCK_NAME).read_text()) and time.monotonic() < deadline:
            time.sleep(0.05)
        with pytest.raises(OutputBusyError, match=f"pid {holder.pid}"), locked(tmp_path):
            pass
    finally:
        holder.kill()  # SIGKILL: no clean-up; the system releases its lock
        holder.wait()
    assert (tmp_path / LOCK_NAME).read_text() == str(holder.pid)  # left behind by the killed writer
    with locked(tmp_path):
        assert (tmp_path / LOCK_NAME).read_text() == str(os.getpid())
    assert not (tmp_path / LOCK_NAME).exists()


RACE = r"""import os, sys, time
from pathlib import Path
from hcci_mpc.bench.store import OutputBusyError, locked
out, log, start = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3])
while time.time() < start:
    pass
for _ in range(30):
    try:
        with locked(out):
            fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
            os.write(fd, b"enter\n")
            time.sleep(0.002)
            os.write(fd, b"exit\n")
            os.close(fd)
    except OutputBusyError:
        pass
"""


@pytest.mark.slow
def test_eight_writers_entering_together_never_hold_the_lock_at_once(tmp_path):
    log, start = tmp_path / "log", time.time() + 3.0
    procs = [subprocess.Popen([sys.executable, "-c", RACE, str(tmp_path / "out"), str(log), str(start)]) for _ in range(8)]
    assert all(p.wait(timeout=120) == 0 for p in procs)
    events = log.read_text().split()
    assert events and events == ["enter", "exit"] * (len(events) // 2)  # never two holders at once


def _bench_cmd(out):
    return [
        sys.executable,
        "-m",
        "hcci_mpc.cli.main",
        "bench",
        "--quick",
        "--quiet",
        "--cases",
        "1",
        "--cycles",
        "40",
        "--solvers",
        "daqp-direct,dual-gradient-fast,osqp-direct",
        "--no-ladder",
        "--out",
        str(out),
    ]


@pytest.mark.slow
@pytest.mark.bit_for_bit
def test_killed_at_random_moments_the_resumed_run_equals_an_uninterrupted_one(model, tmp_path):
    st = BenchSettings(
        cases=(1,), plants=("elm",), methods=("daqp-direct", "dual-gradient-fast", "osqp-direct"), quick=True, ladder=False, n_cycles=40
    )
    reference = run_bench(model, tmp_path / "uninterrupted", st, quiet=True)
    rng = np.random.default_rng(7)
    for i, delay in enumerate(rng.uniform(1.5, 4.0, size=2)):  # SIGKILL: no handler, no cleanup
        out = tmp_path / f"killed{i}"
        proc = subprocess.Popen(_bench_cmd(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        done = subprocess.run(_bench_cmd(out), capture_output=True, text=True)  # resume (the stale lock is taken over)
        assert done.returncode == 0, done.stderr
        resumed = json.loads((out / "summary.json").read_text())
        assert non_timing(resumed) == non_timing(reference), f"kill after {delay:.2f} s"
