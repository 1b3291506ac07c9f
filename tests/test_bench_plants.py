"""The plant replay benchmark runs end to end in --smoke mode (plant-made logs, no real data).

No timing is asserted. What is asserted holds whatever the machine: the JSON's structure, the
held-out split (scored windows come after the rows that fit the lag), finite RMSEs consistent
with their per-window spread, the figure written, a missing real-data folder skipped with a
reason, and the plant replaying its own noise-free log better than the naive lag does.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_plants.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_plants", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_plants"] = mod  # dataclasses look their module up while being built
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.modules.pop("bench_plants", None)
    return mod


def test_bench_plants_smoke(bench, tmp_path):
    out = tmp_path / "plants.json"
    assert bench.main(["--smoke", "--out", str(out), "--plot-windows", "2", "--traces"]) == 0
    doc = json.loads(out.read_text())
    assert doc["smoke"] is True
    assert doc["machine"]["cores"] >= 1 and doc["machine"]["nnilqr"]
    assert (tmp_path / "plants.png").stat().st_size > 1000
    logs = {r["key"]: r for r in doc["logs"]}
    assert set(logs) == {"smoke_warthog", "smoke_gem"}
    for key, chans in (("smoke_warthog", {"v", "w"}), ("smoke_gem", {"v"})):
        s = logs[key]["score"]
        assert set(s["channels"]) == chans
        assert 1 <= s["windows_scored"] < s["windows_total"]
        assert s["windows_before_holdout"] + s["windows_scored"] == s["windows_total"]
        assert s["lag_fit_rows"] <= s["first_scored_row"]
        assert 1 <= len(s["plots"]) <= 2
        for c in s["channels"].values():
            for model in ("plant", "lag"):
                per = c[f"{model}_per_window"]
                assert len(per) == s["windows_scored"]
                assert all(math.isfinite(x) and x >= 0 for x in per)
                st = c[f"{model}_windows"]
                assert st["min"] <= st["p25"] <= st["median"] <= st["p75"] <= st["max"]
                # pooled RMSE of equal-length windows is the root of the mean of squares
                pooled = float(np.sqrt(np.mean(np.square(per))))
                assert c[f"{model}_rmse"] == pytest.approx(pooled, rel=1e-9)
            assert c["plant_met"] == (c["plant_rmse"] <= c["target"])
        if key == "smoke_gem":  # removing a least-squares drift per window never adds error
            d = s["diagnostic"]
            assert len(d["drift_m_s2"]) == s["windows_scored"]
            assert d["rmse_drift_removed"] <= s["channels"]["v"]["plant_rmse"] + 1e-12
        # the default plant replays its own noise-free drive better than the naive lag
        v = s["channels"]["v"]
        assert v["plant_rmse"] < v["lag_rmse"]


def test_missing_real_data_is_skipped(bench, tmp_path):
    out = tmp_path / "plants.json"
    args = ["--real", str(tmp_path / "absent"), "--logs", "gem_tamu", "--out", str(out)]
    assert bench.main(args) == 0
    doc = json.loads(out.read_text())
    (row,) = doc["logs"]
    assert row["key"] == "gem_tamu" and "not found" in row["skipped"]
    assert doc["figure"] is None


def test_traces_stay_out_of_the_json_by_default(bench):
    row = {"key": "k", "score": {"plots": [1], "windows_scored": 2}}
    assert bench._without_traces(row) == {"key": "k", "score": {"windows_scored": 2}}
    assert row["score"]["plots"] == [1]  # the figure's copy is untouched
    assert bench._without_traces({"key": "k", "skipped": "why"}) == {"key": "k", "skipped": "why"}


def test_bridge_segments_joins_small_forward_gaps_only(bench):
    from nnilqr.logs import Log

    t = np.array([0.0, 0.05, 0.15, 0.2, 0.1, 0.15, 1.0, 1.05])
    seg = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    log = Log(t=t, channels={"v": t}, units={"v": "m/s"}, segment=seg)
    out = bench.bridge_segments(log, 0.3)
    # 0.05 -> 0.15 joins; 0.2 -> 0.1 goes backwards and 0.15 -> 1.0 is too long: both stay cut
    assert out.segment.tolist() == [0, 0, 0, 0, 1, 1, 2, 2]
    assert out.meta["bridged"]["joins"] == 1
    assert bench.bridge_segments(log, 0.0).segment.tolist() == seg.tolist()
