"""The station's devices as plugs: opened together from the config, torn down together
whatever happens (stand stopped first), and an exclusive lock so that one station is
driven by one process at a time.

The drivers are the ones the config names (``[probe] driver``, ``[stand] driver``),
found through their entry points (``rig.drivers``). With ``sim=True`` a simulated bench
(``rig.sim.bench.SimBench``) is started in-process and the real drivers connect to it over
the real stacks (Modbus TCP on 127.0.0.1, CANopen on python-can's virtual bus or a serial
protocol on a pty).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import socket
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rig import drivers
from rig.clock import Clock, WallClock
from rig.config import StationConfig
from rig.devices import Probe, Stand
from rig.errors import BadInput
from rig.records import utc_now
from rig.sim.bench import SimBench


class StationBusy(BadInput):
    """Another process holds the station."""


@dataclass
class Station:
    config: StationConfig  # pointed at the simulated bench when there is one
    clock: Clock
    stand: Stand | None
    probe: Probe | None
    bench: SimBench | None


def device_keys(config: StationConfig) -> list[str]:
    """The devices a station config drives, as the words that name them: the stand's
    address and the probe's interface (two configs that name one bench share them)."""
    stand, probe = config.stand, config.probe
    if stand.transport == "rtu":
        keys = [f"stand on {stand.serial_port}"]
    else:
        keys = [f"stand at {stand.host}:{stand.port}"]
    if probe.interface == "can":
        keys.append(f"probe on {probe.can.interface} {probe.can.channel} node {probe.can.node_id}")
    else:
        keys.append(f"probe on {probe.serial.port}")
    return keys


LOCK_DIR_ENV = "RIG_LOCK_DIR"


def lock_dir() -> Path:
    """Where the device locks live: ``$RIG_LOCK_DIR``, else ``/run/lock/rig`` (shared by
    every service and user, unlike a private /tmp), else the temporary directory's
    ``rig-locks``."""
    if os.environ.get(LOCK_DIR_ENV):
        return Path(os.environ[LOCK_DIR_ENV])
    run_lock = Path("/run/lock")
    base = run_lock if run_lock.is_dir() and os.access(run_lock, os.W_OK) else Path(
        tempfile.gettempdir())
    return base / ("rig" if base == run_lock else "rig-locks")


@contextlib.contextmanager
def station_lock(
    config: StationConfig, purpose: str, *, devices: bool = True
) -> Iterator[Path]:
    """Hold the station's lock (a flock on ``<records_dir>/station.lock``) for the block,
    and with ``devices`` one per device it drives (``lock_dir()``, see ``device_keys``): two
    configs with different records directories cannot drive one bench at once. A
    simulated bench's devices are its own (``devices=False``).

    A second holder is refused at once with who holds it: pid, host, command, since when.
    The kernel drops the lock when the process dies, so a crash never leaves it stuck.
    """
    root = Path(config.records_dir)
    with contextlib.ExitStack() as stack:
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BadInput(
                f"records_dir {root}: cannot hold the station's records there ({exc.strerror})"
            ) from None
        path = stack.enter_context(
            _flock(root / "station.lock", purpose, f"station {config.name!r}", shared=False))
        if devices:
            where = lock_dir()
            try:
                where.mkdir(parents=True, exist_ok=True)
                with contextlib.suppress(OSError):
                    os.chmod(where, 0o1777)  # every user's rig takes its locks here
            except OSError as exc:
                raise BadInput(f"device locks {where}: cannot make it ({exc.strerror})") from None
            for key in device_keys(config):
                name = hashlib.sha256(key.encode()).hexdigest()[:16]
                stack.enter_context(_flock(where / f"{name}.lock", purpose, f"the {key}"))
        yield path


@contextlib.contextmanager
def _flock(path: Path, purpose: str, what: str, *, shared: bool = True) -> Iterator[Path]:
    """An exclusive flock on ``path`` holding who has it; ``shared``: a lock file every
    user's rig may take (a device lock), else the records' owner's."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 if shared else 0o644)
        if shared:
            with contextlib.suppress(OSError):
                os.fchmod(fd, 0o666)
    except OSError as exc:
        raise BadInput(f"{path}: cannot make the lock for {what} ({exc.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(path)
            raise StationBusy(
                f"{what} is in use by {holder} (lock {path}); "
                "stop that first or use another station config"
            ) from None
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "purpose": purpose,
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
            "since": utc_now(),
        }
        # who holds it is a courtesy to the next one refused: a full disk keeps the lock
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        try:
            yield path
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the flock


def _holder(path: Path) -> str:
    try:
        info: dict[str, Any] = json.loads(path.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        info = {}
    if not info:
        return "another process"
    return (
        f"{info.get('purpose', '?')} (pid {info.get('pid', '?')} on {info.get('host', '?')}, "
        f"`{info.get('command', '?')}`, since {info.get('since', '?')})"
    )


@contextlib.contextmanager
def open_station(
    config: StationConfig,
    *,
    sim: bool = False,
    stand: bool = True,
    probe: bool = True,
    bench: SimBench | None = None,
    require_probe: bool = True,
) -> Iterator[Station]:
    """Open the devices a procedure needs. ``sim``: start a simulated bench for them (or use
    the running ``bench`` given, as the daemon does). ``require_probe=False`` opens the
    probe's line even when no probe answers yet (the daemon's empty fixture). On exit the
    stand is stopped, then every device closed and the bench (if started here) stopped —
    also on errors."""
    with contextlib.ExitStack() as stack:
        clock: Clock = WallClock()
        if bench is None and sim:
            bench = stack.enter_context(SimBench(config))
        if bench is not None:
            config = dataclasses.replace(bench.config, records_dir=config.records_dir)
            clock = bench.clock
        the_stand = the_probe = None
        if stand:
            the_stand = open_stand(config, clock)
            stack.callback(the_stand.close)
            stack.callback(_stop_quietly, the_stand)
        if probe:
            the_probe = open_probe(config, clock, require_present=require_probe)
            stack.callback(the_probe.close)
        yield Station(config, clock, the_stand, the_probe, bench)


def open_stand(config: StationConfig, clock: Clock) -> Stand:
    """The stand through its driver's entry point (``[stand] driver``), behind the driver
    boundary (``rig.boundary``)."""
    from rig.boundary import GuardedStand

    return GuardedStand(drivers.stand(config.stand.driver), config, clock)


def open_probe(config: StationConfig, clock: Clock, *, require_present: bool = True) -> Probe:
    """The probe through its driver's entry point (``[probe] driver``), behind the driver
    boundary (``rig.boundary``: undocumented exceptions and answers are device errors)."""
    from rig.boundary import GuardedProbe

    return GuardedProbe(drivers.probe(config.probe.driver), config.probe, clock,
                        require_present=require_present)


def probe_endpoint(config: StationConfig) -> str:
    return drivers.probe(config.probe.driver).endpoint(config.probe)


def stand_endpoint(config: StationConfig) -> str:
    return drivers.stand(config.stand.driver).endpoint(config.stand)


def _stop_quietly(stand: Stand) -> None:
    # teardown must reach close() even when the stand no longer answers
    with contextlib.suppress(Exception):
        stand.stop()
