"""The station configuration (``station.toml``), validated on load.

Each section is a frozen dataclass; the loader (``rig.config.schema``) checks every key
against the dataclass fields (unknown keys, types, choices and ranges) and every error
names the file, the key path and what was expected. ``StationConfig()`` with no file is
the built-in default: the simulated bench, so ``rig … --sim`` needs no file at all.

The sections live by what they describe: ``devices`` (stand, sleeve, probe),
``procedure`` (capture, limits, field, calibration, qualification, checks, thermal), ``station``
(daemon, operator, reference equipment, quality, central store) and ``sim`` (the
simulated bench). To add a setting, add a field with a default (and
``metadata=bounds(lo, hi)`` for a range) to its section: the loader, the defaults and the
error messages follow.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from rig.config.devices import CanConfig, ProbeConfig, SerialConfig, SleeveConfig, StandConfig
from rig.config.procedure import (
    CalibrationConfig,
    CaptureConfig,
    ChecksConfig,
    FieldConfig,
    LimitsConfig,
    QualificationConfig,
    ThermalConfig,
)
from rig.config.schema import section, to_toml
from rig.config.sim import (
    ProbeFaults,
    SimConfig,
    SimEncoderScale,
    SimProbeConfig,
    SimRecordsConfig,
    SimSleeveConfig,
    SimStandConfig,
    SimStandGeometry,
    SleeveFaults,
    StandFaults,
)
from rig.config.station import (
    DaemonConfig,
    LaboratoryConfig,
    OperatorConfig,
    PeopleConfig,
    QualityConfig,
    RecordsConfig,
    StationInfoConfig,
    central_url,
)
from rig.errors import ConfigError

__all__ = [
    "DATABASE_URL_ENV", "DEFAULT_FILE", "MAX_FILE_BYTES", "CalibrationConfig", "CanConfig",
    "CaptureConfig", "ChecksConfig", "DaemonConfig", "FieldConfig", "LaboratoryConfig",
    "LimitsConfig", "OperatorConfig", "PeopleConfig",
    "ProbeConfig", "ProbeFaults", "QualificationConfig", "QualityConfig", "RecordsConfig",
    "SerialConfig", "SimConfig", "SimEncoderScale", "SimProbeConfig", "SimRecordsConfig",
    "SimSleeveConfig", "SimStandConfig", "SimStandGeometry", "SleeveConfig", "SleeveFaults",
    "StandConfig", "StandFaults", "StationConfig", "StationInfoConfig", "ThermalConfig",
    "default_records_dir", "load", "loads", "section", "to_toml", "with_environment",
]

DEFAULT_FILE = "<built-in simulated bench>"


MAX_FILE_BYTES = 1024 * 1024  # a station config is a few kilobytes


def default_records_dir() -> Path:
    """Where runs are recorded when the station config does not say (``records_dir``): a
    per-user data directory that does not depend on where the command is run —
    ``$XDG_DATA_HOME/rig/runs``, else ``~/.local/share/rig/runs``."""
    base = os.environ.get("XDG_DATA_HOME", "")
    root = Path(base) if os.path.isabs(base) else Path.home() / ".local" / "share"
    return root / "rig" / "runs"


DATABASE_URL_ENV = "RIG_DATABASE_URL"


@dataclass(frozen=True)
class StationConfig:
    name: str = "sim-bench"
    records_dir: Path = field(default_factory=default_records_dir)
    stand: StandConfig = field(default_factory=StandConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    sleeve: SleeveConfig = field(default_factory=SleeveConfig)
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    earth: FieldConfig = field(default_factory=FieldConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    records: RecordsConfig = field(default_factory=RecordsConfig)
    qualification: QualificationConfig = field(default_factory=QualificationConfig)
    checks: ChecksConfig = field(default_factory=ChecksConfig)
    station: StationInfoConfig = field(default_factory=StationInfoConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    people: PeopleConfig = field(default_factory=PeopleConfig)
    thermal: ThermalConfig = field(default_factory=ThermalConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    source: str = field(default=DEFAULT_FILE, metadata={"internal": True})
    # SHA-256 of the file's text: which version of the config a run used (None: built in)
    source_sha256: str | None = field(default=None, metadata={"internal": True})


def load(path: str | Path | None) -> StationConfig:
    """Load and validate ``station.toml``; ``None`` gives the built-in simulated bench.
    ``RIG_DATABASE_URL``, when set, is the central store whatever the file says."""
    if path is None:
        config = StationConfig()
    else:
        path = Path(path)
        where = str(path)
        try:
            with path.open("rb") as f:
                data = f.read(MAX_FILE_BYTES + 1)
        except OSError as exc:
            raise ConfigError(where, "", f"cannot read the file ({exc.strerror})") from exc
        if len(data) > MAX_FILE_BYTES:
            raise ConfigError(
                where, "", f"more than {MAX_FILE_BYTES // 1024} KiB: not a station config"
            )
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(where, "", f"not UTF-8 text (byte {exc.start})") from None
        config = loads(text, where, base_dir=path.parent)
        records = config.records_dir
        if records.exists() and not records.is_dir():
            raise ConfigError(where, "records_dir", f"{records} exists and is not a directory")
    return with_environment(config, os.environ)


def with_environment(config: StationConfig, environ: Mapping[str, str]) -> StationConfig:
    url = environ.get(DATABASE_URL_ENV, "")
    if not url:
        return config
    central_url(url, "records.central", DATABASE_URL_ENV)
    records = dataclasses.replace(config.records, central=url, central_from=DATABASE_URL_ENV)
    return dataclasses.replace(config, records=records)


def loads(text: str, where: str = "station.toml", base_dir: Path | None = None) -> StationConfig:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(where, "", f"not valid TOML: {exc}") from exc
    except RecursionError:
        raise ConfigError(where, "", "not valid TOML: nested too deeply") from None
    config = section(StationConfig, doc, "", where)
    def beside(path: Path | None) -> Path | None:  # a relative path: to the file
        return path if base_dir is None or path is None or path.is_absolute() else base_dir / path

    daemon = config.daemon
    # a station with a [checks] table checks itself, unless the table says otherwise
    table = doc.get("checks")
    checks = dataclasses.replace(
        config.checks, standard_certificate=beside(config.checks.standard_certificate),
        enabled=config.checks.enabled or (isinstance(table, Mapping) and "enabled" not in table),
    )
    digest = hashlib.sha256(text.encode("utf-8")).hexdigest()
    return dataclasses.replace(
        config, records_dir=beside(config.records_dir), source=where, source_sha256=digest,
        checks=checks, qualification=dataclasses.replace(
            config.qualification, certificate=beside(config.qualification.certificate)),
        people=dataclasses.replace(config.people, accounts=beside(config.people.accounts)),
        daemon=dataclasses.replace(daemon, tls_certificate=beside(daemon.tls_certificate),
                                   tls_key=beside(daemon.tls_key)),
    )
