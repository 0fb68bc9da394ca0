"""The run report: one self-contained HTML file a person can open (no scripts, no network):
the verdict, per-pose INC/TF/AZ errors against their limits as plots and a table, the
coefficients, the steps and where the time went. Built from the plain run record only.
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em; max-width: 960px }
table { border-collapse: collapse; margin: .5em 0 1.5em }
td, th { border: 1px solid #ccc; padding: 3px 8px; text-align: right;
         font-variant-numeric: tabular-nums }
th { background: #f3f3f3 }
.verdict { font-size: 2.5em; font-weight: bold; color: #fff; padding: .2em .6em;
           display: inline-block; border-radius: .2em }
.reason { font-size: 1.2em }
svg { max-width: 100%; height: auto }
.fail { color: #b3261e; font-weight: bold }
"""
_COLOURS = {
    "pass": "#1b7f3b", "fail": "#b3261e", "error": "#b3261e", "aborted": "#8a5a00",
    "interrupted": "#8a5a00",
}  # fmt: skip


def _esc(value: Any) -> str:
    return html.escape("" if value is None else str(value))


def _num(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, int | float):
        return f"{value:.{digits}f}"
    return _esc(value)


def error_chart(
    title: str, labels: Sequence[str], errors: Sequence[float | None], limit: float, unit: str
) -> str:
    """A bar chart (inline SVG) of per-pose errors with the ±limit band; None is 'skipped'.

    The scale follows the errors, so small ones stay visible; a limit beyond the scale is
    said in the title (the whole plot then lies inside the band)."""
    width, height, pad_l, pad_b, pad_t = 720, 220, 56, 46, 26
    n = max(len(errors), 1)
    finite = [abs(e) for e in errors if e is not None and math.isfinite(e)]
    worst = max(finite, default=0.0)
    top = max(worst * 1.25, limit * 0.02) if worst * 1.25 < limit else max(limit, worst) * 1.25
    if finite:
        title += f" — max {worst:.4g}{unit}, {100 * worst / limit:.0f} % of the limit"
    plot_w, plot_h = width - pad_l - 10, height - pad_b - pad_t
    mid = pad_t + plot_h / 2

    def y(v: float) -> float:
        return mid - v / top * plot_h / 2

    bar_w = plot_w / n
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" '
        f'role="img" aria-label="{_esc(title)}">',
        f'<text x="{pad_l}" y="16" font-size="13" font-weight="bold">{_esc(title)}</text>',
        f'<rect x="{pad_l}" y="{y(min(limit, top)):.1f}" width="{plot_w}" '
        f'height="{y(-min(limit, top)) - y(min(limit, top)):.1f}" fill="#e6f4ea"/>',
    ]
    lines = ((limit, "4 3"), (-limit, "4 3"), (0.0, "")) if limit <= top else ((0.0, ""),)
    for v, dash in lines:
        parts.append(
            f'<line x1="{pad_l}" x2="{pad_l + plot_w}" y1="{y(v):.1f}" y2="{y(v):.1f}" '
            f'stroke="{"#1b7f3b" if v else "#555"}" stroke-dasharray="{dash}"/>'
        )
    for v in (top, 0.0, -top, *((limit, -limit) if limit <= top else ())):
        parts.append(
            f'<text x="{pad_l - 4}" y="{y(v) + 4:.1f}" font-size="10" text-anchor="end">'
            f"{v:+.3g}</text>"
        )
    parts.append(
        f'<text x="12" y="{mid:.1f}" font-size="10" transform="rotate(-90 12 {mid:.1f})" '
        f'text-anchor="middle">error ({_esc(unit)})</text>'
    )
    for i, (label, e) in enumerate(zip(labels, errors, strict=True)):
        x = pad_l + i * bar_w
        cx = x + bar_w / 2
        if e is None or not math.isfinite(e):
            parts.append(
                f'<text x="{cx:.1f}" y="{mid - 3:.1f}" font-size="9" text-anchor="middle" '
                f'fill="#777">n/a</text>'
            )
        else:
            colour = "#1b7f3b" if abs(e) <= limit else "#b3261e"
            y0, y1 = sorted((y(0.0), y(max(-top, min(top, e)))))
            parts.append(
                f'<rect x="{x + bar_w * 0.15:.1f}" y="{y0:.1f}" width="{bar_w * 0.7:.1f}" '
                f'height="{max(y1 - y0, 0.8):.1f}" fill="{colour}"><title>{_esc(label)}: '
                f"{e:+.4f} {_esc(unit)}</title></rect>"
            )
        parts.append(
            f'<text x="{cx:.1f}" y="{height - pad_b + 12}" font-size="9" text-anchor="end" '
            f'transform="rotate(-45 {cx:.1f} {height - pad_b + 12})">{_esc(label)}</text>'
        )
    parts.append("</svg>")
    return "".join(parts)


def _summary_value(key: str, value: Any) -> str:
    if key.endswith("crc") and isinstance(value, int):
        return f"0x{value:08X}"
    return _num(value, 4) if isinstance(value, float) else _esc(value)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{_esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _matrix(m: Sequence[Sequence[float]]) -> str:
    return "<br>".join(" ".join(f"{v: .6g}" for v in row) for row in m)


def _step(record: Mapping[str, Any], name: str) -> Mapping[str, Any] | None:
    return next((s for s in reversed(record.get("steps", [])) if s["name"] == name), None)


def render(record: Mapping[str, Any], coefficients: Mapping[str, Any] | None = None) -> str:
    status = record.get("status", "running")
    serial = (record.get("probe") or {}).get("serial") or "unidentified"
    summary = record.get("summary") or {}
    colour = _COLOURS.get(status, "#333")
    error = record.get("error") or {}
    reason = f"<p class=reason>{_esc(error.get('message'))}</p>" if error else ""
    out = [
        "<!doctype html><html><head><meta charset=utf-8>",
        f"<title>{_esc(serial)} {_esc(record.get('run_id'))} {status.upper()}</title>",
        f"<style>{_STYLE}</style></head><body>",
        f"<h1>Probe {_esc(serial)} — {_esc(record.get('procedure'))}</h1>",
        f'<div class=verdict style="background:{colour}">{_esc(status.upper())}</div>{reason}',
        _table(
            ["run", "from run", "station", "operator", "started", "ended", "cycle time (s)"],
            [[
                _esc(record.get("run_id")), _esc(record.get("parent_run") or "—"),
                _esc((record.get("station") or {}).get("name")), _esc(record.get("operator")),
                _esc(record.get("started_at")), _esc(record.get("ended_at")),
                _num(summary.get("cycle_time_s"), 1),
            ]],
        ),
    ]
    verify = _step(record, "verify")
    poses = (verify or {}).get("data", {}).get("poses")
    # a verify step that ended before its check (an error mid-capture) has no per-pose list
    if isinstance(poses, list) and poses and all(isinstance(p, Mapping) for p in poses):
        out.append(_verification(verify["data"]))
    if summary:
        rows = [[_esc(k), _summary_value(k, v)] for k, v in summary.items()]
        out += ["<h2>Summary</h2>", _table(["", "value"], rows)]
    timing = record.get("timing_s") or {}
    if timing:
        total = sum(timing.values()) or 1.0
        rows = [[_esc(k), _num(v, 1), f"{100 * v / total:.0f} %"] for k, v in timing.items()]
        out += ["<h2>Where the stand time went</h2>", _table(["", "s", "share"], rows)]
    if coefficients:
        out.append(_coefficients(coefficients))
    steps = [
        [
            _esc(s["name"]), _esc(s["status"]), _num(s.get("duration_s"), 1),
            _esc((s.get("error") or {}).get("message", "")),
        ]
        for s in record.get("steps", [])
    ]
    out += ["<h2>Steps</h2>", _table(["step", "status", "duration (s)", "error"], steps)]
    versions = ", ".join(f"{k} {v}" for k, v in (record.get("versions") or {}).items())
    out += [f"<p><small>{_esc(versions)}</small></p>", "</body></html>"]
    return "\n".join(out)


def _verification(data: Mapping[str, Any]) -> str:
    poses = data["poses"]
    limits = data.get("limits", {})
    labels = [str(p["pose"]) for p in poses]
    parts = ["<h2>Verification</h2>"]
    for key, name, limit_key in (
        ("inc_err_deg", "Inclination error", "inclination_deg"),
        ("az_err_deg", "Azimuth error", "azimuth_deg"),
        ("tf_err_deg", "Toolface error", "toolface_deg"),
    ):
        limit = limits.get(limit_key)
        if limit is not None:
            parts.append(error_chart(
                f"{name} (limit ±{limit}°)", labels, [p.get(key) for p in poses], limit, "°"
            ))

    def cell(p: Mapping[str, Any], key: str, limit_key: str) -> str:
        value, limit = p.get(key), limits.get(limit_key)
        bad = value is not None and limit is not None and abs(value) > limit
        return f'<span class="{"fail" if bad else ""}">{_num(value, 4)}</span>'

    rows = [
        [
            _esc(p["pose"]), _num(p.get("azimuth_deg"), 2), _num(p.get("inclination_deg"), 2),
            _num(p.get("toolface_deg"), 2), cell(p, "inc_err_deg", "inclination_deg"),
            cell(p, "tf_err_deg", "toolface_deg"), cell(p, "az_err_deg", "azimuth_deg"),
        ]
        for p in poses
    ]
    parts.append(_table(["pose", "AZ", "INC", "TF", "INC err", "TF err", "AZ err"], rows))
    return "".join(parts)


def _coefficients(doc: Mapping[str, Any]) -> str:
    rows = []
    for sensor in ("accelerometer", "magnetometer"):
        s = doc.get(sensor) or {}
        rows.append([
            _esc(sensor),
            _matrix(s.get("matrix", [])),
            _esc(" ".join(f"{v:.3f}" for v in s.get("bias", []))),
            _esc(s.get("unit")),
        ])
    ref = doc.get("reference") or {}
    return (
        "<h2>Coefficients</h2>"
        + _table(["sensor", "matrix S", "bias b (counts)", "unit"], rows)
        + f"<p>calibrated = S · (raw − b); method {_esc(doc.get('method'))}; reference dip "
        f"{_num(ref.get('dip_deg'), 2)}°, total field {_num(ref.get('total_field_ut'), 2)} µT</p>"
    )


def write_report(ctx: Any) -> None:
    """The runner's ``finalize`` hook: render the record into the run's report.html."""
    coefficients = None
    path = ctx.files.path("coefficients.json")
    if path.exists():
        coefficients = json.loads(path.read_text(encoding="utf-8"))
    ctx.files.record["report"] = "report.html"
    ctx.files.write("report.html", render(ctx.files.record, coefficients))
