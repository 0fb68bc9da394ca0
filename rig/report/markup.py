"""The report's HTML primitives: the style sheet, escaping, numbers, tables, key-value
lists, the printed page's boxes, and the small texts several sections share (a slot, a
pose set, a digest, the qualification an EOL ran on). Text from a record is data: every
value passes through ``esc``."""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from typing import Any

STYLE = """
:root { --pass: #1b7f3b; --fail: #b3261e; --aborted: #8a5a00; --ink: #1d1f21; }
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--ink);
       margin: 2em auto; max-width: 980px; padding: 0 1em; font-size: 14px; line-height: 1.35 }
h1 { font-size: 1.6em; margin: 0 0 .4em } h2 { font-size: 1.2em; margin: 1.4em 0 .4em;
     border-bottom: 2px solid #ddd; padding-bottom: .15em }
table { border-collapse: collapse; margin: .3em 0 1em; font-size: .92em }
td, th { border: 1px solid #ccc; padding: 2px 7px; text-align: right;
         font-variant-numeric: tabular-nums; vertical-align: top }
th { background: #f3f3f3 } td.l, th.l { text-align: left }
table.kv td:first-child { text-align: left; color: #444; background: #fafafa }
table.kv td { text-align: left }
.head { display: flex; gap: 1.2em; align-items: center; flex-wrap: wrap }
.verdict { font-size: 2.4em; font-weight: 800; color: #fff; padding: .1em .5em;
           border-radius: .2em }
.v-pass { background: var(--pass) } .v-fail, .v-error { background: var(--fail) }
.v-aborted, .v-interrupted, .v-running, .v-too-uncertain { background: var(--aborted) }
.reason { font-size: 1.25em; font-weight: 600 } .todo { font-size: 1.05em }
.fail { color: var(--fail); font-weight: 700 } .pass { color: var(--pass) }
.muted { color: #666 } .cols { display: grid; grid-template-columns: 1fr 1fr; gap: 0 1.5em }
svg.chart { width: 100%; height: auto; display: block; margin: .2em 0 .8em }
svg.chart, table.kv, tr { break-inside: avoid }
code.hash { font-size: .85em; word-break: break-all }
.cert { border: 2px solid var(--ink); padding: .4em .8em; margin: 0 0 1em }
.cert h1 { margin: 0 } .cert .no { font-size: 1.1em; font-weight: 700 }
.warn { color: var(--aborted); font-weight: 700 }
@page { size: A4; margin: 16mm 11mm 16mm }
@media print {
  body { margin: 0; max-width: none; padding: 0; font-size: 10.5px }
  h2 { break-after: avoid }
  th, .verdict, table.kv td:first-child {
    print-color-adjust: exact; -webkit-print-color-adjust: exact }
  svg.chart { max-height: 62mm }
  .cols { grid-template-columns: 1fr 1fr }
}
"""


def esc(value: Any) -> str:
    return html.escape("—" if value is None else str(value))


def num(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | float):
        return f"{value:.{digits}f}"
    return esc(value)


def table(
    header: Sequence[str] | None, rows: Sequence[Sequence[str]], cls: str = "",
    text_columns: int = 1,
) -> str:
    """A table: its first ``text_columns`` columns (negative: the first and the last
    ones) are text, aligned left; the others are numbers."""

    def align(i: int, n: int) -> str:
        text = i < text_columns if text_columns >= 0 else i == 0 or i >= n + text_columns
        return "l" if text else ""

    n = len(header) if header else max((len(r) for r in rows), default=0)
    head = "" if header is None else "<thead><tr>" + "".join(
        f'<th class="{align(i, n)}">{esc(h)}</th>' for i, h in enumerate(header)
    ) + "</tr></thead>"
    body = "".join(
        "<tr>" + "".join(f'<td class="{align(i, n)}">{c}</td>' for i, c in enumerate(r))
        + "</tr>"
        for r in rows
    )
    return f'<table class="{cls}">{head}<tbody>{body}</tbody></table>'


def kv(rows: Sequence[tuple[str, str]]) -> str:
    body = "".join(f"<tr><td>{esc(k)}</td><td>{v}</td></tr>" for k, v in rows)
    return f'<table class="kv"><tbody>{body}</tbody></table>'


def find_step(record: Mapping[str, Any], name: str) -> Mapping[str, Any] | None:
    return next((s for s in reversed(record.get("steps", [])) if s["name"] == name), None)


def hash_code(digest: str | None) -> str:
    """A digest in full (a certificate names exactly what it used), breaking anywhere."""
    return "—" if not digest else f"<code class=hash>{esc(digest)}</code>"


def pass_fail(ok: bool | None) -> str:
    if ok is None:
        return ""
    return '<span class="pass">pass</span>' if ok else '<span class="fail">FAIL</span>'


def slot_name(slot: Any) -> str:
    return {0: "none", 1: "A", 2: "B"}.get(slot, "—" if slot is None else str(slot))


def pose_set_text(data: Mapping[str, Any]) -> str:
    if not data.get("pose_set"):
        return "—"
    poses = data.get("poses_planned", data.get("poses"))  # verify: its per-pose results
    count = len(poses) if isinstance(poses, list) else poses
    return (f"{esc(data['pose_set'])} ({esc(count)} poses) · "
            f"{hash_code(data.get('pose_set_sha256'))}")


def qualification_used(q: Mapping[str, Any]) -> str:
    """Which qualification an EOL ran on, and the correction it applied."""
    state = str(q.get("state"))
    applied = q.get("applied") or {}
    text = f"{esc(state)} (run {esc(q.get('run_id'))})" if q.get("run_id") else esc(state)
    tilt = applied.get("seat_tilt_deg")
    if tilt:
        text += (f" · seat tilt {num(tilt[0], 4)}° / {num(tilt[1], 4)}° corrected "
                 f"(run {esc(applied.get('run_id'))})")
    else:
        text += " · no correction"
    if q.get("reason"):
        text += f' · <span class="fail">{esc(q["reason"])}</span>'
    return text


def css_string(value: Any) -> str:
    """Text as a CSS string literal (the page boxes' content): quotes, backslashes,
    control characters and angle brackets escaped, so it can end neither the string nor
    the style element."""
    out = []
    for ch in str(value):
        if ch.isalnum() or ch in " -_.:/·#()+,":
            out.append(ch)
        else:
            out.append(f"\\{ord(ch):x} ")
    return '"' + "".join(out) + '"'


def page_boxes(title: str, serial: str, marks: str = "") -> str:
    """Every printed page names the document and the probe, says "page k of n" and the
    document's state ``marks`` (rig.report.marks; CSS page margin boxes: Chromium ≥ 131
    prints them; the browser's own header and footer give way to them)."""
    font = "font: 8.5px system-ui, sans-serif; color: #333"
    mark = ("" if not marks else f"@top-center {{ content: {css_string(marks)}; "
            "font: 800 11px system-ui, sans-serif; color: #b3261e } ")
    return (
        "@page { "
        f"@top-left {{ content: {css_string(title)}; {font} }} "
        f"{mark}"
        f"@top-right {{ content: {css_string('probe ' + serial)}; {font} }} "
        f'@bottom-right {{ content: "page " counter(page) " of " counter(pages); {font} }} '
        "}"
    )
