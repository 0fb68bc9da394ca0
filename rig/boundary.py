"""The driver boundary: the station holds every driver behind it (``rig.station`` opens
them here), so that what a driver does wrong ends a run as a device error, never as a
traceback or a wrong record.

- Exceptions: only the documented kinds pass (``DeviceError``, ``BadInput``, ``Aborted``;
  Ctrl-C and exits); anything else a driver raises — ``TimeoutError``, ``OSError``, a
  library's own — becomes a ``DriverFault`` (a ``DeviceError``: exit 3, JSON, the run's
  record) naming the driver and the method.
- Answers: each method's record is of its type (``identify`` a ``ProbeIdentity`` with a
  valid serial, ``move_to`` a ``Pose``…); ``None`` or anything else is a ``DriverFault``.
- Samples (``rig.devices`` rules): every window's counts within the driver's declared
  ``capabilities.counts_range``, its temperature within ``TEMPERATURE_RANGE_C`` (°C),
  its counters increasing, and no sample received before its stream was started (stale:
  the driver kept samples of the previous pose).

``GuardedProbe.reconnect`` closes the driver and opens it again: the station's fresh
connection, where a driver's cache cannot answer for the probe.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import numpy as np

from rig.clock import Clock
from rig.devices import (
    TEMPERATURE_RANGE_C,
    ActiveCalibration,
    CalibratedBlock,
    ProbeCapabilities,
    ProbeError,
    ProbeIdentity,
    Rollback,
    SampleBlock,
    WriteReport,
    validate_serial,
)
from rig.errors import Aborted, BadInput, DeviceError
from rig.stand.errors import StandError

_T = TypeVar("_T")
DOCUMENTED = (DeviceError, BadInput, Aborted)


class DriverFault(ProbeError):
    """A driver broke its contract: it raised an undocumented exception or answered
    something that is not the record the contract names."""


class StandDriverFault(StandError):
    """The same, of a stand driver."""


def _call(fault: type[DeviceError], who: str, method: str, fn: Callable[[], _T]) -> _T:
    try:
        return fn()
    except DOCUMENTED:
        raise
    except Exception as exc:
        raise fault(f"{who}: {method}() raised {type(exc).__name__}: {exc} (an error the "
                    "rig.devices contract does not allow: a fault of the driver)") from exc


def _expect(fault: type[DeviceError], who: str, method: str, value: Any, kind: type) -> Any:
    if kind is bool and isinstance(value, np.bool_):
        return bool(value)
    if not isinstance(value, kind):
        raise fault(f"{who}: {method}() answered {type(value).__name__} {value!r:.80}, not a "
                    f"{kind.__name__} (the rig.devices contract)")
    return value


class GuardedProbe:
    """A probe driver (``rig.devices.Probe``) behind the boundary."""

    def __init__(self, plugin: Any, config: Any, clock: Clock, *, require_present: bool) -> None:
        self._plugin, self._config, self._clock = plugin, config, clock
        self._require_present = require_present
        name = f"probe driver {plugin.name!r}"
        endpoint = _call(DriverFault, name, "endpoint", lambda: plugin.endpoint(config))
        self.who = f"{endpoint} ({name})"
        self._inner = self._open()

    def _open(self) -> Any:
        inner = _call(DriverFault, self.who, "open", lambda: self._plugin.open(
            self._config, self._clock, require_present=self._require_present))
        if inner is None:
            raise DriverFault(f"{self.who}: open() answered None, not a driver")
        caps = getattr(inner, "capabilities", None)
        problem = _capabilities_problem(caps)
        if problem:
            with contextlib.suppress(Exception):
                inner.close()
            raise DriverFault(f"{self.who}: capabilities {problem} (rig.devices.ProbeCapabilities)")
        return inner

    def _do(self, method: str, fn: Callable[[], _T]) -> _T:
        return _call(DriverFault, self.who, method, fn)

    # ------------------------------------------------------------------ what it is

    @property
    def capabilities(self) -> ProbeCapabilities:
        return self._inner.capabilities

    @property
    def sample_rate_hz(self) -> int:
        return self._inner.sample_rate_hz

    def __getattr__(self, name: str) -> Any:
        """What the contract does not name (a driver's extras, e.g. ``capture_for``),
        with its exceptions translated."""
        if name.startswith("_"):  # never the driver's privates (nor ours, half made)
            raise AttributeError(name)
        value = getattr(self._inner, name)
        if not callable(value):
            return value

        def call(*args: Any, **kwargs: Any) -> Any:
            return self._do(name, lambda: value(*args, **kwargs))

        return call

    # ------------------------------------------------------------------ the contract

    def identify(self, label_serial: str | None = None) -> ProbeIdentity:
        identity = _expect(DriverFault, self.who, "identify",
                           self._do("identify", lambda: self._inner.identify(label_serial)),
                           ProbeIdentity)
        try:
            validate_serial(identity.serial, f"{self.who}: identify().serial")
        except BadInput as exc:
            raise DriverFault(f"{exc} (drivers validate it: rig.devices.validate_serial)") from None
        for name in ("acc_counts_per_g", "mag_counts_per_ut"):
            value = getattr(identity, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise DriverFault(f"{self.who}: identify().{name} is {value!r}, not a positive "
                                  "number of counts")
        return identity

    @contextlib.contextmanager
    def stream(self) -> Iterator[GuardedStream]:
        started = self._clock.now()
        manager = self._do("stream", self._inner.stream)
        reader = self._do("stream().__enter__", manager.__enter__)
        try:
            yield GuardedStream(self, reader, started)
        except BaseException as exc:
            info = (type(exc), exc, exc.__traceback__)
            if not self._do("stream().__exit__", lambda: manager.__exit__(*info)):
                raise
        else:
            self._do("stream().__exit__", lambda: manager.__exit__(None, None, None))

    def capture(self, n_samples: int) -> SampleBlock:
        started = self._clock.now()
        block = self._do("capture", lambda: self._inner.capture(n_samples))
        return self.check_block("capture", block, started)

    def read_active_calibration(self) -> ActiveCalibration:
        return _expect(DriverFault, self.who, "read_active_calibration",
                       self._do("read_active_calibration", self._inner.read_active_calibration),
                       ActiveCalibration)

    def accepts_layout(self, layout: str) -> bool:
        return _expect(DriverFault, self.who, "accepts_layout",
                       self._do("accepts_layout", lambda: self._inner.accepts_layout(layout)),
                       bool)

    def write_calibration(self, coefficients: Any) -> WriteReport:
        return _expect(DriverFault, self.who, "write_calibration",
                       self._do("write_calibration",
                                lambda: self._inner.write_calibration(coefficients)),
                       WriteReport)

    def calibrated_output(self, n_samples: int) -> CalibratedBlock:
        block = _expect(DriverFault, self.who, "calibrated_output",
                        self._do("calibrated_output",
                                 lambda: self._inner.calibrated_output(n_samples)),
                        CalibratedBlock)
        n = len(block.counter)
        shapes = [np.shape(getattr(block, f)) for f in ("acc", "mag", "gravity_g", "field_ut")]
        if n < 1 or any(s != (n, 3) for s in shapes) or np.shape(block.temperature_c) != (n,):
            raise DriverFault(f"{self.who}: calibrated_output() arrays of shapes {shapes}, "
                              f"not (n, 3) for {n} samples")
        return block

    def undo_write(self, report: WriteReport) -> Rollback:
        return _expect(DriverFault, self.who, "undo_write",
                       self._do("undo_write", lambda: self._inner.undo_write(report)), Rollback)

    def reset(self) -> None:
        self._do("reset", self._inner.reset)

    def present(self, timeout_s: float) -> bool:
        return _expect(DriverFault, self.who, "present",
                       self._do("present", lambda: self._inner.present(timeout_s)), bool)

    def close(self) -> None:
        self._do("close", self._inner.close)

    def reconnect(self) -> None:
        """Close the driver and open it again: a fresh connection (no driver state left)."""
        with contextlib.suppress(DeviceError):
            self.close()
        self._inner = self._open()

    # ------------------------------------------------------------------ samples

    def check_block(self, method: str, block: Any, started: float) -> SampleBlock:
        """A window as the contract has it, else a ``DriverFault`` saying what is wrong."""
        block = _expect(DriverFault, self.who, method, block, SampleBlock)
        n = len(block.counter)
        arrays = {"acc": (n, 3), "mag": (n, 3), "temperature_c": (n,), "host_time_s": (n,)}
        wrong = [f"{k} {np.shape(getattr(block, k))}" for k, shape in arrays.items()
                 if np.shape(getattr(block, k)) != shape]
        if wrong:
            raise DriverFault(f"{self.who}: {method}(): {', '.join(wrong)} for {n} samples")
        if not n:
            return block
        where = f"{self.who}: {method}()"
        counts = np.concatenate([block.acc, block.mag], axis=1)
        lo, hi = self.capabilities.counts_range
        if not np.all(np.isfinite(counts)) or counts.min() < lo or counts.max() > hi:
            raise DriverFault(
                f"{where}: raw counts from {counts.min():g} to {counts.max():g}, outside the "
                f"driver's declared range {lo} … {hi} (capabilities.counts_range): not the "
                "probe's counts"
            )
        temps = block.temperature_c[np.isfinite(block.temperature_c)]
        t_lo, t_hi = TEMPERATURE_RANGE_C
        if len(temps) and (temps.min() < t_lo or temps.max() > t_hi):
            bad = temps.max() if temps.max() > t_hi else temps.min()
            raise DriverFault(
                f"{where}: temperature {bad:g} °C, outside {t_lo:g} … {t_hi:g} °C: not °C "
                "(kelvin? hundredths?)"
            )
        if np.any(np.diff(block.counter) <= 0):
            raise DriverFault(f"{where}: sample counters that do not increase")
        if np.any(block.host_time_s < started - 1e-9):
            stale = int(np.sum(block.host_time_s < started - 1e-9))
            raise DriverFault(
                f"{where}: {stale} of {n} samples were received before the stream was started "
                "(stale: of the previous pose; the driver does not drop what it held)"
            )
        return block


class GuardedStream:
    """An open stream (``rig.devices.SampleStream``) behind the boundary."""

    def __init__(self, probe: GuardedProbe, reader: Any, started: float) -> None:
        self._probe, self._reader, self._started = probe, reader, started

    def read(self, n: int, timeout_s: float | None = None) -> SampleBlock:
        block = self._probe._do("read", lambda: self._reader.read(n, timeout_s=timeout_s))
        return self._probe.check_block("read", block, self._started)


def _capabilities_problem(caps: Any) -> str | None:
    if not isinstance(caps, ProbeCapabilities):
        return f"is {type(caps).__name__}, not a ProbeCapabilities"
    lo, hi = caps.counts_range
    if not (isinstance(lo, int) and isinstance(hi, int) and lo < 0 < hi):
        return f"counts_range {caps.counts_range!r} is not a range of integer counts about 0"
    if not (isinstance(caps.counter_modulo, int) and caps.counter_modulo >= 2):
        return f"counter_modulo {caps.counter_modulo!r} is not a counter's period"
    return None


class GuardedStand:
    """A stand driver (``rig.devices.Stand``) behind the boundary."""

    def __init__(self, plugin: Any, config: Any, clock: Clock) -> None:
        name = f"stand driver {plugin.name!r}"
        endpoint = _call(StandDriverFault, name, "endpoint", lambda: plugin.endpoint(config.stand))
        self.who = f"{endpoint} ({name})"
        self._inner = _call(StandDriverFault, self.who, "open", lambda: plugin.open(config, clock))
        if self._inner is None:
            raise StandDriverFault(f"{self.who}: open() answered None, not a driver")

    def _do(self, method: str, fn: Callable[[], _T]) -> _T:
        return _call(StandDriverFault, self.who, method, fn)

    def _pose(self, method: str, fn: Callable[[], Any]) -> Any:
        from calib.frames import Pose

        pose = _expect(StandDriverFault, self.who, method, self._do(method, fn), Pose)
        if not all(math.isfinite(a) for a in (pose.azimuth_deg, pose.inclination_deg,
                                               pose.toolface_deg)):
            raise StandDriverFault(f"{self.who}: {method}() answered {pose}")
        return pose

    @property
    def last_move(self) -> Any:
        return getattr(self._inner, "last_move", None)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        value = getattr(self._inner, name)
        if not callable(value):
            return value

        def call(*args: Any, **kwargs: Any) -> Any:
            return self._do(name, lambda: value(*args, **kwargs))

        return call

    def move_to(self, pose: Any, cancel: Any = None) -> Any:
        return self._pose("move_to", lambda: self._inner.move_to(pose, cancel))

    def read_pose(self) -> Any:
        return self._pose("read_pose", self._inner.read_pose)

    def status(self) -> Any:
        from rig.devices import StandStatus

        return _expect(StandDriverFault, self.who, "status",
                       self._do("status", self._inner.status), StandStatus)
