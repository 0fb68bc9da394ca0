import json
import threading

import pytest

from rig import runner
from rig.clock import VirtualClock
from rig.config import StationConfig
from rig.devices import ProbeIdentity
from rig.errors import BadInput, DeviceError
from rig.records import RecordStore
from rig.runner import Limit, RunOptions

IDENTITY = ProbeIdentity("PR-000042", "INC-3AM", "2.4.1", 0x19A, 1, 2, 3, 10000, 200)


class StopRecorder:
    """Only what the runner itself touches: stop() on the way out."""

    def __init__(self):
        self.stops = 0

    def stop(self):
        self.stops += 1


def _run(procedure, tmp_path, **kw):
    events = []
    stand = StopRecorder()
    result = runner.run(
        procedure, RunOptions("test"), StationConfig(), VirtualClock(),
        RecordStore(tmp_path), stand=stand, on_event=events.append, **kw,
    )
    return result, events, stand


def test_passing_run_records_steps_and_measurements(tmp_path):
    def proc(ctx):
        with ctx.step("identify"):
            ctx.set_identity(IDENTITY)
        with ctx.step("verify") as step:
            step.measure("max_inc_err_deg", 0.02, "deg", Limit.within(0.1))
            step.measure("samples", 100, "count")

    result, events, stand = _run(proc, tmp_path)
    assert result.status == "pass" and result.exit_code == 0
    assert result.run_dir == tmp_path / "PR-000042" / result.run_id
    on_disk = json.loads((result.run_dir / "run.json").read_text())
    assert [s["name"] for s in on_disk["steps"]] == ["identify", "verify"]
    assert [s["status"] for s in on_disk["steps"]] == ["pass", "pass"]
    m = on_disk["steps"][1]["measurements"][0]
    assert (m["low"], m["high"], m["outcome"]) == (-0.1, 0.1, "pass")
    assert on_disk["probe"]["serial"] == "PR-000042"
    assert on_disk["versions"]["rig"]
    assert stand.stops == 1
    kinds = [e.kind for e in events]
    assert kinds[0] == "run_started" and kinds[-1] == "run_ended"
    assert kinds.count("step_started") == kinds.count("step_ended") == 2


def test_out_of_limit_measurement_fails_the_run(tmp_path):
    def proc(ctx):
        with ctx.step("verify") as step:
            assert not step.measure("max_az_err_deg", 2.0, "deg", Limit.within(1.5))
            assert not step.measure("missing", None, "deg", Limit.within(1.5))

    result, _, _ = _run(proc, tmp_path)
    assert result.status == "fail" and result.exit_code == 1
    assert result.run_dir.parent.name == "unidentified"


@pytest.mark.parametrize(
    ("exc", "status", "code"),
    [(BadInput("bad pose set"), "error", 2), (DeviceError("stand silent"), "error", 3),
     (RuntimeError("bug"), "error", 3), (KeyboardInterrupt(), "aborted", 4)],
)
def test_exceptions_become_the_outcome_and_the_stand_stops(tmp_path, exc, status, code):
    def proc(ctx):
        with ctx.step("capture"):
            raise exc

    result, events, stand = _run(proc, tmp_path)
    assert (result.status, result.exit_code) == (status, code)
    assert stand.stops == 1
    assert result.record["steps"][0]["status"] == ("aborted" if status == "aborted" else "error")
    assert events[-1].data["status"] == status
    if isinstance(exc, RuntimeError):
        assert "Traceback" in result.record["traceback"]


def test_cancel_aborts_at_the_next_check(tmp_path):
    cancel = threading.Event()

    def proc(ctx):
        with ctx.step("capture"):
            ctx.set_identity(IDENTITY)
            cancel.set()
            ctx.check_cancel()
            raise AssertionError("not reached")

    result, _, stand = _run(proc, tmp_path, cancel=cancel)
    assert result.status == "aborted" and result.exit_code == 4
    assert result.error == "run aborted by request"
    assert json.loads((result.run_dir / "run.json").read_text())["status"] == "aborted"
    assert stand.stops == 1


def test_rerun_finds_artifacts_of_the_parent(tmp_path):
    def first(ctx):
        with ctx.step("identify"):
            ctx.set_identity(IDENTITY)
            ctx.files.write("captures.csv", "pose\n")

    parent, _, _ = _run(first, tmp_path)
    seen = {}

    def second(ctx):
        seen["path"] = ctx.artifact("captures.csv")
        with pytest.raises(BadInput, match=r"coefficients\.json not found"):
            ctx.artifact("coefficients.json")

    store = RecordStore(tmp_path)
    result = runner.run(second, RunOptions("fit", parent_run=parent.run_id), StationConfig(),
                        VirtualClock(), store)
    assert result.status == "pass"
    assert seen["path"] == parent.run_dir / "captures.csv"
    assert result.record["parent_run"] == parent.run_id
    assert result.run_dir.parent == parent.run_dir.parent  # same probe, known from the parent
