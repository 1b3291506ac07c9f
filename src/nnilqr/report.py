"""Tables and the HTML report of the paper's experiments: Table I beside the paper's, and the
comparison of every controller on every track.

``results.json`` schema (metres, m/s, milliseconds)::

    {"runs": [{"vehicle", "track", "formulation", "controller", "completed",
               "ace", "mce", "ave", "mve",                      # against the TRUE state
               "ace_measured", "mce_measured", "ave_measured", "mve_measured",  # from the GPS
               "solve_ms_p50", "solve_ms_p99", "fallback_steps", "safe_stop_steps", ...}],
     "paper": [{"vehicle", "track", "ace", "mce", "ave", "mve"}],
     "comparison": [{"vehicle", "track", "controller", "formulation", "ace",
                     "best_baseline", "best_baseline_ace", "ace_reduction", "target_met"}],
     "notes": [str]}

``controller`` is ``"nnilqr"`` for the paper's controller (the default when a row has none);
a classical baseline's row has ``formulation`` :data:`NO_FORMULATION` (``"-"``: no error-state
formulation), which is how this module tells baselines from iLQR controllers (it imports no
controller). ``comparison`` has one entry per run of ``nnilqr`` (each formulation): its true ACE
against the lowest true ACE of a COMPLETED baseline run on the same track, ``ace_reduction =
1 - ace / best_baseline_ace`` and ``target_met = ace_reduction >= ACE_TARGET`` (the target:
at least 30 % lower ACE than the best baseline on every track).

The paper's errors were measured from the GPS the vehicles saw, so they compare with the
``*_measured`` columns; the plain columns are the honest figures against the true position.
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

#: the ``formulation`` of a baseline's row
NO_FORMULATION = "-"
#: the paper's controller
OURS = "nnilqr"
#: the target ACE reduction against the best baseline
ACE_TARGET = 0.30

#: Nagariya & Saripalli, Table I: (vehicle, track) -> (ACE m, MCE m, AVE m/s, MVE m/s)
PAPER_TABLE: dict[tuple[str, str], tuple[float, float, float, float]] = {
    ("gem", "circle"): (0.24, 0.61, 0.44, 1.73),
    ("gem", "oval"): (0.32, 0.66, 0.48, 1.61),
    ("gem", "snake"): (0.40, 0.72, 0.46, 1.02),
    ("gem", "eight"): (0.44, 1.32, 0.58, 3.88),
    ("gem", "combination"): (0.43, 0.89, 0.43, 2.10),
    ("warthog", "combination"): (0.25, 0.56, 0.28, 2.46),
}


def paper_rows() -> list[dict[str, Any]]:
    """The paper's Table I as results.json ``paper`` rows."""
    return [
        {"vehicle": v, "track": t, "ace": a, "mce": m, "ave": av, "mve": mv}
        for (v, t), (a, m, av, mv) in PAPER_TABLE.items()
    ]


def paper_key(vehicle: str, track: str) -> tuple[str, str] | None:
    """The Table I row a track corresponds to (track names may carry a vehicle prefix)."""
    for v, t in PAPER_TABLE:
        if v == vehicle and (track == t or track.endswith(f"-{t}") or track.startswith(f"{t}")):
            return (v, t)
    return None


def _fmt(x: Any, digits: int = 2) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def _controller(r: Mapping[str, Any]) -> str:
    return str(r.get("controller", OURS))


def is_baseline(r: Mapping[str, Any]) -> bool:
    """A classical baseline's row (``formulation == "-"``)."""
    return str(r.get("formulation", "")) == NO_FORMULATION


def _paper_cells(r: Mapping[str, Any]) -> list[str]:
    key = paper_key(str(r["vehicle"]), str(r["track"]))
    p = PAPER_TABLE.get(key) if key else None
    return [_fmt(v) for v in p] if p else ["–"] * 4


def _error_cells(r: Mapping[str, Any]) -> list[str]:
    return [
        *(_fmt(float(r[k])) for k in ("ace", "mce", "ave", "mve")),
        *(_fmt(float(r[f"{k}_measured"])) for k in ("ace", "mce", "ave", "mve")),
    ]


def _md_table(heads: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    out = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out) + "\n"


_ERROR_HEADS = ("ACE", "MCE", "AVE", "MVE", "ACE (GPS)", "MCE (GPS)", "AVE (GPS)", "MVE (GPS)")
_TABLE1_HEADS = (
    "vehicle",
    "track",
    "controller",
    "formulation",
    "done",
    *_ERROR_HEADS,
    "paper ACE",
    "paper MCE",
    "paper AVE",
    "paper MVE",
    "solve p50 ms",
    "solve p99 ms",
    "fallback",
    "safe stop",
)
_COMPARE_HEADS = (
    "vehicle",
    "track",
    "controller",
    "formulation",
    "done",
    *_ERROR_HEADS,
    "solve p50 ms",
    "solve p99 ms",
    "fallback",
    "safe stop",
    "ACE vs best baseline",
)


def _table1_cells(r: Mapping[str, Any]) -> list[str]:
    return [
        str(r["vehicle"]),
        str(r["track"]),
        _controller(r),
        str(r.get("formulation", "")),
        _fmt(bool(r["completed"])),
        *_error_cells(r),
        *_paper_cells(r),
        _fmt(float(r["solve_ms_p50"])),
        _fmt(float(r["solve_ms_p99"])),
        str(r["fallback_steps"]),
        str(r["safe_stop_steps"]),
    ]


def table_markdown(runs: Sequence[Mapping[str, Any]]) -> str:
    """Table I as Markdown: each run's true and as-measured errors beside the paper's (every
    row given; :func:`write_results` passes the ``nnilqr`` rows)."""
    return _md_table(_TABLE1_HEADS, [_table1_cells(r) for r in runs])


def best_baselines(
    runs: Sequence[Mapping[str, Any]],
) -> dict[tuple[str, str], tuple[str, float]]:
    """Per ``(vehicle, track)``: ``(controller, true ACE)`` of the completed baseline run with
    the lowest true ACE (tracks without a completed baseline are absent)."""
    best: dict[tuple[str, str], tuple[str, float]] = {}
    for r in runs:
        if not (is_baseline(r) and r["completed"]):
            continue
        key = (str(r["vehicle"]), str(r["track"]))
        ace = float(r["ace"])
        if key not in best or ace < best[key][1]:
            best[key] = (_controller(r), ace)
    return best


def _vs_best(r: Mapping[str, Any], best: Mapping[tuple[str, str], tuple[str, float]]) -> str:
    b = best.get((str(r["vehicle"]), str(r["track"])))
    if b is None or b[1] <= 0:
        return "–"
    if is_baseline(r) and _controller(r) == b[0]:
        return "best baseline"
    return f"{(float(r['ace']) / b[1] - 1.0) * 100:+.0f}%"


def comparison(runs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """results.json ``comparison`` entries (module docstring): every ``nnilqr`` run against
    the best completed baseline on its track."""
    best = best_baselines(runs)
    out = []
    for r in runs:
        if _controller(r) != OURS or is_baseline(r):
            continue
        key = (str(r["vehicle"]), str(r["track"]))
        if key not in best:
            continue
        name, b_ace = best[key]
        red = 1.0 - float(r["ace"]) / b_ace if b_ace > 0 else float("nan")
        out.append(
            {
                "vehicle": key[0],
                "track": key[1],
                "controller": OURS,
                "formulation": str(r.get("formulation", "")),
                "completed": bool(r["completed"]),
                "ace": float(r["ace"]),
                "best_baseline": name,
                "best_baseline_ace": b_ace,
                "ace_reduction": red,
                "target_met": bool(r["completed"]) and red >= ACE_TARGET,
            }
        )
    return out


def comparison_markdown(runs: Sequence[Mapping[str, Any]]) -> str:
    """The controller x track comparison table (Markdown), then one line per ``nnilqr`` run
    saying how its true ACE compares with the best baseline's (the >= 30 % target)."""
    best = best_baselines(runs)
    rows = [
        [
            str(r["vehicle"]),
            str(r["track"]),
            _controller(r),
            str(r.get("formulation", "")),
            _fmt(bool(r["completed"])),
            *_error_cells(r),
            _fmt(float(r["solve_ms_p50"])),
            _fmt(float(r["solve_ms_p99"])),
            str(r["fallback_steps"]),
            str(r["safe_stop_steps"]),
            _vs_best(r, best),
        ]
        for r in sorted(runs, key=lambda r: (str(r["vehicle"]), str(r["track"])))
    ]
    lines = [
        f"- {c['vehicle']} {c['track']}, nnilqr ({c['formulation']}): ACE {c['ace']:.2f} m vs "
        f"{c['best_baseline']} {c['best_baseline_ace']:.2f} m: "
        f"{abs(c['ace_reduction']) * 100:.0f}% {'lower' if c['ace_reduction'] >= 0 else 'higher'}"
        f" (target >= {ACE_TARGET * 100:.0f}% lower: {'met' if c['target_met'] else 'NOT met'})"
        for c in comparison(runs)
    ]
    return _md_table(_COMPARE_HEADS, rows) + ("\n" + "\n".join(lines) + "\n" if lines else "")


def sim_to_real_markdown(runs: Sequence[Mapping[str, Any]], real: str = "ilqr-real") -> str:
    """The sim-to-real gap: per (vehicle, track, formulation) where both ran, the errors of
    ``nnilqr`` (model trained on simulated driving) beside ``real`` (model trained on the
    real log), both on the same simulated plant. Empty when no ``real`` run exists."""
    by = {
        (str(r["vehicle"]), str(r["track"]), str(r.get("formulation")), _controller(r)): r
        for r in runs
    }
    rows = []
    for (v, t, f, c), r_real in by.items():
        if c != real or (v, t, f, OURS) not in by:
            continue
        r_sim = by[(v, t, f, OURS)]
        rows.append(
            [v, t, f]
            + [
                f"{float(r_sim[k]):.2f} / {float(r_real[k]):.2f}"
                for k in ("ace", "mce", "ave", "mve")
            ]
            + [_fmt(bool(r_sim["completed"])) + " / " + _fmt(bool(r_real["completed"]))]
        )
    if not rows:
        return ""
    heads = ("vehicle", "track", "formulation", "ACE sim / real", "MCE sim / real",
             "AVE sim / real", "MVE sim / real", "done")  # fmt: skip
    return _md_table(heads, rows)


def write_results(
    runs: Sequence[Mapping[str, Any]], out_dir: str | Path, notes: Sequence[str] = ()
) -> dict[str, Path]:
    """Write ``results.json`` and ``table.md`` (Table I of the ``nnilqr`` runs, the controller
    comparison, the sim-to-real gap when ``ilqr-real`` ran, the notes) into ``out_dir``;
    returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = {
        "runs": [dict(r) for r in runs],
        "paper": paper_rows(),
        "comparison": comparison(runs),
        "notes": list(notes),
    }
    rj = out / "results.json"
    rj.write_text(json.dumps(results, indent=2, default=float) + "\n")
    ours = [r for r in runs if _controller(r) == OURS]
    parts = [
        "# Table I: nnilqr beside Nagariya & Saripalli\n\n"
        "ACE/MCE/AVE/MVE (m, m/s) against the TRUE state; '(GPS)' columns as measured by the "
        "GPS the vehicle saw, the way the paper measured (compare those with the paper's).\n\n"
        + table_markdown(ours),
        "## Controllers compared\n\n"
        "Every controller on the same plant, sensors, reference and seed. Baselines have no "
        "error-state formulation ('-'). 'ACE vs best baseline': true ACE relative to the "
        "completed baseline with the lowest true ACE on the track.\n\n" + comparison_markdown(runs),
    ]
    gap = sim_to_real_markdown(runs)
    if gap:
        parts.append(
            "## Sim-to-real gap\n\nnnilqr's model trained on simulated driving / on the real "
            "TAMU log (ilqr-real), both tracking on the same calibrated plant.\n\n" + gap
        )
    if notes:
        parts.append("## Notes\n\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    tm = out / "table.md"
    tm.write_text("\n".join(parts))
    return {"results": rj, "table": tm}


def _html_table(heads: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in heads)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _rel(path: Path | str, out: Path) -> str:
    p = Path(path)
    try:
        p = p.relative_to(out)
    except ValueError:
        pass
    return html.escape(p.as_posix())


def write_html(
    runs: Sequence[Mapping[str, Any]],
    figures: Mapping[str, Sequence[Path]],
    out_dir: str | Path,
    title: str = "nnilqr: the paper's experiments",
    overlays: Mapping[str, Path] | None = None,
    notes: Sequence[str] = (),
) -> Path:
    """An HTML report: Table I (``nnilqr`` runs), the controller comparison, per track the
    overlay of every controller's path (``overlays``: name -> figure), then each run's
    figures (paths relative to ``out_dir``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ours = [r for r in runs if _controller(r) == OURS]
    best = best_baselines(runs)
    compare_rows = [
        [
            r["vehicle"],
            r["track"],
            _controller(r),
            r.get("formulation", ""),
            _fmt(bool(r["completed"])),
            *_error_cells(r),
            _fmt(float(r["solve_ms_p50"])),
            _fmt(float(r["solve_ms_p99"])),
            r["fallback_steps"],
            r["safe_stop_steps"],
            _vs_best(r, best),
        ]
        for r in sorted(runs, key=lambda r: (str(r["vehicle"]), str(r["track"])))
    ]
    verdicts = "".join(
        f"<li>{html.escape(line[2:])}</li>"
        for line in comparison_markdown(runs).splitlines()
        if line.startswith("- ")
    )
    over = "".join(
        f'<h3>{html.escape(name)}: every controller</h3><img src="{_rel(p, out)}" width="640">'
        for name, p in (overlays or {}).items()
    )
    figs = "".join(
        f"<h3>{html.escape(name)}</h3><div>"
        + "".join(f'<img src="{_rel(p, out)}" width="480">' for p in paths)
        + "</div>"
        for name, paths in figures.items()
    )
    note_html = (
        "<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>"
        if notes
        else ""
    )
    doc = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}}</style></head>
<body><h1>{html.escape(title)}</h1>
<p>Errors in metres and m/s. Plain columns: against the TRUE state (honest). "GPS" columns: from
the GPS the vehicle saw, the way the paper measured; compare those with the paper's.</p>
<h2>Table I: nnilqr beside the paper</h2>
{_html_table(_TABLE1_HEADS, [_table1_cells(r) for r in ours])}
<h2>Controllers compared</h2>
<p>Same plant, sensors, reference and seed for every controller; baselines have no error-state
formulation ("-").</p>
{_html_table(_COMPARE_HEADS, compare_rows)}
<ul>{verdicts}</ul>
{note_html}
<h2>Paths, every controller per track</h2>
{over}
<h2>Runs</h2>
{figs}
</body></html>
"""
    path = out / "report.html"
    path.write_text(doc)
    return path
