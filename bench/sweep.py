"""``hcci-mpc sweep``: Monte Carlo closed loops over noise seeds, on Dask, with confidence intervals.

Each task is one closed loop: (seed, case, plant, method, disturbance). Its row holds the closed-loop
metrics (tracking RMSE, cost, Rmax on the measured and the true outputs, fallbacks, rejected claims),
computed in the worker, and the full key of the settings that produced it; the NMPC loop of the same
(seed, case, plant) is a task too, and the loss against it is computed when the rows are aggregated.
No timing comes from the workers (they share the machine); the bench measures time.

Rows are written one file per task (``DIR/sweep/<key hash>.json``, atomically), so a rerun resumes and
a rerun with other settings computes new rows beside the old ones. ``DIR/summary.json`` aggregates the
rows of the run asked for: per (case, plant, method, disturbance) and metric, the mean, the standard
deviation and a 95 % t-interval across seeds. Runs on a ``distributed.LocalCluster`` of ``workers``
processes, on an existing scheduler, or serially (``workers=0``; the same rows, bit for bit).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc.exceptions import HcciMpcError
from hcci_mpc.io import write_json
from hcci_mpc.model.identify import load_default_model
from hcci_mpc.problem.cases import get_case
from hcci_mpc.sim.closed_loop import run_closed_loop
from hcci_mpc.sim.metrics import closed_loop_metrics, sweep_keys
from hcci_mpc.sim.plants import make_plant

from . import methods as M
from .store import claim, digest, load_json, locked, reuse

CONNECT_TIMEOUT_S = 10  # for a Dask scheduler to answer at --scheduler ADDRESS


class SchedulerUnreachable(HcciMpcError, ConnectionError):
    """Nothing that speaks Dask answers at the scheduler address."""


COUNTERS = ("fallbacks", "rejected")  # the controller's counters each task records beside the registered metrics


def metrics() -> tuple[str, ...]:
    """What each task records: the registered metrics' sweep keys (:mod:`hcci_mpc.sim.metrics`) and the counters."""
    return (*sweep_keys(), *COUNTERS)


def summary_metrics() -> tuple[str, ...]:
    """What the summary gives intervals for: every task metric and the loss against NMPC's loop."""
    return (*metrics(), "closed_loop_loss_vs_nmpc")


@dataclass(frozen=True)
class Task:
    """One closed loop of the sweep."""

    seed: int
    case: int
    plant: str
    method: str
    disturbance: str
    cycles: int

    def key(self, code: str, model_sha256: str) -> dict[str, Any]:
        return {
            **asdict(self),
            "code": code,
            "model_sha256": model_sha256,
            "config": get_case(self.case).config(disturbance=self.disturbance).to_dict(),
        }


@lru_cache(maxsize=1)
def _model() -> Any:
    return load_default_model()


def run_task(task: Task) -> dict[str, Any]:
    """The closed-loop metrics of one task (runs in a worker; everything it needs comes from ``task``)."""
    model = _model()
    case = get_case(task.case)
    cfg = case.config(disturbance=task.disturbance)
    controller = M.get_method(task.method).controller(model, cfg)
    res = run_closed_loop(make_plant(task.plant, model, cfg, task.seed), controller, case.reference(task.cycles, task.seed))
    m = closed_loop_metrics(res.z, res.u, res.reference, cfg, case.stepwise, res.z_true)
    m["fallbacks"] = res.counters["fallback_soft"] + res.counters["fallback_hold"]
    m["rejected"] = res.counters["rejected"]
    return {**asdict(task), **{k: m.get(k) for k in metrics()}}


def plan(
    seeds: int, cases: tuple[int, ...], plants: tuple[str, ...], methods: tuple[str, ...], disturbances: tuple[str, ...], cycles: int
) -> list[Task]:
    """Every task, NMPC's reference loops included (once per seed, case, plant and disturbance)."""
    names = list(dict.fromkeys([*methods, M.NMPC]))
    return [Task(s, c, p, m, d, cycles) for s in range(seeds) for c in cases for p in plants for m in names for d in disturbances]


def probe(address: str) -> None:
    """A Dask scheduler answers at ``address`` within CONNECT_TIMEOUT_S (its identity call), or a clear error: a
    port where something else listens would otherwise hang the client's handshake. Any failure to get a
    scheduler's answer (no listener, a web server behind ws://, tls:// without certificates, a protocol this
    Dask cannot speak) is :class:`SchedulerUnreachable`, one line."""
    import asyncio

    from distributed.core import rpc

    async def identity() -> Any:
        r = rpc(address)
        try:
            return await r.identity()
        finally:
            await r.close_rpc()

    try:
        who = asyncio.run(asyncio.wait_for(identity(), CONNECT_TIMEOUT_S))
    except Exception as exc:  # whatever the comm layer raises, the answer is "no scheduler here"
        why = ": " + " ".join(str(exc).split())[:200] if str(exc).strip() else ""
        raise SchedulerUnreachable(
            f"--scheduler {address}: no Dask scheduler answered within {CONNECT_TIMEOUT_S} s ({type(exc).__name__}{why})"
        ) from exc
    if not isinstance(who, dict) or who.get("type") != "Scheduler":
        raise SchedulerUnreachable(f"--scheduler {address}: what answers there is not a Dask scheduler")


def _execute(todo: list[Task], workers: int, scheduler: str | None) -> Iterator[tuple[Task, dict[str, Any]]]:
    """Run tasks serially, on a LocalCluster of ``workers`` processes, or on the scheduler at an address."""
    if not todo:
        return
    if workers == 0 and scheduler is None:
        for t in todo:
            yield t, run_task(t)
        return
    from distributed import Client, LocalCluster, as_completed

    cluster = None if scheduler else LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    with Client(scheduler or cluster, timeout=f"{CONNECT_TIMEOUT_S}s") as client:
        futures = {client.submit(run_task, t, pure=False): t for t in todo}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
    if cluster is not None:
        cluster.close()


def _is_row_of(key: dict[str, Any]) -> Callable[[Any], bool]:
    """A loop's saved row is reused only if it is a dict written for exactly this key."""
    return lambda doc: isinstance(doc, dict) and doc.get("key") == key


def run_sweep(
    out: Path, tasks: list[Task], workers: int = 2, scheduler: str | None = None, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """Run (or resume) the tasks into ``out``; returns the summary of exactly these tasks."""
    from .environment import commit

    out = Path(out)
    if scheduler:
        probe(scheduler)  # before --out is created or marked: a scheduler that does not answer leaves nothing
    with locked(out):
        claim(out, "sweep")
        code, model_sha = commit(), digest(_model().to_dict())
        path = {t: out / "sweep" / f"{digest(t.key(code, model_sha))}.json" for t in tasks}
        done: dict[Task, dict[str, Any] | None] = {t: reuse(path[t], load_json, _is_row_of(t.key(code, model_sha))) for t in tasks}
        todo = [t for t in tasks if done[t] is None]
        if progress and todo:
            progress(0, len(todo))  # said at once: what is left to run (a long plan is not silence)
        for i, (t, row) in enumerate(_execute(todo, workers, scheduler), start=1):
            done[t] = {**row, "key": t.key(code, model_sha)}
            write_json(path[t], done[t])
            if progress:
                progress(i, len(todo))
        rows = [r for t in tasks if (r := done[t]) is not None]
        summary = {
            "header": {
                "kind": "sweep",
                "code": code,
                "model_sha256": model_sha,
                "tasks": len(tasks),
                "workers": workers,
                "scheduler": scheduler,
                "timing": "not measured: the workers share the machine (the bench measures time)",
            },
            "rows": rows,
            "aggregate": aggregate(rows),
        }
        write_json(out / "summary.json", summary)
        return summary


def with_loss_vs_nmpc(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Copies of the rows with their closed-loop loss against NMPC of the same seed, case, plant, disturbance."""
    nmpc = {(r["seed"], r["case"], r["plant"], r["disturbance"]): r["closed_loop_cost"] for r in rows if r["method"] == M.NMPC}
    out = []
    for r in rows:
        ref = nmpc.get((r["seed"], r["case"], r["plant"], r["disturbance"]))
        out.append({**r, "closed_loop_loss_vs_nmpc": None if not ref else (r["closed_loop_cost"] - ref) / ref})
    return out


def ci95(values: list[Any]) -> dict[str, float | int | None]:
    """Mean, standard deviation and the 95 % t-interval of the mean across seeds."""
    from scipy.stats import t as student

    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"n": 0, "mean": None, "std": None, "ci95_low": None, "ci95_high": None}
    mean = float(v.mean())
    if v.size == 1:  # one loop: a mean, no spread and no interval (said so in the report)
        return {"n": 1, "mean": mean, "std": None, "ci95_low": None, "ci95_high": None}
    std = float(v.std(ddof=1))
    half = float(student.ppf(0.975, v.size - 1) * std / math.sqrt(v.size))
    return {"n": int(v.size), "mean": mean, "std": std, "ci95_low": mean - half, "ci95_high": mean + half}


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (case, plant, method, disturbance) and metric: n, mean, std and the 95 % interval across seeds."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in with_loss_vs_nmpc(rows):
        groups.setdefault((r["case"], r["plant"], r["method"], r["disturbance"]), []).append(r)
    return [
        {"case": c, "plant": p, "method": m, "disturbance": d, **{k: ci95([r.get(k) for r in rs]) for k in summary_metrics()}}
        for (c, p, m, d), rs in sorted(groups.items())
    ]
