"""Cycle time of `rig eol --sim` at several paces and under host load (a benchmark, not a
test).

    python -m rig.bench.cycle --scales 0,1,20 --load 0,2

Each case runs ``rig eol --sim --json`` in its own process on the same simulated bench
(``[sim.stand] seed`` fixed, so the stand powers up in the same place and repeats the same
errors) at the time scale asked for, with that many CPU-bound loops running beside it
(``sh -c 'while :; do :; done'``, ended when the case is over). It prints, per case, the
cycle time, its share on a homed stand (the cycle less the homing), the kinematic lower
bound of the poses visited (``calib.tour``, in the summary as ``kinematic_bound_s``), where
the stand time went, Modbus requests per move and the wall time; then how far apart the
cycle times are. On the virtual clock they should not differ at all.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import typer

from calib.quantities import AZ, INC


@contextlib.contextmanager
def cpu_load(loops: int) -> Iterator[None]:
    """``loops`` CPU-bound shell loops beside the case, each ended by its own pid."""
    procs = [
        subprocess.Popen(["sh", "-c", "while :; do :; done"], start_new_session=True)
        for _ in range(loops)
    ]
    try:
        yield
    finally:
        for proc in procs:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()


def run_case(workdir: Path, scale: float, loops: int, seed: int, interface: str) -> dict[str, Any]:
    station = workdir / f"station-{scale:g}-{loops}.toml"
    station.write_text(
        f'records_dir = "runs-{scale:g}-{loops}"\n[probe]\ninterface = "{interface}"\n'
        f"[sim]\ntime_scale = {scale}\n[sim.stand]\nseed = {seed}\n"
    )
    with cpu_load(loops):
        out = subprocess.run(
            [sys.executable, "-m", "rig", "eol", "--sim", "--json", "--station", str(station)],
            capture_output=True, text=True, cwd=workdir, timeout=3600,
        )
    doc = json.loads(out.stdout)
    timing = doc.get("timing_s") or {}
    return {
        "time_scale": scale,
        "cpu_loops": loops,
        "verdict": doc["verdict"],
        "cycle_time_s": doc["cycle_time_s"],
        "homed_cycle_s": round(doc["cycle_time_s"] - timing.get("homing", 0.0), 3),
        "kinematic_bound_s": doc.get("kinematic_bound_s"),
        "timing_s": timing,
        "modbus_requests_per_move": doc.get("modbus_requests_per_move"),
        **{q.max_key: doc.get(q.max_key) for q in (INC, AZ)},
        "wall_time_s": doc.get("wall_time_s"),
    }


def run(
    scales: str = typer.Option("0,1,20", help="Time scales (0: unpaced), comma-separated."),
    load: str = typer.Option("0,2", help="CPU-bound loops beside each run, comma-separated."),
    seed: int = typer.Option(7, help="[sim.stand] seed: the same bench every case."),
    interface: str = typer.Option("can", help="The probe's line: can or serial."),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
) -> None:
    """Run the simulated EOL at each time scale and host load and compare the cycle times."""
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        for scale in (float(s) for s in scales.split(",")):
            for loops in (int(n) for n in load.split(",")):
                cases.append(run_case(Path(tmp), scale, loops, seed, interface))
                if not as_json:
                    c = cases[-1]
                    shares = ", ".join(f"{k} {v:.2f}" for k, v in c["timing_s"].items())
                    ratio = c["homed_cycle_s"] / c["kinematic_bound_s"]
                    typer.echo(
                        f"scale {scale:>4g}, {loops} loops: {c['verdict']}, cycle "
                        f"{c['cycle_time_s']:.3f} s (homed {c['homed_cycle_s']:.3f} s, bound "
                        f"{c['kinematic_bound_s']:.3f} s, ×{ratio:.3f}); {shares}; "
                        f"{c['modbus_requests_per_move']} requests/move; wall "
                        f"{c['wall_time_s']:.1f} s"
                    )
    cycles = [c["cycle_time_s"] for c in cases]
    spread = (max(cycles) - min(cycles)) / min(cycles)
    if as_json:
        typer.echo(json.dumps({"cases": cases, "spread": spread}, indent=2))
    else:
        typer.echo(f"cycle times {min(cycles):.3f} … {max(cycles):.3f} s: {spread:.3%} apart")


if __name__ == "__main__":
    typer.run(run)
