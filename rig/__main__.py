"""`python -m rig` and the `rig` command.

Ctrl-C or SIGTERM while the command is still loading (its imports take a moment) ends it
with exit code 4 and a line saying so — and, for `rig eol` and `rig run` with `--json`, the
one JSON answer they always give — instead of a traceback or death by the signal. Once it
is loaded the usual handling is back, and the commands that need more install their own
(a run aborts safely).
"""

import json
import signal
import sys


def _interrupted(signum: int, frame: object) -> None:
    args = sys.argv[1:]
    if args[:1] in (["eol"], ["run"]) and "--json" in args:
        answer = {"run_id": None, "verdict": "aborted", "exit_code": 4,
                  "error": "interrupted before the run began: nothing was done",
                  "coefficients_written": False}
        sys.stdout.write(json.dumps(answer) + "\n")
    sys.stderr.write(f"{signal.Signals(signum).name}: interrupted\n")
    raise SystemExit(4)


def main() -> None:
    usual = {s: signal.signal(s, _interrupted) for s in (signal.SIGINT, signal.SIGTERM)}
    from rig.cli import main as cli  # the imports a signal may interrupt

    for signum, handler in usual.items():
        signal.signal(signum, handler)
    cli()


if __name__ == "__main__":
    main()
