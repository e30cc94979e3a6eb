"""Monte Carlo sweeps: the same rows on a 2-worker LocalCluster as serially, resumable, with intervals."""

import json

import pytest

from hcci_mpc.bench import sweep as S
from hcci_mpc.cli.main import main

TASKS = dict(seeds=2, cases=(2,), plants=("elm", "engine-lhv+5"), methods=("daqp-direct",), disturbances=("none", "output"), cycles=30)


@pytest.mark.slow
@pytest.mark.bit_for_bit
def test_a_local_cluster_gives_the_serial_rows_bit_for_bit(tmp_path):
    tasks = S.plan(**TASKS)
    serial = S.run_sweep(tmp_path / "serial", tasks, workers=0)
    parallel = S.run_sweep(tmp_path / "parallel", tasks, workers=2)
    assert len(serial["rows"]) == len(tasks) == 16  # 2 seeds x 2 plants x (daqp + NMPC) x 2 disturbances
    assert json.dumps(serial["rows"]) == json.dumps(parallel["rows"])  # every bit, keys included
    calls = []
    S.run_sweep(tmp_path / "serial", tasks, workers=0, progress=lambda i, n: calls.append(i))
    assert calls == []  # resumed: nothing recomputed


def test_intervals_and_loss_against_nmpc_of_the_same_seed():
    others = [k for k in S.metrics() if k != "closed_loop_cost"]
    rows = [
        {"seed": s, "case": 2, "plant": "elm", "method": m, "disturbance": "none", **dict.fromkeys(others, 1.0), "closed_loop_cost": c}
        for s, (a, b) in enumerate([(10.0, 11.0), (20.0, 21.0), (40.0, 44.0)])
        for m, c in (("nmpc-ipopt", a), ("daqp-direct", b))
    ]
    agg = {a["method"]: a for a in S.aggregate(rows)}
    loss = agg["daqp-direct"]["closed_loop_loss_vs_nmpc"]
    assert loss["n"] == 3 and loss["mean"] == pytest.approx((0.1 + 0.05 + 0.1) / 3)
    assert loss["ci95_low"] < loss["mean"] < loss["ci95_high"]
    half = 4.302652729911275 * loss["std"] / 3**0.5  # t(0.975, 2 degrees of freedom)
    assert loss["ci95_high"] - loss["mean"] == pytest.approx(half)


SMALL_SWEEP = ["sweep", "--seeds", "2", "--cases", "1", "--plants", "elm", "--cycles", "20", "--quiet"]


def test_the_sweep_command_writes_a_report(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main([*SMALL_SWEEP, "--workers", "0", "--disturbance", "none", "--out", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert "| 1 | elm | daqp-direct | none | 2 | - |" in text and (out / "plots" / "sweep_rmax_share_true.png").exists()
    assert main(["report", str(out)]) == 0  # report renders a sweep too
    assert main(["sweep", "--plants", "dyno", "--out", str(tmp_path / "x")]) == 2
    assert "--plants must be a comma-separated list from elm" in capsys.readouterr().err


def test_a_scheduler_address_where_something_else_listens_is_a_clear_error(tmp_path, capsys, monkeypatch):
    import socket
    import threading

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    accepted = []
    threading.Thread(target=lambda: accepted.append(server.accept()), daemon=True).start()  # accepts, never answers
    monkeypatch.setattr(S, "CONNECT_TIMEOUT_S", 2)
    port = server.getsockname()[1]
    try:
        rc = main([*SMALL_SWEEP, "--scheduler", f"tcp://127.0.0.1:{port}", "--out", str(tmp_path / "s")])
    finally:
        server.close()
    assert rc == 2 and "no Dask scheduler answered within 2 s" in capsys.readouterr().err
