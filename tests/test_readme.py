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


COMMANDS = sorted(set(re.findall(r"^\| `rig ([a-z]+(?: [a-z]+)?)", README, re.M)))


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_in_the_table_exists(command):
    result = CliRunner().invoke(app, [*command.split(), "--help"])
    assert result.exit_code == 0, result.output


def test_quick_start_commands_are_the_ones_ci_runs():
    ci = (Path(__file__).parent.parent / ".ci" / "run").read_text()
    assert "rig eol --sim" in README and "python -m pytest" in README
    assert "python -m pytest" in ci
