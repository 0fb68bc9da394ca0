"""The station's own sections: the daemon, the operator, the reference equipment, the
quality department and the central store."""

from __future__ import annotations

import datetime
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from rig.config.schema import bounds
from rig.errors import ConfigError
from rig.hosts import normal_host


def _check_locale(value: str, path: str, where: str) -> None:
    if value and not re.fullmatch(r"[A-Za-z]{2,3}(-[A-Za-z0-9]{2,8})*", value):
        raise ConfigError(where, path, f"expected a language tag (en-GB, de-DE), got {value!r}")


def _check_hosts(value: tuple[str, ...], path: str, where: str) -> None:
    for i, host in enumerate(value):
        if normal_host(host) is None:
            raise ConfigError(
                where, f"{path}[{i}]", f"expected a host name or an IP address, got {host!r}"
            )


@dataclass(frozen=True)
class DaemonConfig:
    """`rig serve` (``[daemon]``)."""

    host: str = "127.0.0.1"
    port: int = field(default=8080, metadata=bounds(0, 65535))
    # bearer token for requests that change anything
    token: str | None = field(default=None, metadata={"secret": lambda value: "********"})
    # the names and addresses clients reach the daemon by, besides loopback and `host`
    # (a Host header naming anything else is refused: DNS rebinding)
    allowed_hosts: tuple[str, ...] = field(default=(), metadata={"check": _check_hosts})
    auto_start: bool = False  # a probe newly seen in the fixture starts the EOL
    probe_poll_s: float = field(default=1.0, metadata=bounds(0.05, 60))  # fixture look, idle
    sse_keepalive_s: float = field(default=15.0, metadata=bounds(0.1, 300))  # event stream
    # event-stream clients at once (over it: 503); each holds a socket for its life
    max_event_clients: int = field(default=64, metadata=bounds(1, 10_000))
    # connections held at once (event streams included); more wait in the kernel's
    # backlog before accept, so they take none of the descriptors the records need
    max_connections: int = field(default=256, metadata=bounds(16, 100_000))
    # file descriptors kept free for the runs' records: a request that would eat into
    # them is refused (503), so no number of clients can make a record unsavable
    reserved_fds: int = field(default=128, metadata=bounds(16, 100_000))
    # reading (status, runs, reports, events, the page) from another machine without the
    # token; off: only loopback reads without it
    public_reads: bool = False
    # how the operator page writes times (BCP 47, e.g. "de-DE"; empty: the browser's), 24 h
    locale: str = field(default="", metadata={"check": _check_locale})
    # the sound the operator page plays when a run ends: "verdict" (a rising chime for a
    # pass, a low double tone for a fail, a long low tone for an error or abort), "beep"
    # (one tone whatever the outcome), "off"
    end_sound: Literal["verdict", "beep", "off"] = "verdict"
    # TLS: rig serve speaks HTTPS itself with this certificate (PEM, its chain after it)
    # and key; relative paths are to the config file. Without them, credentials (a
    # sign-in, a release, the token) are taken from loopback only
    tls_certificate: Path | None = None
    tls_key: Path | None = None


@dataclass(frozen=True)
class OperatorConfig:
    """What the station asks of the person at it (``[operator]``)."""

    confirm_seated: bool = False  # ask "seat the probe and confirm" before the stand moves
    scan_unreadable_serial: bool = True  # a probe whose serial cannot be read: scan the label
    prompt_timeout_s: float = field(default=600.0, metadata=bounds(0, 86400))  # 0: no limit
    # a run starts only with the operator named (the page's badge or name, the API's
    # requested_by); without it the page and the API name "operator page" / the client
    require_identity: bool = False


@dataclass(frozen=True)
class LaboratoryConfig:
    """Who issues the certificates (``[station.laboratory]``, ISO/IEC 17025 §7.8.2.1 a):
    the laboratory's name and address, its accreditation (optional) and the document
    that describes the method (optional: the certificate names rig's own)."""

    name: str = ""
    address: str = ""
    accreditation: str = ""  # e.g. "DAkkS D-K-12345-01-00"
    method_document: str = ""  # e.g. "WI-CAL-017 rev. C"


@dataclass(frozen=True)
class StationInfoConfig:
    """The station's reference equipment, as its calibration certificates name it
    (``[station]``): the stand's asset number and calibration due date, the master
    probe's (``[qualification] master_serial`` and ``certificate``) due date. A date that
    has passed is a warning on the certificate, or with ``on_overdue = "refuse"`` the EOL
    is refused before anything moves."""

    stand_asset: str = ""  # the stand's asset or inventory number
    stand_calibration_due: datetime.date | None = None  # YYYY-MM-DD (a TOML date)
    master_calibration_due: datetime.date | None = None
    on_overdue: Literal["warn", "refuse"] = "warn"
    # the stand's calibration certificate: its number and who issued it (traceability)
    stand_certificate: str = ""
    stand_certificate_issuer: str = ""
    master_certificate_issuer: str = ""  # who calibrated the master probe
    # the thermal sleeve (rig thermal): its asset, calibration certificate and due date
    sleeve_asset: str = ""
    sleeve_certificate: str = ""
    sleeve_certificate_issuer: str = ""
    sleeve_calibration_due: datetime.date | None = None
    laboratory: LaboratoryConfig = field(default_factory=LaboratoryConfig)


@dataclass(frozen=True)
class QualityConfig:
    """What the quality department signs (``[quality]``)."""

    # a passed EOL's certificate is "awaiting release" until a second, named person
    # releases it (`rig runs release`, the operator page)
    require_release: bool = False
    # certificate.pdf beside report.html: "auto" with Chromium when one is found,
    # "off", or the path of a Chromium-compatible browser
    pdf: str = "off"
    # the specification the statement of conformity is made against (the probe's data
    # sheet, a customer's); left out: the station's own [limits]
    specification: str = ""


@dataclass(frozen=True)
class PeopleConfig:
    """The station's accounts and sign-ins (``[people]``)."""

    accounts: Path | None = None  # the accounts file; left out: people.db beside the records
    session_h: float = field(default=12.0, metadata=bounds(0.05, 168))  # a sign-in lasts
    max_failures: int = field(default=5, metadata=bounds(1, 100))  # wrong ones in a row …
    lockout_s: float = field(default=300.0, metadata=bounds(1, 86400))  # … lock for this
    # the cost of each credential's argon2id hash (and of every check of it): argon2-cffi's
    # defaults (RFC 9106's low-memory choice); never below OWASP's minimum for argon2id
    # (19 MiB, 2 passes, 1 lane), the floor these bounds keep
    argon2_memory_kib: int = field(default=65536, metadata=bounds(19456, 4194304))
    argon2_time_cost: int = field(default=3, metadata=bounds(2, 64))
    argon2_parallelism: int = field(default=4, metadata=bounds(1, 64))


def central_url(value: str, path: str, where: str) -> None:
    from rig.records.url import check_url_shape  # libpq checks it whole where it is used

    check_url_shape(value, path, where)


def _mask_url(value: str) -> str:
    from rig.records.url import mask_url

    return mask_url(value)


@dataclass(frozen=True)
class RecordsConfig:
    """The central store the station forwards its records to (``[records]``). The records
    on the station's disk stay the source of truth; PostgreSQL gets a copy when it can."""

    # postgresql://user:password@host:5432/db?sslmode=verify-full&sslrootcert=… (any libpq
    # URL or "key=value" string); RIG_DATABASE_URL, when set, takes its place
    central: str | None = field(
        default=None, metadata={"check": central_url, "secret": _mask_url}
    )
    connect_timeout_s: int = field(default=5, metadata=bounds(2, 120))  # libpq: whole seconds
    statement_timeout_s: float = field(default=15.0, metadata=bounds(0.1, 3600))  # per statement
    sync_interval_s: float = field(default=30.0, metadata=bounds(1, 86400))  # rig serve, retry
    sync_budget_s: float = field(default=300.0, metadata=bounds(1, 86400))  # one sync at most
    batch_runs: int = field(default=50, metadata=bounds(1, 1000))  # runs per transaction
    # a run starts only with this much room for its records (a run takes ~0.2 MB, 7 inodes)
    min_free_mb: float = field(default=50.0, metadata=bounds(0, 1_000_000))
    min_free_inodes: int = field(default=200, metadata=bounds(0, 10**9))
    # where ``central`` came from, for the errors libpq finds in it
    central_from: str = field(default="", metadata={"internal": True})
