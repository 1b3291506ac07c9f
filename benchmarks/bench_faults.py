"""The full fault campaign: every fault kind on both vehicles, both cheap controllers, 5 seeds.

Usage::

    .venv/bin/python benchmarks/bench_faults.py            # the full campaign (>= 100,000 steps)
    .venv/bin/python benchmarks/bench_faults.py --quick    # the `nnilqr faults --quick` one
    .venv/bin/python benchmarks/bench_faults.py --seeds 2 --jobs 4

What it runs: ``nnilqr.fault_campaign.run_campaign`` with ``CampaignConfig()`` (both vehicles
x 23 fault kinds x ``ilqr-nominal`` and ``pure-pursuit`` x 5 seeds = 460 runs; the module
docstring says what each run is and which invariants it checks), in a spawned process pool.
The step count and the rate (control steps per second of wall time, all workers together) are
measured, not asserted. Output: the campaign's table (printed), ``benchmarks/results/
bench_faults.json`` (machine info, the table, the invariants, every run's row) and
``benchmarks/results/bench_faults.md`` (the table). Exit code 1 when an invariant fails.
"""

from __future__ import annotations

import os

os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import argparse
import sys
from pathlib import Path

from rich.console import Console

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine_info  # noqa: E402
from nnilqr import fault_campaign  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def main(argv: list[str] | None = None) -> int:
    """Run the campaign, print and write its table; returns 0, or 1 when an invariant fails."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="the quick campaign (< 2 min)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per run (default 5)")
    parser.add_argument("--jobs", type=int, default=None, help="workers (default: CPU cores)")
    parser.add_argument(
        "--out", type=Path, default=RESULTS / "bench_faults.json", help="JSON output file"
    )
    args = parser.parse_args(argv)
    console = Console(width=170)
    machine = machine_info()
    kw = {k: v for k, v in (("seeds", args.seeds), ("jobs", args.jobs)) if v is not None}
    make = fault_campaign.CampaignConfig.quick if args.quick else fault_campaign.CampaignConfig
    results = fault_campaign.run_campaign(make(**kw), console=console)
    machine["load_average_end"] = list(os.getloadavg())
    results = {"benchmark": "bench_faults", "quick": args.quick, "machine": machine, **results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    md = fault_campaign.markdown(results)
    tmp = fault_campaign.write(results, args.out.parent / ".bench_faults", force=True)
    os.replace(tmp["json"], args.out)
    os.replace(tmp["markdown"], args.out.with_suffix(".md"))
    tmp["json"].parent.rmdir()
    console.print(md)
    console.print(f"wrote {args.out} and {args.out.with_suffix('.md')}")
    return 0 if results["invariants"]["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
