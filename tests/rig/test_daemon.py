"""The station daemon's API, in-process (FastAPI's TestClient) against the simulated bench,
through the real stacks (Modbus TCP, CANopen on python-can's virtual bus). An EOL takes
~6 s of wall time here: time scale 40 with the probe at 50 Hz keeps the probe's wall-time
throughput at that of the default dry run (100 Hz at scale 20)."""

import dataclasses
import json
import socket
import time
import warnings

import pytest
from starlette.exceptions import StarletteDeprecationWarning

from procedures.posesets import load_pose_set
from rig.config import DaemonConfig, StandFaults, StationConfig, ThermalConfig
from rig.daemon import StationService, create_app
from rig.daemon.fixture import Seen
from rig.devices import ProbeIdentity
from rig.people import account_store
from rig.records import RecordStore
from rig.station import StationBusy, station_lock
from tests.helpers import people_at_floor, poll_until

pytestmark = pytest.mark.long(60)  # wall seconds of a worker: handed out first

with warnings.catch_warnings():
    warnings.simplefilter("ignore", StarletteDeprecationWarning)  # "install httpx2"
    from fastapi.testclient import TestClient

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BASE = "http://127.0.0.1"  # the daemon answers only to the names it is reached by
LOOPBACK = ("127.0.0.1", 50000)  # the client's address: reads on loopback need no token
WAIT_S = 300.0  # wall: the longest anything here may take, far above the work (an EOL is
# ~6 s unloaded, a minute at a load of 15)


def fast_config(tmp_path, stand_timeout_s=5.0, **daemon) -> StationConfig:
    """A quick simulated bench whose deadlines are far above what the stacks take on a
    loaded host: a Modbus reply within 5 s; a probe silent for 10 s (20 heartbeats) has
    left the fixture — a late heartbeat thread must not look like a removal and a second
    insertion (which would start a second, unasked EOL)."""
    c = StationConfig()
    return dataclasses.replace(
        c,
        records_dir=tmp_path,
        stand=dataclasses.replace(c.stand, timeout_s=stand_timeout_s),
        probe=dataclasses.replace(
            c.probe, sample_rate_hz=50,
            can=dataclasses.replace(c.probe.can, heartbeat_timeout_s=10.0),
        ),
        capture=dataclasses.replace(c.capture, samples_per_pose=50, settle_window_samples=10),
        sim=dataclasses.replace(c.sim, time_scale=40.0),
        daemon=DaemonConfig(probe_poll_s=0.1, sse_keepalive_s=0.5, **daemon),
    )


@pytest.fixture
def served(tmp_path):
    service = StationService(fast_config(tmp_path), sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        yield service, client


@pytest.fixture(scope="module")
def idle(tmp_path_factory):
    """One daemon for the tests of requests it refuses (they change nothing)."""
    service = StationService(fast_config(tmp_path_factory.mktemp("idle")), sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        yield service, client


def wait_for(client, predicate, what, timeout_s=WAIT_S):
    """The daemon's status once ``predicate`` holds for it. Looked at 5 times a second: a
    status answered through the TestClient costs both threads CPU, and at 20 a second the
    looks cost more than the run they wait for (a thermal run's 30 s of wall time)."""
    return poll_until(
        lambda: client.get("/api/status").json(), what, accept=predicate, timeout_s=timeout_s,
        every_s=0.2,
    )


def insert_probe(client, serial=None):
    r = client.post("/api/sim/probe", json={"action": "insert", "serial": serial}, headers=AUTH)
    assert r.status_code == 200, r.text
    return wait_for(client, lambda s: s["state"] == "ready", "the probe to be seen")


def sse(response, timeout_s=WAIT_S):
    """(event name, data) from an SSE response; the keep-alives bound each wait."""
    deadline = time.monotonic() + timeout_s
    kind, data = None, []
    for line in response.iter_lines():
        assert time.monotonic() < deadline, "the event stream went on too long"
        if line == "":
            if data:
                yield kind, json.loads("\n".join(data))
            kind, data = None, []
        elif line.startswith("event:"):
            kind = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())


def stand_moving(bench) -> bool:
    return bool(bench.stand.read_input(0x0000, 1)[0] & 0b10)  # STAND_STATUS bit 1


# ---------------------------------------------------------------------- a whole EOL


def test_an_eol_started_through_the_api_streams_to_its_end_and_files_its_record(served):
    _, client = served
    insert_probe(client)
    with client.stream("GET", "/api/events") as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        events = sse(stream)
        kind, first = next(events)
        assert kind == "status" and first["state"] == "ready"
        r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert r.status_code == 202, r.text
        run_id = r.json()["run_id"]
        seen = []
        for kind, data in events:
            seen.append((kind, data))
            if kind == "run_ended":
                break
    runner_events = [(k, d) for k, d in seen if k not in ("status",)]
    assert runner_events[0][0] == "run_started" and runner_events[0][1]["run_id"] == run_id
    assert all(d["run_id"] == run_id for _, d in runner_events)
    steps = [d["data"]["step"] for k, d in runner_events if k == "step_started"]
    assert steps == ["identify", "capture", "fit", "verify", "write"]
    progress = [d["data"] for k, d in runner_events if k == "progress"]
    capture = [p for p in progress if p["step"] == "capture"]
    assert [p["k"] for p in capture] == sorted(p["k"] for p in capture)
    sets = StationConfig().calibration
    n = sum(len(load_pose_set(name, role)) for name, role in (
        (sets.calibration_poses, "calibration"), (sets.validation_poses, "validation")))
    assert capture[-1]["k"] == capture[-1]["n"] == n  # one tour: both roles
    assert all(p["eta_wall_s"] is not None for p in capture[1:])
    ended = runner_events[-1][1]["data"]
    assert ended["status"] == "pass" and ended["summary"]["coefficients_written"] is True
    running = [d for k, d in seen if k == "status" and d["state"] == "running"]
    assert running and running[0]["run"]["run_id"] == run_id

    record = client.get(f"/api/runs/{run_id}").json()
    assert record["status"] == "pass" and record["probe"]["serial"] == "PR-000123"
    assert record["operator"].startswith("API client")
    report = client.get(f"/api/runs/{run_id}/report")
    assert report.status_code == 200 and report.headers["content-type"].startswith("text/html")
    assert run_id in report.text and "script-src" not in report.headers["content-security-policy"]
    listed = client.get("/api/runs", params={"serial": "PR-000123", "verdict": "pass"}).json()
    assert [r["run_id"] for r in listed] == [run_id]
    assert listed[0]["report"] == f"/api/runs/{run_id}/report"

    status = wait_for(client, lambda s: s["run"] is None, "the run to be finished")
    assert status["state"] == "finished"
    assert status["last_result"]["run_id"] == run_id
    assert status["last_result"]["status"] == "pass"
    assert status["probe"] == {**status["probe"], "serial": "PR-000123", "ran": run_id}

    # the probe has a verdict: a second EOL only when the operator says so (the page asks)
    again = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
    assert again.status_code == 409 and "has a verdict already" in again.json()["detail"]
    assert again.json()["run_id"] == run_id and again.json()["status"] == "pass"
    assert client.post("/api/runs", json={"procedure": "write", "parent_run": run_id},
                       headers=AUTH).status_code == 409
    r = client.post("/api/runs", json={"procedure": "eol", "again": True}, headers=AUTH)
    assert r.status_code == 202, r.text
    client.post(f"/api/runs/{r.json()['run_id']}/abort", json={}, headers=AUTH)
    status = wait_for(client, lambda s: s["run"] is None, "the second run to end")
    assert status["last_result"]["status"] == "aborted"


def test_a_thermal_run_started_through_the_api_reaches_a_verdict_and_leaves_the_sleeve_off(
    tmp_path,
):
    c = fast_config(tmp_path)
    config = dataclasses.replace(
        c,
        # hours of chamber time: the virtual clock unpaced, three plateaus, a quick probe
        sim=dataclasses.replace(
            c.sim, time_scale=0.0, probe=dataclasses.replace(c.sim.probe, thermal_tau_s=60.0)
        ),
        thermal=ThermalConfig(
            points_c=(10.0, 40.0, 70.0), validation_points_c=(25.0, 55.0), soak_poll_s=10.0,
            probe_tau_s=60.0, calibration_poses="default", method="plateaus",
        ),
    )
    service = StationService(config, sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        insert_probe(client)
        r = client.post("/api/runs", json={"procedure": "thermal"}, headers=AUTH)
        assert r.status_code == 202, r.text
        run_id = r.json()["run_id"]
        status = wait_for(
            client, lambda s: s["run"] is None, "the thermal run to end", timeout_s=4 * WAIT_S
        )
        assert status["last_result"]["run_id"] == run_id
        assert status["last_result"]["status"] == "pass"
        record = client.get(f"/api/runs/{run_id}").json()
        assert record["procedure"] == "thermal" and record["summary"]["coefficients_written"]
        assert [s["name"] for s in record["steps"]][-3:] == ["fit", "verify", "write"]
        assert record["sleeve_left"]["off"] is True
        sleeve = service.bench.sleeve
        assert not sleeve.running and sleeve.stats.watchdog_trips == 0
        assert len(record["summary"]["thermal"]["temperatures"]) == 5
        # it wrote the probe's calibration: a second one only when the operator says so
        again = client.post("/api/runs", json={"procedure": "thermal"}, headers=AUTH)
        assert again.status_code == 409 and "has a verdict already" in again.json()["detail"]


def test_openapi_describes_the_paths_the_line_relies_on(idle):
    _, client = idle
    doc = client.get("/openapi.json").json()
    for path, method in [
        ("/api/status", "get"), ("/api/runs", "post"), ("/api/runs", "get"),
        ("/api/runs/{run_id}", "get"), ("/api/runs/{run_id}/report", "get"),
        ("/api/runs/{run_id}/abort", "post"), ("/api/events", "get"),
    ]:
        assert method in doc["paths"][path], (path, method)
    assert doc["paths"]["/api/runs"]["post"]["security"]  # the token, documented
    assert "procedure" in doc["components"]["schemas"]["StartRun"]["required"]


# ---------------------------------------------------------------------- abort, busy


def test_abort_mid_run_stops_the_stand_records_the_run_aborted_and_writes_nothing(served, tmp_path):
    service, client = served
    insert_probe(client)
    eeprom = tmp_path / ".sim-probe" / "PR-000123.eeprom"
    with client.stream("GET", "/api/events") as stream:
        events = sse(stream)
        run_id = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH).json()["run_id"]
        for kind, data in events:
            if kind == "progress" and data["data"]["step"] == "capture" and data["data"]["k"] >= 3:
                break
        busy = client.post("/api/runs", json={"procedure": "identify"}, headers=AUTH)
        assert busy.status_code == 409
        assert run_id in busy.json()["detail"] and busy.json()["run_id"] == run_id
        r = client.post(f"/api/runs/{run_id}/abort", headers=AUTH,
                        json={"by": "Cy Tran", "reason": "probe cable loose"})
        assert r.status_code == 202
        assert r.json() == {"run_id": run_id, "status": "aborting", "by": "Cy Tran"}
        ended = next(d for k, d in events if k == "run_ended")
    assert ended["data"]["status"] == "aborted"
    bench = service.bench
    bench.clock.sleep(1.0)  # longer than a stop from full speed takes
    assert not stand_moving(bench)
    rest = bench.stand.true_pose()
    bench.clock.sleep(1.0)
    assert abs(bench.stand.true_pose().inclination_deg - rest.inclination_deg) < 0.01
    record = client.get(f"/api/runs/{run_id}").json()
    assert record["status"] == "aborted" and record["steps"][-1]["status"] == "aborted"
    assert record["abort"]["by"] == "Cy Tran" and record["abort"]["reason"] == "probe cable loose"
    assert not eeprom.exists()  # the probe keeps the calibration it came with
    status = wait_for(client, lambda s: s["run"] is None, "the run to be finished")
    assert status["last_result"]["status"] == "aborted"
    again = client.post(f"/api/runs/{run_id}/abort", json={}, headers=AUTH)
    assert again.status_code == 409 and "not running" in again.json()["detail"]
    unknown = client.post("/api/runs/20200101-000000-abcdef/abort", json={}, headers=AUTH)
    assert unknown.status_code == 404


def test_a_run_that_needs_a_probe_is_refused_while_the_fixture_is_empty(idle):
    _, client = idle
    wait_for(client, lambda s: s["state"] == "waiting-for-probe", "the empty fixture")
    r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
    assert r.status_code == 409 and "no probe in the fixture" in r.json()["detail"]
    assert client.get("/api/runs").json() == []


@pytest.fixture
def quick_to_fail(tmp_path):
    """A daemon whose stand driver gives up quickly on a silent stand."""
    service = StationService(fast_config(tmp_path, stand_timeout_s=0.3), sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        yield service, client


def test_after_a_device_error_the_status_says_why_and_the_next_run_reopens_the_devices(
    quick_to_fail,
):
    service, client = quick_to_fail
    insert_probe(client)
    with client.stream("GET", "/api/events") as stream:
        events = sse(stream)
        client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        for kind, data in events:
            if kind == "progress" and data["data"]["step"] == "capture" and data["data"]["k"] == 2:
                service.bench.stand.faults = StandFaults(no_reply_every=1)
            if kind == "run_ended":
                break
    assert data["data"]["status"] == "error"
    status = wait_for(client, lambda s: s["run"] is None, "the run to be finished")
    assert status["last_result"]["status"] == "error"
    assert "no answer from the stand" in status["last_result"]["reason"]
    service.bench.stand.faults = StandFaults()  # the stand is back
    with client.stream("GET", "/api/events") as stream:
        events = sse(stream)
        r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert r.status_code == 202, r.text
        for kind, data in events:
            if kind == "progress" and data["data"]["step"] == "capture" and data["data"]["k"] >= 1:
                break  # the stand moved a pose: it works again
        client.post(f"/api/runs/{r.json()['run_id']}/abort", json={}, headers=AUTH)
        assert next(d for k, d in events if k == "run_ended")["data"]["status"] == "aborted"
    assert client.get("/api/status").json()["devices"]["stand"]["ok"] is True


# ---------------------------------------------------------------------- auth, validation


@pytest.mark.parametrize(
    "headers",
    [{}, {"Authorization": "Bearer wrong-token-0123456789"}, {"Authorization": f"Basic {TOKEN}"},
     {"Authorization": f"Bearer {TOKEN}x"}],
    ids=["none", "wrong", "not-bearer", "longer"],
)
def test_requests_that_change_anything_need_the_token(idle, headers):
    service, client = idle
    for path, body in [
        ("/api/runs", {"procedure": "eol"}),
        ("/api/runs/20200101-000000-abcdef/abort", {}),
        ("/api/sim/probe", {"action": "insert"}),
    ]:
        r = client.post(path, json=body, headers=headers)
        assert r.status_code == 401, (path, r.text)
        assert r.headers["www-authenticate"] == "Bearer" and "token" in r.json()["detail"]
    status = client.get("/api/status").json()  # reading needs none
    assert status["token_required"] is True and status["run"] is None
    assert not service.bench.probe.present  # the refused insert did nothing


@pytest.mark.parametrize(
    ("body", "hint"),
    [
        ("not json", "JSON"),
        ([], "object"),
        ({}, "procedure: Field required"),
        ({"procedure": "calibrate-everything"}, "unknown procedure 'calibrate-everything'"),
        ({"procedure": "eol", "serial": "../../x"}, "'../../x' is not a probe serial number"),
        ({"procedure": "eol", "serail": "PR-000123"}, "serail: Extra inputs"),
        ({"procedure": "eol", "method": "guess"}, "method"),
        ({"procedure": "fit"}, "works on an earlier run: give parent_run"),
        ({"procedure": "fit", "parent_run": "../../etc"}, "is not of the form YYYYMMDD"),
        ({"procedure": "eol", "parent_run": "20200101-000000-abcdef"}, "does not take"),
        ({"procedure": "verify", "parent_run": "20200101-000000-abcdef", "offline": "yes"},
         "offline"),
        ({"procedure": "eol", "requested_by": "x" * 65}, "requested_by"),
    ],
)
def test_malformed_bodies_get_422_with_a_message(idle, body, hint):
    _, client = idle
    if isinstance(body, str):
        headers = {**AUTH, "Content-Type": "application/json"}
        r = client.post("/api/runs", content=body, headers=headers)
    else:
        r = client.post("/api/runs", json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    assert hint in r.json()["detail"]
    assert client.get("/api/runs").json() == []  # nothing was started


def test_a_parent_run_that_does_not_exist_is_refused_before_anything_runs(idle):
    _, client = idle
    r = client.post("/api/runs", json={"procedure": "fit", "parent_run": "20200101-000000-abcdef"},
                    headers=AUTH)
    assert r.status_code == 422 and "no run 20200101-000000-abcdef" in r.json()["detail"]
    assert client.get("/api/status").json()["run"] is None


@pytest.mark.parametrize(
    ("path", "status", "hint"),
    [
        ("/api/runs/not-a-run", 422, "run id 'not-a-run' is not of the form"),
        ("/api/runs/..%2F..%2Fetc%2Fpasswd", 404, "Not Found"),  # no route takes a '/'
        ("/api/runs/%2E%2E/report", 422, "run id '..' is not of the form"),
        ("/api/runs/20200101-000000-abcdef", 404, "no run 20200101-000000-abcdef"),
        ("/api/runs/20200101-000000-abcdef/report", 404, "no run"),
        ("/api/runs?serial=../x", 422, "'../x' is not a probe serial number"),
        ("/api/runs?verdict=great", 422, "verdict"),
        ("/api/runs?limit=0", 422, "limit"),
    ],
)
def test_bad_run_ids_and_filters_are_refused_with_a_message(idle, path, status, hint):
    _, client = idle
    r = client.get(path)
    assert r.status_code == status, r.text
    assert hint in r.json()["detail"]


def test_the_simulator_refuses_a_second_probe_and_a_bad_serial(served):
    _, client = served
    insert_probe(client, "PR-000456")
    r = client.post("/api/sim/probe", json={"action": "insert"}, headers=AUTH)
    assert r.status_code == 409 and "remove it first" in r.json()["detail"]
    r = client.post("/api/sim/probe", json={"action": "insert", "serial": "PR-1"}, headers=AUTH)
    assert r.status_code == 422
    assert client.get("/api/status").json()["probe"]["serial"] == "PR-000456"


# ---------------------------------------------------------------------- the station


def test_the_station_is_locked_while_the_daemon_serves(tmp_path):
    config = fast_config(tmp_path)
    service = StationService(config, sim=True)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK):
        with (
            pytest.raises(StationBusy, match=r"in use by rig serve \(pid \d+"),
            station_lock(config, "rig eol"),
        ):
            pass
        with pytest.raises(StationBusy):
            StationService(config, sim=True).start()
    with station_lock(config, "rig eol"):  # released on shutdown
        pass


def test_auto_start_runs_the_eol_once_per_insertion(tmp_path):
    service = StationService(fast_config(tmp_path), sim=True, token=TOKEN, auto_start=True)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        wait_for(client, lambda s: s["state"] == "waiting-for-probe", "the empty fixture")
        with client.stream("GET", "/api/events") as stream:
            events = sse(stream)
            client.post("/api/sim/probe", json={"action": "insert"}, headers=AUTH)
            inserted = next(d for k, d in events if k == "probe_inserted")
            assert inserted["serial"] == "PR-000123"
            started = next(d for k, d in events if k == "run_started")
            ended = next(d for k, d in events if k == "run_ended")
        assert ended["data"]["status"] == "pass"
        first = client.get(f"/api/runs/{started['run_id']}").json()
        assert first["options"]["expected_serial"] == "PR-000123"
        assert first["operator"] == "rig serve (auto start)"
        time.sleep(5 * service.config.daemon.probe_poll_s)  # many looks at the same probe
        status = client.get("/api/status").json()
        assert status["state"] == "finished" and status["run"] is None
        assert len(RecordStore(tmp_path).list()) == 1  # not calibrated twice
        client.post("/api/sim/probe", json={"action": "remove"}, headers=AUTH)
        wait_for(client, lambda s: s["state"] == "waiting-for-probe", "the removal")
        with client.stream("GET", "/api/events") as stream:
            events = sse(stream)
            client.post("/api/sim/probe", json={"action": "insert", "serial": "PR-000124"},
                        headers=AUTH)
            second = next(d for k, d in events if k == "run_started")
            client.post(f"/api/runs/{second['run_id']}/abort", json={}, headers=AUTH)
            assert next(d for k, d in events if k == "run_ended")["data"]["status"] == "aborted"
        assert client.get(f"/api/runs/{second['run_id']}").json()["options"][
            "expected_serial"] == "PR-000124"


def test_auto_start_decisions_per_look_at_the_fixture(tmp_path):
    service = StationService(fast_config(tmp_path), auto_start=True)  # not started: no devices

    def look(serial=None, present=True, error=None):
        identity = None if serial is None else ProbeIdentity(
            serial, "INC-3AM", "2.4.1", 0x19A, 1, 2, 3, 10000, 200)
        return service._observe(Seen(present, identity, error), changed=False)

    assert look("PR-000001") is None  # there when the daemon started: it may be done already
    assert "no auto start" in service.status()["probe"]["note"]
    assert look(present=False) is None
    assert look(error="device type 0x1 is not an INC-3AM") is None  # answers, not identified
    assert look("PR-000001") == "PR-000001"  # identified now: a new insertion, not yet run
    service._fixture.handled = True  # (as a run marks it)
    assert look("PR-000001") is None  # the same probe, still there: never twice
    assert look("PR-000002") == "PR-000002"  # another probe took its place
    service.auto_start = False
    assert look(present=False) is None and look("PR-000003") is None  # the operator starts


def test_devices_that_cannot_be_opened_are_reported_and_runs_refused_with_why(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        closed_port = s.getsockname()[1]  # nothing listens there once this is closed
    c = StationConfig()
    config = dataclasses.replace(
        c,
        records_dir=tmp_path,
        stand=dataclasses.replace(c.stand, port=closed_port, timeout_s=0.2),
        probe=dataclasses.replace(
            c.probe, interface="serial",
            serial=dataclasses.replace(c.probe.serial, port=str(tmp_path / "no-such-tty")),
        ),
    )
    service = StationService(config, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        status = client.get("/api/status").json()
        assert status["state"] == "device-error"
        assert "cannot connect to the stand" in status["devices"]["stand"]["error"]
        assert "no-such-tty" in status["devices"]["probe"]["error"]
        r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert r.status_code == 503
        assert "the stand (modbus-tcp 127.0.0.1:" in r.json()["detail"]
        assert "cannot connect" in r.json()["detail"]
        sim = client.post("/api/sim/probe", json={"action": "insert"}, headers=AUTH)
        assert sim.status_code == 404 and "no simulated probe" in sim.json()["detail"]


def test_a_prompt_is_in_the_status_and_answered_through_the_api(tmp_path):
    config = fast_config(tmp_path)
    config = dataclasses.replace(config, operator=dataclasses.replace(
        config.operator, confirm_seated=True))
    service = StationService(config, sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        insert_probe(client)
        run_id = client.post("/api/runs", json={"procedure": "capture"}, headers=AUTH).json()[
            "run_id"]
        status = wait_for(client, lambda s: (s["run"] or {}).get("prompt"), "the question")
        prompt = status["run"]["prompt"]
        assert prompt["key"] == "seat-probe" and prompt["choices"] == ["seated"]
        assert 0 < prompt["left_s"] <= prompt["timeout_s"] == 600.0  # the time left to answer
        assert status["run"]["steps"] == ["identify", "capture"]
        url = f"/api/runs/{run_id}/prompts/{prompt['id']}"
        assert client.post(url, json={"answer": "yes"}).status_code == 401  # token needed
        wrong = client.post(url, json={"answer": "[/x]"}, headers=AUTH)
        assert wrong.status_code == 422 and "'[/x]' is not one of seated" in wrong.json()["detail"]
        assert client.post(f"/api/runs/{run_id}/prompts/7", json={"answer": "seated"},
                           headers=AUTH).status_code == 404
        ok = client.post(url, json={"answer": "seated", "by": "ann"}, headers=AUTH)
        assert ok.status_code == 200 and ok.json()["by"] == "ann"
        done = wait_for(client, lambda s: s["state"] == "finished", "the run to end")
        assert done["last_result"]["status"] == "pass"
        record = client.get(f"/api/runs/{run_id}").json()
        assert record["prompts"][0]["answer"] == "seated" and record["prompts"][0]["by"] == "ann"


def test_trends_as_json_and_as_a_self_contained_page(idle):
    _, client = idle
    empty = client.get("/api/stats").json()
    assert empty["yields"]["units"] == 0 and empty["max_errors"] == []
    page = client.get("/stats?since=2026-01-01&serial_prefix=PR-0")
    assert page.status_code == 200 and "first-pass yield" in page.text
    assert "<script" not in page.text and page.headers["content-security-policy"].startswith(
        "default-src 'none'")
    assert client.get("/api/stats?since=someday").status_code == 422
    assert client.get("/api/stats?serial_prefix=%25x").status_code == 422
    assert client.get("/api/status").json()["limits"]["azimuth_deg"] == 1.5


def test_an_unnamed_start_is_refused_with_require_identity_and_release_goes_through_the_api(
    tmp_path,
):
    c = fast_config(tmp_path)
    config = dataclasses.replace(
        c, operator=dataclasses.replace(c.operator, require_identity=True),
        quality=dataclasses.replace(c.quality, require_release=True),
        people=people_at_floor(),
    )
    accounts = account_store(config)
    accounts.add("alee", "4711", ["operator", "quality"], name="Ann Lee", badge="B-0042")
    accounts.add("raj", "raj-secret", ["quality"], name="Raj Patel")
    accounts.add("eve", "eve-secret", ["operator"], name="Eve Ross")
    service = StationService(config, sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=LOOPBACK) as client:
        insert_probe(client)
        wait_for(client, lambda s: s["state"] == "ready", "the probe to be seen")
        refused = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert refused.status_code == 409 and "sign in first" in refused.json()["detail"]
        assert client.post("/api/operator", json={"name": "Ann"}).status_code == 401
        blank = client.post("/api/operator", json={"name": "  "}, headers=AUTH)
        assert blank.status_code == 422
        # with accounts, a machine names one of them (its id or badge), never a free name
        stranger = client.post("/api/operator", json={"name": "Ann Lee"}, headers=AUTH)
        assert stranger.status_code == 403 and "not an account" in stranger.json()["detail"]
        who = client.post("/api/operator", json={"name": "B-0042"}, headers=AUTH).json()
        assert (who["name"], who["account"]) == ("Ann Lee", "alee") and who["since"]
        status = client.get("/api/status").json()
        assert status["operator"]["name"] == "Ann Lee" and status["operator"]["required"]
        assert status["accounts"] is True and status["tls"] is False
        run_id = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH).json()[
            "run_id"]
        done = wait_for(client, lambda s: s["state"] == "finished", "the run to end")
        assert done["last_result"]["status"] == "pass"
        assert done["last_result"]["release"] == "awaiting"
        record = client.get(f"/api/runs/{run_id}").json()
        assert (record["operator"], record["operator_account"]) == ("Ann Lee", "alee")
        assert record["release"]["state"] == "awaiting"
        assert client.get("/api/runs").json()[0]["release"] == "awaiting"

        url = f"/api/runs/{run_id}/release"
        # a name typed without its credential signs nothing, with the token or without
        bare = client.post(url, json={"by": "raj", "reason": "ok"})
        assert bare.status_code == 401 and "not signed" in bare.json()["detail"]
        machine = client.post(url, json={"by": "raj", "reason": "ok"}, headers=AUTH)
        assert machine.status_code == 401 and "signs nothing" in machine.json()["detail"]
        wrong = client.post(url, json={"by": "raj", "credential": "guess", "reason": "ok"})
        assert wrong.status_code == 401 and "wrong name" in wrong.json()["detail"]
        # the performer cannot release it, under their id or their badge
        for login in ("alee", "B-0042", "ALEE"):
            mine = client.post(url, json={"by": login, "credential": "4711", "reason": "ok"})
            assert mine.status_code == 422 and "a second person" in mine.json()["detail"]
        # an account without the quality role signs no release
        eve = client.post(url, json={"by": "eve", "credential": "eve-secret", "reason": "ok"})
        assert eve.status_code == 422 and "quality role" in eve.json()["detail"]
        ok = client.post(url, json={"by": "raj", "credential": "raj-secret",
                                    "reason": "reviewed"})
        assert ok.status_code == 200 and ok.json()["state"] == "released"
        signature = ok.json()["signature"]
        assert (signature["account"], signature["name"], signature["role"],
                signature["meaning"]) == ("raj", "Raj Patel", "quality", "released")
        assert "credential" not in json.dumps(record) + json.dumps(ok.json()).replace(
            "own credential entered at signing", "")
        assert client.get("/api/status").json()["last_result"]["release"] == "released"
        report = client.get(f"/api/runs/{run_id}/report").text
        assert "Raj Patel" in report and "AWAITING RELEASE" not in report
        again = client.post(url, json={"by": "raj", "credential": "raj-secret",
                                       "reason": "again"})
        assert again.status_code == 422 and "awaits no release" in again.json()["detail"]
        unknown = client.post("/api/runs/20200101-000000-abcdef/release",
                              json={"by": "raj", "credential": "raj-secret", "reason": "x"})
        assert unknown.status_code == 422

        # the same run as CSV, as `rig runs export` writes it
        runs = client.get("/api/export.csv?what=runs")
        assert runs.status_code == 200 and runs.headers["content-type"].startswith("text/csv")
        assert "attachment" in runs.headers["content-disposition"]
        lines = runs.text.splitlines()
        assert lines[0].startswith("run_id,station,serial,started_at [UTC],status")
        assert len(lines) == 2 and run_id in lines[1] and "Raj Patel" in lines[1]
        poses = client.get("/api/export.csv?what=poses&since=2020-01-01").text.splitlines()
        assert len(poses) == 1 + len(record["steps"][-2]["data"]["poses"])
        assert client.get("/api/export.csv?what=all").status_code == 422
        assert client.get("/api/export.csv?since=someday").status_code == 422
        page = client.get("/stats").text
        assert 'href="/api/export.csv?what=poses"' in page

        # the certificate as PDF, printed on demand by the station's Chromium
        pdf = client.get(f"/api/runs/{run_id}/certificate.pdf")
        assert pdf.status_code == 200 and pdf.headers["content-type"] == "application/pdf"
        assert pdf.content.startswith(b"%PDF-")
        assert (service.store.find(run_id) / "certificate.pdf").read_bytes() == pdf.content

        # signed out: nobody is named, so nothing starts
        assert client.post("/api/operator", json={"name": None}, headers=AUTH).json()[
            "name"] is None
        insert = client.post("/api/runs", json={"procedure": "identify"}, headers=AUTH)
        assert insert.status_code == 409
