"""The conformance kit: runs the ``rig.devices`` contract against a driver and reports each
clause passed or failed with its evidence (``rig devices conform``).

With ``sim`` the driver is connected to its own simulator on a simulated bench started for
the purpose (records and EEPROM images in a throw-away directory); the kit then also sets
the simulated world (a probe held level, on its side…) and the simulator's faults (a
silent probe, a write that fails its check, a stand that stops answering). Without it the
driver talks to the hardware of the station config, read-only unless ``allow_write``: the
clauses that need the simulator or a write are reported as skipped, with why.

Every call into the driver runs under a wall-time watchdog, so a driver that hangs fails
its clause instead of hanging the kit. Clause numbers are the ones ``rig.devices`` cites.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import tempfile
import threading
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calib import frames
from calib.frames import Pose
from calib.model import ProbeCoefficients, ReferenceField, SensorCalibration
from rig.clock import Clock, WallClock
from rig.config import StationConfig
from rig.devices import (
    LAYOUT_CONSTANT,
    LAYOUTS,
    Probe,
    ProbeTimeout,
    SampleBlock,
    Stand,
    WriteBackError,
)
from rig.errors import Aborted, BadInput, DeviceError, RigError

# P1: raw counts through the nominal sensitivities against the true vectors. An
# uncalibrated probe is off by its bias (±5 % of full scale ≈ 0.16 g), scale (±5 %) and
# misalignment (±3°): 0.35 g and 30 % of the field allow all that, and no unit or axis
# mistake (a flipped axis is 2 g off, counts reported as g or mg are ~1 g off).
GRAVITY_TOLERANCE_G = 0.35
FIELD_TOLERANCE_FRACTION = 0.30
LEVEL = Pose(0.0, 0.0, 0.0)
# level (+z), on its side (−x), tilted and turned (+y): a swapped or flipped axis shows
FRAME_POSES = (LEVEL, Pose(0.0, 90.0, 0.0), Pose(0.0, 45.0, 90.0), Pose(45.0, 30.0, 200.0))
WINDOW = 40  # samples per window of P2
TIMEOUT_S = 1.0  # P3: the read timeout asked for, clock seconds
TIMEOUT_MARGIN_S = 1.0  # … and how much later than that the read may end
STAND_POSE = Pose(30.0, 45.0, 90.0)  # S1
READBACK_TOLERANCE_DEG = 0.05
CANCEL_AFTER_S = 0.3  # S2: clock seconds into a long move
CANCEL_BOUND_S = 3.0  # … by which the move must have ended in Aborted and the stand be still
REST_POLL_S = 0.05  # clock s between looks at a braking stand
WATCHDOG_WALL_S = 60.0  # the longest any one clause may take, wall seconds
# wall seconds a closed driver's threads and descriptors may take to go, and a silent probe's
# driver to say so: far above the work, so a loaded host does not fail a correct driver
RELEASE_WAIT_S = 10.0
SILENT_WALL_S = 10.0


@dataclass(frozen=True)
class Clause:
    id: str  # "P1"
    title: str
    status: str  # "pass", "fail", "skip"
    evidence: str

    @property
    def ok(self) -> bool:
        return self.status != "fail"


@dataclass(frozen=True)
class Report:
    kind: str  # "probe" or "stand"
    driver: str
    target: str  # "simulator" or the endpoint
    clauses: tuple[Clause, ...]

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.clauses)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind, "driver": self.driver, "target": self.target, "ok": self.ok,
            "clauses": [dataclasses.asdict(c) for c in self.clauses],
        }


class ClauseFailed(Exception):
    """A clause's check did not hold: the message is the evidence."""


class _Hung(Exception):
    pass


def _guarded(fn: Callable[[], Any], what: str, wall_s: float = WATCHDOG_WALL_S) -> Any:
    """``fn()`` in a thread; a call that has not returned after ``wall_s`` is a failure."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:
            box["error"] = exc

    thread = threading.Thread(target=run, name=f"conform: {what}", daemon=True)
    thread.start()
    thread.join(wall_s)
    if thread.is_alive():
        raise _Hung(f"{what} had not returned after {wall_s:g} s of wall time")
    if "error" in box:
        raise box["error"]
    return box.get("value")


class _Run:
    """Collects the clauses; each runs in ``clause()`` and ends passed, failed or skipped.
    ``only``: run just these clauses (the others are left out of the report)."""

    def __init__(self, only: Collection[str] | None = None) -> None:
        self.clauses: list[Clause] = []
        self.only = only

    def clause(self, cid: str, title: str, check: Callable[[], str]) -> None:
        if self.only is not None and cid not in self.only:
            return
        try:
            status, evidence = "pass", check()
        except _Skip as skip:
            status, evidence = "skip", str(skip)
        except (ClauseFailed, _Hung) as exc:
            status, evidence = "fail", str(exc)
        except Exception as exc:  # an undocumented exception is itself a breach
            status, evidence = "fail", f"raised {type(exc).__name__}: {exc}"
        self.clauses.append(Clause(cid, title, status, evidence))


class _Skip(Exception):
    pass


def _require(condition: bool, problem: str) -> None:
    if not condition:
        raise ClauseFailed(problem)


# ---------------------------------------------------------------- what a driver holds


def _snapshot() -> tuple[dict[str, str], set[int]]:
    fds = {}
    for name in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            fds[name] = os.readlink(f"/proc/self/fd/{name}")
    return fds, {t.ident for t in threading.enumerate() if t.ident is not None}


def _simulator_modules(bench: Any) -> frozenset[str]:
    """The modules of the simulated probe's classes: threads it starts (a probe that boots
    again starts its sampling anew) are the simulator's, not the driver's."""
    if bench is None:
        return frozenset()
    return frozenset(c.__module__ for c in type(bench.probe).__mro__)


def _leaks(
    before: tuple[dict[str, str], set[int]], ignore: frozenset[str] = frozenset()
) -> list[str]:
    """What is open now and was not in ``before`` (waiting a little for it to go); threads
    running code of the ``ignore`` modules aside."""
    deadline = time.monotonic() + RELEASE_WAIT_S
    while True:
        fds, _ = _snapshot()
        new_fds = sorted(
            f"descriptor {n} → {target}" for n, target in fds.items()
            if before[0].get(n) != target and not target.startswith(("pipe:", "anon_inode:"))
            and "/proc/" not in target
        )
        new_threads = sorted(
            f"thread {t.name!r}" for t in threading.enumerate()
            if t.ident not in before[1] and t.is_alive() and not t.name.startswith("conform")
            and getattr(getattr(t, "_target", None), "__module__", None) not in ignore
        )
        if not (new_fds or new_threads) or time.monotonic() > deadline:
            return new_fds + new_threads
        time.sleep(0.05)


# ---------------------------------------------------------------- the probe


@contextlib.contextmanager
def _sim_bench(config: StationConfig) -> Iterator[Any]:
    from rig.sim.bench import SimBench

    with tempfile.TemporaryDirectory(prefix="rig-conform-") as tmp:
        config = dataclasses.replace(config, records_dir=Path(tmp))
        sim = dataclasses.replace(
            config.sim, probe=dataclasses.replace(config.sim.probe, state_dir=None)
        )
        with SimBench(dataclasses.replace(config, sim=sim)) as bench:
            yield bench


def conform_probe(
    plugin: Any, config: StationConfig, *, sim: bool = False, allow_write: bool = False,
    only: Collection[str] | None = None, clock: Clock | None = None,
) -> Report:
    """Run the probe clauses (P0 … P6) against the driver ``plugin`` (a ``rig.probes``
    plugin object) on its simulator (``sim``) or on the probe ``config`` describes (on
    ``clock``, the wall clock by default)."""
    run = _Run(only)
    given_clock = clock
    with contextlib.ExitStack() as stack:
        # the kit makes the probe go silent on purpose: its stack's log lines are noise
        for name in ("canopen", "can"):
            logger = logging.getLogger(name)
            stack.callback(logger.setLevel, logger.level)
            logger.setLevel(logging.CRITICAL)
        bench = None
        clock = given_clock or WallClock()
        stand = None
        if sim:
            bench = stack.enter_context(_sim_bench(config))
            config, clock = bench.config, bench.clock
        target = "simulator" if sim else plugin.endpoint(config.probe)
        probe_config = config.probe

        def open_probe() -> Probe:
            return _guarded(lambda: plugin.open(probe_config, clock), "open()")

        def hold(pose: Pose) -> None:
            """Put the probe in ``pose``: the simulated world, or the station's stand."""
            if bench is not None:
                from rig.sim.world import FixedPose

                bench.world.attach(FixedPose(pose))
            elif stand is not None:
                _guarded(lambda: stand.move_to(pose), f"stand move to {pose}")
            else:
                raise _Skip("no stand to hold the probe in a known pose")

        if not sim:
            with contextlib.suppress(RigError):
                from rig.station import open_stand

                stand = open_stand(config, clock)
                stack.callback(stand.close)
                _guarded(stand.home, "stand home()")

        before = _snapshot()
        probe: Probe | None = None
        with contextlib.suppress(Exception):
            probe = open_probe()
        if probe is None:
            run.clause("P0", "identity and capabilities", lambda: _open_fails(open_probe))
            return Report("probe", plugin.name, target, tuple(run.clauses))
        stack.callback(_close_quietly, probe)
        state: dict[str, Any] = {}
        run.clause("P0", "identity and capabilities", lambda: _identity(probe, state))
        run.clause("P1", "units and frames: raw counts, probe frame (a level probe reads +1 g "
                   "on z)", lambda: _units(probe, state, hold, bench))
        run.clause("P2", "sample counters and windows", lambda: _windows(probe, clock))
        run.clause("P3", "a read ends within its timeout (how a capture is cancelled)",
                   lambda: _timeout(probe, clock, bench))
        run.clause("P4", "errors of the documented kinds", lambda: _errors(probe, bench, state))
        run.clause("P5", "write-back: read back, active, rolled back on failure",
                   lambda: _write_back(probe, bench, state, hold, allow_write))
        run.clause("P6", "close always releases the line",
                   lambda: _releases(probe, before, open_probe, _simulator_modules(bench)))
    return Report("probe", plugin.name, target, tuple(run.clauses))


def _close_quietly(device: Any) -> None:
    with contextlib.suppress(Exception, _Hung):
        _guarded(device.close, "close()", 10.0)


def _open_fails(open_probe: Callable[[], Probe]) -> str:
    try:
        open_probe()
    except (DeviceError, BadInput) as exc:
        raise ClauseFailed(f"the driver could not open the probe: {exc}") from None
    raise ClauseFailed("open() failed")  # pragma: no cover - it failed a moment ago


def _identity(probe: Probe, state: dict[str, Any]) -> str:
    from rig.devices import validate_serial

    identity = _guarded(probe.identify, "identify()")
    validate_serial(identity.serial, "identify().serial")
    _require(identity.acc_counts_per_g > 0 and identity.mag_counts_per_ut > 0,
             f"nominal sensitivities must be positive, got {identity.acc_counts_per_g} "
             f"counts/g and {identity.mag_counts_per_ut} counts/µT")
    caps = getattr(probe, "capabilities", None)
    _require(caps is not None, "the driver has no `capabilities` (rig.devices.ProbeCapabilities)")
    unknown = [x for x in caps.layouts if x not in LAYOUTS]
    _require(LAYOUT_CONSTANT in caps.layouts and not unknown,
             f"capabilities.layouts is {caps.layouts!r}: must include {LAYOUT_CONSTANT!r} "
             f"and only layouts of rig.devices.LAYOUTS {LAYOUTS}")
    _require(caps.slot_name(0) != "0", "capabilities.slots names no slot 0 (no calibration)")
    rate = probe.sample_rate_hz
    _require(isinstance(rate, int) and rate > 0, f"sample_rate_hz is {rate!r}")
    accepted = [x for x in caps.layouts if _guarded(lambda x=x: probe.accepts_layout(x),
                                                     "accepts_layout()")]
    _require(LAYOUT_CONSTANT in accepted,
             f"accepts_layout({LAYOUT_CONSTANT!r}) is False: the probe can hold nothing")
    state["identity"] = identity
    return (f"{caps.model} {identity.serial} firmware {identity.firmware}, "
            f"{identity.acc_counts_per_g} counts/g, {identity.mag_counts_per_ut} counts/µT, "
            f"{rate} Hz, layouts {', '.join(caps.layouts)} (this one accepts "
            f"{', '.join(accepted)})")


def _mean(probe: Probe, n: int = 40) -> tuple[np.ndarray, np.ndarray, SampleBlock]:
    block = _guarded(lambda: probe.capture(n), f"capture({n})")
    _require(len(block) > 0, f"capture({n}) gave no samples")
    return block.acc.mean(axis=0), block.mag.mean(axis=0), block


def _units(probe: Probe, state: dict[str, Any], hold: Callable[[Pose], None], bench: Any) -> str:
    identity = state.get("identity") or _guarded(probe.identify, "identify()")
    k_acc, k_mag = identity.acc_counts_per_g, identity.mag_counts_per_ut
    poses = FRAME_POSES if bench is not None else (LEVEL,)
    evidence = []
    for pose in poses:
        hold(pose)
        acc, mag, block = _mean(probe)
        _require(block.acc.shape[1:] == (3,) and block.mag.shape[1:] == (3,),
                 f"acc and mag must be (n, 3) arrays, got {block.acc.shape} and {block.mag.shape}")
        g = acc / k_acc
        expected = frames.rotation_matrix(pose.azimuth_deg, pose.inclination_deg,
                                          pose.toolface_deg)[2, :]
        where = f"at {pose}"
        _require(float(np.max(np.abs(g - expected))) <= GRAVITY_TOLERANCE_G,
                 f"{where} gravity reads {np.round(g, 4).tolist()} g (counts / "
                 f"{k_acc} counts/g), expected about {np.round(expected, 3).tolist()} g: wrong "
                 "units or a flipped or swapped axis")
        b = mag / k_mag
        if bench is not None:
            r = bench.world.rotation()
            truth = r.T @ (bench.world.earth.vector_ut() + bench.world.disturbance_ut)
            scale = float(np.linalg.norm(truth))
            _require(float(np.max(np.abs(b - truth))) <= FIELD_TOLERANCE_FRACTION * scale,
                     f"{where} the field reads {np.round(b, 2).tolist()} µT, expected about "
                     f"{np.round(truth, 2).tolist()} µT: wrong units or a flipped axis")
        evidence.append(f"{where}: {np.round(g, 3).tolist()} g, |B| {np.linalg.norm(b):.1f} µT")
    if bench is not None:
        hold(LEVEL)
    return "; ".join(evidence)


def _windows(probe: Probe, clock: Clock) -> str:
    n, rate = WINDOW, probe.sample_rate_hz
    with _guarded(probe.stream, "stream()") as stream:
        t0 = clock.now()
        first = _guarded(lambda: stream.read(n), f"read({n})")
        t1 = clock.now()
        second = _guarded(lambda: stream.read(n), f"read({n})")
    for name, block in (("first", first), ("second", second)):
        c = np.asarray(block.counter)
        _require(len(block) + block.dropped == n,
                 f"{name} window: {len(block)} samples + {block.dropped} dropped, not {n}")
        _require(bool(np.all(np.diff(c) > 0)), f"{name} window: counters not increasing: "
                 f"{c[:8].tolist()}…")
        _require(len(c) == 0 or int(c[-1] - c[0]) < n,
                 f"{name} window spans counters {int(c[0])} … {int(c[-1])}: more than {n} periods")
        _require(all(len(getattr(block, f)) == len(c)
                     for f in ("acc", "mag", "temperature_c", "host_time_s")),
                 f"{name} window: its arrays differ in length")
        _require(bool(np.all(np.diff(block.host_time_s) >= 0)),
                 f"{name} window: host_time_s goes back")
    gap = int(second.counter[0] - first.counter[-1])
    _require(1 <= gap <= 1 + first.dropped + second.dropped,
             f"the second window starts at counter {int(second.counter[0])}, the first ended "
             f"at {int(first.counter[-1])}: windows must be consecutive sample periods")
    took = t1 - t0
    expected = n / rate
    _require(0.5 * expected <= took <= 1.5 * expected + 0.5,
             f"read({n}) took {took:.3f} s of clock time, expected about {expected:.3f} s at "
             f"{rate} Hz")
    spacing = float(np.median(np.diff(first.host_time_s))) if len(first) > 2 else math.nan
    return (f"2 × {n} samples, counters {int(first.counter[0])} … {int(second.counter[-1])}, "
            f"{first.dropped + second.dropped} dropped; read({n}) took {took:.3f} s "
            f"(clock) for {expected:.3f} s at {rate} Hz; median spacing {spacing * 1e3:.1f} ms")


def _timeout(probe: Probe, clock: Clock, bench: Any) -> str:
    if bench is None or not hasattr(bench.probe, "remove"):
        raise _Skip("needs the simulator (a probe that goes silent mid-stream)")
    with _guarded(probe.stream, "stream()") as stream:
        _guarded(lambda: stream.read(5), "read(5)")
        bench.probe.remove()
        try:
            t0 = clock.now()
            try:
                _guarded(lambda: stream.read(20, timeout_s=TIMEOUT_S), "read(20, timeout_s=1)",
                         wall_s=_wall(clock, TIMEOUT_S + TIMEOUT_MARGIN_S) + 10.0)
            except ProbeTimeout as exc:
                took = clock.now() - t0
                _require(took <= TIMEOUT_S + TIMEOUT_MARGIN_S,
                         f"the read ignores its timeout_s={TIMEOUT_S}: it raised ProbeTimeout "
                         f"after {took:.2f} s of clock time")
                return (f"silent probe: read(20, timeout_s={TIMEOUT_S}) raised ProbeTimeout "
                        f"after {took:.2f} s (clock): {exc}")
            except _Hung as exc:
                raise ClauseFailed(f"the read ignores its timeout_s={TIMEOUT_S}: {exc}") from None
            except Exception as exc:
                raise ClauseFailed(
                    f"a silent probe's read raised {type(exc).__name__} ({exc}), not ProbeTimeout"
                ) from None
            raise ClauseFailed("a read returned although the probe had gone silent")
        finally:
            bench.probe.insert()
            _settle(probe, clock)


def _wall(clock: Clock, clock_s: float) -> float:
    scale = getattr(clock, "scale", 1.0) or 1.0
    return clock_s / scale if scale > 0 else clock_s


def _settle(probe: Probe, clock: Clock) -> None:
    """Wait until the probe answers again (a reinserted probe boots)."""
    for _ in range(50):
        with contextlib.suppress(Exception):
            if _guarded(lambda: probe.present(1.0), "present()", 20.0):
                return
        clock.sleep(0.1)


def _errors(probe: Probe, bench: Any, state: dict[str, Any]) -> str:
    evidence = []
    with _guarded(probe.stream, "stream()") as stream:
        try:
            stream.read(0)
        except BadInput as exc:
            evidence.append(f"read(0): BadInput ({exc})")
        except Exception as exc:
            raise ClauseFailed(f"read(0) raised {type(exc).__name__}, not BadInput") from None
        else:
            raise ClauseFailed("read(0) was accepted: a sample count below 1 is BadInput")
    identity = state.get("identity") or _guarded(probe.identify, "identify()")
    other = "PR-999999" if identity.serial != "PR-999999" else "PR-999998"
    before = _guarded(probe.read_active_calibration, "read_active_calibration()")
    coefficients = _coefficients(identity, np.ones(3), np.ones(3), other)
    try:
        _guarded(lambda: probe.write_calibration(coefficients), "write_calibration()")
    except BadInput as exc:
        evidence.append(f"coefficients for {other}: BadInput ({exc})")
    except Exception as exc:
        raise ClauseFailed(f"coefficients for another probe ({other}) raised "
                           f"{type(exc).__name__} ({exc}), not BadInput") from None
    else:
        raise ClauseFailed(f"coefficients for {other} were written into {identity.serial}")
    after = _guarded(probe.read_active_calibration, "read_active_calibration()")
    _require((after.slot, after.crc) == (before.slot, before.crc),
             "the refused write changed the active calibration")
    if bench is None or not hasattr(bench.probe, "remove"):
        return "; ".join([*evidence, "(no simulator: a silent probe not tried)"])
    bench.probe.remove()
    try:
        present = _silent(probe)
        _require(present is False, f"present() is {present!r} {SILENT_WALL_S:g} s (wall) "
                 "after the probe left the line")
        try:
            _guarded(probe.identify, "identify()")
        except DeviceError as exc:
            evidence.append(f"no probe: present() False, identify() {type(exc).__name__} ({exc})")
        except Exception as exc:
            raise ClauseFailed(f"identify() of a silent probe raised {type(exc).__name__} "
                               f"({exc}), not a DeviceError") from None
        else:
            raise ClauseFailed("identify() answered with no probe on the line")
    finally:
        bench.probe.insert()
    return "; ".join(evidence)


def _silent(probe: Probe) -> Any:
    """``present(0.5)`` once the probe has gone: asked again until it says False (a loaded
    host may still be handing the driver frames sent before) or ``SILENT_WALL_S`` pass."""
    deadline = time.monotonic() + SILENT_WALL_S
    while True:
        time.sleep(0.6)  # present(t): heard within the last t s (wall), or the next
        present = _guarded(lambda: probe.present(0.5), "present(0.5)")
        if present is False or time.monotonic() > deadline:
            return present


def _coefficients(identity: Any, acc: np.ndarray, mag: np.ndarray, serial: str,
                  field_ut: float = 50.0) -> ProbeCoefficients:
    """Coefficients that make the mean raw ``acc`` 1 g and ``mag`` ``field_ut`` long:
    diagonal, no bias (valid for any probe, calibrating nothing)."""
    acc_scale = 1.0 / max(float(np.linalg.norm(acc)), 1e-9)
    mag_scale = field_ut / max(float(np.linalg.norm(mag)), 1e-9)
    return ProbeCoefficients(
        accelerometer=SensorCalibration(np.eye(3) * acc_scale, np.zeros(3), "g"),
        magnetometer=SensorCalibration(np.eye(3) * mag_scale, np.zeros(3), "uT"),
        reference=ReferenceField(math.nan, None),
        method="conformance kit",
        serial=serial,
    )


def _write_back(probe: Probe, bench: Any, state: dict[str, Any],
                hold: Callable[[Pose], None], allow_write: bool) -> str:
    if bench is None and not allow_write:
        raise _Skip("read-only on hardware (--allow-write writes a calibration)")
    identity = state.get("identity") or _guarded(probe.identify, "identify()")
    hold(LEVEL)
    acc, mag, _ = _mean(probe)
    new = _coefficients(identity, acc, mag, identity.serial)
    report = _guarded(lambda: probe.write_calibration(new), "write_calibration()")
    active = _guarded(probe.read_active_calibration, "read_active_calibration()")
    _require((active.slot, active.crc) == (report.slot, report.crc),
             f"after the write the active slot is {active.slot} CRC 0x{active.crc:08X}, the "
             f"report said {report.slot} CRC 0x{report.crc:08X}")
    _require(active.coefficients is not None, "the written calibration does not read back")
    got = active.coefficients.accelerometer.matrix
    _require(np.allclose(got, new.accelerometer.matrix, rtol=1e-6, atol=1e-9),
             f"the accelerometer matrix reads back {got.tolist()}, wrote "
             f"{new.accelerometer.matrix.tolist()}")
    evidence = [f"wrote slot {probe.capabilities.slot_name(report.slot)} "
                f"CRC 0x{report.crc:08X}, read back equal and active"]
    fail = getattr(bench.probe, "fail_writes", None) if bench is not None else None
    if fail is None:
        return "; ".join([*evidence, "(no simulator: the rollback not tried)"])
    worse = _coefficients(identity, acc * 1.01, mag, identity.serial)
    fail(True)
    try:
        _guarded(lambda: probe.write_calibration(worse), "write_calibration()")
    except WriteBackError as exc:
        rollback = exc.rollback
        _require(rollback is not None and rollback.ok,
                 f"the failed write was not rolled back and confirmed: {exc}")
        evidence.append(f"a write that fails its check: WriteBackError at '{exc.step}', "
                        f"{rollback.action}")
    except Exception as exc:
        raise ClauseFailed(f"a write that fails its check raised {type(exc).__name__} ({exc}), "
                           "not WriteBackError") from None
    else:
        raise ClauseFailed("a write that fails its check was reported as written")
    finally:
        fail(False)
    after = _guarded(probe.read_active_calibration, "read_active_calibration()")
    _require((after.slot, after.crc) == (report.slot, report.crc),
             f"after the rollback the active slot is {after.slot} CRC 0x{after.crc:08X}, "
             f"not the previous {report.slot} CRC 0x{report.crc:08X}")
    return "; ".join([*evidence, "the previous calibration is active again"])


def _closes(probe: Probe, what: str) -> None:
    try:
        _guarded(probe.close, f"close() {what}", 20.0)
        _guarded(probe.close, "close() again", 20.0)
    except (_Hung, DeviceError) as exc:
        raise ClauseFailed(f"close() must always succeed: {exc}") from None


def _releases(
    probe: Probe, before: tuple[dict[str, str], set[int]], open_probe: Callable[[], Probe],
    simulator: frozenset[str],
) -> str:
    """The driver the other clauses used, closed; then one closed while it streams."""
    _closes(probe, "after use")
    leaks = _leaks(before, simulator)
    _require(not leaks, "after close() the driver still holds: " + "; ".join(leaks))
    before = _snapshot()
    probe = open_probe()
    stream = _guarded(probe.stream, "stream()")
    reader = _guarded(stream.__enter__, "stream().__enter__()")
    _guarded(lambda: reader.read(5), "read(5)")
    _closes(probe, "while streaming")
    with contextlib.suppress(Exception):
        stream.__exit__(None, None, None)
    leaks = _leaks(before, simulator)
    _require(not leaks, "after close() while streaming the driver still holds: "
             + "; ".join(leaks))
    return ("closed after use, and opened, streaming, closed twice: no descriptor or thread "
            "left behind")


# ---------------------------------------------------------------- the stand


def conform_stand(
    plugin: Any, config: StationConfig, *, sim: bool = False, allow_write: bool = False,
    only: Collection[str] | None = None,
) -> Report:
    """Run the stand clauses (S1 … S5) against the driver ``plugin`` (``rig.stands``) on
    the simulated stand (``sim``) or on the stand ``config`` describes (it moves: the
    stand's travel is checked first)."""
    run = _Run(only)
    with contextlib.ExitStack() as stack:
        bench = None
        clock: Clock = WallClock()
        if sim:
            bench = stack.enter_context(_sim_bench(config))
            config, clock = bench.config, bench.clock
        target = "simulator" if sim else plugin.endpoint(config.stand)

        def open_stand() -> Stand:
            return _guarded(lambda: plugin.open(config, clock), "open()")

        try:
            stand = open_stand()
        except Exception as exc:
            problem = f"the driver could not open the stand: {exc}"
            run.clauses.append(Clause("S0", "opens", "fail", problem))
            return Report("stand", plugin.name, target, tuple(run.clauses))
        stack.callback(_close_quietly, stand)
        run.clause("S1", "units: degrees, read back where it went",
                   lambda: _stand_units(stand, bench))
        run.clause("S2", "cancel stops a move within its bound",
                   lambda: _stand_cancel(stand, clock))
        run.clause("S3", "a pose outside travel is refused before anything moves",
                   lambda: _stand_travel(stand, clock))
        run.clause("S5", "close always releases the connection",
                   lambda: _stand_releases(open_stand))
        # last: on the simulator it stops the stand's server
        run.clause("S4", "errors of the documented kinds", lambda: _stand_errors(stand, bench))
    return Report("stand", plugin.name, target, tuple(run.clauses))


def _angle_error(a: Pose, b: Pose) -> float:
    return max(abs(frames.wrap_deg(a.azimuth_deg - b.azimuth_deg)),
               abs(a.inclination_deg - b.inclination_deg),
               abs(frames.wrap_deg(a.toolface_deg - b.toolface_deg)))


def _stand_units(stand: Stand, bench: Any) -> str:
    _homed(stand)
    got = _guarded(lambda: stand.move_to(STAND_POSE), f"move_to({STAND_POSE})")
    _require(isinstance(got, Pose), f"move_to returned {got!r}, not a Pose")
    _require(_angle_error(got, STAND_POSE) <= READBACK_TOLERANCE_DEG,
             f"move_to({STAND_POSE}) read back {got}: not degrees, or not there")
    now = _guarded(stand.read_pose, "read_pose()")
    _require(_angle_error(now, STAND_POSE) <= READBACK_TOLERANCE_DEG,
             f"read_pose() is {now} after moving to {STAND_POSE}")
    evidence = f"move_to({STAND_POSE}) read back {got}"
    if bench is not None:
        true = bench.stand.true_pose()
        _require(_angle_error(true, STAND_POSE) <= READBACK_TOLERANCE_DEG,
                 f"the simulated stand is truly at {true}, not {STAND_POSE}")
        evidence += f", truly at {true}"
    return evidence


def _homed(stand: Stand) -> None:
    status = _guarded(stand.status, "status()")
    if not all(a.homed for a in status.axes):
        _guarded(stand.home, "home()")


def _stand_cancel(stand: Stand, clock: Clock) -> str:
    _homed(stand)
    cancel = threading.Event()
    far = Pose(300.0, -60.0, 10.0)
    set_at: list[float] = []

    def trip() -> None:
        set_at.append(clock.now())
        cancel.set()

    def move() -> Any:
        due = clock.now() + CANCEL_AFTER_S
        at = getattr(clock, "at", None)
        if at is not None:
            # a virtual clock runs it inside the driver's own wait that reaches ``due``:
            # the cancel comes at that clock time exactly, however the host is loaded
            at(due, trip)
        else:  # the hardware's wall clock: a thread sets it on time
            threading.Thread(target=lambda: (clock.sleep(due - clock.now()), trip()),
                             name="conform: cancel", daemon=True).start()
        return stand.move_to(far, cancel)

    try:
        _guarded(move, f"move_to({far}, cancel)",
                 wall_s=_wall(clock, CANCEL_AFTER_S + CANCEL_BOUND_S) + 30.0)
    except Aborted as exc:
        if not set_at:
            raise ClauseFailed(f"move_to raised Aborted ({exc}) before cancel was set") from None
        took = clock.now() - set_at[0]
        _require(took <= CANCEL_BOUND_S,
                 f"Aborted {took:.2f} s (clock) after cancel was set; the bound is "
                 f"{CANCEL_BOUND_S} s")
        rest = _at_rest(stand, clock, set_at[0] + CANCEL_BOUND_S)
        _require(rest is not None, f"the stand is still moving {CANCEL_BOUND_S} s (clock) "
                 "after the cancelled move's cancel")
        return (f"Aborted {took:.2f} s (clock) after cancel, the stand at rest "
                f"{rest - set_at[0]:.2f} s after it ({exc})")
    except _Hung as exc:
        raise ClauseFailed(f"the move ignores its cancel: {exc}") from None
    except Exception as exc:
        raise ClauseFailed(f"a cancelled move raised {type(exc).__name__} ({exc}), "
                           "not Aborted") from None
    if not set_at:
        raise ClauseFailed(f"move_to({far}) returned before cancel was due {CANCEL_AFTER_S} s "
                           "(clock) into it")
    raise ClauseFailed(f"move_to({far}) ran to its end although cancel was set "
                       f"{CANCEL_AFTER_S} s into it: it ignores cancel")


def _at_rest(stand: Stand, clock: Clock, until: float) -> float | None:
    """Poll ``status()`` on the station's clock until the stand is at rest (a stopped move
    brakes first): the clock time it was seen at rest, None if still moving at ``until``."""
    while True:
        if not _guarded(stand.status, "status()").moving:
            return clock.now()
        if clock.now() >= until:
            return None
        clock.sleep(REST_POLL_S)


def _stand_travel(stand: Stand, clock: Clock) -> str:
    kin = _guarded(stand.kinematics, "kinematics()")
    limited = [(i, a) for i, a in enumerate(kin.axes) if a.travel_deg is not None]
    if not limited:
        raise _Skip("no axis has a limited travel")
    i, axis = limited[0]
    angles = [0.0, 0.0, 0.0]
    angles[i] = axis.travel_deg[1] + 10.0
    outside = Pose(*angles)
    # at rest first (a stand braking from a cancelled move reads a new pose each time)
    _require(_at_rest(stand, clock, clock.now() + CANCEL_BOUND_S) is not None,
             f"the stand is still moving {CANCEL_BOUND_S} s (clock) after the last move")
    before = _guarded(stand.read_pose, "read_pose()")
    for call, what in ((lambda: stand.check_travel(outside), "check_travel"),
                       (lambda: stand.move_to(outside), "move_to")):
        try:
            _guarded(call, f"{what}({outside})")
        except BadInput:
            continue
        except Exception as exc:
            raise ClauseFailed(f"{what}({outside}) raised {type(exc).__name__} ({exc}), "
                               "not PoseOutsideTravel (a BadInput)") from None
        raise ClauseFailed(f"{what}({outside}) was accepted; the travel is {axis.travel_deg}")
    after = _guarded(stand.read_pose, "read_pose()")
    _require(_angle_error(before, after) <= READBACK_TOLERANCE_DEG,
             f"the refused move moved the stand from {before} to {after}")
    return f"{outside} refused by check_travel and move_to (travel {axis.travel_deg}); unmoved"


def _stand_errors(stand: Stand, bench: Any) -> str:
    status = _guarded(stand.status, "status()")
    _require(len(status.axes) == 3, f"status() has {len(status.axes)} axes, expected 3")
    if bench is None:
        return f"status: firmware {status.firmware}, 3 axes (no simulator: a dead stand not tried)"
    bench.stand_server.stop()
    try:
        _guarded(stand.read_pose, "read_pose() of a stand that is gone")
    except DeviceError as exc:
        return f"a stand that is gone: {type(exc).__name__} ({exc})"
    except Exception as exc:
        raise ClauseFailed(f"a stand that is gone raised {type(exc).__name__} ({exc}), not "
                           "a DeviceError") from None
    raise ClauseFailed("read_pose() answered although the stand's server had stopped")


def _stand_releases(open_stand: Callable[[], Stand]) -> str:
    before = _snapshot()
    stand = open_stand()
    _guarded(stand.read_pose, "read_pose()")
    try:
        _guarded(stand.close, "close()", 20.0)
        _guarded(stand.close, "close() again", 20.0)
    except (_Hung, DeviceError) as exc:
        raise ClauseFailed(f"close() must always succeed: {exc}") from None
    leaks = _leaks(before)
    _require(not leaks, "after close() the driver still holds: " + "; ".join(leaks))
    return "opened, read, closed twice: no descriptor or thread left behind"
