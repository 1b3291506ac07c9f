"""Outputs are safe: `track` never overwrites a run without --force, `paper` writes a new run
folder or nothing, Ctrl-C ends `paper` with one line, and workers leave SIGINT to the parent."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from nnilqr import experiments
from nnilqr.cli import app

runner = CliRunner()


def _track(out: Path, *extra: str) -> Any:
    args = ["track", "--vehicle", "warthog", "--controller", "pure-pursuit"]
    return runner.invoke(
        app, [*args, "--reference", "warthog-combination", "--out", str(out), *extra]
    )


def test_track_refuses_to_overwrite_a_run_without_force(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    result = _track(out)
    assert result.exit_code == 2
    assert "--force" in result.output and "metrics.json" in result.output
    assert (out / "metrics.json").read_text() == "{}"

    def reached(*args: Any, **kw: Any) -> Any:
        raise RuntimeError("the run was reached")

    monkeypatch.setattr(experiments, "run_track", reached)
    forced = _track(out, "--force")
    assert forced.exit_code == 1 and "the run was reached" in forced.output


def _stub_paper(files: dict[str, str], fail: BaseException | None = None) -> Any:
    def into(out: Path, config: Any, console: Any, on_run: Any) -> dict[str, Any]:
        for name, text in files.items():
            (Path(out) / name).write_text(text)
        if fail is not None:
            raise fail
        return {"timings": {}}

    return into


def test_paper_writes_a_new_folder_or_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "paper"
    monkeypatch.setattr(
        experiments, "_paper_into", _stub_paper({"model.npz": "x"}, KeyboardInterrupt())
    )
    with pytest.raises(KeyboardInterrupt):
        experiments.paper(out)
    assert not out.exists() and list(tmp_path.iterdir()) == []  # no partial folder left
    monkeypatch.setattr(experiments, "_paper_into", _stub_paper({"results.json": "new"}))
    experiments.paper(out)
    assert (out / "results.json").read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["paper"]


def test_paper_refuses_a_non_empty_folder_without_force(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "paper"
    out.mkdir()
    (out / "results.json").write_text("old")
    (out / "report.html").write_text("old")
    monkeypatch.setattr(experiments, "_paper_into", _stub_paper({"results.json": "new"}))
    with pytest.raises(FileExistsError, match="--force"):
        experiments.paper(out)
    cli = runner.invoke(app, ["paper", "--quick", "--out", str(out)])
    assert cli.exit_code == 2 and "--force" in cli.output
    assert (out / "results.json").read_text() == "old"
    # with force: replaced whole, once the new run is complete (the old report is gone)
    experiments.paper(out, force=True)
    assert (out / "results.json").read_text() == "new" and not (out / "report.html").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["paper"]
    # a failed forced run leaves the old folder as it was
    monkeypatch.setattr(experiments, "_paper_into", _stub_paper({}, RuntimeError("boom")))
    with pytest.raises(RuntimeError):
        experiments.paper(out, force=True)
    assert (out / "results.json").read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["paper"]


def test_ctrl_c_ends_paper_with_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def interrupted(*args: Any, **kw: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(experiments, "paper", interrupted)
    out = tmp_path / "paper"
    result = runner.invoke(app, ["paper", "--quick", "--out", str(out)])
    assert result.exit_code == 130
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert lines == [f"interrupted: {out} left as it was"]
    assert "Traceback" not in result.output


def test_workers_leave_ctrl_c_to_the_parent(monkeypatch: pytest.MonkeyPatch) -> None:
    from nnilqr import fault_campaign

    old = signal.getsignal(signal.SIGINT)
    monkeypatch.setattr(experiments, "_WORKER", None)
    try:
        for init in (experiments._worker_init, fault_campaign._worker_init):
            signal.signal(signal.SIGINT, signal.default_int_handler)
            init()
            assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)
