"""The central store over TLS, as a line's server demands it: libpq's TLS options in the
`[records] central` URL pass through to a real PostgreSQL that refuses connections
without TLS (on 127.0.0.1), and a server whose certificate the station cannot verify is a
clear error that loses nothing."""

import psycopg
import pytest

from rig.config import RecordsConfig, StationConfig
from rig.records import RecordStore, central
from rig.records.central import Settings
from rig.records.pgcluster import Cluster
from rig.records.sync import sync
from rig.records.synthetic import make_runs
from tests.certificates import certificate_authority, server_certificate


@pytest.fixture(scope="module")
def tls_cluster(tmp_path_factory):
    directory = tmp_path_factory.mktemp("tls")
    ca_file, ca = certificate_authority(directory, "line-ca")
    other_ca, _ = certificate_authority(directory, "someone-else")
    with Cluster(tls=server_certificate(directory, ca)) as cluster:
        cluster.create_database("line")
        yield cluster, ca_file, other_ca


def station(tmp_path, url):
    return StationConfig(name="EOL-1", records_dir=tmp_path / "EOL-1",
                         records=RecordsConfig(central=url))


def test_runs_are_pushed_over_verified_tls_and_plain_tcp_is_refused(tmp_path, tls_cluster):
    cluster, ca_file, _ = tls_cluster
    url = cluster.tcp_url("line", sslmode="verify-full", sslrootcert=str(ca_file))
    config = station(tmp_path, url)
    settings = Settings.of(config)
    with central.connect(settings) as conn:
        central.migrate(conn, settings.shown, "test")
    store = RecordStore.of(config)
    ids = make_runs(store, 3, station="EOL-1")

    result = sync(config)

    assert (result.error, result.inserted, result.backlog) == (None, 3, 0)
    with psycopg.connect(url) as conn:
        (ssl_on,) = conn.execute(
            "SELECT ssl FROM pg_stat_ssl WHERE pid = pg_backend_pid()").fetchone()
        pushed = {r for (r,) in conn.execute("SELECT run_id FROM runs")}
    assert ssl_on and pushed == set(ids)
    # the same server without TLS: refused by the server, never silently in the clear
    refused = r"pg_hba.conf rejects connection.*no encryption"
    with pytest.raises(psycopg.OperationalError, match=refused):
        psycopg.connect(cluster.tcp_url("line", sslmode="disable"), connect_timeout=5)


def test_a_server_the_station_cannot_verify_is_a_clear_error_and_the_backlog_waits(
    tmp_path, tls_cluster
):
    cluster, _, other_ca = tls_cluster
    url = cluster.tcp_url("line", sslmode="verify-full", sslrootcert=str(other_ca))
    config = station(tmp_path, url.replace("rig_admin@", "rig_admin:s3cret-pw@"))
    store = RecordStore.of(config)
    make_runs(store, 2, station="EOL-1", seed=5)

    result = sync(config)

    assert result.inserted == 0 and result.backlog == 2  # nothing lost: it waits
    assert result.error is not None and "certificate verify failed" in result.error
    assert "s3cret-pw" not in result.error
