"""The probe clauses (P0 …): a ``rig.probes`` driver against the contract of
``rig.devices.Probe``, on its simulator or on the station's probe."""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable, Collection
from typing import Any

import numpy as np

from calib import frames
from calib.frames import Pose
from rig.clock import Clock, WallClock
from rig.config import StationConfig
from rig.conform.dut import ProbeUnderTest
from rig.conform.kit import (
    WATCHDOG_WALL_S,
    ClauseFailed,
    Hung,
    Report,
    Run,
    Skip,
    close_quietly,
    guarded,
    leaks,
    require,
    sim_bench,
    simulator_modules,
    snapshot,
    wall_for,
)
from rig.conform.probe_write import LEVEL, applies, kit_coefficients, layouts, mean_of, write_back
from rig.devices import LAYOUT_CONSTANT, LAYOUTS, TEMPERATURE_RANGE_C, Probe, ProbeTimeout
from rig.errors import BadInput, DeviceError, RigError

# P1: raw counts through the nominal sensitivities against the true vectors. An
# uncalibrated probe is off by its bias (±5 % of full scale ≈ 0.16 g), scale (±5 %) and
# misalignment (±3°): 0.35 g and 30 % of the field allow all that, and no unit or axis
# mistake (a flipped axis is 2 g off, counts reported as g or mg are ~1 g off).
GRAVITY_TOLERANCE_G = 0.35
FIELD_TOLERANCE_FRACTION = 0.30
# level (+z), on its side (−x), tilted and turned (+y): a swapped or flipped axis shows
FRAME_POSES = (LEVEL, Pose(0.0, 90.0, 0.0), Pose(0.0, 45.0, 90.0), Pose(45.0, 30.0, 200.0))
WINDOW = 40  # samples per window of P2
TIMEOUT_S = 1.0  # P3: the read timeout asked for, clock seconds
TIMEOUT_MARGIN_S = 1.0  # … and how much later than that the read may end
SILENT_WALL_S = 10.0  # P4: wall seconds a silent probe's driver may take to say so
MOVE_S = 2.0  # P7: clock seconds of a move between a stream and the next capture
UPSIDE_DOWN = Pose(0.0, 0.0, 180.0)  # P7: gravity on −z, where the level pose has +z
AMBIENT_TOLERANCE_C = 5.0  # P9: the simulated probe's temperature about its ambient


def conform_probe(
    plugin: Any, config: StationConfig, *, sim: bool = False, allow_write: bool = False,
    only: Collection[str] | None = None, clock: Clock | None = None,
) -> Report:
    """Run the probe clauses (P0 … P12) against the driver ``plugin`` (a ``rig.probes``
    plugin object) on its simulator (``sim``) or on the probe ``config`` describes (on
    ``clock``, the wall clock by default)."""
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
            bench = stack.enter_context(sim_bench(config))
            config, clock = bench.config, bench.clock
        target = "simulator" if sim else plugin.endpoint(config.probe)
        probe_config = config.probe

        def open_probe() -> Probe:
            return guarded(lambda: plugin.open(probe_config, clock), "open()")

        def hold(pose: Pose) -> None:
            """Put the probe in ``pose``: the simulated world, or the station's stand."""
            if bench is not None:
                from rig.sim.world import FixedPose

                bench.world.attach(FixedPose(pose))
            elif stand is not None:
                guarded(lambda: stand.move_to(pose), f"stand move to {pose}")
            else:
                raise Skip("no stand to hold the probe in a known pose")

        if not sim:
            with contextlib.suppress(RigError):
                from rig.station import open_stand

                stand = open_stand(config, clock)
                stack.callback(stand.close)
                guarded(stand.home, "stand home()")

        before = snapshot()
        try:
            dut = ProbeUnderTest(open_probe, clock, bench, hold, allow_write, config)
        except Exception:
            run = Run(only)
            run.clause("P0", "identity and capabilities", lambda: _open_fails(open_probe))
            return Report("probe", plugin.name, target, tuple(run.clauses))
        stack.callback(lambda: close_quietly(dut.probe))
        run = Run(only, after=dut.note_serial)
        run.clause("P0", "identity and capabilities", lambda: _identity(dut))
        run.clause("P1", "units and frames: raw counts in their declared range, probe frame "
                   "(a level probe reads +1 g on z)", lambda: _units(dut))
        run.clause("P2", "sample counters and windows", lambda: _windows(dut))
        run.clause("P7", "samples are fresh after a move (simulated time between the move and "
                   "the capture)", lambda: _fresh(dut))
        run.clause("P8", "counters of the declared width wrap: windows past a wrap",
                   lambda: _wrap(dut))
        run.clause("P9", "temperature in °C, plausible", lambda: _temperature(dut))
        run.clause("P3", "a read ends within its timeout (how a capture is cancelled)",
                   lambda: _timeout(dut))
        run.clause("P4", "errors of the documented kinds", lambda: _errors(dut))
        run.clause("P5", "write-back: read back (also over a fresh connection), active, "
                   "rolled back on failure, undone on request", lambda: write_back(dut))
        run.clause("P10", "the probe applies its calibration to the counts the driver reports "
                   "(its own output against gravity and the field)", lambda: applies(dut))
        run.clause("P11", "every layout claimed is stored as written", lambda: layouts(dut))
        run.clause("P12", "the same serial over the whole run", lambda: _serials(dut))
        run.clause("P6", "close always releases the line",
                   lambda: _releases(dut, before, simulator_modules(bench)))
    return Report("probe", plugin.name, target, tuple(run.clauses))


def _open_fails(open_probe: Callable[[], Probe]) -> str:
    try:
        open_probe()
    except (DeviceError, BadInput) as exc:
        raise ClauseFailed(f"the driver could not open the probe: {exc}") from None
    raise ClauseFailed("open() failed")  # pragma: no cover - it failed a moment ago


def _identity(dut: ProbeUnderTest) -> str:
    from rig.devices import validate_serial

    probe = dut.probe
    identity = guarded(probe.identify, "identify()")
    validate_serial(identity.serial, "identify().serial")
    require(identity.acc_counts_per_g > 0 and identity.mag_counts_per_ut > 0,
             f"nominal sensitivities must be positive, got {identity.acc_counts_per_g} "
             f"counts/g and {identity.mag_counts_per_ut} counts/µT")
    caps = getattr(probe, "capabilities", None)
    require(caps is not None, "the driver has no `capabilities` (rig.devices.ProbeCapabilities)")
    unknown = [x for x in caps.layouts if x not in LAYOUTS]
    require(LAYOUT_CONSTANT in caps.layouts and not unknown,
             f"capabilities.layouts is {caps.layouts!r}: must include {LAYOUT_CONSTANT!r} "
             f"and only layouts of rig.devices.LAYOUTS {LAYOUTS}")
    require(caps.slot_name(0) != "0", "capabilities.slots names no slot 0 (no calibration)")
    rate = probe.sample_rate_hz
    require(isinstance(rate, int) and rate > 0, f"sample_rate_hz is {rate!r}")
    accepted = [x for x in caps.layouts if guarded(lambda x=x: probe.accepts_layout(x),
                                                     "accepts_layout()")]
    require(LAYOUT_CONSTANT in accepted,
             f"accepts_layout({LAYOUT_CONSTANT!r}) is False: the probe can hold nothing")
    lo, hi = caps.counts_range
    require(isinstance(lo, int) and isinstance(hi, int) and lo < 0 < hi,
            f"capabilities.counts_range is {caps.counts_range!r}: the raw counts' range")
    require(isinstance(caps.counter_modulo, int) and caps.counter_modulo >= 2,
            f"capabilities.counter_modulo is {caps.counter_modulo!r}: the counter's period")
    dut.identity = identity
    return (f"{caps.model} {identity.serial} firmware {identity.firmware}, "
            f"{identity.acc_counts_per_g} counts/g, {identity.mag_counts_per_ut} counts/µT, "
            f"{rate} Hz, layouts {', '.join(caps.layouts)} (this one accepts "
            f"{', '.join(accepted)}), counts {lo} … {hi}, counter period {caps.counter_modulo}, "
            f"calibrated output {'yes' if caps.calibrated_output else 'no'}, reset "
            f"{'yes' if caps.reset else 'no'}")


def _units(dut: ProbeUnderTest) -> str:
    probe, hold, bench = dut.probe, dut.hold, dut.bench
    identity = dut.identify()
    k_acc, k_mag = identity.acc_counts_per_g, identity.mag_counts_per_ut
    lo, hi = probe.capabilities.counts_range
    poses = FRAME_POSES if bench is not None else (LEVEL,)
    evidence = []
    for pose in poses:
        hold(pose)
        acc, mag, block = mean_of(probe)
        require(block.acc.shape[1:] == (3,) and block.mag.shape[1:] == (3,),
                 f"acc and mag must be (n, 3) arrays, got {block.acc.shape} and {block.mag.shape}")
        counts = np.concatenate([block.acc, block.mag], axis=1)
        require(bool(np.all((counts >= lo) & (counts <= hi))),
                f"at {pose} raw counts from {counts.min():g} to {counts.max():g}, outside the "
                f"declared range {lo} … {hi} (capabilities.counts_range): not the probe's "
                "counts (a unit the driver adds?) or a range that is not the probe's")
        g = acc / k_acc
        expected = frames.rotation_matrix(pose.azimuth_deg, pose.inclination_deg,
                                          pose.toolface_deg)[2, :]
        where = f"at {pose}"
        require(float(np.max(np.abs(g - expected))) <= GRAVITY_TOLERANCE_G,
                 f"{where} gravity reads {np.round(g, 4).tolist()} g (counts / "
                 f"{k_acc} counts/g), expected about {np.round(expected, 3).tolist()} g: wrong "
                 "units or a flipped or swapped axis")
        b = mag / k_mag
        if bench is not None:
            r = bench.world.rotation()
            truth = r.T @ (bench.world.earth.vector_ut() + bench.world.disturbance_ut)
            scale = float(np.linalg.norm(truth))
            require(float(np.max(np.abs(b - truth))) <= FIELD_TOLERANCE_FRACTION * scale,
                     f"{where} the field reads {np.round(b, 2).tolist()} µT, expected about "
                     f"{np.round(truth, 2).tolist()} µT: wrong units or a flipped axis")
        evidence.append(f"{where}: {np.round(g, 3).tolist()} g, |B| {np.linalg.norm(b):.1f} µT")
    if bench is not None:
        hold(LEVEL)
    return "; ".join(evidence)


def _windows(dut: ProbeUnderTest) -> str:
    probe, clock = dut.probe, dut.clock
    n, rate = WINDOW, probe.sample_rate_hz
    with guarded(probe.stream, "stream()") as stream:
        t0 = clock.now()
        first = guarded(lambda: stream.read(n), f"read({n})")
        t1 = clock.now()
        second = guarded(lambda: stream.read(n), f"read({n})")
    for name, block in (("first", first), ("second", second)):
        c = np.asarray(block.counter)
        require(len(block) + block.dropped == n,
                 f"{name} window: {len(block)} samples + {block.dropped} dropped, not {n}")
        require(bool(np.all(np.diff(c) > 0)), f"{name} window: counters not increasing: "
                 f"{c[:8].tolist()}…")
        require(len(c) == 0 or int(c[-1] - c[0]) < n,
                 f"{name} window spans counters {int(c[0])} … {int(c[-1])}: more than {n} periods")
        require(all(len(getattr(block, f)) == len(c)
                     for f in ("acc", "mag", "temperature_c", "host_time_s")),
                 f"{name} window: its arrays differ in length")
        require(bool(np.all(np.diff(block.host_time_s) >= 0)),
                 f"{name} window: host_time_s goes back")
    gap = int(second.counter[0] - first.counter[-1])
    require(1 <= gap <= 1 + first.dropped + second.dropped,
             f"the second window starts at counter {int(second.counter[0])}, the first ended "
             f"at {int(first.counter[-1])}: windows must be consecutive sample periods")
    took = t1 - t0
    expected = n / rate
    require(0.5 * expected <= took <= 1.5 * expected + 0.5,
             f"read({n}) took {took:.3f} s of clock time, expected about {expected:.3f} s at "
             f"{rate} Hz")
    spacing = float(np.median(np.diff(first.host_time_s))) if len(first) > 2 else math.nan
    return (f"2 × {n} samples, counters {int(first.counter[0])} … {int(second.counter[-1])}, "
            f"{first.dropped + second.dropped} dropped; read({n}) took {took:.3f} s "
            f"(clock) for {expected:.3f} s at {rate} Hz; median spacing {spacing * 1e3:.1f} ms")


def _fresh(dut: ProbeUnderTest) -> str:
    """A stream read at one pose; the stand's move to the opposite pose takes simulated
    time (the probe still where it was, as during a move); then a capture at the new pose
    must hold its samples only, all received after it began."""
    probe, clock = dut.probe, dut.clock
    k_acc = dut.identify().acc_counts_per_g
    dut.hold(LEVEL)
    with guarded(probe.stream, "stream()") as stream:
        guarded(lambda: stream.read(WINDOW), f"read({WINDOW})")
    clock.sleep(MOVE_S)  # the stand on its way: samples of the old pose meanwhile
    dut.hold(UPSIDE_DOWN)
    started = clock.now()
    block = guarded(lambda: probe.capture(WINDOW), f"capture({WINDOW})")
    require(len(block) > 0, f"capture({WINDOW}) gave no samples")
    z = block.acc[:, 2] / k_acc  # −1 g now, +1 g before the move
    stale = int(np.sum(z > 0.0))
    require(stale == 0,
            f"{stale} of {len(block)} samples of the capture after the move read z "
            f"{np.round(z[z > 0][:3], 2).tolist()} g, the pose before it ({UPSIDE_DOWN} reads "
            "−1 g): stale samples (a capture holds only samples taken after its stream began)")
    early = int(np.sum(block.host_time_s < started - 1e-9))
    require(early == 0, f"{early} of {len(block)} samples were received (host_time_s) before "
            "the capture began: stale samples of the previous pose")
    return (f"{MOVE_S:g} s (clock) of a move after a stream, then {len(block)} samples at "
            f"{UPSIDE_DOWN}: all of the new pose (z {np.mean(z):+.3f} g), all received after "
            "the capture began")


def _wrap(dut: ProbeUnderTest) -> str:
    """Consecutive windows across the counter's wrap at ``counter_modulo``: with the
    simulator's ``set_counter`` just before it, else streaming one whole period."""
    probe = dut.probe
    modulo = probe.capabilities.counter_modulo
    set_counter = getattr(dut.bench.probe, "set_counter", None) if dut.bench else None
    if set_counter is not None:
        set_counter(modulo - WINDOW)
        windows, size, how = 3, WINDOW, f"the simulator's counter set to {modulo - WINDOW}"
    else:
        size = 1000
        windows = -(-(modulo + 2 * WINDOW) // size)
        how = f"streaming a whole counter period ({modulo / probe.sample_rate_hz:.0f} s)"
    blocks = []
    with guarded(probe.stream, "stream()") as stream:
        for _ in range(windows):
            blocks.append(guarded(lambda: stream.read(size), f"read({size})",
                                  wall_s=WATCHDOG_WALL_S * max(1, size // 100)))
    taken = sum(len(b) for b in blocks)
    dropped = sum(b.dropped for b in blocks)
    counters = np.concatenate([np.asarray(b.counter) for b in blocks])
    require(bool(np.all(np.diff(counters) > 0)),
            f"counters across the wrap at {modulo} do not increase: "
            f"{counters[np.argmin(np.diff(counters)):][:4].tolist()}… (unwrapped at another "
            "width than the probe's counter has?)")
    require(dropped <= 0.05 * windows * size,
            f"{dropped} of {windows * size} sample periods dropped across the wrap at {modulo}")
    return (f"{windows} windows of {size} across the counter's wrap at {modulo} ({how}): "
            f"{taken} samples, {dropped} dropped, counters {int(counters[0])} … "
            f"{int(counters[-1])} increasing")


def _temperature(dut: ProbeUnderTest) -> str:
    block = guarded(lambda: dut.probe.capture(WINDOW), f"capture({WINDOW})")
    temps = np.asarray(block.temperature_c, float)
    known = temps[np.isfinite(temps)]
    require(len(known) > 0, "no sample has a temperature (temperature_c all NaN)")
    lo, hi = TEMPERATURE_RANGE_C
    t = float(np.mean(known))
    require(lo <= known.min() and known.max() <= hi,
            f"temperature {t:g} °C, outside {lo:g} … {hi:g} °C: not °C (kelvin? 0.01 °C?)")
    if dut.bench is None:
        return f"{t:.2f} °C, within {lo:g} … {hi:g} °C"
    ambient = dut.bench.config.sim.probe.ambient_c
    require(abs(t - ambient) <= AMBIENT_TOLERANCE_C,
            f"temperature {t:.2f} °C, the simulator's ambient is {ambient:g} °C: not °C "
            "(Fahrenheit? an offset?)")
    return f"{t:.2f} °C, the simulator's ambient {ambient:g} °C"


def _serials(dut: ProbeUnderTest) -> str:
    for _ in range(2):
        dut.note_serial()
    seen = sorted(set(dut.serials))
    require(len(seen) == 1, f"identify() gave {' and '.join(seen)} over the run: the serial "
            "names the records and must not change")
    return f"{seen[0]} at each of {len(dut.serials)} reads, after every clause"


def _timeout(dut: ProbeUnderTest) -> str:
    probe, clock, bench = dut.probe, dut.clock, dut.bench
    if bench is None or not hasattr(bench.probe, "remove"):
        raise Skip("needs the simulator (a probe that goes silent mid-stream)")
    with guarded(probe.stream, "stream()") as stream:
        guarded(lambda: stream.read(5), "read(5)")
        bench.probe.remove()
        try:
            t0 = clock.now()
            try:
                guarded(lambda: stream.read(20, timeout_s=TIMEOUT_S), "read(20, timeout_s=1)",
                         wall_s=wall_for(clock, TIMEOUT_S + TIMEOUT_MARGIN_S) + 10.0)
            except ProbeTimeout as exc:
                took = clock.now() - t0
                require(took <= TIMEOUT_S + TIMEOUT_MARGIN_S,
                         f"the read ignores its timeout_s={TIMEOUT_S}: it raised ProbeTimeout "
                         f"after {took:.2f} s of clock time")
                return (f"silent probe: read(20, timeout_s={TIMEOUT_S}) raised ProbeTimeout "
                        f"after {took:.2f} s (clock): {exc}")
            except Hung as exc:
                raise ClauseFailed(f"the read ignores its timeout_s={TIMEOUT_S}: {exc}") from None
            except Exception as exc:
                raise ClauseFailed(
                    f"a silent probe's read raised {type(exc).__name__} ({exc}), not ProbeTimeout"
                ) from None
            raise ClauseFailed("a read returned although the probe had gone silent")
        finally:
            bench.probe.insert()
            _settle(probe)



def _settle(probe: Probe) -> None:
    """Wait until the probe answers again (a reinserted probe boots), for at most
    ``SILENT_WALL_S`` of wall time: a driver may answer ``present`` from what it heard
    without waiting."""
    deadline = time.monotonic() + SILENT_WALL_S
    while time.monotonic() < deadline:
        with contextlib.suppress(Exception):
            if guarded(lambda: probe.present(1.0), "present()", 20.0):
                return
        time.sleep(0.1)


def _errors(dut: ProbeUnderTest) -> str:
    probe, bench = dut.probe, dut.bench
    evidence = []
    with guarded(probe.stream, "stream()") as stream:
        try:
            stream.read(0)
        except BadInput as exc:
            evidence.append(f"read(0): BadInput ({exc})")
        except Exception as exc:
            raise ClauseFailed(f"read(0) raised {type(exc).__name__}, not BadInput") from None
        else:
            raise ClauseFailed("read(0) was accepted: a sample count below 1 is BadInput")
    identity = dut.identify()
    other = "PR-999999" if identity.serial != "PR-999999" else "PR-999998"
    before = guarded(probe.read_active_calibration, "read_active_calibration()")
    foreign = kit_coefficients(identity, np.ones(3), np.ones(3), other)
    try:
        guarded(lambda: probe.write_calibration(foreign), "write_calibration()")
    except BadInput as exc:
        evidence.append(f"coefficients for {other}: BadInput ({exc})")
    except Exception as exc:
        raise ClauseFailed(f"coefficients for another probe ({other}) raised "
                           f"{type(exc).__name__} ({exc}), not BadInput") from None
    else:
        raise ClauseFailed(f"coefficients for {other} were written into {identity.serial}")
    after = guarded(probe.read_active_calibration, "read_active_calibration()")
    require((after.slot, after.crc) == (before.slot, before.crc),
             "the refused write changed the active calibration")
    if bench is None or not hasattr(bench.probe, "remove"):
        return "; ".join([*evidence, "(no simulator: a silent probe not tried)"])
    bench.probe.remove()
    try:
        present = _silent(probe)
        require(present is False, f"present() is {present!r} {SILENT_WALL_S:g} s (wall) "
                 "after the probe left the line")
        try:
            guarded(probe.identify, "identify()")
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
        present = guarded(lambda: probe.present(0.5), "present(0.5)")
        if present is False or time.monotonic() > deadline:
            return present



def _closes(probe: Probe, what: str) -> None:
    try:
        guarded(probe.close, f"close() {what}", 20.0)
        guarded(probe.close, "close() again", 20.0)
    except (Hung, DeviceError) as exc:
        raise ClauseFailed(f"close() must always succeed: {exc}") from None


def _releases(
    dut: ProbeUnderTest, before: tuple[dict[str, str], set[int]], simulator: frozenset[str],
) -> str:
    """The driver the other clauses used, closed; then one closed while it streams."""
    _closes(dut.probe, "after use")
    held = leaks(before, simulator)
    require(not held, "after close() the driver still holds: " + "; ".join(held))
    before = snapshot()
    probe = dut.open_probe()
    stream = guarded(probe.stream, "stream()")
    reader = guarded(stream.__enter__, "stream().__enter__()")
    guarded(lambda: reader.read(5), "read(5)")
    _closes(probe, "while streaming")
    with contextlib.suppress(Exception):
        stream.__exit__(None, None, None)
    held = leaks(before, simulator)
    require(not held, "after close() while streaming the driver still holds: "
            + "; ".join(held))
    return ("closed after use, and opened, streaming, closed twice: no descriptor or thread "
            "left behind")


