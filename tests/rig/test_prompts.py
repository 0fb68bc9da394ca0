"""Operator prompts: a procedure asks, someone answers (the simulated operator, the
terminal, the API), the run goes on; no answer in time or an abort ends the run safely."""

import dataclasses
import getpass
import json
import subprocess
import sys
import threading

import numpy as np
import pytest

import procedures
from rig import runner
from rig.clock import ScaledClock
from rig.config import OperatorConfig, ProbeFaults, SimConfig, SimProbeConfig, StationConfig
from rig.errors import BadInput
from rig.prompts import Prompt, Prompts
from rig.records import RecordStore
from rig.runner import RunOptions
from rig.sim.bench import SimBench
from rig.sim.operator import SimOperator
from rig.station import open_station


def _run(procedure, tmp_path, prompts, cancel=None):
    events = []
    result = runner.run(
        procedure, RunOptions("test"), StationConfig(records_dir=tmp_path), ScaledClock(1000.0),
        RecordStore(tmp_path), on_event=events.append, prompts=prompts, cancel=cancel,
    )
    return result, events


def test_a_question_is_answered_recorded_and_emitted(tmp_path):
    prompts = Prompts()
    operator = SimOperator(prompts, {"pick": "[/b]"})
    got = {}

    def proc(ctx):
        with ctx.step("check"):
            got["answer"] = ctx.ask("Which [bold]one[/]?", ("[/a]", "[/b]"), key="pick")

    result, events = _run(proc, tmp_path, prompts)
    assert result.status == "pass" and got["answer"] == "[/b]"
    assert [p.key for p in operator.asked] == ["pick"]
    asked = next(e for e in events if e.kind == "prompt").data
    assert asked["message"] == "Which [bold]one[/]?" and asked["choices"] == ["[/a]", "[/b]"]
    ended = next(e for e in events if e.kind == "prompt_ended").data
    assert (ended["outcome"], ended["answer"], ended["by"]) == ("answered", "[/b]",
                                                                "simulated operator")
    entry = json.loads((result.run_dir / "run.json").read_text())["prompts"][0]
    assert (entry["step"], entry["answer"], entry["outcome"]) == ("check", "[/b]", "answered")


def test_answers_are_checked_and_a_wrong_one_leaves_the_question_open(tmp_path):
    prompts = Prompts()
    answered = threading.Event()

    def answer_from_another_thread(prompt):
        def go():
            with pytest.raises(BadInput, match="not one of"):
                prompts.answer(prompt.id, "maybe", "test")
            with pytest.raises(BadInput, match="no prompt '9'"):
                prompts.answer("9", "yes", "test")
            prompts.answer(prompt.id, "yes", "test")
            answered.set()
        threading.Thread(target=go).start()

    prompts.on_ask(answer_from_another_thread)
    result, _ = _run(lambda ctx: ctx.ask("OK?", ("yes", "no"), key="ok"), tmp_path, prompts)
    assert answered.is_set() and result.status == "pass"


def test_a_typed_answer_must_match_its_pattern():
    p = Prompt("1", "scan-serial", "scan", pattern=r"PR-\d{6}", placeholder="PR-nnnnnn")
    assert p.check(" PR-000555 ") == "PR-000555"
    with pytest.raises(BadInput, match="does not look like PR-nnnnnn"):
        p.check("../etc")
    with pytest.raises(ValueError):
        Prompt("1", "Bad Key", "x", ("a",))


def test_no_answer_in_time_or_an_abort_ends_the_run_as_aborted(tmp_path):
    def proc(ctx):
        with ctx.step("seat"):
            ctx.ask("Seat it", ("seated",), key="seat-probe", timeout_s=0.05)

    result, events = _run(proc, tmp_path, Prompts())
    assert (result.status, result.exit_code) == ("aborted", 4)
    assert result.error == "no answer within 0.05 s to: Seat it"
    assert result.record["summary"]["reason"] == result.error
    assert next(e for e in events if e.kind == "prompt_ended").data["outcome"] == "timeout"

    cancel, prompts = threading.Event(), Prompts()
    prompts.on_ask(lambda prompt: cancel.set())  # the operator presses Abort instead
    result, _ = _run(lambda ctx: ctx.ask("Seat it", ("seated",), key="seat-probe"),
                     tmp_path, prompts, cancel)
    assert result.status == "aborted" and "while waiting for the answer" in result.error


def test_an_answered_prompt_runs_the_fixture_action_of_the_simulated_bench():
    with SimBench(StationConfig()) as bench:
        before = bench.stand.true_rotation(bench.clock.now()).copy()
        prompt = Prompt("1", "turn-probe-180", "Turn the probe 180° in its seat",
                        ("done", "cannot"))
        bench.prompt_answered(prompt, "cannot")  # not confirmed: nothing happens
        assert bench.actions_done == []
        bench.prompt_answered(prompt, "done")
        after = bench.stand.true_rotation(bench.clock.now())
    assert bench.actions_done == ["turn-probe-180"]
    # turned about the tool axis: the x axis stays, y and z reverse
    np.testing.assert_allclose(after, before @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)


def _sim_config(tmp_path, **operator):
    c = StationConfig(records_dir=tmp_path)
    return dataclasses.replace(c, operator=OperatorConfig(**operator))


def test_an_unreadable_serial_is_scanned_from_the_label_and_the_run_goes_on(tmp_path):
    c = _sim_config(tmp_path)
    c = dataclasses.replace(c, sim=SimConfig(probe=SimProbeConfig(
        faults=ProbeFaults(serial_number=1234567))))
    prompts = Prompts()
    operator = SimOperator(prompts, {"scan-serial": "PR-000555"})
    with open_station(c, sim=True, stand=False) as station:
        result = procedures.execute(RunOptions("identify"), c, station=station, prompts=prompts)
    assert result.status == "pass", result.error
    assert [p.key for p in operator.asked] == ["scan-serial"]
    assert result.run_dir.parent.name == "PR-000555"
    assert result.record["steps"][0]["data"]["serial_from"] == "label"


def test_seat_the_probe_is_asked_once_before_the_stand_moves(tmp_path):
    c = _sim_config(tmp_path, confirm_seated=True)
    # unpaced: the question is asked and answered in wall time whatever the bench's clock
    c = dataclasses.replace(c, sim=dataclasses.replace(c.sim, time_scale=0.0))
    prompts = Prompts()
    operator = SimOperator(prompts)
    with open_station(c, sim=True) as station:
        result = procedures.execute(RunOptions("capture"), c, station=station, prompts=prompts)
    assert result.status == "pass", result.error
    assert [p.key for p in operator.asked] == ["seat-probe"]
    assert result.record["prompts"][0]["step"] == "capture"


def test_rig_eol_asks_at_the_terminal(tmp_path):
    station = tmp_path / "station.toml"
    # the bench's clock unpaced ([sim] time_scale = 0): what is tested is the terminal's
    # question and answer, not how long the stand takes to move (10 s less of sim threads)
    station.write_text(f'records_dir = "{tmp_path / "runs"}"\n[operator]\nconfirm_seated = true\n'
                       "[capture]\nsamples_per_pose = 20\nsettle_window_samples = 5\n"
                       "[sim]\ntime_scale = 0\n")
    cmd = [sys.executable, "-m", "rig", "run", "capture", "--sim", "--station", str(station)]
    named = [*cmd, "--operator", "Dee Park"]
    out = subprocess.run(named, input="sea\n", capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "Seat the probe in the fixture" in out.stderr
    # the answer is the operator's, named as --operator names them
    assert "answered seated (Dee Park)" in out.stderr
    # nobody at the terminal (standard input closed): the run is aborted, exit 4
    out = subprocess.run(cmd, input="", capture_output=True, text=True, timeout=120)
    assert out.returncode == 4, out.stderr
    assert "standard input is closed" in out.stderr
    runs = sorted((tmp_path / "runs" / "PR-000123").iterdir())
    aborted = json.loads((runs[-1] / "run.json").read_text())
    assert aborted["operator"] == getpass.getuser()  # by default: the login name
    assert aborted["abort"]["by"] == "nobody"
    assert "standard input closed" in aborted["abort"]["reason"]
