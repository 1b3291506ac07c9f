"""Metric functions against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from nnilqr.metrics import RUN_COLUMNS, run_metrics, tracking_errors


def test_tracking_errors_hand_computed() -> None:
    m = tracking_errors(cte=[0.1, -0.3, 0.2], v=[5.0, 6.0, 7.5], v_ref=[5.0, 7.0, 7.0])
    assert m.ace == pytest.approx(0.2)
    assert m.mce == pytest.approx(0.3)
    assert m.ave == pytest.approx(0.5)
    assert m.mve == pytest.approx(1.0)


def test_tracking_errors_reject_bad_input() -> None:
    with pytest.raises(ValueError, match=r"cte has 1 non-finite values \(first at index 1\)"):
        tracking_errors([0.0, math.nan], [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="lengths differ"):
        tracking_errors([0.0], [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="non-empty"):
        tracking_errors([], [], [])


def test_run_metrics_true_and_measured_and_solver() -> None:
    log = pd.DataFrame(
        {
            "cte_true": [0.0, 0.2, -0.4, 0.2],
            "cte_meas": [0.1, 0.3, -0.3, 0.1],
            "v_true": [0.0, 1.0, 2.0, 3.0],
            "v_meas": [0.1, 1.0, 2.0, 3.0],
            "v_ref": [1.0, 1.0, 2.0, 2.0],
            "solve_ms": [1.0, 2.0, 3.0, np.nan],  # a step without a solve
            "fallback": [False, True, False, False],
            "safe_stop": [False, False, True, True],
        }
    )
    m = run_metrics(log)
    assert m.true.ace == pytest.approx(0.2) and m.true.mce == pytest.approx(0.4)
    assert m.measured.ace == pytest.approx(0.2) and m.measured.mce == pytest.approx(0.3)
    assert m.true.ave == pytest.approx(0.5) and m.true.mve == pytest.approx(1.0)
    assert m.measured.ave == pytest.approx(0.475)
    # the first solve (1 ms here) compiles: reported alone, not a solve time
    assert m.solve_ms_p50 == pytest.approx(2.5) and m.solve_ms_max == pytest.approx(3.0)
    assert m.compile_ms == pytest.approx(1.0)
    assert m.fallback_steps == 1 and m.safe_stop_steps == 2 and m.steps == 4
    d = m.to_dict()
    assert d["ace"] == m.true.ace and d["ace_measured"] == m.measured.ace


def test_measured_figures_skip_rows_without_fix_and_use_their_own_reference_speed() -> None:
    log = pd.DataFrame(
        {
            "cte_true": [0.0, 0.1, 0.2],
            "cte_meas": [np.nan, 0.5, -0.1],
            "v_true": [1.0, 1.0, 1.0],
            "v_meas": [np.nan, 1.2, 1.0],
            "v_ref": [1.0, 1.0, 1.0],
            "v_ref_meas": [np.nan, 1.0, 2.0],
            "solve_ms": [1.0, 1.0, 1.0],
            "fallback": [False] * 3,
            "safe_stop": [False] * 3,
        }
    )
    m = run_metrics(log)
    assert m.measured.ace == pytest.approx(0.3) and m.measured.mce == pytest.approx(0.5)
    assert m.measured.ave == pytest.approx(0.6) and m.measured.mve == pytest.approx(1.0)
    log["cte_meas"] = np.nan
    with pytest.raises(ValueError, match="no row with a GPS fix"):
        run_metrics(log)


def test_run_metrics_names_missing_columns() -> None:
    log = pd.DataFrame({c: [0.0] for c in RUN_COLUMNS if c != "v_ref"})
    with pytest.raises(ValueError, match="v_ref"):
        run_metrics(log)


def test_solve_ms_max_leaves_out_the_compiling_first_solve() -> None:
    """The first solve that ran iterations (after steps waiting for a fix) compiles the solver;
    it is ``compile_ms``, and ``solve_ms_max`` is the slowest warm solve."""
    log = pd.DataFrame(
        {
            "cte_true": [0.0] * 5,
            "cte_meas": [0.0] * 5,
            "v_true": [1.0] * 5,
            "v_meas": [1.0] * 5,
            "v_ref": [1.0] * 5,
            "solve_ms": [0.1, 20000.0, 4.0, 6.0, 5.0],  # waiting, compiling, warm
            "iterations": [0, 3, 3, 3, 3],
            "fallback": [False] * 5,
            "safe_stop": [False] * 5,
        }
    )
    m = run_metrics(log)
    assert m.compile_ms == pytest.approx(20000.0)
    assert m.solve_ms_max == pytest.approx(6.0)
    assert m.to_dict()["compile_ms"] == pytest.approx(20000.0)
