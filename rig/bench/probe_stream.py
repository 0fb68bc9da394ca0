"""Throughput of the probe stack against the simulated INC-3AM (a benchmark, not a test).

    python -m rig.bench.probe_stream --interface can --time-scale 20 --rate 100 --samples 4000

Runs the real driver against the simulated probe on the chosen line and reports, per
capture, the wall-clock sample rate the station received, the samples dropped (counter
gaps; without faults the simulator drops none, so any drop is the host falling behind)
and what the simulator sent. ``--with-stand`` runs it inside the whole simulated bench,
the stand's true orientation feeding the probe, as in a dry run. Push ``--time-scale``
and ``--rate`` to find the limit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import typer

from calib.frames import Pose
from rig.clock import Clock, ScaledClock
from rig.config import ProbeConfig, SimProbeConfig, StationConfig
from rig.probe.driver import ProbeDriver, open_probe
from rig.sim.bench import SimBench
from rig.sim.probe import SimCanProbe, SimProbe, SimSerialProbe
from rig.sim.world import FixedPose, World


def run(
    interface: str = typer.Option("can", help="can (python-can virtual) or serial (a pty)."),
    time_scale: float = typer.Option(20.0, help="Clock seconds per wall second."),
    rate: int = typer.Option(100, help="Probe sample rate, Hz of clock time (10…200)."),
    samples: int = typer.Option(4000, help="Samples per capture."),
    captures: int = typer.Option(3, help="Number of captures."),
    with_stand: bool = typer.Option(
        False, "--with-stand", help="Inside the whole simulated bench (stand over Modbus TCP)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
) -> None:
    """Measure how many samples per wall second the station takes in without loss."""
    with tempfile.TemporaryDirectory() as state, contextlib.ExitStack() as stack:
        sim, clock = _simulated_probe(stack, interface, time_scale, Path(state), with_stand)
        config = dataclasses.replace(sim.probe_config(ProbeConfig()), sample_rate_hz=rate)
        probe = stack.enter_context(open_probe(config, clock))
        results = [_capture(probe, sim, samples) for _ in range(captures)]
    offered = rate * time_scale
    if as_json:
        typer.echo(json.dumps({"offered_samples_per_s": offered, "captures": results}, indent=2))
        return
    where = f"{interface}{' with the stand' if with_stand else ''}"
    typer.echo(f"{where}: {rate} Hz × time scale {time_scale:g} = {offered:.0f} samples/s offered")
    for r in results:
        typer.echo(
            f"  {r['samples']} samples in {r['wall_s']:.3f} s wall: "
            f"{r['samples_per_s']:.0f} samples/s, {r['dropped']} dropped, "
            f"{r['sim_frames_sent']} frames sent by the probe, {r['sim_samples_lost']} lost by it"
        )


def _simulated_probe(
    stack: contextlib.ExitStack, interface: str, time_scale: float, state: Path, with_stand: bool
) -> tuple[SimProbe, Clock]:
    if with_stand:
        base = StationConfig(records_dir=state)
        base = dataclasses.replace(base, probe=dataclasses.replace(base.probe, interface=interface))
        bench = stack.enter_context(SimBench(base, time_scale=time_scale))
        return bench.probe, bench.clock
    clock = ScaledClock(time_scale)
    world = World(clock, source=FixedPose(Pose(30.0, 10.0, 45.0)))
    make = SimCanProbe if interface == "can" else SimSerialProbe
    return stack.enter_context(make(world, SimProbeConfig(state_dir=state))), clock


def _capture(probe: ProbeDriver, sim: SimProbe, n: int) -> dict[str, Any]:
    frames, lost = sim.stats.frames_sent, sim.stats.samples_lost
    t0 = time.perf_counter()
    block = probe.capture(n)
    wall_s = time.perf_counter() - t0
    return {
        "samples": len(block),
        "wall_s": wall_s,
        "samples_per_s": len(block) / wall_s,
        "dropped": block.dropped,
        "sim_frames_sent": sim.stats.frames_sent - frames,
        "sim_samples_lost": sim.stats.samples_lost - lost,
    }


if __name__ == "__main__":
    typer.run(run)
