"""`rig serve`'s ``/metrics``: the station in the Prometheus text format (prometheus-client).

Counters and histograms follow the runs the daemon ran (since it started, as Prometheus
expects of counters); the gauges are read when scraped, from the facts themselves (the
fixture, the event-stream clients, the outbox), so they are never stale. Each service has
its own registry: nothing is global, two daemons in one process (the tests) do not mix.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, Protocol

import prometheus_client
from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, InfoMetricFamily
from prometheus_client.registry import Collector

from rig import __version__
from rig.errors import DeviceError
from rig.probe.errors import ProbeError
from rig.records.outbox import Outbox
from rig.records.qualification import station_state
from rig.stand.errors import StandError

if TYPE_CHECKING:
    from rig.config import StationConfig
    from rig.daemon.events import EventHub
    from rig.daemon.gate import AcceptGate
    from rig.daemon.records_watch import RecordsWatch
    from rig.records.store import RecordStore


class Published(Protocol):
    """What the station's service publishes that its metrics read (the service is one):
    the metrics depend on this, not on the service, which builds them."""

    config: StationConfig
    store: RecordStore
    hub: EventHub
    records: RecordsWatch
    gate: AcceptGate | None

    def probe_present(self) -> bool: ...

    def run_active(self) -> bool: ...

CONTENT_TYPE = prometheus_client.CONTENT_TYPE_LATEST
# stand time of a whole run and of one step, seconds (an EOL is ~3 min on the RS-3)
CYCLE_BUCKETS_S = (15, 30, 60, 90, 120, 150, 180, 210, 240, 300, 420, 600, 900, 1800)
STEP_BUCKETS_S = (0.5, 1, 2, 5, 10, 20, 30, 45, 60, 90, 120, 180, 300, 600)

prometheus_client.disable_created_metrics()  # no *_created series beside each counter


def _subclasses(cls: type) -> Iterator[type]:
    for sub in cls.__subclasses__():
        yield sub
        yield from _subclasses(sub)


# an error's type name (as a run record has it) → the device it is about
_DEVICE_OF = {
    **{c.__name__: "stand" for c in (StandError, *_subclasses(StandError))},
    **{c.__name__: "probe" for c in (ProbeError, *_subclasses(ProbeError))},
}


def device_of(error_type: str) -> str:
    return _DEVICE_OF.get(error_type, "other")


class StationMetrics:
    def __init__(self, service: Published) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.runs = Counter(
            "rig_runs", "Runs ended since the daemon started, by procedure and verdict.",
            ["procedure", "verdict"], registry=self.registry,
        )  # fmt: skip
        self.cycle_time = Histogram(
            "rig_cycle_time_seconds", "Stand time of a run (its cycle time), by procedure.",
            ["procedure"], buckets=CYCLE_BUCKETS_S, registry=self.registry,
        )  # fmt: skip
        self.step_duration = Histogram(
            "rig_step_duration_seconds", "Stand time of a step, by step.",
            ["step"], buckets=STEP_BUCKETS_S, registry=self.registry,
        )  # fmt: skip
        self.device_errors = Counter(
            "rig_device_errors", "Device errors: a run that ended in one, a device that could "
            "not be opened or stopped answering; by device and kind (the error's type).",
            ["device", "kind"], registry=self.registry,
        )  # fmt: skip
        self.registry.register(_Live(service))

    def observe_run(self, record: Mapping[str, Any], device_error: bool) -> None:
        """A run ended (its record as filed)."""
        procedure, status = str(record.get("procedure")), str(record.get("status"))
        self.runs.labels(procedure, status).inc()
        cycle = (record.get("summary") or {}).get("cycle_time_s")
        if _finite(cycle):
            self.cycle_time.labels(procedure).observe(cycle)
        for step in record.get("steps") or []:
            if _finite(step.get("duration_s")):
                self.step_duration.labels(str(step.get("name"))).observe(step["duration_s"])
        if device_error:
            kind = str((record.get("error") or {}).get("type") or "DeviceError")
            self.device_errors.labels(device_of(kind), kind).inc()

    def device_failed(self, device: str, exc: BaseException) -> None:
        """A device could not be opened, or stopped answering."""
        kind = type(exc).__name__ if isinstance(exc, DeviceError) else "OpenFailed"
        self.device_errors.labels(device, kind).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _Live(Collector):
    """The gauges, read at each scrape."""

    def __init__(self, service: Published) -> None:
        self.service = service
        self.outbox = Outbox(service.store.root) if service.config.records.central else None

    def describe(self) -> list[Any]:
        return []  # the families are known only when collected

    def collect(self) -> Iterator[Any]:
        s = self.service
        yield InfoMetricFamily("rig_station", "The station and the software it runs.",
                               value={"station": s.config.name, "version": __version__})
        yield GaugeMetricFamily(
            "rig_probe_present", "1 when a probe answers in the fixture, else 0.",
            value=1.0 if s.probe_present() else 0.0,
        )  # fmt: skip
        yield GaugeMetricFamily("rig_run_active", "1 while a run is in progress, else 0.",
                                value=1.0 if s.run_active() else 0.0)
        yield GaugeMetricFamily("rig_event_stream_clients",
                                "Clients connected to the event stream (/api/events).",
                                value=float(s.hub.subscribers))
        yield GaugeMetricFamily(
            "rig_records_full", "1 while the records disk has less room than a run needs "
            "(or refused a write since it was last looked at): starts are refused; else 0.",
            value=1.0 if s.records.full else 0.0,
        )  # fmt: skip
        yield GaugeMetricFamily(
            "rig_records_owed_reports", "Reports the records disk refused, drawn when it has "
            "room again.", value=float(s.records.owed_reports),
        )  # fmt: skip
        if s.gate is not None:
            yield GaugeMetricFamily("rig_connections_open", "Connections the daemon holds.",
                                    value=float(s.gate.open))
            yield GaugeMetricFamily(
                "rig_connections_max", "The most it holds at once (more wait before accept).",
                value=float(s.gate.bound),
            )  # fmt: skip
        q = station_state(s.config)
        yield GaugeMetricFamily(
            "rig_qualification_valid",
            "1 while the station's qualification is valid (passed, not stale), else 0.",
            value=1.0 if q.state == "valid" else 0.0,
        )  # fmt: skip
        yield GaugeMetricFamily(
            "rig_qualification_age_hours",
            "Hours since the station's latest qualification (NaN: none).",
            value=math.nan if q.age_h is None else q.age_h,
        )  # fmt: skip
        yield GaugeMetricFamily(
            "rig_sync_configured", "1 when the station forwards its records to a central store.",
            value=0.0 if self.outbox is None else 1.0,
        )  # fmt: skip
        if self.outbox is None:
            return
        status = self.outbox.status()
        yield GaugeMetricFamily("rig_sync_backlog_runs",
                                "Runs queued for the central store, not yet acknowledged.",
                                value=float(status.backlog))
        yield GaugeMetricFamily("rig_sync_failing_runs",
                                "Queued runs whose last push the central store refused.",
                                value=float(status.failing))
        last = _timestamp(status.last_success_at)
        yield GaugeMetricFamily(
            "rig_sync_last_success_timestamp_seconds",
            "When a sync last reached the central store (Unix time; NaN: never).", value=last,
        )  # fmt: skip
        age = datetime.now(UTC).timestamp() - last if math.isfinite(last) else math.nan
        yield GaugeMetricFamily(
            "rig_sync_last_success_age_seconds",
            "Seconds since a sync last reached the central store (NaN: never).", value=age,
        )  # fmt: skip
        yield GaugeMetricFamily(
            "rig_sync_up", "1 when the last sync reached the central store, else 0.",
            value=0.0 if status.last_error or status.last_success_at is None else 1.0,
        )  # fmt: skip


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _timestamp(text: str | None) -> float:
    if not text:
        return math.nan
    try:
        return datetime.fromisoformat(text).timestamp()
    except ValueError:
        return math.nan
