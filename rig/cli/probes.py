"""``rig probes``: one probe's history — every run of it, at every station of the line
(from the central store; a station without one shows its own records)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from calib.quantities import AZ, INC
from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    STATUS_STYLES,
    cell,
    command_group,
    console,
    exits_on_error,
    fixed,
    load_station,
    plural,
    print_json,
    say,
    text,
)
from rig.cli.records import central_settings, read_central
from rig.devices import validate_serial
from rig.errors import BadInput, RigError
from rig.records import RecordStore

app = command_group("A probe's history across the line.")


@app.command("show")
def show(
    serial: str = typer.Argument(..., help="The probe's serial number (PR-nnnnnn)."),
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Every run of one probe, oldest first, with the station, the verdict, the errors
    against the stand and the coefficients each run wrote (CRC)."""
    config = load_station(station)
    with exits_on_error():
        serial = validate_serial(serial, "SERIAL")
    if config.records.central:
        doc, where = _central(config, serial)
    else:
        doc, where = _local(config, serial), f"{config.records_dir} (no central store)"
    if as_json:
        print_json({**doc, "source": where})
        return
    runs = doc["runs"]
    say("[bold]{}[/]  firmware {}  first seen {}  last seen {} at {}", serial,
        doc.get("firmware") or "—", doc.get("first_seen_at") or "—",
        doc.get("last_seen_at") or "—", doc.get("last_station") or "—")  # fmt: skip
    table = Table(title=text("{} in {}", plural(len(runs), "run"), where), title_justify="left",
                  box=None, pad_edge=False, padding=(0, 1, 0, 0),
                  header_style="bold underline")  # fmt: skip
    for name in ("run", "station", "procedure", "verdict"):
        table.add_column(name, no_wrap=True)
    for name in ("INC°", "AZ°", "written CRC"):
        table.add_column(name, justify="right", no_wrap=True)
    for r in runs:
        colour = STATUS_STYLES.get(r["status"], "default")
        crc = r.get("coefficients_crc")
        written = f"0x{crc:08X}" if r.get("coefficients_written") and crc is not None else ""
        table.add_row(
            cell(r["run_id"]), cell(r.get("station") or "—"), cell(r["procedure"]),
            text(f"[{colour}]{{}}[/]", r["status"]),
            *map(cell, (fixed(r.get(INC.max_key), ".3f"), fixed(r.get(AZ.max_key), ".3f"),
                        written)),
        )  # fmt: skip
    console.print(table)


def _central(config: Any, serial: str) -> tuple[dict[str, Any], str]:
    from rig.records import central

    settings = central_settings(config)
    with exits_on_error():
        with central.connect(settings) as conn:
            central.check_schema(conn, settings.shown, writing=False)
            found = read_central(settings, central.probe_history, conn, serial)
        if found is None:
            raise BadInput(f"probe {serial} has no runs in the central store {settings.shown}")
    for key in ("first_seen_at", "last_seen_at"):
        found[key] = found[key].isoformat() if found.get(key) else None
    return found, f"the central store {settings.shown}"


def _local(config: Any, serial: str) -> dict[str, Any]:
    with exits_on_error():
        store = RecordStore(config.records_dir)
        rows = store.list(serial=serial, limit=1_000_000)
        if not rows:
            raise BadInput(f"probe {serial} has no runs in {config.records_dir}")
        firmware = _firmware(store, rows)
    runs = [
        {**dataclasses.asdict(r), "coefficients_written": r.coefficients_crc is not None}
        for r in reversed(rows)
    ]
    return {
        "serial": serial, "firmware": firmware, "first_seen_at": runs[0]["started_at"],
        "last_seen_at": runs[-1]["started_at"], "last_station": runs[-1]["station"], "runs": runs,
    }  # fmt: skip


def _firmware(store: RecordStore, rows: list[Any]) -> str | None:
    """The firmware the newest run that identified the probe read from it (the index has
    no firmware column: it is in run.json)."""
    for r in rows:  # newest first
        try:
            firmware = (store.load(r.run_id).get("probe") or {}).get("firmware")
        except RigError:
            continue  # a damaged record: the next one may say
        if isinstance(firmware, str) and firmware:
            return firmware
    return None
