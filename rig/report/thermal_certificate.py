"""A temperature calibration's certificate (`rig thermal`): the item and its condition, the
results and their expanded uncertainty at each validation temperature with the decision
rule, the temperature range the calibration is valid for, the statement of conformity,
the references (the stand, the master probe, the thermal sleeve and the probe's
thermometer) with their traceability, the software and the people."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from rig import reasons
from rig.report.certificate import DECISION_RULES, people_section
from rig.report.issue import conformity, traceability
from rig.report.markup import esc, find_step, hash_code, kv, num, pass_fail, slot_name, table

if TYPE_CHECKING:
    from rig.captures import Captures

ANGLES = (("inc", "max_inc_err_deg", "inclination_deg"),  # in the table's order
          ("az", "max_az_err_deg", "azimuth_deg"),
          ("tf", "max_tf_err_deg", "toolface_deg"))


def valid_range(coefficients: Mapping[str, Any] | None) -> str:
    t = (coefficients or {}).get("temperature") or {}
    if t.get("min_c") is None:
        return "—"
    return (f"probe temperatures {num(t['min_c'], 1)} … {num(t['max_c'], 1)} °C (the range "
            f"calibrated; reference {num(t.get('reference_c'), 1)} °C, polynomials of order "
            f"{esc(t.get('order'))}). Outside it the probe holds its correction at the "
            "nearest end and the results here do not apply; rig calib check refuses rows "
            "outside it")


def thermal_certificate_body(
    record: Mapping[str, Any], coefficients: Mapping[str, Any] | None,
    captures: Captures | None, validation: Captures | None,
) -> str:
    probe = record.get("probe") or {}
    ident = (find_step(record, "identify") or {}).get("data") or {}
    vdata = (find_step(record, "verify") or {}).get("data") or {}
    per = vdata.get("per_temperature") or []
    limits = vdata.get("limits") or {}
    rule = str(limits.get("decision") or "simple")
    written = (record.get("summary") or {}).get("coefficients_written")
    received = ("—" if not ident else
                f"received with calibration slot {esc(slot_name(ident.get('active_slot')))}, "
                f"sequence {esc(ident.get('active_sequence'))}, CRC "
                f"{esc(ident.get('active_crc'))}")
    item = kv([
        ("item", f"inclinometer probe {esc(probe.get('device_name'))}, serial "
                 f"<b>{esc(probe.get('serial'))}</b>"),
        ("firmware", esc(probe.get("firmware"))),
        ("condition as received", received),
        ("method", "temperature calibration in the thermal sleeve: "
                   f"{_captured(record)}, the coefficients as polynomials in the probe's "
                   f"temperature, verified at {len(per)} validation temperatures"),
        ("valid temperature range", valid_range(coefficients)),
        ("as left", "the new layout-2 calibration, written" if written else
                    "unchanged: the calibration it came with (nothing written)"),
    ])
    rows = []
    for r in per:
        cells = [num(r.get("temperature_c"), 1), esc(r.get("poses"))]
        for key, value_key, limit_key in ANGLES:
            limit = limits.get(limit_key)
            cells += [esc(reasons.number(r.get(value_key), "deg", 4)),
                      esc(reasons.number((r.get("max_u") or {}).get(key), "deg", 4)),
                      esc("—" if limit is None else f"±{limit:g}°")]
        rows.append([*cells, pass_fail(r.get("pass"))])
    results = table(["°C", "poses", "INC |error|", "U (k = 2)", "limit", "AZ |error|",
                     "U (k = 2)", "limit", "TF |error|", "U (k = 2)", "limit", ""], rows)
    notes = (f"<p>Decision rule: {esc(DECISION_RULES.get(rule, rule))} ([limits] decision = "
             f"{esc(rule)}), judged pose by pose at each pose's own temperature. U is the "
             "expanded uncertainty with coverage factor k = 2 (about 95 % coverage), from the "
             "probe's noise at each pose and the stand's repeatability.</p>")
    where = "the calibration this run made" if not written else f"probe {probe.get('serial')}"
    return ("<section><h2>Item calibrated</h2>" + item
            + "<h2>Results at each validation temperature</h2>" + results + notes
            + conformity(record, limits, DECISION_RULES.get(rule, rule), where)
            + traceability(record, thermal=True) + _software(record, coefficients)
            + people_section(record) + "</section>")


def _captured(record: Mapping[str, Any]) -> str:
    """How the calibration poses were taken through temperature (a sweep's or plateaus')."""
    thermal = (record.get("summary") or {}).get("thermal") or {}
    if thermal.get("method") == "sweep":
        tours = sum(t.get("role") == "calibration" for t in thermal.get("tours") or [])
        lo, hi = (thermal.get("range_c") or [None, None])[:2]
        return (f"the calibration poses toured {tours} times while the sleeve swept the probe "
                f"over {num(lo, 0)} … {num(hi, 0)} °C, each pose at its own temperature (the "
                "thermometer's lag estimated and undone)")
    plateaus = [c for c in thermal.get("temperatures") or [] if c.get("role") == "calibration"]
    return f"a tour of the calibration poses at each of {len(plateaus)} plateaus"


def _software(record: Mapping[str, Any], coefficients: Mapping[str, Any] | None) -> str:
    station = record.get("station") or {}
    rows = [(name, esc(version)) for name, version in (record.get("versions") or {}).items()]
    rows.append(("station config", f"{esc(station.get('config'))} · SHA-256 "
                                   f"{hash_code(station.get('config_sha256'))}"))
    for role, s in (record.get("pose_sets") or {}).items():
        rows.append((f"{role} poses", f"{esc(s.get('pose_set'))} ({esc(s.get('poses_planned'))}"
                                      f" poses) · {hash_code(s.get('pose_set_sha256'))}"))
    rows.append(("coefficients", esc((coefficients or {}).get("format") or "—")))
    return "<h2>Software and configuration</h2>" + kv(rows)
