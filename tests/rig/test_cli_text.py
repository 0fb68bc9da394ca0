"""Text from users, files and devices is data: every terminal path prints it literally
(rich markup, emoji codes and control characters included), never interprets it."""

import contextlib
import io
import json
import signal
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

from calib import bench
from calib.synthetic import draw_probe_truth
from procedures.posesets import load_pose_set
from rig.captures import CaptureRow, Captures, write_captures
from rig.cli import app
from rig.cli.common import cell, exits_on_error, say, text
from rig.cli.run import ProgressView
from rig.errors import BadInput
from rig.runner import Event

runner = CliRunner()
NASTY = "[/x] [bold]b[/bold] [red] :warning: \\"


def test_text_inserts_values_literally_with_the_templates_style():
    t = text("[red]{}[/] then {} {{braces}}", NASTY, "[/]")
    assert t.plain == f"{NASTY} then [/] {{braces}}"
    assert [(s.start, s.end, str(s.style)) for s in t.spans] == [(0, len(NASTY), "red")]
    assert cell("[bold]x").plain == "[bold]x"


def test_control_characters_are_shown_not_sent():
    assert text("{}", "a\x1b[31mb\rc\x07").plain == "a\\x1b[31mb\\x0dc\\x07"
    assert text("{}", "line\tone").plain == "line\tone"


def test_a_template_with_the_wrong_fields_is_a_bug():
    for template, values in (("{} {}", ("a",)), ("{0}", ("a",)), ("{name}", ())):
        with pytest.raises(ValueError):
            text(template, *values)


def test_say_and_errors_print_literally(capsys):
    say("error: {}", "Set RIG_TOKEN or [daemon] token")
    assert capsys.readouterr().out.strip() == "error: Set RIG_TOKEN or [daemon] token"
    with pytest.raises(Exception), exits_on_error():  # noqa: B017 (typer's Exit)
        raise BadInput("Set RIG_TOKEN or [daemon] token; file [/x].csv")
    assert "Set RIG_TOKEN or [daemon] token; file [/x].csv" in capsys.readouterr().err


def test_progress_view_prints_pose_ids_and_messages_literally():
    out = io.StringIO()
    view = ProgressView(Console(file=out, width=200, force_terminal=False))
    with view.progress:
        for kind, data in (
            ("step_started", {"step": "capture"}),
            ("progress", {"step": "capture", "k": 1, "n": 2, "pose": "[/x]"}),
            ("message", {"text": "pose [/x]: [bold]moved"}),
            ("step_ended", {"step": "capture", "status": "error",
                            "error": {"message": "[/] broke"}}),
        ):
            view(Event(kind, "20260101-000000-abcdef", "t", data))
    shown = out.getvalue()
    assert "pose [/x]: [bold]moved" in shown and "[/] broke" in shown and "[/x]" in shown


def _captures(path, pose_ids):
    ps = load_pose_set("calibration-24")
    rng = np.random.default_rng(3)
    acc, mag = bench.simulate(draw_probe_truth(rng), ps.as_array(), 58.0, 52.0, 2.0, 2.08, rng)
    rows = [
        CaptureRow(pid, pose, tuple(acc[i]), tuple(mag[i]), 100, (20.0,) * 3, (20.8,) * 3)
        for i, (pid, (_, pose)) in enumerate(zip(pose_ids, ps, strict=False))
    ]
    write_captures(path, Captures.from_rows(rows))
    return path


def test_calib_fit_and_check_print_file_names_and_pose_ids_literally(tmp_path):
    ids = ["[/x]", "[red]V01[/red]", ":warning:"] + [f"P{i}" for i in range(21)]
    cal = _captures(tmp_path / "[bold]cal[/bold].csv", ids)
    out = tmp_path / "c.json"
    r = runner.invoke(app, ["calib", "fit", str(cal), "--out", str(out), "--field-ut", "52"])
    assert r.exit_code == 0, r.output
    flat = "".join(r.output.split())  # the title wraps
    assert "[bold]cal[/bold].csv" in flat
    r = runner.invoke(
        app, ["calib", "check", str(cal), "--coefficients", str(out)], env={"COLUMNS": "200"}
    )
    assert r.exit_code in (0, 1), r.output
    for pid in ids[:3]:
        assert pid in r.output


def test_a_missing_file_with_markup_in_its_name_is_a_clear_error(tmp_path):
    r = runner.invoke(app, ["calib", "fit", str(tmp_path / "[/x].csv")])
    assert r.exit_code == 2
    assert "[/x].csv: cannot read the captures" in r.output


def test_config_show_prints_the_station_name_and_file_literally(tmp_path):
    station = tmp_path / "[red]station.toml"
    station.write_text('name = "[/]"\n')
    r = runner.invoke(app, ["config", "show", "--station", str(station)])
    assert r.exit_code == 0, r.output
    assert "[red]station.toml: valid" in r.output and 'name = "[/]"' in r.output


def test_runs_show_prints_a_record_literally(tmp_path):
    run_dir = tmp_path / "runs" / "PR-000123" / "20260101-000000-abcdef"
    run_dir.mkdir(parents=True)
    record = {
        "format": "rig-run/1", "run_id": "20260101-000000-abcdef", "procedure": "eol",
        "status": "error", "probe": {"serial": "PR-000123"}, "started_at": "x",
        "station": {"name": "[/]"}, "summary": {},
        "error": {"type": "ProbeError", "message": "[/x] [bold]no answer"},
        "steps": [{"name": "identify", "status": "error", "duration_s": 0.1,
                   "measurements": [{"name": "[/m]", "value": "[/v]", "unit": "", "low": None,
                                     "high": None, "outcome": "info"}]}],
    }
    (run_dir / "run.json").write_text(json.dumps(record))
    station = tmp_path / "station.toml"
    station.write_text('records_dir = "runs"\n')
    r = runner.invoke(app, ["runs", "show", "20260101-000000-abcdef", "--station", str(station)])
    assert r.exit_code == 0, r.output
    assert "[/x] [bold]no answer" in r.output and "[/m]" in r.output and "[/v]" in r.output


def test_rig_serve_with_a_markup_station_name_starts_and_stops(tmp_path):
    station = tmp_path / "station.toml"
    station.write_text('name = "[/] [bold]x"\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig", "serve", "--sim", "--port", "0", "--station", str(station)],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        url = proc.stdout.readline().split("listening on ")[1].strip()
        notes = proc.stderr.readline()
        while notes and "(simulated bench)" not in notes:
            notes = proc.stderr.readline()
        assert "station '[/] [bold]x' (simulated bench)" in notes
        for _ in range(600):  # serving: it answers (and has its SIGTERM handler)
            with contextlib.suppress(OSError):
                status = json.loads(urllib.request.urlopen(url + "api/status", timeout=5).read())
                break
            time.sleep(0.05)
        assert status["station"] == "[/] [bold]x"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
