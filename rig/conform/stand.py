"""The stand clauses (S1 …): a ``rig.stands`` driver against the contract of
``rig.devices.Stand``, on the simulated stand or on the station's."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Collection
from typing import Any

from calib import frames
from calib.frames import Pose
from rig.clock import Clock, WallClock
from rig.config import StationConfig
from rig.conform.kit import (
    Clause,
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
    snapshot,
    wall_for,
)
from rig.devices import Stand
from rig.errors import Aborted, BadInput, DeviceError

STAND_POSE = Pose(30.0, 45.0, 90.0)  # S1
READBACK_TOLERANCE_DEG = 0.05
CANCEL_AFTER_S = 0.3  # S2: clock seconds into a long move
CANCEL_BOUND_S = 3.0  # … by which the move must have ended in Aborted and the stand be still
REST_POLL_S = 0.05  # clock s between looks at a braking stand


def conform_stand(
    plugin: Any, config: StationConfig, *, sim: bool = False, allow_write: bool = False,
    only: Collection[str] | None = None,
) -> Report:
    """Run the stand clauses (S1 … S5) against the driver ``plugin`` (``rig.stands``) on
    the simulated stand (``sim``) or on the stand ``config`` describes (it moves: the
    stand's travel is checked first)."""
    run = Run(only)
    with contextlib.ExitStack() as stack:
        bench = None
        clock: Clock = WallClock()
        if sim:
            bench = stack.enter_context(sim_bench(config))
            config, clock = bench.config, bench.clock
        target = "simulator" if sim else plugin.endpoint(config.stand)

        def open_stand() -> Stand:
            return guarded(lambda: plugin.open(config, clock), "open()")

        try:
            stand = open_stand()
        except Exception as exc:
            problem = f"the driver could not open the stand: {exc}"
            run.clauses.append(Clause("S0", "opens", "fail", problem))
            return Report("stand", plugin.name, target, tuple(run.clauses))
        stack.callback(close_quietly, stand)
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
    got = guarded(lambda: stand.move_to(STAND_POSE), f"move_to({STAND_POSE})")
    require(isinstance(got, Pose), f"move_to returned {got!r}, not a Pose")
    require(_angle_error(got, STAND_POSE) <= READBACK_TOLERANCE_DEG,
             f"move_to({STAND_POSE}) read back {got}: not degrees, or not there")
    now = guarded(stand.read_pose, "read_pose()")
    require(_angle_error(now, STAND_POSE) <= READBACK_TOLERANCE_DEG,
             f"read_pose() is {now} after moving to {STAND_POSE}")
    evidence = f"move_to({STAND_POSE}) read back {got}"
    if bench is not None:
        true = bench.stand.true_pose()
        require(_angle_error(true, STAND_POSE) <= READBACK_TOLERANCE_DEG,
                 f"the simulated stand is truly at {true}, not {STAND_POSE}")
        evidence += f", truly at {true}"
    return evidence


def _homed(stand: Stand) -> None:
    status = guarded(stand.status, "status()")
    if not all(a.homed for a in status.axes):
        guarded(stand.home, "home()")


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
        guarded(move, f"move_to({far}, cancel)",
                 wall_s=wall_for(clock, CANCEL_AFTER_S + CANCEL_BOUND_S) + 30.0)
    except Aborted as exc:
        if not set_at:
            raise ClauseFailed(f"move_to raised Aborted ({exc}) before cancel was set") from None
        took = clock.now() - set_at[0]
        require(took <= CANCEL_BOUND_S,
                 f"Aborted {took:.2f} s (clock) after cancel was set; the bound is "
                 f"{CANCEL_BOUND_S} s")
        rest = _at_rest(stand, clock, set_at[0] + CANCEL_BOUND_S)
        require(rest is not None, f"the stand is still moving {CANCEL_BOUND_S} s (clock) "
                 "after the cancelled move's cancel")
        return (f"Aborted {took:.2f} s (clock) after cancel, the stand at rest "
                f"{rest - set_at[0]:.2f} s after it ({exc})")
    except Hung as exc:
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
        if not guarded(stand.status, "status()").moving:
            return clock.now()
        if clock.now() >= until:
            return None
        clock.sleep(REST_POLL_S)


def _stand_travel(stand: Stand, clock: Clock) -> str:
    kin = guarded(stand.kinematics, "kinematics()")
    limited = [(i, a) for i, a in enumerate(kin.axes) if a.travel_deg is not None]
    if not limited:
        raise Skip("no axis has a limited travel")
    i, axis = limited[0]
    angles = [0.0, 0.0, 0.0]
    angles[i] = axis.travel_deg[1] + 10.0
    outside = Pose(*angles)
    # at rest first (a stand braking from a cancelled move reads a new pose each time)
    require(_at_rest(stand, clock, clock.now() + CANCEL_BOUND_S) is not None,
             f"the stand is still moving {CANCEL_BOUND_S} s (clock) after the last move")
    before = guarded(stand.read_pose, "read_pose()")
    for call, what in ((lambda: stand.check_travel(outside), "check_travel"),
                       (lambda: stand.move_to(outside), "move_to")):
        try:
            guarded(call, f"{what}({outside})")
        except BadInput:
            continue
        except Exception as exc:
            raise ClauseFailed(f"{what}({outside}) raised {type(exc).__name__} ({exc}), "
                               "not PoseOutsideTravel (a BadInput)") from None
        raise ClauseFailed(f"{what}({outside}) was accepted; the travel is {axis.travel_deg}")
    after = guarded(stand.read_pose, "read_pose()")
    require(_angle_error(before, after) <= READBACK_TOLERANCE_DEG,
             f"the refused move moved the stand from {before} to {after}")
    return f"{outside} refused by check_travel and move_to (travel {axis.travel_deg}); unmoved"


def _stand_errors(stand: Stand, bench: Any) -> str:
    status = guarded(stand.status, "status()")
    require(len(status.axes) == 3, f"status() has {len(status.axes)} axes, expected 3")
    if bench is None:
        return f"status: firmware {status.firmware}, 3 axes (no simulator: a dead stand not tried)"
    bench.stand_server.stop()
    try:
        guarded(stand.read_pose, "read_pose() of a stand that is gone")
    except DeviceError as exc:
        return f"a stand that is gone: {type(exc).__name__} ({exc})"
    except Exception as exc:
        raise ClauseFailed(f"a stand that is gone raised {type(exc).__name__} ({exc}), not "
                           "a DeviceError") from None
    raise ClauseFailed("read_pose() answered although the stand's server had stopped")


def _stand_releases(open_stand: Callable[[], Stand]) -> str:
    before = snapshot()
    stand = open_stand()
    guarded(stand.read_pose, "read_pose()")
    try:
        guarded(stand.close, "close()", 20.0)
        guarded(stand.close, "close() again", 20.0)
    except (Hung, DeviceError) as exc:
        raise ClauseFailed(f"close() must always succeed: {exc}") from None
    held = leaks(before)
    require(not held, "after close() the driver still holds: " + "; ".join(held))
    return "opened, read, closed twice: no descriptor or thread left behind"

