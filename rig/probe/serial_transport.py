"""Serial transport: the INC-3AM framed protocol over pyserial (115200 8N1).

Requests carry a sequence number 1…255 and are answered with the same one; a request
without an answer within ``timeout_s`` (wall time) is sent again, ``retries`` times, with
the same sequence number, so a late answer to an earlier attempt is still a valid answer
and answers to abandoned requests are recognised and dropped. A receiving thread splits
the byte stream at 0x00, drops (and counts) frames with bad COBS or CRC, and routes SAMPLE
frames (sequence 0, unsolicited) to the sample queue.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time

import serial

from rig.clock import Clock
from rig.config import SerialConfig
from rig.errors import BadInput
from rig.probe import framing as fr
from rig.probe.errors import ProbeError, ProbeTimeout, SdoAbort
from rig.probe.od import DEVICE_TYPE, where
from rig.probe.transport import RawSample, SampleQueue

_READ_CHUNK_TIMEOUT_S = 0.02
# Replies waiting for their request: one request is in flight at a time, so a handful is
# plenty; a line that floods answers nobody asked for loses its oldest, never our memory.
REPLY_QUEUE_SIZE = 64


class SerialTransport:
    def __init__(self, config: SerialConfig, clock: Clock) -> None:
        if not config.port:
            raise BadInput("probe.serial.port: no serial port configured (e.g. /dev/ttyUSB1)")
        self.name = self.describe(config)
        self.retries = config.retries
        self.samples = SampleQueue()
        self._timeout_s = config.timeout_s
        self._clock = clock
        self._lock = threading.Lock()  # one request at a time
        self._replies: queue.Queue[fr.Frame] = queue.Queue(REPLY_QUEUE_SIZE)
        self._reader = fr.FrameReader()
        self._seq = 0
        self._streaming = False
        self._closing = threading.Event()
        self.stale_replies = 0
        self.unexpected_samples = 0
        try:
            self._port = serial.Serial(
                config.port,
                baudrate=config.baudrate,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=_READ_CHUNK_TIMEOUT_S,
                write_timeout=config.timeout_s,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ProbeError(f"{self.name}: cannot open the port: {exc}") from exc
        self._port.reset_input_buffer()
        self._thread = threading.Thread(target=self._receive, name=f"rx {self.name}", daemon=True)
        self._thread.start()

    @staticmethod
    def describe(config: SerialConfig) -> str:
        return f"serial {config.port}"

    @property
    def bad_frames(self) -> int:
        """Frames dropped for bad COBS or CRC (line noise, resynchronisation)."""
        return self._reader.bad_frames

    # ------------------------------------------------------------------ receiving

    def _receive(self) -> None:
        while not self._closing.is_set():
            try:
                data = self._port.read(max(1, self._port.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                if not self._closing.is_set():
                    self.samples.fail(ProbeError(f"{self.name}: the port failed: {exc}"))
                return
            for frame in self._reader.feed(data) if data else ():
                self._dispatch(frame)

    def _dispatch(self, frame: fr.Frame) -> None:
        if frame.type != fr.SAMPLE:
            while True:  # only this thread puts: once the oldest is out, there is room
                try:
                    self._replies.put_nowait(frame)
                    return
                except queue.Full:
                    with contextlib.suppress(queue.Empty):
                        self._replies.get_nowait()
                        self.stale_replies += 1
        if not self._streaming or len(frame.payload) != fr.SAMPLE_PAYLOAD.size:
            self.unexpected_samples += 1
            return
        counter, ax, ay, az, mx, my, mz, temperature = fr.SAMPLE_PAYLOAD.unpack(frame.payload)
        self.samples.put(
            RawSample(counter, (ax, ay, az), (mx, my, mz), temperature, self._clock.now())
        )

    # ------------------------------------------------------------------ requests

    def _request(
        self,
        ftype: int,
        payload: bytes,
        answer: int,
        what: str,
        attempts: int | None = None,
        timeout_s: float | None = None,
    ) -> fr.Frame:
        attempts = self.retries + 1 if attempts is None else attempts
        timeout_s = self._timeout_s if timeout_s is None else timeout_s
        with self._lock:
            self._seq = self._seq % 255 + 1  # 1…255: SAMPLE frames use 0
            seq = self._seq
            encoded = fr.encode_frame(fr.Frame(ftype, seq, payload))
            while True:  # answers to abandoned requests
                try:
                    self._replies.get_nowait()
                    self.stale_replies += 1
                except queue.Empty:
                    break
            for _ in range(attempts):
                try:
                    self._port.write(encoded)
                except (serial.SerialException, OSError) as exc:
                    raise ProbeError(f"{self.name}: {what}: writing failed: {exc}") from exc
                reply = self._await(seq, timeout_s)
                if reply is None:
                    self._clock.spent(timeout_s)  # what waiting for it takes
                    continue
                if reply.type == fr.ERROR:
                    raise self._abort(reply, what)
                if reply.type != answer:
                    raise ProbeError(f"{self.name}: {what}: the probe answered {reply}")
                return reply
        raise ProbeTimeout(
            f"{self.name}: {what}: no answer in {attempts} attempt(s) of {timeout_s} s"
        )

    def _await(self, seq: int, timeout_s: float) -> fr.Frame | None:
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                reply = self._replies.get(timeout=remaining)
            except queue.Empty:
                return None
            if reply.seq == seq:
                return reply
            self.stale_replies += 1
        return None

    def _abort(self, reply: fr.Frame, what: str) -> ProbeError:
        size = fr.OBJECT_REF.size + fr.ABORT_CODE.size
        if len(reply.payload) != size:
            return ProbeError(f"{self.name}: {what}: malformed ERROR frame {reply}")
        index, subindex = fr.OBJECT_REF.unpack_from(reply.payload)
        (code,) = fr.ABORT_CODE.unpack_from(reply.payload, fr.OBJECT_REF.size)
        return SdoAbort(index, subindex, code, self.name)

    def _object_reply(self, reply: fr.Frame, index: int, subindex: int, what: str) -> bytes:
        if len(reply.payload) < fr.OBJECT_REF.size:
            raise ProbeError(f"{self.name}: {what}: malformed answer {reply}")
        got = fr.OBJECT_REF.unpack_from(reply.payload)
        if got != (index, subindex):
            raise ProbeError(f"{self.name}: {what}: the probe answered for {where(*got)}")
        return reply.payload[fr.OBJECT_REF.size :]

    def detect(self, timeout_s: float) -> bool:
        """An answer to READ 0x1000 within ``timeout_s``, over ``retries + 1`` attempts."""
        attempts = self.retries + 1
        ref = fr.OBJECT_REF.pack(DEVICE_TYPE, 0)
        try:
            self._request(fr.READ, ref, fr.READ_OK, "detect", attempts, timeout_s / attempts)
        except ProbeTimeout:
            return False
        except SdoAbort:
            return True  # a refusal ("busy") is an answer: the probe is there
        return True

    def read_object(self, index: int, subindex: int) -> bytes:
        what = f"READ {where(index, subindex)}"
        reply = self._request(fr.READ, fr.OBJECT_REF.pack(index, subindex), fr.READ_OK, what)
        return self._object_reply(reply, index, subindex, what)

    def write_object(self, index: int, subindex: int, data: bytes) -> None:
        what = f"WRITE {where(index, subindex)}"
        payload = fr.OBJECT_REF.pack(index, subindex) + bytes(data)
        reply = self._request(fr.WRITE, payload, fr.WRITE_OK, what)
        if self._object_reply(reply, index, subindex, what):
            raise ProbeError(f"{self.name}: {what}: WRITE_OK with trailing data {reply}")

    def _stream(self, on: bool) -> None:
        flag = b"\x01" if on else b"\x00"
        reply = self._request(fr.STREAM, flag, fr.STREAM_OK, f"STREAM {int(on)}")
        if reply.payload != flag:
            raise ProbeError(f"{self.name}: STREAM {int(on)} answered with {reply}")

    def start_stream(self) -> None:
        self.samples.reset()
        self._streaming = True
        try:
            self._stream(True)
        except ProbeError:
            self._streaming = False
            raise

    def stop_stream(self) -> None:
        self._streaming = False
        self._stream(False)

    def close(self) -> None:
        with contextlib.suppress(ProbeError):  # best effort: the probe may be gone already
            if self._streaming:
                self.stop_stream()
        self._closing.set()
        self._thread.join(timeout=1.0)
        self._port.close()
