"""The daemon and the station's intermediate checks: after `rig serve` starts a check is
due and the EOL is refused, a check with the check standard runs through the API and lets
EOLs run again; the recall list is at /api/suspects."""

import dataclasses
from datetime import UTC, datetime, timedelta

from rig.config import ChecksConfig
from rig.daemon import StationService, create_app
from rig.records import qualification as station
from rig.sim.probe import SIM_MASTER_SERIAL, certificate
from rig.sim.world import EarthField
from tests.rig.test_daemon import AUTH, BASE, TOKEN, TestClient, fast_config, insert_probe, wait_for

ZERO_SE = {"field_nt": [0.0, 0.0, 0.0], "field_se_nt": [1.0, 1.0, 1.0],
           "tilt_deg": [0.0, 0.0], "tilt_se_deg": [0.001, 0.001], "toolface_zero_deg": 0.0,
           "toolface_zero_se_deg": 0.002}


def _qualified(config):
    """A passing qualification of the clean simulated stand, as its document says it."""
    at = datetime.now(UTC) - timedelta(hours=1)
    station.save(config.records_dir, {
        "format": station.FORMAT, "run_id": f"{at:%Y%m%d-%H%M%S}-0abcde",
        "station": config.name, "qualified_at": at.isoformat(), "verdict": "pass",
        "master": {"serial": SIM_MASTER_SERIAL}, "seat": ZERO_SE,
        "stand": {"azimuth_zero_deg": 0.0, "azimuth_zero_se_deg": 0.005,
                  "inclination_zero_deg": 0.0, "inclination_zero_se_deg": 0.001,
                  "geometry": {}, "geometry_covariance": [[1e-12 if i == j else 0.0
                                                           for j in range(5)] for i in range(5)]},
    })


def _config(tmp_path):
    c = fast_config(tmp_path)
    cert = tmp_path / "master.json"
    cert.write_text(certificate(SIM_MASTER_SERIAL, EarthField()).to_json())
    return dataclasses.replace(
        c, name="EOL-K",
        qualification=dataclasses.replace(c.qualification, master_serial=SIM_MASTER_SERIAL,
                                          certificate=cert),
        checks=ChecksConfig(enabled=True, samples_per_pose=20),
    )


def test_a_check_is_due_after_the_daemon_starts_and_runs_through_the_api(tmp_path):
    config = _config(tmp_path)
    _qualified(config)
    service = StationService(config, sim=True, token=TOKEN)
    with TestClient(create_app(service), base_url=BASE, client=("127.0.0.1", 50000)) as client:
        status = insert_probe(client)
        checks = status["checks"]
        assert checks["state"] == "due" and checks["refused"] and checks["enabled"]
        assert "rig serve started" in checks["reason"] and checks["standard"] == "PR-000900"
        r = client.post("/api/runs", json={"procedure": "eol"}, headers=AUTH)
        assert r.status_code == 202, r.text
        refused = r.json()["run_id"]
        done = wait_for(client, lambda s: (s["last_result"] or {}).get("run_id") == refused,
                        "the refused EOL")
        assert done["last_result"]["status"] == "error"
        assert "a check is due" in done["last_result"]["reason"]

        client.post("/api/sim/probe", json={"action": "remove"}, headers=AUTH)
        wait_for(client, lambda s: s["state"] == "waiting-for-probe", "the empty fixture")
        insert_probe(client, SIM_MASTER_SERIAL)
        r = client.post("/api/runs", json={"procedure": "check"}, headers=AUTH)
        assert r.status_code == 202, r.text
        run_id = r.json()["run_id"]
        done = wait_for(client, lambda s: (s["last_result"] or {}).get("run_id") == run_id,
                        "the check")
        assert done["last_result"]["status"] == "pass", done["last_result"]
        assert done["checks"]["state"] == "ok" and not done["checks"]["refused"]
        assert done["checks"]["since"] == {"run_id": run_id, "what": "check",
                                           "at": done["checks"]["last"]["checked_at"]}
        assert done["checks"]["runs_left"] == config.checks.every_runs
        assert client.get("/api/suspects").json() == []
        names = [p["name"] for p in client.get("/api/procedures").json()]
        assert "check" in names
