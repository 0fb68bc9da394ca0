"""The station's devices as the daemon holds them: each a plug from ``open_station`` (the
stand stopped and closed, the probe line closed on teardown), opened separately so one
that is down does not keep the other from being watched, and re-opened when a run ended
in a device error or a health check failed.

``lock`` gives the devices to one user at a time: a run for its whole length, or one poll
of the probe watcher (the drivers are not made for two threads at once).
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rig.clock import Clock, WallClock
from rig.config import StationConfig
from rig.devices import Probe, Stand
from rig.sim.bench import SimBench
from rig.station import Station, open_station, probe_endpoint, stand_endpoint

REOPEN_INTERVAL_S = 5.0  # wall seconds between attempts to open a device that is down
HEALTH_INTERVAL_S = 5.0  # wall seconds between checks of an idle stand


@dataclass
class _Plug:
    name: str  # "stand" or "probe"
    endpoint: str
    stack: contextlib.ExitStack | None = None
    device: Any = None
    error: str | None = None
    detail: dict[str, Any] = dataclasses.field(default_factory=dict)
    last_attempt: float = -1e9  # time.monotonic() of the last open attempt

    def status(self) -> dict[str, Any]:
        return {
            "ok": self.device is not None,
            "endpoint": self.endpoint,
            "error": self.error,
            **self.detail,
        }


class Devices:
    def __init__(
        self,
        config: StationConfig,
        bench: SimBench | None,
        on_error: Callable[[str, BaseException], None] | None = None,
        on_event: Callable[[str, str], None] | None = None,
    ) -> None:
        self._config = config
        self._bench = bench
        self._on_error = on_error or (lambda device, exc: None)  # for the metrics
        # what makes the station's next check due (rig.records.checks): "reconnect" (a
        # device open again after it was down), "alarm" (the idle stand in alarm)
        self._on_event = on_event or (lambda kind, what: None)
        # what the runs see: pointed at the simulated bench when there is one
        self.config = (
            dataclasses.replace(bench.config, records_dir=config.records_dir) if bench else config
        )
        self.clock: Clock = bench.clock if bench else WallClock()
        self.lock = threading.Lock()
        self._plugs = {
            "stand": _Plug("stand", stand_endpoint(self.config)),
            "probe": _Plug("probe", probe_endpoint(self.config)),
        }
        self._last_health = 0.0

    @property
    def stand(self) -> Stand | None:
        return self._plugs["stand"].device

    @property
    def probe(self) -> Probe | None:
        return self._plugs["probe"].device

    def station(self) -> Station:
        """The open devices as ``procedures.execute`` takes them (None: that one is down)."""
        return Station(self.config, self.clock, self.stand, self.probe, self._bench)

    def status(self) -> dict[str, Any]:
        return {name: plug.status() for name, plug in self._plugs.items()}

    def missing(self, stand: bool, probe: bool) -> list[str]:
        """Problems with the devices asked for, as sentences (empty: all are open)."""
        return [
            f"the {p.name} ({p.endpoint}) is not available: {p.error or 'not opened yet'}"
            for name, p in self._plugs.items()
            if (stand if name == "stand" else probe) and p.device is None
        ]

    # The methods below are called with ``lock`` held.

    def open_missing(self, *, force: bool = False) -> bool:
        """Open every device that is not open (a device that failed is tried again after
        ``REOPEN_INTERVAL_S``, or at once with ``force``). True if anything changed."""
        changed = False
        for plug in self._plugs.values():
            if plug.device is None and (
                force or time.monotonic() - plug.last_attempt >= REOPEN_INTERVAL_S
            ):
                changed |= self._open(plug)
        return changed

    def _open(self, plug: _Plug) -> bool:
        before = plug.error
        plug.last_attempt = time.monotonic()
        stack = contextlib.ExitStack()
        try:
            station = stack.enter_context(
                open_station(
                    self._config, bench=self._bench, stand=plug.name == "stand",
                    probe=plug.name == "probe", require_probe=False,
                )
            )
        except Exception as exc:  # any failure to open is a device that is down, said why
            stack.close()
            plug.error = str(exc) or type(exc).__name__
            self._on_error(plug.name, exc)
            return plug.error != before
        plug.stack, plug.error = stack, None
        if before is not None:
            self._on_event("reconnect", f"the {plug.name} ({plug.endpoint})")
        if plug.name == "stand":
            plug.device = station.stand
            plug.detail = {"firmware": getattr(station.stand, "firmware", "")}
        else:
            plug.device = station.probe
        return True

    def close(self, name: str, error: str | None = None) -> None:
        """Close one device (it is opened again by ``open_missing``); ``error`` says why."""
        plug = self._plugs[name]
        stack, plug.stack, plug.device = plug.stack, None, None
        plug.error, plug.detail, plug.last_attempt = error, {}, -1e9
        if stack is not None:
            with contextlib.suppress(Exception):  # a dead device may fail to close cleanly
                stack.close()

    def close_all(self, error: str | None = None) -> None:
        for name in self._plugs:
            self.close(name, error)

    def check_stand(self) -> bool:
        """Every ``HEALTH_INTERVAL_S``: read the idle stand's status (alarms, e-stop,
        homed); a stand that does not answer is closed, to be re-opened. True if the
        devices' status changed."""
        plug = self._plugs["stand"]
        if plug.device is None or time.monotonic() - self._last_health < HEALTH_INTERVAL_S:
            return False
        self._last_health = time.monotonic()
        before = dict(plug.detail)
        try:
            status = plug.device.status()
        except Exception as exc:
            self._on_error("stand", exc)
            self.close("stand", f"stopped answering: {exc}")
            return True
        plug.detail = {
            "firmware": status.firmware,
            "ready": status.ready,
            "alarm": status.alarm,
            "estop": status.estop,
            "homed": all(a.homed for a in status.axes),
            "alarms": [f"{a.name}: {a.alarm}" for a in status.axes if a.alarm_code],
        }
        if (status.alarm or status.estop) and not (before.get("alarm") or before.get("estop")):
            said = "the emergency stop" if status.estop else "; ".join(plug.detail["alarms"])
            self._on_event("alarm", f"the idle stand's alarm ({said or 'alarm'})")
        return plug.detail != before
