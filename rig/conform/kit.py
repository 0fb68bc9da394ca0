"""The kit's machinery: clauses and their report, the watchdog every driver call runs
under, what a driver holds (descriptors, threads) and the simulated bench a ``--sim`` run
starts for the purpose."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import tempfile
import threading
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rig.clock import Clock
from rig.config import StationConfig

WATCHDOG_WALL_S = 60.0  # the longest any one clause may take, wall seconds
# wall seconds a closed driver's threads and descriptors may take to go: far above the
# work, so a loaded host does not fail a correct driver
RELEASE_WAIT_S = 10.0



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


class Hung(Exception):
    pass


def guarded(fn: Callable[[], Any], what: str, wall_s: float = WATCHDOG_WALL_S) -> Any:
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
        raise Hung(f"{what} had not returned after {wall_s:g} s of wall time")
    if "error" in box:
        raise box["error"]
    return box.get("value")


class Run:
    """Collects the clauses; each runs in ``clause()`` and ends passed, failed or skipped.
    ``only``: run just these clauses (the others are left out of the report)."""

    def __init__(self, only: Collection[str] | None = None,
                 after: Callable[[], None] | None = None) -> None:
        """``after``: called after each clause (its errors ignored), e.g. to read the serial
        over the whole run."""
        self.clauses: list[Clause] = []
        self.only = only
        self._after = after

    def clause(self, cid: str, title: str, check: Callable[[], str]) -> None:
        if self.only is not None and cid not in self.only:
            return
        try:
            status, evidence = "pass", check()
        except Skip as skip:
            status, evidence = "skip", str(skip)
        except (ClauseFailed, Hung) as exc:
            status, evidence = "fail", str(exc)
        except Exception as exc:  # an undocumented exception is itself a breach
            status, evidence = "fail", f"raised {type(exc).__name__}: {exc}"
        self.clauses.append(Clause(cid, title, status, evidence))
        if self._after is not None:
            with contextlib.suppress(Exception, Hung):
                self._after()


class Skip(Exception):
    pass


def require(condition: bool, problem: str) -> None:
    if not condition:
        raise ClauseFailed(problem)


# ---------------------------------------------------------------- what a driver holds


def snapshot() -> tuple[dict[str, str], set[int]]:
    fds = {}
    for name in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            fds[name] = os.readlink(f"/proc/self/fd/{name}")
    return fds, {t.ident for t in threading.enumerate() if t.ident is not None}


def simulator_modules(bench: Any) -> frozenset[str]:
    """The modules of the simulated probe's classes: threads it starts (a probe that boots
    again starts its sampling anew) are the simulator's, not the driver's."""
    if bench is None:
        return frozenset()
    return frozenset(c.__module__ for c in type(bench.probe).__mro__)


def leaks(
    before: tuple[dict[str, str], set[int]], ignore: frozenset[str] = frozenset()
) -> list[str]:
    """What is open now and was not in ``before`` (waiting a little for it to go); threads
    running code of the ``ignore`` modules aside."""
    deadline = time.monotonic() + RELEASE_WAIT_S
    while True:
        fds, _ = snapshot()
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


@contextlib.contextmanager
def sim_bench(config: StationConfig) -> Iterator[Any]:
    from rig.sim.bench import SimBench

    with tempfile.TemporaryDirectory(prefix="rig-conform-") as tmp:
        config = dataclasses.replace(config, records_dir=Path(tmp))
        sim = dataclasses.replace(
            config.sim, probe=dataclasses.replace(config.sim.probe, state_dir=None)
        )
        with SimBench(dataclasses.replace(config, sim=sim)) as bench:
            yield bench


def close_quietly(device: Any) -> None:
    with contextlib.suppress(Exception, Hung):
        guarded(device.close, "close()", 10.0)


def wall_for(clock: Clock, clock_s: float) -> float:
    scale = getattr(clock, "scale", 1.0) or 1.0
    return clock_s / scale if scale > 0 else clock_s


