"""``rig runs``: list and show the run records."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import typer
from rich import box
from rich.table import Table

from rig import reasons
from rig.cli.common import (
    CENTRAL_OPTION,
    JSON_OPTION,
    STATION_NAME_OPTION,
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
from rig.cli.records import (
    central_eol_runs,
    central_only,
    central_record,
    central_runs,
)
from rig.errors import BadInput, RigError
from rig.records import RUN_STATUSES, RecordStore, stats, write_atomic
from rig.records.store import bad_record_note

app = command_group("List and show run records, and their trends across units.")


@app.command("list")
def list_runs(
    serial: str = typer.Option(None, "--serial", help="Only this probe (PR-nnnnnn)."),
    verdict: str = typer.Option(
        None, "--verdict", help=f"Only runs with this outcome: {', '.join(RUN_STATUSES)}."
    ),
    limit: int = typer.Option(50, "--limit", min=1, help="At most this many, newest first."),
    central: bool = CENTRAL_OPTION,
    station_name: str = STATION_NAME_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """List runs, newest first (--central: the whole line's)."""
    if verdict is not None and verdict not in RUN_STATUSES:
        expected = ", ".join(RUN_STATUSES)
        raise typer.BadParameter(f"expected one of {expected}", param_hint="--verdict")
    central_only(station_name, central)
    config = load_station(station)
    if central:
        rows, where = central_runs(config, serial=serial, status=verdict, limit=limit,
                                   station_name=station_name)
    else:
        store = RecordStore(config.records_dir)
        with exits_on_error():
            rows = store.list(serial=serial, status=verdict, limit=limit)
        for _, reason in store.skipped():  # named every time until someone deals with it
            say("[yellow]{}[/]", bad_record_note(reason), err=True, soft_wrap=True)
        where = str(config.records_dir)
    if as_json:
        print_json([dataclasses.asdict(r) for r in rows])
        return
    # the run id starts with its UTC date and time, so it is the "started" column too
    table = Table(
        title=text("runs in {}", where), title_justify="left", box=None,
        pad_edge=False, padding=(0, 1, 0, 0), header_style="bold underline",
    )
    if central:
        table.add_column("station", no_wrap=True)
    for name, width in (("run", 22), ("probe", 9), ("procedure", 9), ("verdict", 8)):
        table.add_column(name, no_wrap=True, min_width=width)
    for name in ("INC°", "TF°", "AZ°", "cycle s"):
        table.add_column(name, justify="right", no_wrap=True, min_width=6)
    # why a run did not pass goes under the table, numbered: a column would not fit 80
    notes: list[str] = []
    for r in rows:
        why = r.reason or ("its certificate awaits release: rig runs release "
                           f"{r.run_id} --by NAME --reason …" if r.release == "awaiting" else None)
        if r.release == "withdrawn":
            why = "its certificate is WITHDRAWN (rig runs show: by whom and why)" + (
                f"; {why}" if why else "")
        if r.suspect == "open":
            why = ((f"{why}; " if why else "")
                   + "under review after a failed check (rig runs suspects)")
        if why:
            notes.append(why)
        note = f" ({len(notes)})" if why else ""
        table.add_row(
            *([cell(r.station)] if central else []),
            cell(r.run_id), cell(r.serial or "—"), cell(r.procedure),
            text(f"[{STATUS_STYLES.get(r.status, 'default')}]{{}}[/]{{}}", r.status, note),
            *map(cell, (fixed(r.max_inc_err_deg, ".3f"), fixed(r.max_tf_err_deg, ".3f"),
                        fixed(r.max_az_err_deg, ".3f"), fixed(r.cycle_time_s, ".1f"))),
        )
    console.print(table)
    for i, note in enumerate(notes, start=1):
        say("({}) {}", i, note, soft_wrap=True)


@app.command("show")
def show_run(
    run_id: str = typer.Argument(..., help="The run id (see `rig runs list`)."),
    central: bool = CENTRAL_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Show one run: its steps, measurements against limits, and its files (--central:
    any station's run, from the central store)."""
    config = load_station(station)
    run_dir = None
    if central:
        record, filed_at = central_record(config, run_id)
    else:
        store = RecordStore(config.records_dir)
        with exits_on_error():
            run_dir = store.find(run_id)
            record = store.load(run_id)
        filed_at = str(run_dir)
    if as_json:
        print_json({**record, "run_dir": filed_at})
        return
    probe = (record.get("probe") or {}).get("serial") or "unidentified"
    status = record["status"]
    colour = STATUS_STYLES.get(status, "default")
    say(f"[bold]{{}}[/]  {{}}  probe {{}}  [bold {colour}]{{}}[/]", record["run_id"],
        record["procedure"], probe, str(status).upper())
    if record.get("parent_run"):
        say("from run {}", record["parent_run"])
    why = (record.get("summary") or {}).get("reason") or reasons.reason(record)
    if why:
        say(f"[{colour}]{{}}[/]", why, soft_wrap=True)
    if todo := reasons.instruction(record):
        say("{}", todo, soft_wrap=True)
    _people(record)
    # one row per step (name, status, stand time) and its measurements indented under it,
    # so nothing is cut on a narrow terminal: a long measurement name wraps
    table = Table(box=box.SIMPLE_HEAD, pad_edge=False, show_header=True)
    table.add_column("step · measurement", ratio=1, min_width=16)
    table.add_column("value", no_wrap=True, justify="right")
    table.add_column("limit", no_wrap=True)
    table.add_column("", no_wrap=True)
    for step in record["steps"]:
        seconds = step.get("duration_s")
        table.add_row(
            text("[bold]{}[/]  {}{}", step["name"], step["status"],
                 "" if seconds is None else f"  {seconds:.1f} s"),
            "", "", "",
        )
        for m in step.get("measurements") or []:
            unit = reasons.unit_of(m)
            outcome = "" if m["outcome"] == "info" else m["outcome"]
            table.add_row(
                cell(f"  {reasons.words(m['name'])}"),
                cell(reasons.number(m["value"], unit, digits=4)),
                cell(reasons.limit_text(m["low"], m["high"], unit)),
                text(f"[{STATUS_STYLES.get(outcome, 'default')}]{{}}[/]", outcome),
            )
    console.print(table)
    if run_dir is None:
        say("filed at {}", filed_at)
        return
    for name in sorted(p.name for p in run_dir.iterdir()):
        say("  {}", run_dir / name, soft_wrap=True)


EXPORT_OUT = typer.Option(..., "--out", help="The CSV file to write (- : standard output).")
SINCE_OPTION = typer.Option(None, "--since", help="Only runs started on or after this date "
                            "(YYYY-MM-DD, UTC) or ISO date and time.")
SERIAL_PREFIX_OPTION = typer.Option(None, "--serial-prefix",
                                    help="Only probes whose serial starts so (PR-0001).")


@app.command("export")
def export_command(
    what: str = typer.Option(..., "--what", help="runs, poses (validation poses) or "
                             "coefficients: one row of each per EOL run."),
    out: Path = EXPORT_OUT,
    fmt: str = typer.Option("csv", "--format", help="csv (the only format)."),
    since: str = SINCE_OPTION,
    serial_prefix: str = SERIAL_PREFIX_OPTION,
    central: bool = CENTRAL_OPTION,
    station_name: str = STATION_NAME_OPTION,
    station: Path = STATION_OPTION,
) -> None:
    """The EOL runs as CSV, for a spreadsheet or a statistics package: one row per run,
    per validation pose or per coefficient, each column's unit in its header (--central:
    the whole line's; --station-name: one station of it)."""
    from rig.records import export

    central_only(station_name, central)
    if fmt != "csv":
        raise typer.BadParameter("expected csv", param_hint="--format")
    config = load_station(station)
    with exits_on_error():
        export.check_what(what)
        start = None if since is None else stats.since_text(since, "--since")
    if central:
        found = central_eol_runs(config, start, serial_prefix, station_name)
    else:
        with exits_on_error():
            found = RecordStore(config.records_dir).eol_runs(start, serial_prefix)
    table = export.ROWS[what](found)
    text_out = export.to_csv(table, what)
    if str(out) == "-":
        sys.stdout.write(text_out)
        return
    with exits_on_error():
        try:
            write_atomic(out, text_out.encode("utf-8"))
        except OSError as exc:
            raise BadInput(f"--out {out}: cannot write it ({exc.strerror or exc})") from None
    rows = len(table)
    say("{} {} row{} of {} EOL run{} → {}", rows, what, "" if rows == 1 else "s", len(found),
        "" if len(found) == 1 else "s", out, soft_wrap=True)


@app.command("certificate")
def certificate_command(
    run_id: str = typer.Argument(..., help="An EOL's run id."),
    station: Path = STATION_OPTION,
) -> None:
    """Print the run's calibration certificate to certificate.pdf beside its report
    (headless Chromium: [quality] pdf, else the one on the PATH); kept when it is newer
    than the report."""
    from rig.report import certificate_pdf

    config = load_station(station)
    store = RecordStore(config.records_dir)
    with exits_on_error():
        run_dir = store.find(run_id)
        path = certificate_pdf(run_dir, store.load(run_id), config.quality.pdf)
    say("certificate {}", path, soft_wrap=True)


BY_SIGNER = typer.Option(..., "--by", help="Your account (user name or badge): a quality "
                         "account; its credential or personal token is asked for.")
REASON_OPTION = typer.Option(..., "--reason", help="Why, for the audit trail.")


@app.command("release")
def release_run(
    run_id: str = typer.Argument(..., help="The run whose certificate awaits release."),
    by: str = BY_SIGNER,
    reason: str = REASON_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Release a passed EOL's certificate held "awaiting release" ([quality]
    require_release) by your electronic signature: your own credential or personal token,
    asked for now (the first line of standard input when it is not a terminal); a quality
    account, not the one that performed the run. Recorded in the run's audit trail (and
    the central store's copy) with its meaning and time; the report and certificate.pdf
    are rendered again."""
    from rig.records.release import release

    record = _signed(release, run_id, by, reason, station)
    if as_json:
        print_json(record["release"])
        return
    done = record["release"]
    say("[green]released[/] certificate of run {} (probe {}), signed by {} ({}, {}) at {}",
        run_id, (record.get("probe") or {}).get("serial") or "unidentified", done["by"],
        done["account"], done["signature"]["role"], done["at"], soft_wrap=True)


@app.command("withdraw")
def withdraw_run(
    run_id: str = typer.Argument(..., help="The run whose certificate is withdrawn."),
    by: str = BY_SIGNER,
    reason: str = REASON_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Withdraw a run's certificate by your electronic signature (a quality account's own
    credential or personal token, asked for now): a new revision of its record with the
    withdrawal in its audit trail (and the central store's copy); report.html and
    certificate.pdf are rendered again, WITHDRAWN on every page."""
    from rig.records.release import withdraw

    record = _signed(withdraw, run_id, by, reason, station)
    if as_json:
        print_json(record["release"])
        return
    w = record["release"]["withdrawal"]
    say("[bold red]withdrawn[/] certificate of run {} (probe {}), signed by {} ({}, {}) at "
        "{}", run_id, (record.get("probe") or {}).get("serial") or "unidentified", w["name"],
        w["account"], w["role"], w["at"], soft_wrap=True)


def _signed(act, run_id: str, by: str, reason: str, station: Path) -> dict:
    """``act`` (rig.records.release's) signed by ``by`` with the secret read now."""
    from rig.cli.users import read_credential
    from rig.people import account_store
    from rig.report import rewrite_report

    config = load_station(station)
    store = RecordStore.of(config)
    with exits_on_error():
        store.load(run_id)  # an unknown run is said before a credential is asked for
        secret = read_credential(f"credential or personal token of {by}")
        return act(store, run_id, account_store(config), by, secret, reason,
                   lambda files: rewrite_report(files, config.quality.pdf))


def withdrawn_note(record: dict) -> str | None:
    """"certificate WITHDRAWN by … at …: reason" (None: it stands)."""
    w = (record.get("release") or {}).get("withdrawal")
    if not isinstance(w, dict):
        return None
    return (f"certificate WITHDRAWN by {w.get('name')} ({w.get('account')}, {w.get('role')}) "
            f"at {w.get('at')}: {w.get('reason')}")


SUSPECT_COLUMNS = (
    "run_id", "serial", "started_at", "coefficients_crc", "state", "check_run", "since_run",
    "since_at", "reason", "marked_at", "cleared_by", "cleared_at", "cleared_reason",
    "last_seen_run", "last_seen_station", "last_seen_procedure", "last_seen_at",
)  # fmt: skip


def _suspect_row(s: dict) -> dict:
    since, cleared, seen = s.get("since") or {}, s.get("cleared") or {}, s.get("last_seen") or {}
    return {
        **{k: s.get(k) for k in SUSPECT_COLUMNS[:6]},
        "since_run": since.get("run_id"), "since_at": since.get("at"), "reason": s.get("reason"),
        "marked_at": s.get("marked_at"), "cleared_by": cleared.get("by"),
        "cleared_at": cleared.get("at"), "cleared_reason": cleared.get("reason"),
        "last_seen_run": seen.get("run_id"), "last_seen_station": seen.get("station"),
        "last_seen_procedure": seen.get("procedure"), "last_seen_at": seen.get("started_at"),
    }


def _where_seen(config, rows: list[dict]) -> None:
    """Where each suspect probe was seen last across the line (the central store, when the
    station has one): its latest run anywhere, if later than what this station knows."""
    if not config.records.central or not rows:
        return
    from rig.cli.records import central_settings
    from rig.records import central

    settings = central_settings(config)
    try:
        with central.connect(settings) as conn:
            central.check_schema(conn, settings.shown, writing=False)
            for s in rows:
                found = central.probe_history(conn, s["serial"]) if s["serial"] else None
                later = [r for r in (found or {}).get("runs", [])
                         if (r.get("started_at") or "") > (s.get("started_at") or "")]
                if later and (later[-1].get("started_at") or "") > (
                        (s.get("last_seen") or {}).get("started_at") or ""):
                    last = later[-1]
                    s["last_seen"] = {k: last.get(k) for k in (
                        "run_id", "station", "procedure", "status", "started_at")}
    except (RigError, central.psycopg.Error) as exc:
        say("[yellow]the central store could not say where the probes went: {}[/]", exc,
            err=True, soft_wrap=True)


@app.command("suspects")
def suspects_command(
    fmt: str = typer.Option(None, "--format", help="csv: the list as CSV on standard output."),
    include_cleared: bool = typer.Option(False, "--all", help="The cleared ones too."),
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """The recall list: the calibrations of this station a failed check put under review
    (suspect), oldest first — the probe, the check, since when and why, and where the
    probe was seen last (its later runs here; with a central store, across the line)."""
    from rig.records import export, suspects

    if fmt not in (None, "csv"):
        raise typer.BadParameter("expected csv", param_hint="--format")
    config = load_station(station)
    with exits_on_error():
        rows = suspects.listing(RecordStore(config.records_dir), include_cleared)
    _where_seen(config, rows)
    if as_json:
        print_json(rows)
        return
    if fmt == "csv":
        sys.stdout.write(export.to_csv([_suspect_row(s) for s in rows], "suspects",
                                       SUSPECT_COLUMNS))
        return
    if not rows:
        say("no calibration of {} is under review", config.name)
        return
    table = Table(title=text("{} under review in {}", plural(len(rows), "calibration"),
                             config.records_dir), title_justify="left", box=None,
                  pad_edge=False, padding=(0, 1, 0, 0), header_style="bold underline")
    for name in ("run", "probe", "check", "state", "last seen"):
        table.add_column(name, no_wrap=True)
    for s in rows:
        seen = s.get("last_seen") or {}
        table.add_row(*map(cell, (
            s["run_id"], s["serial"] or "—", s["check_run"], s["state"],
            f"{seen['station']} {seen['run_id']} ({seen['procedure']})" if seen else "—")))
    console.print(table)
    for reason in dict.fromkeys(s["reason"] for s in rows):
        say("why: {}", reason, soft_wrap=True)
    say("clear one: rig runs clear-suspect RUN_ID --by ACCOUNT --reason … (a quality "
        "account signs with its credential); calibrating the probe "
        "again clears its own")


@app.command("clear-suspect")
def clear_suspect(
    run_id: str = typer.Argument(..., help="The run under review (rig runs suspects)."),
    by: str = BY_SIGNER,
    reason: str = REASON_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Clear a calibration under review by your electronic signature (a quality account's
    own credential or personal token, asked for now), with a reason: recorded in the run's
    suspect trail (and the central store's copy), its certificate rendered again without
    the UNDER REVIEW mark."""
    from rig.records.suspects import clear

    record = _signed(clear, run_id, by, reason, station)
    if as_json:
        print_json(record["suspect"])
        return
    cleared = record["suspect"]["cleared"]
    say("[green]cleared[/] run {} (probe {}), signed by {} ({}) at {}", run_id,
        (record.get("probe") or {}).get("serial") or "unidentified", cleared["by"],
        cleared["account"], cleared["at"], soft_wrap=True)


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def _people(record: dict) -> None:
    """Who performed it, who aborted it and why, the certificate's release and whether a
    failed check put it under review."""
    say("operator {}", record.get("operator") or "—", soft_wrap=True)
    abort = record.get("abort")
    if isinstance(abort, dict):
        say("[yellow]aborted by {}: {}[/]", abort.get("by") or "nobody",
            abort.get("reason") or "", soft_wrap=True)
    release = record.get("release")
    if isinstance(release, dict):
        if release.get("signature"):
            say("[green]certificate released by {} at {}[/]", release.get("by"),
                release.get("at"), soft_wrap=True)
        elif release.get("state") == "awaiting":
            say("[yellow]certificate awaiting release[/]: rig runs release {} --by ACCOUNT "
                "--reason … (a quality account signs with its credential)", record["run_id"],
                soft_wrap=True)
        if (why := withdrawn_note(record)) is not None:
            say("[bold red]{}[/]", why, soft_wrap=True)
    suspect = record.get("suspect")
    if isinstance(suspect, dict) and suspect.get("state") == "open":
        say("[bold red]UNDER REVIEW[/] since the failed check of run {}: {}",
            suspect.get("check_run"), suspect.get("reason"), soft_wrap=True)
    elif isinstance(suspect, dict) and isinstance(suspect.get("cleared"), dict):
        cleared = suspect["cleared"]
        say("[green]cleared of review by {} at {}[/]: {}", cleared.get("by"), cleared.get("at"),
            cleared.get("reason"), soft_wrap=True)


@app.command("stats")
def stats_command(
    since: str = SINCE_OPTION,
    serial_prefix: str = SERIAL_PREFIX_OPTION,
    central: bool = CENTRAL_OPTION,
    station_name: str = STATION_NAME_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Trends across units (SPC): units calibrated, first-pass and final yield, each
    verification measurement against its limit with Cp/Cpk, and individuals control
    charts of the max errors, key coefficients and stand offsets in time order
    (--central: across the whole line; --station-name: one station of it)."""
    central_only(station_name, central)
    config = load_station(station)
    with exits_on_error():
        start = None if since is None else stats.since_text(since, "--since")
    if central:
        points = [stats.run_point(r, c)
                  for r, c in central_eol_runs(config, start, serial_prefix, station_name)]
    else:
        with exits_on_error():
            points = RecordStore(config.records_dir).eol_points(start, serial_prefix,
                                                                ("eol", "check"))
    result = stats.compute(points)
    if as_json:
        print_json(result.to_dict())
        return
    y = result.yields
    say("[bold]{}[/] unit{} with an EOL ({}; {} ended in an error or abort)", y.units,
        "" if y.units == 1 else "s", plural(y.runs, "EOL run"), y.not_concluded)
    say("calibrated {} · first-pass yield [bold]{}[/] ({} of {}) · final yield [bold]{}[/]",
        y.calibrated, _pct(y.first_pass_yield), y.passed_first, y.with_verdict,
        _pct(y.final_yield))
    table = Table(title=cell("verification measurements against their limits"),
                  title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    for name in ("measurement", "n", "units", "mean", "σ", "limit", "Cp", "Cpk (95 % CI)",
                 "out of control"):
        table.add_column(name, justify="left" if name == "measurement" else "right")
    for m in (*result.max_errors, *result.pose_errors):
        c = m.capability
        limit = "—" if c.high is None else (f"±{c.high:.4g}" if c.low is not None
                                            else f"≤ {c.high:.4g}")
        beyond = "" if m.chart is None else str(len(m.chart.out_of_control))
        table.add_row(*map(cell, (f"{m.words} ({m.unit})", c.n, c.units, _g(c.mean), _g(c.sd),
                                  limit, _g(c.cp, 3), _cpk(c), beyond)))
    if table.row_count:
        console.print(table)
        few = [m.words for m in result.max_errors if not m.capability.enough]
        if few:
            say("[yellow]Cpk from fewer than {} units is not judged (too few units):[/] {}",
                stats.MIN_UNITS, ", ".join(few), soft_wrap=True)
        for m in (*result.max_errors, *result.pose_errors):
            if m.capability.other_limits:
                say("{}: {} earlier run{} judged against another limit left out of Cp/Cpk",
                    m.words, m.capability.other_limits,
                    "" if m.capability.other_limits == 1 else "s", soft_wrap=True)
    charts = Table(title=cell("control charts (individuals, in time order)"),
                   title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    for name in ("quantity", "n", "centre", "LCL", "UCL", "last", "out of control"):
        charts.add_column(name, justify="left" if name == "quantity" else "right")
    for name, chart in (*[(m.words, m.chart) for m in result.max_errors if m.chart],
                        *result.coefficients, *result.stand_offsets, *result.checks):
        charts.add_row(*map(cell, (name, len(chart.values), _g(chart.centre), _g(chart.lcl),
                                   _g(chart.ucl), _g(chart.values[-1] if chart.values else None),
                                   ", ".join(chart.run_ids[i] for i in chart.out_of_control)
                                   or "none")))
    if charts.row_count:
        console.print(charts)
    for signal in result.signals:
        say("[yellow]signal[/] {}", signal.message)  # it names the runs that make it
    if result.seat_warning:
        say("[bold red]{}[/]", result.seat_warning)


def _cpk(c: stats.Capability) -> str:
    """"1.42 (0.98 … 1.86)", and "too few units" under ``stats.MIN_UNITS``."""
    if c.cpk is None:
        return "—"
    shown = f"{c.cpk:.3g}"
    if c.cpk_low is not None and c.cpk_high is not None:
        shown += f" ({c.cpk_low:.3g} … {c.cpk_high:.3g})"
    return shown if c.enough else f"{shown} too few units"


def _g(value: float | None, digits: int = 4) -> str:
    return "—" if value is None else f"{value:.{digits}g}"
