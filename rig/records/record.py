"""Reading a run record (``run.json``) that may be damaged, truncated, hand-edited or hostile.

Every reader of a stored record — the index, `rig runs show`, the daemon, the central sync —
goes through ``read_run``: a record is either returned whole, with the fields its readers
rely on of the expected types, or refused with a ``BadRecord`` naming the file and what is
wrong. One bad record never stops the others from being read.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rig.devices import validate_serial
from rig.errors import BadInput
from rig.files import RUN_FORMAT, RUN_ID_PATTERN, UNIDENTIFIED

RUN_STATUSES = ("running", "pass", "fail", "error", "aborted", "interrupted")
MAX_RUN_JSON_BYTES = 16 * 1024 * 1024  # a real one is ~20 kB; raw samples live in CSV files
MAX_DEPTH = 32  # a real one nests 6 deep
# the summary keys the index and the central store hold as numbers
NUMERIC_SUMMARY = ("max_inc_err_deg", "max_tf_err_deg", "max_az_err_deg", "cycle_time_s")


class BadRecord(BadInput):
    """A run.json that cannot be used; the message names the file and the reason."""

    damaged = True  # its content is wrong (not a passing read error)


class UnreadableRecord(BadRecord):
    """A run.json that could not be read now (a read error, no descriptors left): not
    damage, it is read again next time."""

    damaged = False


def read_run(path: Path, *, run_dir: Path | None = None) -> dict[str, Any]:
    """Read and check ``path``; with ``run_dir``, its run id and probe serial must also
    match the directory it lies in (``<serial>/<run id>/``)."""
    try:
        size = path.stat().st_size
        if size > MAX_RUN_JSON_BYTES:
            raise BadRecord(
                f"{path}: {size} bytes, more than a run record can be "
                f"({MAX_RUN_JSON_BYTES // (1024 * 1024)} MiB)"
            )
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise UnreadableRecord(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise BadRecord(f"{path}: not UTF-8 text (byte {exc.start})") from None
    return parse_run(text, path, run_dir=run_dir)


def parse_run(text: str, where: Path | str, *, run_dir: Path | None = None) -> dict[str, Any]:
    try:
        doc = json.loads(text)
    except RecursionError:
        raise BadRecord(f"{where}: nested too deeply to be a run record") from None
    except ValueError as exc:  # JSONDecodeError, or an integer of thousands of digits
        raise BadRecord(f"{where}: not valid JSON ({exc})") from None
    try:
        check_run(doc)
    except _Wrong as exc:
        raise BadRecord(f"{where}: {exc}") from None
    if run_dir is not None:
        if doc["run_id"] != run_dir.name:
            raise BadRecord(f"{where}: holds run {doc['run_id']}, its directory is {run_dir.name}")
        serial = (doc.get("probe") or {}).get("serial")
        if run_dir.parent.name != (serial or UNIDENTIFIED):
            raise BadRecord(
                f"{where}: a record of probe {serial or 'unidentified'} filed under "
                f"{run_dir.parent.name}/"
            )
    return doc


class _Wrong(Exception):
    pass


def check_record(doc: Any, where: str) -> dict[str, Any]:
    """``doc`` if it is a run record readers can rely on, else ``BadRecord``."""
    try:
        check_run(doc)
    except _Wrong as exc:
        raise BadRecord(f"{where}: {exc}") from None
    return doc


def check_run(doc: Any) -> None:
    """Check the fields readers rely on; raises ``_Wrong`` saying which one and why."""
    _check_depth(doc)
    if not isinstance(doc, dict):
        raise _Wrong(f"expected a JSON object, got {type(doc).__name__}")
    if doc.get("format") != RUN_FORMAT:
        raise _Wrong(f"format {_show(doc.get('format'))}, expected {RUN_FORMAT!r}")
    run_id = _get(doc, "run_id", str)
    if not RUN_ID_PATTERN.fullmatch(run_id):
        raise _Wrong(f"run_id {_show(run_id)} is not of the form YYYYMMDD-HHMMSS-xxxxxx")
    sequence = doc.get("sequence")
    if sequence is not None and not (_is_int(sequence) and sequence >= 0):
        raise _Wrong(f"sequence is {_show(sequence)}, expected a run number or null")
    _get(doc, "procedure", str)
    if _get(doc, "status", str) not in RUN_STATUSES:
        raise _Wrong(f"status {_show(doc['status'])}, expected one of {', '.join(RUN_STATUSES)}")
    _get(doc, "started_at", str)  # ISO 8601 from the runner; the central store insists
    _get(doc, "ended_at", str, optional=True)
    parent = _get(doc, "parent_run", str, optional=True)
    if parent is not None and not RUN_ID_PATTERN.fullmatch(parent):
        raise _Wrong(f"parent_run {_show(parent)} is not a run id")
    probe = _get(doc, "probe", dict, optional=True) or {}
    serial = _get(probe, "serial", str, optional=True, key="probe.serial")
    if serial is not None:
        try:
            validate_serial(serial, "probe.serial")
        except BadInput as exc:
            raise _Wrong(str(exc)) from None
    station = _get(doc, "station", dict, optional=True) or {}
    _get(station, "name", str, optional=True, key="station.name")
    summary = _get(doc, "summary", dict, optional=True) or {}
    for name in NUMERIC_SUMMARY:
        value = summary.get(name)
        if value is not None and not _is_number(value):
            raise _Wrong(f"summary.{name} is {_show(value)}, expected a finite number or null")
    crc = summary.get("coefficients_crc")
    if crc is not None and not (_is_int(crc) and 0 <= crc < 2**32):
        raise _Wrong(f"summary.coefficients_crc is {_show(crc)}, expected a 32-bit CRC")
    error = _get(doc, "error", dict, optional=True)
    if error is not None:
        _get(error, "message", str, optional=True, key="error.message")
    for i, step in enumerate(_get(doc, "steps", list)):
        where = f"steps[{i}]"
        if not isinstance(step, dict):
            raise _Wrong(f"{where} is {_show(step)}, expected an object")
        _get(step, "name", str, key=f"{where}.name")
        _get(step, "status", str, key=f"{where}.status")
        if not isinstance(step.get("data", {}), dict):
            raise _Wrong(f"{where}.data is not an object")
        for j, m in enumerate(_get(step, "measurements", list, optional=True, key=where) or []):
            _check_measurement(m, f"{where}.measurements[{j}]")


def _check_measurement(m: Any, where: str) -> None:
    if not isinstance(m, dict):
        raise _Wrong(f"{where} is {_show(m)}, expected an object")
    _get(m, "name", str, key=f"{where}.name")
    _get(m, "outcome", str, key=f"{where}.outcome")
    _get(m, "unit", str, optional=True, key=f"{where}.unit")
    for bound in ("low", "high"):
        value = m.get(bound)
        if value is not None and not _is_number(value):
            raise _Wrong(f"{where}.{bound} is {_show(value)}, expected a number or null")
    value = m.get("value")
    if value is not None and not isinstance(value, str | bool) and not _is_real(value):
        raise _Wrong(f"{where}.value is {_show(value)}, expected a number, text or null")


def _get(
    doc: Mapping[str, Any], name: str, kind: type, *, optional: bool = False, key: str = ""
) -> Any:
    value = doc.get(name)
    if value is None and optional:
        return None
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        what = "missing" if name not in doc else f"{_show(value)}"
        expected = {str: "text", dict: "an object", list: "a list"}.get(kind, kind.__name__)
        raise _Wrong(f"{key or name} is {what}, expected {expected}" + (" or null" * optional))
    return value


def _check_depth(doc: Any) -> None:
    stack = [(doc, 1)] if isinstance(doc, dict | list) else []
    while stack:
        value, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise _Wrong(f"nested more than {MAX_DEPTH} levels deep")
        children = value.values() if isinstance(value, dict) else value
        stack.extend((v, depth + 1) for v in children if isinstance(v, dict | list))


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_real(value: Any) -> bool:
    return _is_int(value) or isinstance(value, float)


def _is_number(value: Any) -> bool:
    return _is_int(value) or (isinstance(value, float) and math.isfinite(value))


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "…"
