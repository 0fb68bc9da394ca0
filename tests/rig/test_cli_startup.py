"""`rig --version`, `rig --help` and `rig runs list` start without the numerics or the
device stacks (how long they take is a benchmark: python -m rig.bench.startup); the lazy
command list says what each command's own help says."""

import inspect
import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from rig import cli

HEAVY = ("numpy", "scipy", "pymodbus", "can", "canopen", "serial", "fastapi", "uvicorn",
         "psycopg", "rig.daemon", "procedures")
PROBE = """
import json, runpy, sys
sys.argv = ["rig", *json.loads(sys.argv[1])]
try:
    runpy.run_module("rig", run_name="__main__")
except SystemExit as exc:
    code = exc.code
with open(OUT, "w") as f:
    json.dump({"code": code, "loaded": [m for m in HEAVY if m in sys.modules]}, f)
"""


def _loaded(tmp_path, *args):
    out = tmp_path / "loaded.json"
    script = f"OUT = {str(out)!r}\nHEAVY = {HEAVY!r}\ncode = None\n" + PROBE
    done = subprocess.run([sys.executable, "-c", script, json.dumps(args)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert out.exists(), done.stderr
    return json.loads(out.read_text()), done.stdout


@pytest.mark.parametrize("args", [("--version",), ("--help",), ("runs", "list")])
def test_light_commands_import_no_numerics_and_no_device_stacks(tmp_path, args):
    (tmp_path / "station.toml").write_text('records_dir = "runs"\n')
    if args[0] == "runs":
        args = (*args, "--station", str(tmp_path / "station.toml"))
    doc, stdout = _loaded(tmp_path, *args)
    assert doc["code"] in (0, None), stdout
    assert doc["loaded"] == []
    assert stdout.strip()  # it did say something


def test_a_heavy_command_still_loads_what_it_needs(tmp_path):
    doc, stdout = _loaded(tmp_path, "eol", "--help")
    assert doc["code"] in (0, None) and "--sim" in stdout
    assert "numpy" in doc["loaded"] and "procedures" in doc["loaded"]


def test_the_command_list_says_what_each_commands_own_help_says():
    for name, (_, _, listed) in cli.COMMANDS.items():
        own = inspect.cleandoc(cli.load(name).help or "").split("\n\n")[0].replace("\n", " ")
        assert listed == own.strip(), name
    shown = CliRunner().invoke(cli.app, ["--help"], env={"COLUMNS": "200"}).output
    for name in cli.COMMANDS:
        assert f" {name} " in shown


def test_no_module_of_the_station_loads_scipy_stats():
    """scipy.stats costs every process about half a second to import; calib.distributions
    has what the station uses of it. Every module of the three packages, imported."""
    script = """
import importlib, pkgutil, sys
import calib, procedures, rig
for package in (calib, procedures, rig):
    for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
        if info.name != "rig.__main__":
            importlib.import_module(info.name)
print(sorted(m for m in sys.modules if m == "scipy.stats" or m.startswith("scipy.stats.")))
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
