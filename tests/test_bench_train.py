"""The training benchmark runs end to end in --smoke mode (tiny synthetic data, 2 epochs)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_train.py"


def test_bench_train_smoke(tmp_path):
    spec = importlib.util.spec_from_file_location("bench_train", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_train"] = mod  # dataclasses look their module up while being built
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.modules.pop("bench_train", None)
    out = tmp_path / "bench.json"
    assert mod.main(["--smoke", "--no-progress", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["smoke"] is True
    assert res["machine"]["cores"] >= 1 and res["machine"]["nnilqr"]
    assert res["train"]["epochs_run"] == 2
    sim = res["simulated_gem"]  # nnilqr paper's training step, timed on half a minute
    assert sim["minutes"] == 0.5 and sim["epochs_run"] == 2 and sim["log_rows"] > 100
    assert sim["collect_wall_s"] > 0 and sim["train_wall_s"] > 0 and sim["samples_per_s"] > 0
    table = res["synthetic"]["table"]
    assert set(table) == {"v", "w"}
    for out_name in table:
        for metric in ("one_step_rmse", "rollout_1s_rmse", "rollout_3s_rmse"):
            assert set(table[out_name][metric]) == {"mlp", "arx", "persistence"}
    one = table["v"]["one_step_rmse"]
    assert all(v is not None and v >= 0 for v in one.values())
