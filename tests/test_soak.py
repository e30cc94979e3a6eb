"""The soak benchmark's machinery on a short loop (its long runs are benchmarks: python -m hcci_mpc.bench.soak)."""

from __future__ import annotations

import json

import numpy as np

from hcci_mpc.bench import soak


def test_a_short_soak_streams_windows_checks_every_cycle_and_writes_its_files(tmp_path):
    out = tmp_path / "soak.json"
    assert (
        soak.main(["--controller", "daqp-direct", "--cycles", "450", "--window", "200", "--plant", "elm", "--out", str(out), "--quiet"])
        == 0
    )
    doc = json.loads(out.read_text())
    assert [w["cycles"] for w in doc["windows"]] == [200, 200, 50] and [w["first_cycle"] for w in doc["windows"]] == [0, 200, 400]
    assert doc["totals"]["non_finite"] == 0 and doc["totals"]["outside_bounds"] == 0 and doc["totals"]["unverified_applied"] == 0
    assert all(w["rss_bytes"] > 0 and 0 < w["step_us"]["p50"] <= w["step_us"]["p99"] <= w["step_us"]["max"] for w in doc["windows"])
    assert out.with_suffix(".png").exists()


def test_the_reference_keeps_changing_over_chunks():
    w = np.array([r[0] for r in soak.reference_windows(2, 2 * soak.CHUNK, 3, 0)][: soak.CHUNK + 300])
    assert len({tuple(np.round(x, 6)) for x in w}) > 50  # many levels, not one held
