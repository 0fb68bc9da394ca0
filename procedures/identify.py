"""Identify: who is in the fixture. Reads the probe's identity twice (its serial validated
before it is used anywhere, and the same both times: a serial that changes between reads
would file the records under the wrong probe), refuses an unexpected probe, and notes its
active calibration."""

from __future__ import annotations

from rig.devices import SERIAL_PATTERN, ProbeError, SerialUnreadable
from rig.errors import BadInput
from rig.runner import Context


def identify(ctx: Context, expected_serial: str | None = None) -> None:
    """Read who is in the fixture; refuse any probe but ``expected_serial`` (or the run's
    ``--serial``, or the probe of the run it came from)."""
    probe = ctx.need_probe()
    with ctx.step("identify") as step:
        try:
            identity = probe.identify()
            source = "probe"
        except SerialUnreadable as exc:
            if not ctx.config.operator.scan_unreadable_serial:
                raise
            label = ctx.ask(
                f"The probe's serial number cannot be read ({exc}): scan the label on the probe",
                key="scan-serial", pattern=SERIAL_PATTERN.pattern, placeholder="PR-nnnnnn",
            )
            identity = probe.identify(label_serial=label)
            source = "label"
        again = probe.identify(label_serial=identity.serial if source == "label" else None)
        if again.serial != identity.serial:
            raise ProbeError(
                f"the probe's serial reads {identity.serial}, then {again.serial}: its "
                "identity cannot be trusted; nothing was done to it"
            )
        # a rerun works on one probe's artifacts: only that probe may be in the fixture
        parent_serial = ((ctx.parent or {}).get("probe") or {}).get("serial")
        expected = expected_serial or ctx.options.expected_serial or parent_serial
        if expected is not None and identity.serial != expected:
            ctx.set_identity(identity)  # it was read: the refusal is filed under this probe
            step.record["data"].update(serial=identity.serial, expected_serial=expected)
            raise BadInput(
                f"the probe in the fixture is {identity.serial}, expected {expected}: "
                "nothing was done to it"
            )
        ctx.set_identity(identity)
        active = probe.read_active_calibration()
        ctx.results["as_found"] = active  # verify judges it too: the "as found" results
        step.record["data"].update(
            serial=identity.serial,
            serial_from=source,
            firmware=identity.firmware,
            device_name=identity.device_name,
            acc_counts_per_g=identity.acc_counts_per_g,
            mag_counts_per_ut=identity.mag_counts_per_ut,
            active_slot=active.slot,
            active_sequence=active.sequence,
            active_crc=f"0x{active.crc:08X}",
            counts_range=list(probe.capabilities.counts_range),
        )
        ctx.emit("message", text=f"probe {identity.serial}, firmware {identity.firmware}")
