"""The README stays true: its config examples load, its commands exist."""

import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from rig import config
from rig.cli import app

README = (Path(__file__).parent.parent / "README.md").read_text()
TOML_BLOCKS = re.findall(r"```toml\n(.*?)```", README, re.S)


def test_there_are_config_examples():
    assert len(TOML_BLOCKS) >= 3


@pytest.mark.parametrize("block", TOML_BLOCKS)
def test_every_config_example_is_a_valid_station_toml(block):
    config.loads(block, "README.md example")


COMMANDS = sorted(set(re.findall(r"^\| `rig ([a-z]+(?: [a-z][a-z-]*)?)", README, re.M)))


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_in_the_table_exists(command):
    result = CliRunner().invoke(app, [*command.split(), "--help"])
    assert result.exit_code == 0, result.output


def test_quick_start_is_two_commands_and_ci_runs_the_same_test_command():
    ci = (Path(__file__).parent.parent / ".ci" / "run").read_text()
    quick = README.split("## Quick start", 1)[1]
    setup, tests = re.search(r"```sh\n(.*?)```", quick, re.S).group(1).strip().splitlines()
    assert setup.startswith("python3 -m venv .venv") and setup.endswith("rig eol --sim")
    assert tests == ".venv/bin/python -m pytest"
    assert tests in ci.splitlines()  # the very same line
    assert setup.split(" && .venv/bin/rig")[0] in ci
