"""What people see at the terminal: one error style, flags without placeholders, reasons
and prompts printed literally (brackets and all), a table that fits 80 columns."""

import io
import json
import threading

import pytest
from typer.testing import CliRunner

from rig.cli import app
from rig.cli.run import TerminalAnswers, _choice
from rig.errors import Aborted
from rig.prompts import Prompt, Prompts
from rig.records import RecordStore

runner = CliRunner()


def test_usage_errors_have_the_one_error_style_and_flags_no_placeholder():
    r = runner.invoke(app, ["eol", "--probe", "usb"])
    assert r.exit_code == 2
    assert r.output.startswith("error: ") and "╭" not in r.output
    assert "(see: rig eol --help)" in r.output
    help_text = runner.invoke(app, ["eol", "--help"], env={"COLUMNS": "120"}).output
    assert "--sim" in help_text and "<bool>" not in help_text


def _record(run_id, status, reason, serial="PR-000123"):
    return {
        "format": "rig-run/1", "run_id": run_id, "procedure": "eol", "status": status,
        "started_at": f"2026-01-01T00:00:0{run_id[-1]}Z", "ended_at": None,
        "probe": {"serial": serial}, "station": {"name": "[/s]"}, "parent_run": None,
        "summary": {"reason": reason, "max_inc_err_deg": 0.01, "max_tf_err_deg": 0.2,
                    "max_az_err_deg": 1.9, "cycle_time_s": 170.0},
        "steps": [{"name": "verify", "status": status, "duration_s": 70.0,
                   "measurements": [{"name": "max_az_err_deg", "value": 1.9, "unit": "deg",
                                     "low": None, "high": 1.5, "outcome": "fail"}]}],
        "error": None,
    }


def test_runs_list_and_show_give_the_reason_in_words_literally(tmp_path):
    store = RecordStore(tmp_path / "runs")
    for run_id, status, reason in (("20260101-000000-aaaaa1", "pass", None),
                                   ("20260101-000000-aaaaa2", "fail", "azimuth [/x] at V07")):
        d = store.root / "PR-000123" / run_id
        d.mkdir(parents=True)
        (d / "run.json").write_text(json.dumps(_record(run_id, status, reason)))
    store.sync()
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "{store.root}"\n')
    r = runner.invoke(app, ["runs", "list", "--station", str(station)], env={"COLUMNS": "80"})
    assert r.exit_code == 0, r.output
    path, *lines = r.output.splitlines()  # a path is printed whole, however long
    assert path == f"runs in {store.root}"
    assert all(len(line) <= 80 for line in lines), r.output
    assert "TF°" in r.output and "0.200" in r.output  # the toolface column
    assert "fail (1)" in r.output and "(1) azimuth [/x] at V07" in r.output
    r = runner.invoke(app, ["runs", "show", "20260101-000000-aaaaa2", "--station", str(station)],
                      env={"COLUMNS": "60"})
    assert r.exit_code == 0, r.output
    assert "azimuth [/x] at V07" in r.output
    assert "set the probe aside for rework" in r.output
    assert "max azimuth error" in r.output and "max_az_err_deg" not in r.output
    assert "verify  fail  70.0 s" in r.output  # the step's name is never cut


def test_a_prompt_at_the_terminal_prints_its_text_literally(capsys):
    prompts, cancel = Prompts(), threading.Event()
    prompt = Prompt("1", "seat-probe", "Seat [/x] [bold]now", ("[red]ok", "no"))
    # nobody at the terminal (standard input at its end): the question aborts the run
    answers = TerminalAnswers(prompts, cancel, None, stdin=io.StringIO(""))
    with pytest.raises(Aborted):
        prompts.wait(prompt, cancel, lambda: answers._show(prompt.to_dict()))
    err = capsys.readouterr().err
    assert "Seat [/x] [bold]now" in err and "1) [red]ok, 2) no" in err
    assert "nobody can answer" in err and cancel.is_set()


def test_an_answer_typed_as_a_number_a_name_or_its_start():
    choices = ("seated", "skip")
    assert [_choice(t, choices) for t in ("1", "seated", "se", "sk", "s", "x")] == [
        "seated", "seated", "seated", "skip", "s", "x"]
    assert _choice("PR-000555", ()) == "PR-000555"


def test_runs_stats_prints_cpk_with_its_interval_and_too_few_units(tmp_path):
    from rig.records.synthetic import make_runs

    store = RecordStore(tmp_path / "runs")
    make_runs(store, 8, serials=4)
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "{store.root}"\n')
    r = runner.invoke(app, ["runs", "stats", "--station", str(station)], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "Cpk (95 % CI)" in r.output and "too few units" in r.output
    assert "Cpk from fewer than 25 units is not judged" in r.output
    doc = json.loads(runner.invoke(app, ["runs", "stats", "--json", "--station",
                                         str(station)]).output)
    c = doc["max_errors"][0]["capability"]
    assert c["cpk_low"] < c["cpk"] < c["cpk_high"] and c["enough"] is False


def test_probes_show_the_firmware_its_runs_read_and_count_runs_in_words(tmp_path):
    from rig.records.synthetic import make_runs

    store = RecordStore(tmp_path / "runs")
    make_runs(store, 1, serials=1)
    serial = store.list()[0].serial
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "{store.root}"\n')
    r = runner.invoke(app, ["probes", "show", serial, "--station", str(station)],
                      env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "firmware 2.4.1" in r.output and "1 run in" in r.output and "1 runs" not in r.output
    doc = json.loads(runner.invoke(app, ["probes", "show", serial, "--json", "--station",
                                         str(station)]).output)
    assert doc["firmware"] == "2.4.1"


def test_records_status_prints_its_bracketed_key_literally(tmp_path):
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "{tmp_path / "runs"}"\n')
    r = runner.invoke(app, ["records", "status", "--station", str(station)],
                      env={"COLUMNS": "200", "RIG_DATABASE_URL": ""})
    assert r.exit_code == 0, r.output
    assert "no central store ([records] central or RIG_DATABASE_URL not set)" in r.output
    assert "backlog 0 runs" in r.output and "0 runs acknowledged" in r.output


def test_every_cli_template_is_markup_or_literal_text():
    """An audit: a bracketed word in a template that is not a style would vanish (rich reads
    it as a tag): such text goes into a {} field."""
    import ast
    import pathlib
    import re

    from rich.errors import StyleSyntaxError
    from rich.style import Style

    def template(node):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return node.value
        if isinstance(node, ast.JoinedStr):
            return "".join(v.value if isinstance(v, ast.Constant) else "red" for v in node.values)
        return None

    root = pathlib.Path(__file__).parents[2] / "rig"
    bad = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            name = isinstance(node, ast.Call) and node.args and (
                getattr(node.func, "id", None) or getattr(node.func, "attr", None))
            if name not in ("say", "text"):
                continue
            t = template(node.args[0])
            for tag in re.findall(r"(?<!\\)\[([^\[\]/][^\[\]]*)\]", t or ""):
                try:
                    Style.parse(tag)
                except StyleSyntaxError:
                    bad.append(f"{path.name}:{node.lineno}: [{tag}]")
    assert bad == []


def test_runs_show_names_every_verification_measurement_with_its_unit(tmp_path):
    store = RecordStore(tmp_path / "runs")
    record = _record("20260101-000000-aaaaa3", "pass", None)
    record["steps"][0]["measurements"] += [
        {"name": "max_inc_err_plus_u", "value": 0.0123, "unit": "deg", "low": None,
         "high": None, "outcome": "info"},
        {"name": "p_exceed_inc", "value": 1.444e-109, "unit": "", "low": None, "high": None,
         "outcome": "info"},
        {"name": "max_field_u", "value": 0.000545, "unit": "", "low": None, "high": None,
         "outcome": "info"},
    ]
    d = store.root / "PR-000123" / record["run_id"]
    d.mkdir(parents=True)
    (d / "run.json").write_text(json.dumps(record))
    store.sync()
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "{store.root}"\n')
    r = runner.invoke(app, ["runs", "show", record["run_id"], "--station", str(station)],
                      env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "max INC error + U (the guarded decision's measure)" in r.output
    assert "0.0123°" in r.output
    assert "chance the INC error exceeds its limit somewhere" in r.output
    assert "< 0.0001 %" in r.output and "e-109" not in r.output
    assert "largest expanded uncertainty U (k = 2) of the |B| error" in r.output
    assert "0.0545 %" in r.output
    for raw in ("max inc err plus u", "p exceed inc", "max field u"):
        assert raw not in r.output


def test_error_and_fail_have_their_own_colours_at_the_terminal():
    from rig.cli.common import STATUS_STYLES

    # one map for rig eol's outcome, rig runs list/show and rig probes show
    assert STATUS_STYLES["fail"] == "red" and STATUS_STYLES["error"] == "magenta"
    assert len(set(STATUS_STYLES.values()) - {"yellow"}) == 3
