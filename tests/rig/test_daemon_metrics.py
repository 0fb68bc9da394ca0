"""/metrics: what a run, a device failure and the live state put into the Prometheus text
(the daemon's own registry; the whole path through a served daemon is in
tests/rig/records/test_forwarding.py)."""

import re

from rig.config import StationConfig
from rig.daemon import StationService
from rig.daemon.metrics import device_of
from rig.stand.errors import NoAnswer


def _value(text, name, labels=""):
    m = re.search(rf"^{re.escape(name)}{re.escape(labels)} (\S+)$", text, re.MULTILINE)
    return None if m is None else float(m.group(1))


def _record(status, error=None):
    return {
        "procedure": "eol", "status": status, "error": error,
        "summary": {"cycle_time_s": 165.0},
        "steps": [{"name": "capture", "duration_s": 80.0}, {"name": "fit", "duration_s": None}],
    }  # fmt: skip


def test_runs_steps_and_device_errors_are_counted(tmp_path):
    service = StationService(StationConfig(records_dir=tmp_path))  # never started: no devices
    m = service.metrics
    m.observe_run(_record("pass"), device_error=False)
    m.observe_run(_record("error", {"type": "ProbeTimeout", "message": "no answer"}), True)
    m.device_failed("stand", NoAnswer("read status", "127.0.0.1:502", 1, 1.0, 3))
    m.device_failed("probe", OSError("no such device"))
    text = m.render().decode()
    assert _value(text, "rig_runs_total", '{procedure="eol",verdict="pass"}') == 1
    assert _value(text, "rig_runs_total", '{procedure="eol",verdict="error"}') == 1
    assert _value(text, "rig_cycle_time_seconds_count", '{procedure="eol"}') == 2
    assert _value(text, "rig_cycle_time_seconds_bucket", '{le="180.0",procedure="eol"}') == 2
    assert _value(text, "rig_step_duration_seconds_count", '{step="capture"}') == 2
    assert _value(text, "rig_step_duration_seconds_count", '{step="fit"}') is None  # unmeasured
    assert _value(text, "rig_device_errors_total", '{device="probe",kind="ProbeTimeout"}') == 1
    assert _value(text, "rig_device_errors_total", '{device="stand",kind="NoAnswer"}') == 1
    assert _value(text, "rig_device_errors_total", '{device="probe",kind="OpenFailed"}') == 1
    assert _value(text, "rig_probe_present") == 0 and _value(text, "rig_run_active") == 0
    assert _value(text, "rig_event_stream_clients") == 0
    assert _value(text, "rig_sync_configured") == 0  # and no sync gauges without a store
    assert _value(text, "rig_sync_backlog_runs") is None
    assert "_created" not in text


def test_error_types_name_their_device():
    assert device_of("MoveTimeout") == "stand" and device_of("SdoAbort") == "probe"
    assert device_of("ValueError") == "other"
