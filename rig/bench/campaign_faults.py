"""What the fault campaign (``rig.bench.campaign``) does to a run: the scenarios it draws
(a fault of the stand, the probe, the operator, the config, the records, a kill at a random
moment or at an exact point inside the EEPROM write, a signal during start-up, the daemon
among clients that hold its connections) and the station config each run gets."""

from __future__ import annotations

import json
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class Scenario:
    kind: str  # clean, stand, probe, operator, config, kill, disk, index, clock,
    # write-kill, startup, daemon
    name: str
    toml: dict[str, dict[str, Any]] = field(default_factory=dict)
    args: list[str] = field(default_factory=list)
    action: str | None = None  # sigint, sigterm, double-sigint, double-sigterm, kill
    at_step: str | None = None  # act when this step begins (else after delay_s)
    delay_s: float = 0.0
    refused: bool = False  # the config is invalid: refused before any run
    damage: str | None = None  # index files damaged before the run (see DAMAGES)
    kill_at: str | None = None  # a SIGKILL at this point inside the write (KILL_POINTS)
    holders: int = 0  # daemon: clients that connect, ask for the event stream and hold

    @property
    def at_write(self) -> bool:
        return self.at_step == "write"


STEPS = ("identify", "capture", "fit", "verify", "write")
# what is done to the station's index files before a run: each is a cache the run must
# rebuild (runs.db from the run records, the sequence from the index) without a crash
DAMAGES = ("runs.db garbage", "runs.db truncated", "sequence garbage",
           "runs.db and sequence garbage", "journal garbage")


def _step_at(rng: random.Random) -> str:
    return rng.choices(STEPS, [2, 3, 1, 1, 3])[0]


# where a SIGKILL inside the write lands (rig/probe/driver.py's write-back, in order): the
# block encoded, nothing written; the block whole in its slot, not yet activated; just
# activated; the active CRC confirmed; in the sanity check; as a failed write's rollback
# began
KILL_POINTS = ("block encoded", "block written", "activated", "confirmed", "sanity check",
               "rollback began")
# `rig eol` as a user runs it, with the driver patched to SIGKILL itself at KILL_AT
KILL_IN_THE_WRITE = """
import os, signal, sys
import rig.probe.driver as driver
import rig.probe.od as od

writing = []  # the write-back has begun (its block encoded)

def die(point):
    if point == KILL_AT and writing:
        os.kill(os.getpid(), signal.SIGKILL)

write, read, encode = driver.ProbeDriver.write, driver.ProbeDriver.read, driver.encode_block

def patched_write(self, index, sub, value):
    if index == od.ACTIVE_SLOT and not getattr(self, "rolling_back", False):
        die("block written")
    write(self, index, sub, value)
    if index == od.ACTIVE_SLOT:
        die("activated")

def patched_read(self, index, sub=0):
    value = read(self, index, sub)
    if index == od.ACTIVE_CRC:
        die("confirmed")
    if index == od.CALIBRATED:
        die("sanity check")
    return value

def patched_encode(*args, **kwargs):
    block = encode(*args, **kwargs)
    writing.append(True)
    die("block encoded")
    return block

roll_back = driver._WriteBack.roll_back

def patched_roll_back(self):
    self.driver.rolling_back = True
    die("rollback began")
    return roll_back(self)

driver.ProbeDriver.write, driver.ProbeDriver.read = patched_write, patched_read
driver.encode_block, driver._WriteBack.roll_back = patched_encode, patched_roll_back
sys.argv = ["rig", *ARGS]
from rig.__main__ import main
main()
"""


def draw(rng: random.Random) -> Scenario:
    kind = rng.choices(
        ["clean", "stand", "probe", "operator", "config", "kill", "disk", "index", "clock",
         "write-kill", "startup", "daemon"],
        [4, 10, 14, 14, 7, 10, 18, 7, 6, 12, 10, 3])[0]
    s = Scenario(kind, kind)
    axis = rng.choice(["azimuth", "inclination", "toolface"])
    move = rng.randint(1, 45)
    if kind == "stand":
        s.name, faults = rng.choice([
            ("no_reply_every=7", {"no_reply_every": 7}),
            ("no_reply_every=1", {"no_reply_every": 1}),
            ("exception_every=40", {"exception_every": 40}),
            ("stall", {"stall_axis": axis, "stall_at_deg": rng.uniform(-80, 300)}),
            ("alarm", {"alarm_axis": axis, "alarm_on_move": move}),
            ("estop", {"estop_on_move": move}),
        ])
        s.toml["sim.stand.faults"] = faults
        if faults.get("no_reply_every") == 1:
            s.toml["stand"] = {"timeout_s": 0.05, "retries": 1}
    elif kind == "probe":
        s.name, faults = rng.choice([
            ("drop_rate", {"drop_rate": rng.choice([0.002, 0.02, 0.2])}),
            ("reboot", {"reboot_after_samples": rng.randint(200, 8000)}),
            ("torn_write", {"torn_write_bytes": rng.randint(0, 119), "power_off_s": 0.2}),
            ("busy", {"busy_requests": rng.randint(2, 8)}),
            ("misapplied_block", {"calibrated_offset_g": 0.05}),
            ("corrupt_rate", {"corrupt_rate": rng.choice([0.001, 0.01])}),
        ])
        s.toml["sim.probe.faults"] = faults
        if s.name == "corrupt_rate":
            s.toml["probe"] = {"interface": "serial"}
    elif kind == "operator":
        s.name, s.action = rng.choice([
            ("ctrl-c", "sigint"), ("sigterm", "sigterm"), ("ctrl-c twice", "double-sigint"),
            ("sigterm twice", "double-sigterm"), ("wrong probe", None),
        ])
        if s.action is None:
            s.args = ["--serial", "PR-999999"]
        elif rng.random() < 0.7:  # at the start of a step, else at a random moment
            s.at_step = _step_at(rng)
            s.name += f" at {s.at_step}"
        s.delay_s = rng.uniform(0.3, 9.0)
    elif kind == "config":
        s.name, s.toml, s.refused = rng.choice([
            ("tight limits, noisy probe", {
                "limits": {"inclination_deg": 1.0, "toolface_deg": 3.0, "azimuth_deg": 5.0,
                           "dip_deg": 3.0, "gravity_g": 0.02},
                "sim.probe": {"acc_noise_mg": 10.0}}, False),
            ("unmeetable limits", {"limits": {"inclination_deg": 0.0005}}, False),
            ("few samples", {"capture": {"samples_per_pose": 10, "settle_window_samples": 5}},
             False),
            ("unknown key", {"capture": {"samples_per_pse": 10}}, True),
            ("nan", {"stand": {"timeout_s": float("nan")}}, True),
        ])
    elif kind == "kill":
        s.name, s.action = "SIGKILL", "kill"
        if rng.random() < 0.4:
            s.at_step = "write"
        s.delay_s = rng.uniform(0.2, 9.0)
        if rng.random() < 0.3:  # a write that fails and is being rolled back
            s.toml["sim.probe.faults"] = {"calibrated_offset_g": 0.05}
            s.name = "SIGKILL, misapplied block"
    elif kind == "disk":  # the records disk fills: before the run, or as a step starts/ends
        if rng.random() < 0.1:
            s.name, s.refused = "full before the run", True
            s.toml["sim.records"] = {"free_mb": rng.choice([0.0, 1.0])}
        elif rng.random() < 0.3:  # the report does not fit, the record after it does
            s.name = "full at the report"
            s.toml["sim.records"] = {"full_at": "report"}
        else:
            step = _step_at(rng)
            full_at = step + rng.choice(["", ":end"])
            s.name = f"full at {full_at}"
            s.toml["sim.records"] = {"full_at": full_at}
    elif kind == "index":
        s.damage = s.name = rng.choice(DAMAGES)
    elif kind == "write-kill":  # a power cut at an exact point of the EEPROM write
        s.kill_at = rng.choice(KILL_POINTS)
        s.name = f"SIGKILL {s.kill_at}"
        if s.kill_at == "rollback began" or rng.random() < 0.15:
            s.toml["sim.probe.faults"] = {"calibrated_offset_g": 0.05}  # the write fails
            s.kill_at = "rollback began" if rng.random() < 0.7 else s.kill_at
            s.name = f"SIGKILL {s.kill_at}, misapplied block"
    elif kind == "startup":  # while rig and the command load, read the config, open
        s.action = rng.choice(["sigint", "sigterm", "double-sigint", "double-sigterm"])
        s.delay_s = rng.uniform(0.0, 2.5)
        s.name = f"{s.action} during start-up"
    elif kind == "daemon":  # rig serve at 1,024 open files, many clients that hold
        s.holders = rng.choice([300, 800, 1100, 1500])
        s.name = f"rig serve, {s.holders} clients holding"
    elif kind == "clock":
        step_s = rng.choice([-86400.0, -3600.0, -30.0, 3600.0])
        s.name = f"clock {step_s:+g} s"
        s.toml["sim.records"] = {"clock_step_s": step_s}
    if rng.random() < 0.25 and "probe" not in s.toml and kind not in ("write-kill", "daemon"):
        s.toml["probe"] = {"interface": "serial"}
    return s


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float) and v != v:
        return "nan"
    return repr(v)


def station_toml(records: Path, serial: str, scenario: Scenario) -> str:
    tables = {"sim": {"time_scale": 0.0}, "sim.probe": {"serial": serial}}
    for name, table in scenario.toml.items():
        tables[name] = {**tables.get(name, {}), **table}
    lines = [f"records_dir = {json.dumps(str(records))}"]
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"
