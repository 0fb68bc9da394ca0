"""`python -m rig` and the `rig` command.

SIGINT and SIGTERM are rig's from this module's first lines (``rig.interrupts``): a signal
while the command loads (its imports take a second or two), reads its config or does its
work ends it with exit code 4 and a line saying so — and, with `--json`, one JSON answer
(for `rig eol`, `rig run` and `rig thermal` the answer of a run that never began) —
instead of a traceback or death by the signal. The commands that need more install their
own handlers (a run aborts safely, the daemon shuts down); once the command has given its
outcome, the process exits with its exit code whatever signal comes while Python shuts
down. Only a signal before Python has run this module's first line (its own start-up,
tens of milliseconds) still ends the process by the signal; nothing has been done then.
"""

import signal

_early: list[int] = []  # a signal while this module itself loads: answered by main()


def _noted(signum: int, frame: object) -> None:
    _early.append(signum)


for _s in (signal.SIGINT, signal.SIGTERM):  # first, before anything else is imported
    signal.signal(_s, _noted)

import os  # noqa: E402
import sys  # noqa: E402

# One BLAS thread unless the station says otherwise, set before numpy loads: the calibrator's
# matrices are small (tens of rows), and a thread pool spinning beside the device threads
# costs more CPU than it saves (an EOL ~15 % more, a fit's batched solves up to twice)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from rig import interrupts  # noqa: E402


def main() -> None:
    interrupts.install()
    try:
        if _early:
            interrupts.on_signal(_early[0], None)  # raises its interrupt
        from rig.cli import main as cli  # the imports a signal may interrupt

        cli()
    except KeyboardInterrupt:  # one that came between the command's own layers
        sys.exit(interrupts.answer(sys.argv[1:]))
    finally:  # the outcome is out and its exit code set: a signal now would only blur them
        interrupts.answered()
        for signum in interrupts.SIGNALS:
            signal.signal(signum, signal.SIG_IGN)


if __name__ == "__main__":
    main()
