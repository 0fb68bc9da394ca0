"""The EOL runs as CSV for a spreadsheet or a statistics package (`rig runs export`,
``/api/export.csv``, the downloads of ``/stats``): one row per run, per validation pose of
each run, or per coefficient of each run; each column's unit in its header ("inc_err
[deg]"). Pure functions of the runs ((run.json, coefficients.json or None) pairs, as
``RecordStore.eol_runs`` and ``central.eol_runs`` give them), so the local records and
the central store export alike. Each row carries the limits and decision rule of its own
run. Text from a record that a spreadsheet would take for a formula (=, +, -, @ first) is
written with a leading apostrophe: data, never a formula.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from calib.quantities import QUANTITIES
from rig.errors import BadInput, quoted

Run = tuple[Mapping[str, Any], Mapping[str, Any] | None]
WHAT = ("runs", "poses", "coefficients")
_FORMULA = ("=", "+", "-", "@", "\t", "\r")



def _verify(record: Mapping[str, Any]) -> Mapping[str, Any]:
    step = next((s for s in reversed(record.get("steps") or []) if s.get("name") == "verify"),
                None)
    data = (step or {}).get("data")
    return data if isinstance(data, Mapping) else {}


def _run_columns(record: Mapping[str, Any]) -> dict[str, Any]:
    """What every row of a run starts with."""
    probe = record.get("probe") or {}
    return {
        "run_id": record.get("run_id"),
        "station": (record.get("station") or {}).get("name"),
        "serial": probe.get("serial"),
        "started_at [UTC]": record.get("started_at"),
        "status": record.get("status"),
    }


def _limits(data: Mapping[str, Any]) -> dict[str, Any]:
    limits = data.get("limits") if isinstance(data.get("limits"), Mapping) else {}
    out = {f"{q.key}_limit [{q.unit}]": limits.get(q.limit_key) for q in QUANTITIES}
    out["decision"] = data.get("decision") or limits.get("decision")
    return out


def run_rows(runs: Iterable[Run]) -> list[dict[str, Any]]:
    """One row per run: who, what, the verdict and why, the largest errors with their
    expanded uncertainty (k = 2) and the limits, as found, the write, the release."""
    rows = []
    for record, _ in runs:
        summary = record.get("summary") or {}
        data = _verify(record)
        max_u = data.get("max_u") if isinstance(data.get("max_u"), Mapping) else {}
        found = data.get("as_found") if isinstance(data.get("as_found"), Mapping) else {}
        crc = summary.get("coefficients_crc")
        release = record.get("release") if isinstance(record.get("release"), Mapping) else {}
        withdrawal = release.get("withdrawal") if isinstance(release.get("withdrawal"),
                                                             Mapping) else {}
        row = {
            **_run_columns(record),
            "ended_at [UTC]": record.get("ended_at"),
            "procedure": record.get("procedure"),
            "operator": record.get("operator"),
            "firmware": (record.get("probe") or {}).get("firmware"),
            "reason": summary.get("reason"),
        }
        for q in QUANTITIES:
            row[f"max_{q.key}_err [{q.unit}]"] = data.get(q.max_key, summary.get(q.max_key))
            row[f"max_{q.key}_u [{q.unit}]"] = max_u.get(q.key)
        row.update(_limits(data))
        row.update({
            "as_found": found.get("verdict") or ("none" if found.get("slot") == 0 else None),
            **{f"as_found_max_{q.key}_err [deg]": found.get(q.max_key) for q in QUANTITIES[:3]},
            "coefficients_written": summary.get("coefficients_written"),
            "coefficients_crc": None if not isinstance(crc, int) else f"0x{crc:08X}",
            "cycle_time [s]": summary.get("cycle_time_s"),
            "release": release.get("state"),
            "released_by": release.get("by"),
            "withdrawn_by": withdrawal.get("name"),
            "withdrawn_at [UTC]": withdrawal.get("at"),
            "withdrawn_reason": withdrawal.get("reason"),
        })
        rows.append(row)
    return rows


def pose_rows(runs: Iterable[Run]) -> list[dict[str, Any]]:
    """One row per validation pose of each verified run: the pose, each error with its
    expanded uncertainty (k = 2), the run's limits and decision, the pose's verdict."""
    rows = []
    for record, _ in runs:
        data = _verify(record)
        poses = data.get("poses")
        if not isinstance(poses, list):
            continue
        head, limits = _run_columns(record), _limits(data)
        for p in poses:
            if not isinstance(p, Mapping):
                continue
            row = {**head, "pose": p.get("pose"),
                   "azimuth [deg]": p.get("azimuth_deg"),
                   "inclination [deg]": p.get("inclination_deg"),
                   "toolface [deg]": p.get("toolface_deg")}
            for q in QUANTITIES:
                row[f"{q.key}_err [{q.unit}]"] = p.get(q.record_key)
                row[f"{q.key}_u [{q.unit}]"] = p.get(f"{q.key}_u")
            row.update(limits)
            row["pass"] = p.get("pass")
            rows.append(row)
    return rows


_AXES = "xyz"


def coefficient_rows(runs: Iterable[Run]) -> list[dict[str, Any]]:
    """One row per coefficient of each run that fitted some: S (row, column) and b (axis)
    of both sensors, with its unit (calibrated = S · (raw − b)), and the reference field."""
    rows = []
    for record, doc in runs:
        if not isinstance(doc, Mapping):
            continue
        head = {**_run_columns(record),
                "written": (record.get("summary") or {}).get("coefficients_written"),
                "method": doc.get("method")}
        normalised = (doc.get("reference") or {}).get("total_field_ut") is None
        for sensor, unit in (("accelerometer", "g"),
                             ("magnetometer", "unit field" if normalised else "uT")):
            cal = doc.get(sensor) if isinstance(doc.get(sensor), Mapping) else {}
            for i, line in enumerate(cal.get("matrix") or []):
                for j, value in enumerate(line):
                    rows.append({**head, "sensor": sensor, "coefficient": f"S_{_AXES[i]}"
                                 f"{_AXES[j]}", "value": value, "unit": f"{unit}/count"})
            for i, value in enumerate(cal.get("bias") or []):
                rows.append({**head, "sensor": sensor, "coefficient": f"b_{_AXES[i]}",
                             "value": value, "unit": "count"})
        ref = doc.get("reference") or {}
        rows.append({**head, "sensor": "reference", "coefficient": "dip",
                     "value": ref.get("dip_deg"), "unit": "deg"})
        rows.append({**head, "sensor": "reference", "coefficient": "total_field",
                     "value": ref.get("total_field_ut"), "unit": "uT"})
    return rows


ROWS: dict[str, Callable[[Iterable[Run]], list[dict[str, Any]]]] = {
    "runs": run_rows, "poses": pose_rows, "coefficients": coefficient_rows,
}


def check_what(value: str, where: str = "--what") -> str:
    if value not in ROWS:
        raise BadInput(f"{where}: {quoted(value)} is not one of {', '.join(WHAT)}")
    return value


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return "" if isinstance(value, float) and not math.isfinite(value) else repr(value)
    text = str(value)
    return "'" + text if text.startswith(_FORMULA) else text


def to_csv(rows: Sequence[Mapping[str, Any]], what: str,
           columns: Sequence[str] | None = None) -> str:
    """The rows as CSV (RFC 4180: comma, double quotes, CRLF), the header first — the
    header of ``what`` (or ``columns``) even when there are no rows."""
    header = list(columns) if columns is not None else list(rows[0]) if rows else _header(what)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\r\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([_cell(row.get(name)) for name in header])
    return out.getvalue()


def _header(what: str) -> list[str]:
    """The columns of ``what``, from a run with one empty pose and no coefficients."""
    empty: Run = ({"steps": [{"name": "verify", "data": {"poses": [{}]}}]}, {})
    if what == "coefficients":
        return [*_run_columns({}), "written", "method", "sensor", "coefficient", "value",
                "unit"]
    return list(ROWS[what]([empty])[0])


def export(runs: Iterable[Run], what: str) -> str:
    return to_csv(ROWS[check_what(what)](list(runs)), what)
