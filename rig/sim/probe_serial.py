"""The simulated INC-3AM on a serial line: the framed protocol on a pty pair.

The station opens ``endpoint`` (the pty's slave side, e.g. /dev/pts/7, known once
started) with pyserial, exactly as it would open /dev/ttyUSB1. The line outlives power
cycles; a probe that is off (removed, rebooting) reads and ignores everything and sends
nothing.
"""

from __future__ import annotations

import dataclasses
import os
import select
import threading
import tty

from canopen.sdo.exceptions import SdoAbortedError

from rig.config import ProbeConfig, SimProbeConfig
from rig.probe import framing as fr
from rig.probe import od as odm
from rig.sim.probe_core import ABORT_RANGE, PowerLost, ProbeFirmware, SimProbe, SimSample
from rig.sim.world import World

ABORT_UNKNOWN_COMMAND = 0x05040001
# A host that leaves the line unread loses frames, as a real UART's buffer overflows —
# judged only where the line's time is wall time (``rig sim``), and then far above a loaded
# machine's pauses. On the virtual clock a full line waits for the host: the samples of a
# window fall due at once (the station moves the clock to its end) and a loaded host reads
# them late in wall time, which is no stand time at all.
_WRITE_STALL_S = 5.0
_WRITE_SLICE_S = 0.05  # how often a waiting write looks whether the line was stopped


class SimSerialProbe(SimProbe):
    interface = "serial"

    def __init__(
        self,
        world: World,
        settings: SimProbeConfig,
        *,
        node_id: int = odm.DEFAULT_NODE_ID,
        counter_start: int = 0,
    ) -> None:
        self._master = self._slave = -1
        self._write_lock = threading.Lock()
        self._merged = False
        self._frames = fr.FrameReader()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        super().__init__(world, settings, node_id, counter_start)

    def probe_config(self, base: ProbeConfig | None = None) -> ProbeConfig:
        """The station's probe config pointing at this simulated probe."""
        base = base or ProbeConfig()
        serial = dataclasses.replace(base.serial, port=self.endpoint)
        return dataclasses.replace(base, interface="serial", serial=serial)

    @property
    def bad_frames(self) -> int:
        """Frames from the host dropped for bad COBS or CRC."""
        return self._frames.bad_frames

    # ------------------------------------------------------------------ the line

    def _serve(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                return  # closed under us
            for frame in self._frames.feed(data):
                self._handle(frame)

    def _handle(self, frame: fr.Frame) -> None:
        firmware = self.firmware
        if firmware is None or not firmware.alive:
            return  # off: silence
        self.reply_delay()
        reply = self._answer(firmware, frame)
        if reply is not None and firmware.alive:
            self._send(fr.encode_frame(reply))

    def _answer(self, firmware: ProbeFirmware, frame: fr.Frame) -> fr.Frame | None:
        payload, ref = frame.payload, fr.OBJECT_REF
        index, subindex = ref.unpack_from(payload) if len(payload) >= ref.size else (0, 0)
        try:
            if frame.type == fr.READ and len(payload) == ref.size:
                if self.busy():
                    raise SdoAbortedError(odm.ABORT_BUSY)
                data = firmware.read_object(index, subindex)
                return fr.Frame(fr.READ_OK, frame.seq, payload + data)
            if frame.type == fr.WRITE and len(payload) >= ref.size:
                if self.busy():
                    raise SdoAbortedError(odm.ABORT_BUSY)
                firmware.write_object(index, subindex, payload[ref.size :])
                return fr.Frame(fr.WRITE_OK, frame.seq, payload[: ref.size])
            if frame.type == fr.STREAM:
                if payload not in (b"\x00", b"\x01"):
                    raise SdoAbortedError(ABORT_RANGE)
                firmware.set_streaming(payload == b"\x01")
                return fr.Frame(fr.STREAM_OK, frame.seq, payload)
            raise SdoAbortedError(ABORT_UNKNOWN_COMMAND)
        except SdoAbortedError as exc:
            body = ref.pack(index, subindex) + fr.ABORT_CODE.pack(exc.code)
            return fr.Frame(fr.ERROR, frame.seq, body)
        except PowerLost:
            return None

    def _send(self, frame: bytes) -> bool:
        """Put a frame on the line (the corrupt fault may garble it); True if it can arrive:
        intact, and not run into by a previous frame whose delimiter was garbled."""
        with self._write_lock:
            data = self.garble(frame)
            intact = data == frame and not self._merged
            self._merged = data[-1] != 0  # no delimiter: the next frame runs into this one
            view = memoryview(data)
            unread_s = 0.0  # wall time the line has been full
            while view:
                try:
                    written = os.write(self._master, view)
                except BlockingIOError:
                    _, ready, _ = select.select([], [self._master], [], _WRITE_SLICE_S)
                    if ready:
                        unread_s = 0.0
                        continue
                    unread_s += _WRITE_SLICE_S
                    if self._stop.is_set() or (
                        not self.world.clock.virtual and unread_s >= _WRITE_STALL_S
                    ):
                        self.stats.line_overflows += 1
                        if len(view) < len(data):  # a piece is out: the next frame runs into it
                            self._merged = True
                        return False
                    continue
                except OSError:
                    return False  # the line is closed
                view = view[written:]
        self.stats.frames_sent += 1
        return intact

    def emit(self, sample: SimSample) -> None:
        if self.lose(self.faults.drop_rate):
            self.stats.frames_dropped += 1
            self.sample_lost(sample)
            return
        payload = fr.SAMPLE_PAYLOAD.pack(
            sample.counter, *sample.acc, *sample.mag, sample.temperature_raw
        )
        if not self._send(fr.encode_frame(fr.Frame(fr.SAMPLE, 0, payload))):
            self.sample_lost(sample)

    def _attach(self, firmware: ProbeFirmware) -> None:
        """Nothing to do: the line is always there."""

    def _detach(self, firmware: ProbeFirmware) -> None:
        """Nothing to do: the line stays; the firmware is gone."""

    def _open_line(self) -> None:
        if self._thread is not None:
            return
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        # Keeping the slave open ourselves keeps the line up while no station has it open.
        self._master, self._slave = master, slave
        self.endpoint = os.ttyname(slave)
        self._thread = threading.Thread(target=self._serve, name="sim probe serial", daemon=True)
        self._thread.start()

    def _close_line(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self._master, self._slave):
            os.close(fd)
