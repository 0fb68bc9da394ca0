import subprocess
import sys

from typer.testing import CliRunner

from rig import __version__
from rig.cli import app

runner = CliRunner()


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"rig {__version__}"


def test_help_lists_the_command():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "Usage" in result.output and "rig" in result.output


def test_console_entry_point_runs():
    # python -m rig goes through the same main() as the installed `rig` script
    out = subprocess.run(
        [sys.executable, "-m", "rig", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"rig {__version__}"


def test_a_mistyped_command_is_told_what_it_may_have_meant():
    # the root loads no command until one runs: its suggestions come from the table
    result = runner.invoke(app, ["eoll"])
    assert result.exit_code == 2
    assert "No such command 'eoll'. Did you mean 'eol'?" in result.output
    nested = runner.invoke(app, ["runs", "lst"])
    assert nested.exit_code == 2 and "Did you mean 'list'?" in nested.output
    nothing = runner.invoke(app, ["xyzzy"])
    assert nothing.exit_code == 2 and "Did you mean" not in nothing.output
