"""The daemon and the station's qualification: the status says what it allows, an EOL on a
stale one is refused with the reason, a qualification runs through the API (the operator
turns the probe when the page asks) and then qualifies the station."""

import dataclasses
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rig.daemon import StationService, create_app
from rig.records import qualification as station
from rig.sim.probe import SIM_MASTER_SERIAL, certificate
from rig.sim.world import EarthField
from tests.helpers import poll_until
from tests.rig.test_daemon import (
    AUTH,
    BASE,
    TOKEN,
    WAIT_S,
    TestClient,
    fast_config,
    insert_probe,
    wait_for,
)

pytestmark = pytest.mark.long(15)  # wall seconds of a worker: handed out first


def _metric(text, name):
    line = next(x for x in text.splitlines() if x.startswith(name + " "))
    return float(line.split()[1])


def _wait_long(client, predicate, what):
    """``wait_for`` read every 0.25 s, for what takes seconds of wall time (a qualification's
    half or all of it, the daemon seeing the fixture empty): each /api/status costs about
    7 ms of CPU, and at every 0.05 s these polls were a third of this test's."""
    return poll_until(lambda: client.get("/api/status").json(), what, accept=predicate,
                      timeout_s=WAIT_S, every_s=0.25)


def _config(tmp_path):
    c = fast_config(tmp_path)
    cert = tmp_path / "master.json"
    cert.write_text(certificate(SIM_MASTER_SERIAL, EarthField()).to_json())
    return dataclasses.replace(
        c, name="EOL-D",
        qualification=dataclasses.replace(
            c.qualification, master_serial=SIM_MASTER_SERIAL, certificate=cert,
            samples_per_pose=20, revisits=2,
            max_repeatability_mdeg=100.0,  # not measurable at 20 samples: the flow is tested
        ),
        sim=dataclasses.replace(c.sim, stand=dataclasses.replace(
            c.sim.stand, mount_tilt_y_deg=0.2)),
    )


def test_a_stale_station_refuses_the_eol_then_qualifies_through_the_api(tmp_path):
    config = _config(tmp_path)
    old = datetime.now(UTC) - timedelta(hours=30)
    station.save(tmp_path, {
        "format": station.FORMAT, "run_id": f"{old:%Y%m%d-%H%M%S}-0abcde", "station": "EOL-D",
        "qualified_at": old.isoformat(), "verdict": "pass", "master": {"serial": "PR-000900"},
        "seat": {"tilt_deg": [0.0, 0.0], "tilt_se_deg": [0.001, 0.001]},
    })
    service = StationService(config, sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=("127.0.0.1", 50000)) as client:
        status = insert_probe(client)
        q = status["qualification"]
        assert q["state"] == "stale" and q["required"] and "30.0 h old" in q["reason"]
        metrics = client.get("/metrics").text
        assert _metric(metrics, "rig_qualification_valid") == 0.0
        assert 29.9 < _metric(metrics, "rig_qualification_age_hours") < 30.5
        r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert r.status_code == 202, r.text
        refused = r.json()["run_id"]
        done = wait_for(client, lambda s: (s["last_result"] or {}).get("run_id") == refused,
                        "the refused EOL")
        assert done["state"] == "ready"  # the probe was not touched: Start stays offered
        assert done["last_result"]["status"] == "error"
        assert "h old" in done["last_result"]["reason"]
        assert client.get(f"/api/runs/{r.json()['run_id']}").json()["steps"] == []

        # the operator puts the master probe in and qualifies the station from the page
        client.post("/api/sim/probe", json={"action": "remove"}, headers=AUTH)
        _wait_long(client, lambda s: s["state"] == "waiting-for-probe", "the empty fixture")
        insert_probe(client, SIM_MASTER_SERIAL)
        r = client.post("/api/runs", json={"procedure": "qualify"}, headers=AUTH)
        assert r.status_code == 202, r.text
        run_id = r.json()["run_id"]
        asking = _wait_long(client, lambda s: (s.get("run") or {}).get("prompt"), "the prompt")
        prompt = asking["run"]["prompt"]
        assert prompt["key"] == "turn-probe-180" and asking["run"]["step"] == "turn"
        assert asking["run"]["steps"] == ["identify", "capture", "turn", "capture-turned",
                                          "qualify"]
        r = client.post(f"/api/runs/{run_id}/prompts/{prompt['id']}",
                        json={"answer": "turned", "by": "test"}, headers=AUTH)
        assert r.status_code == 200, r.text
        done = _wait_long(client, lambda s: (s["last_result"] or {}).get("run_id") == run_id,
                          "the qualification")
        assert done["last_result"]["status"] == "pass", done["last_result"]
        assert done["qualification"]["state"] == "valid"
        assert _metric(client.get("/metrics").text, "rig_qualification_valid") == 1.0
        assert done["qualification"]["run_id"] == run_id
        tilt = done["qualification"]["applied"]["seat_tilt_deg"]
        assert abs(tilt[0] - 0.2) < 0.02 and abs(tilt[1]) < 0.02
        # the next probe sits in the seat as the seat holds it, not turned like the master
        assert service.bench.actions_done == ["turn-probe-180"]
        client.post("/api/sim/probe", json={"action": "remove"}, headers=AUTH)
        _wait_long(client, lambda s: s["state"] == "waiting-for-probe", "the empty fixture")
        insert_probe(client)
        seat = Rotation.from_rotvec(np.radians([0.0, 0.2, 0.0])).as_matrix()
        np.testing.assert_allclose(service.bench.stand.mount_rotation(), seat, atol=1e-15)
