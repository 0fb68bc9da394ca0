"""How long `rig` takes to start, against a bare Python on the same machine (a benchmark,
not a test: the figures depend on the machine).

    python -m rig.bench.startup [--runs 10] [--json]

Like hyperfine: each command runs ``--runs`` times in a fresh process (after one warm-up
run, so the file cache is the same for all), its wall time from spawn to exit; printed
per command are the median and the spread (min … max), and the median as a multiple of
``python -c pass``'s. The commands: `rig --version`, `rig --help` and `rig runs list` (on
an empty records directory), the ones that must not load numpy, scipy or the device
stacks (README: "Start-up"), and `rig eol --help`, which does.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import typer

BUDGET = 25.0  # × a bare python: the README's bound for the light commands


def wall_times_s(argv: list[str], runs: int, cwd: Path) -> list[float]:
    """Wall times of ``runs`` spawns of ``argv`` (after one unmeasured warm-up)."""
    env = {**os.environ, "COLUMNS": "100"}
    out = []
    for k in range(runs + 1):
        started = time.perf_counter()
        subprocess.run(argv, cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, check=True)
        if k:
            out.append(time.perf_counter() - started)
    return out


def run(
    runs: int = typer.Option(10, "--runs", min=1, help="Measured runs per command."),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
) -> None:
    """Time `rig`'s light commands against `python -c pass`."""
    rig = [sys.executable, "-m", "rig"]
    with tempfile.TemporaryDirectory() as tmp:
        station = Path(tmp) / "station.toml"
        station.write_text('records_dir = "runs"\n')
        cases = {
            "python -c pass": [sys.executable, "-c", "pass"],
            "rig --version": [*rig, "--version"],
            "rig --help": [*rig, "--help"],
            "rig runs list": [*rig, "runs", "list", "--station", str(station)],
            "rig eol --help": [*rig, "eol", "--help"],
        }
        times = {name: wall_times_s(argv, runs, Path(tmp)) for name, argv in cases.items()}
    bare = statistics.median(times["python -c pass"])
    rows = [{"command": name, "median_s": statistics.median(t), "min_s": min(t),
             "max_s": max(t), "times_bare_python": statistics.median(t) / bare}
            for name, t in times.items()]
    if as_json:
        typer.echo(json.dumps({"runs": runs, "budget": BUDGET, "cases": rows}, indent=2))
        return
    for r in rows:
        light = r["command"] in ("rig --version", "rig --help", "rig runs list")
        verdict = (" (within the budget)" if r["times_bare_python"] <= BUDGET
                   else f" (OVER the {BUDGET:g}× budget)") if light else ""
        typer.echo(f"{r['command']:<16} median {1e3 * r['median_s']:7.1f} ms "
                   f"({1e3 * r['min_s']:.1f} … {1e3 * r['max_s']:.1f}), "
                   f"{r['times_bare_python']:5.1f}× python -c pass{verdict}")


if __name__ == "__main__":
    typer.run(run)
