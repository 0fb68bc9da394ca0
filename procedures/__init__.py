"""procedures: what the station does, in order, as plain functions of a ``Context``.

``PROCEDURES`` lists what `rig run` and the daemon can run, with the devices each needs
and whether it works on the artifacts of an earlier run (``--run RUN_ID``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from procedures.capture import capture
from procedures.eol import eol
from procedures.fit import fit
from procedures.identify import identify
from procedures.verify import verify
from procedures.write import write
from rig.runner import Context, RunOptions


def _then(*steps: Callable[[Context], None]) -> Callable[[Context], None]:
    def run(ctx: Context) -> None:
        for step in steps:
            step(ctx)
            if ctx.failed:
                return

    return run


@dataclass(frozen=True)
class ProcedureInfo:
    name: str
    run: Callable[[Context], None]
    summary: str
    stand: bool  # needs the stand
    probe: bool  # needs the probe
    parent: Literal["none", "required"]  # works on an earlier run's artifacts

    def devices(self, options: RunOptions) -> tuple[bool, bool]:
        """(stand, probe) this procedure needs with these options."""
        if self.name == "verify" and options.offline:
            return False, False
        return self.stand, self.probe


PROCEDURES = {
    p.name: p
    for p in (
        ProcedureInfo("eol", eol, "identify → capture → fit → verify → write", True, True, "none"),
        ProcedureInfo("identify", identify, "read the probe's identity and active calibration",
                      False, True, "none"),
        ProcedureInfo("capture", _then(identify, capture),
                      "capture the calibration pose set into captures.csv", True, True, "none"),
        ProcedureInfo("fit", fit, "fit coefficients to the captures of --run (no devices)",
                      False, False, "required"),
        ProcedureInfo("verify", _then(identify, verify),
                      "verify the coefficients of --run on the validation poses "
                      "(--offline: on its saved validation captures, no devices)",
                      True, True, "required"),
        ProcedureInfo("write", _then(identify, write),
                      "write the verified coefficients of --run to the probe", False, True,
                      "required"),
    )
}
