"""The one replay-window rule and report type that every plant calibration uses."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nnilqr.vehicles.calibration import CalibrationReport, replay_windows


@settings(max_examples=60, deadline=None)
@given(
    runs=st.lists(st.integers(1, 400), min_size=1, max_size=6),
    window_s=st.floats(0.2, 5.0),
    min_s=st.one_of(st.none(), st.floats(0.1, 5.0)),
)
def test_windows_stay_in_their_run_and_chain(runs: list[int], window_s: float, min_s) -> None:
    dt = 0.05
    seg = np.repeat(np.arange(len(runs)), runs)
    wins = replay_windows(seg, dt, window_s, min_s)
    n = round(window_s / dt)
    n_min = n if min_s is None else min(n, max(round(min_s / dt), 2))
    for a, b in wins:
        assert len(set(seg[a:b].tolist())) == 1  # never across a run boundary
        assert n_min <= b - a <= n
    for (a0, b0), (a1, _) in itertools.pairwise(wins):
        assert a1 == b0 - 1 or seg[a1] != seg[a0]  # consecutive windows share a row
    for r, length in enumerate(runs):  # a run of at least one window's rows has a window
        if length >= n:
            assert any(seg[a] == r for a, _ in wins)


def test_a_block_of_exactly_one_window_gives_one_window() -> None:
    assert replay_windows(np.zeros(60, int), 1 / 30, 2.0) == [(0, 60)]
    assert replay_windows(np.zeros(59, int), 1 / 30, 2.0) == []
    with pytest.raises(ValueError, match="dt must be positive"):
        replay_windows(np.zeros(5, int), 0.0)
    with pytest.raises(ValueError, match="shorter than two rows"):
        replay_windows(np.zeros(5, int), 0.05, 0.05)


def test_report_checks_its_lengths_and_summarizes() -> None:
    rep = CalibrationReport(("a",), (1.0,), (2.0,), ("v m/s",), (0.5,), (0.1,), 3, 10, True, "ok")
    line = rep.summary()
    assert "v 0.5000 -> 0.1000 m/s" in line and "10 evaluations" in line and "3 windows" in line
    with pytest.raises(ValueError, match="differ in length"):
        CalibrationReport(("a",), (), (2.0,), ("v",), (0.5,), (0.1,), 3, 10, True, "ok")
