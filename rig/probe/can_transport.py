"""CANopen transport: canopen over python-can, any python-can interface.

The probe is detected by its heartbeat (0x700 + node id); objects go over SDO
(expedited or segmented, canopen's client); streaming is NMT start / enter
pre-operational (NMT *stop* would silence SDO as well, CiA 301) and the three TPDOs,
which are read from the probe over SDO and checked against the datasheet's layout
before they are trusted. A sample is whole when TPDO1 (acc) and TPDO2 (mag) with the
same counter have arrived; TPDO3 adds its temperature.
"""

from __future__ import annotations

import contextlib
import queue
import struct
import threading
import time
from collections.abc import Callable
from typing import TypeVar

import can
import canopen
from canopen.objectdictionary import ObjectDictionary
from canopen.pdo.base import PdoMap
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from rig.clock import Clock
from rig.config import CanConfig
from rig.probe import od as odm
from rig.probe.errors import ProbeError, ProbeRebooted, ProbeTimeout, SdoAbort
from rig.probe.transport import COUNTER_MODULO, RawSample, SampleQueue

NMT_START = 0x01
NMT_ENTER_PRE_OPERATIONAL = 0x80
_XYZ_COUNTER = struct.Struct("<hhhH")  # TPDO1 and TPDO2: three INTEGER16, the counter
_TEMP_COUNTER = struct.Struct("<hH")  # TPDO3: temperature, the counter
_T = TypeVar("_T")

ACC, MAG, TEMPERATURE = "acc", "mag", "temperature"


class PdoPairer:
    """Pairs the three TPDOs of a sample by their counter.

    A sample is emitted once all three parts arrived, or, missing only its temperature,
    when a later sample's first frame shows the temperature will not come (it then
    carries the latest temperature received). A sample without acc or mag is dropped
    and shows up downstream as a counter gap.
    """

    def __init__(self, window: int = 8) -> None:
        self._pending: dict[int, dict[str, object]] = {}
        self._window = window
        self._last_temperature: int | None = None

    def feed(self, kind: str, counter: int, value: object) -> list[tuple]:
        """Add one TPDO's content; returns whole samples (counter, acc, mag, temperature)."""
        out = []
        for c in list(self._pending):
            if c != counter and 0 < (counter - c) % COUNTER_MODULO < COUNTER_MODULO // 2:
                out += self._finish(c, self._pending.pop(c))
        entry = self._pending.setdefault(counter, {})
        entry[kind] = value
        if kind == TEMPERATURE:
            self._last_temperature = value  # type: ignore[assignment]
        if len(entry) == 3:
            out += self._finish(counter, self._pending.pop(counter))
        while len(self._pending) > self._window:
            self._pending.pop(next(iter(self._pending)))
        return out

    def _finish(self, counter: int, entry: dict[str, object]) -> list[tuple]:
        if ACC not in entry or MAG not in entry:
            return []
        temperature = entry.get(TEMPERATURE, self._last_temperature)
        return [(counter, entry[ACC], entry[MAG], temperature)]


class CanTransport:
    def __init__(self, config: CanConfig, clock: Clock, od: ObjectDictionary | None = None) -> None:
        self.name = self.describe(config)
        self.retries = config.retries
        self.samples = SampleQueue()
        self._clock = clock
        self._lock = threading.Lock()  # one SDO transfer at a time
        self._pair_lock = threading.Lock()
        self._pairer = PdoPairer()
        self._streaming = False
        self._pdos_ready = False
        self.malformed_frames = 0
        self.boot_ups = 0
        self._last_heartbeat: float | None = None  # wall time
        self._heard = threading.Event()  # a heartbeat since the line was opened, or closed
        self._closed = False
        self._network = canopen.Network()
        self._network.NOTIFIER_CYCLE = 0.1  # how long closing waits for the receive thread
        try:
            self._network.connect(
                interface=config.interface, channel=config.channel, bitrate=config.bitrate
            )
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise ProbeError(f"{self.name}: cannot open the CAN interface: {exc}") from exc
        self._node = canopen.RemoteNode(config.node_id, od or odm.load_od(config.node_id))
        self._network.add_node(self._node)
        self._node.sdo.RESPONSE_TIMEOUT = config.sdo_timeout_s
        self._node.sdo.MAX_RETRIES = config.retries + 1  # attempts, in canopen's terms
        self._node.nmt.add_heartbeat_callback(self._on_heartbeat)
        self._listening_since = time.monotonic()  # every heartbeat from now on is heard

    @staticmethod
    def describe(config: CanConfig) -> str:
        return f"CAN {config.interface}:{config.channel} node 0x{config.node_id:02X}"

    # ------------------------------------------------------------------ objects

    def detect(self, timeout_s: float) -> bool:
        """Heard (heartbeat or boot-up) within the last ``timeout_s`` of listening: the
        heartbeat consumer's view of presence. A line listened to for that long is
        answered at once (silent that long, the probe has left); one opened more recently
        is listened to for the rest of it."""
        now = time.monotonic()
        last = self._last_heartbeat
        if last is not None and now - last <= timeout_s:
            return True
        remaining = timeout_s - (now - self._listening_since)
        if remaining <= 0:
            return False
        # never heard (or it would have answered above): the first heartbeat, or close
        return self._heard.wait(remaining) and not self._closed

    def read_object(self, index: int, subindex: int) -> bytes:
        return self._sdo(
            index, subindex, lambda: bytes(self._node.sdo.upload(index, subindex)), again=True
        )

    def write_object(self, index: int, subindex: int, data: bytes) -> None:
        self._sdo(index, subindex, lambda: self._node.sdo.download(index, subindex, data))

    def _resynced(self, transfer: Callable[[], _T], again: bool) -> _T:
        """One SDO transfer, clear of stale answers. canopen resends a request whose answer
        is late; when both answers come, the second waits in the queue and is taken for
        the next request's (another object's value, or an answer of another kind), which
        happens only on a slow host. Whatever is queued is drained; a read (``again``) is
        taken again, a write is not repeated (its effect is unknown: the caller reads
        back)."""
        with self._lock:
            try:
                return transfer()
            except SdoCommunicationError as exc:
                if "No SDO response" in str(exc):
                    raise
                self._node.sdo.responses = queue.Queue()
                if not again:
                    raise
                return transfer()

    def _sdo(
        self, index: int, subindex: int, transfer: Callable[[], _T], again: bool = False
    ) -> _T:
        try:
            return self._resynced(transfer, again)
        except SdoAbortedError as exc:
            raise SdoAbort(index, subindex, exc.code, self.name) from None
        except SdoCommunicationError as exc:
            what = f"{self.name}: SDO {odm.where(index, subindex)}"
            if "No SDO response" in str(exc):
                sdo = self._node.sdo
                self._clock.spent(sdo.RESPONSE_TIMEOUT * sdo.MAX_RETRIES)
                raise ProbeTimeout(
                    f"{what}: no answer within {self._node.sdo.RESPONSE_TIMEOUT} s "
                    f"({self._node.sdo.MAX_RETRIES} attempts)"
                ) from None
            raise ProbeError(f"{what}: {exc}") from None
        except can.CanError as exc:
            raise ProbeError(f"{self.name}: sending on the bus failed: {exc}") from exc

    # ------------------------------------------------------------------ streaming

    def start_stream(self) -> None:
        if not self._pdos_ready:
            self._setup_pdos()
        with self._pair_lock:
            self._pairer = PdoPairer()
        self.samples.reset()
        self._streaming = True
        self._nmt(NMT_START)

    def stop_stream(self) -> None:
        self._streaming = False
        self._nmt(NMT_ENTER_PRE_OPERATIONAL)
        # one SDO round trip after the NMT frame: the probe has taken the command when it
        # answers (the bus keeps the order), so a probe left streaming cannot flood the bus
        # with a long wait's samples (a simulated one, on a virtual clock that jumps)
        with contextlib.suppress(ProbeError):
            self.read_object(odm.HEARTBEAT_TIME, 0)

    def _nmt(self, command: int) -> None:
        try:
            self._node.nmt.send_command(command)
        except can.CanError as exc:
            raise ProbeError(f"{self.name}: NMT command 0x{command:02X} failed: {exc}") from exc

    def _setup_pdos(self) -> None:
        """Read the TPDO configuration from the probe and check it is the datasheet's."""
        try:
            self._resynced(self._node.tpdo.read, again=True)
        except SdoAbortedError as exc:
            raise ProbeError(f"{self.name}: reading the TPDO configuration: {exc}") from None
        except SdoCommunicationError as exc:
            raise ProbeTimeout(f"{self.name}: reading the TPDO configuration: {exc}") from None
        for number, (cob_base, entries) in odm.TPDO_LAYOUT.items():
            pdo = self._node.tpdo[number]
            found = [(v.index, v.subindex) for v in pdo.map]
            sizes = {v.length for v in pdo.map}
            expected_cob = cob_base + self._node.id
            if (
                not pdo.enabled
                or pdo.cob_id != expected_cob
                or found != list(entries)
                or sizes != {16}
            ):
                raise ProbeError(
                    f"{self.name}: TPDO{number} is COB-ID 0x{pdo.cob_id or 0:X} "
                    f"{'enabled' if pdo.enabled else 'disabled'} mapping "
                    f"{[odm.where(*e) for e in found]}; the INC-3AM datasheet has COB-ID "
                    f"0x{expected_cob:X} mapping {[odm.where(*e) for e in entries]}"
                )
        self._node.tpdo[1].add_callback(lambda m: self._on_pdo(m, ACC, _XYZ_COUNTER))
        self._node.tpdo[2].add_callback(lambda m: self._on_pdo(m, MAG, _XYZ_COUNTER))
        self._node.tpdo[3].add_callback(lambda m: self._on_pdo(m, TEMPERATURE, _TEMP_COUNTER))
        self._pdos_ready = True

    def _on_pdo(self, pdo: PdoMap, kind: str, layout: struct.Struct) -> None:
        if not self._streaming:
            return
        if len(pdo.data) != layout.size:
            self.malformed_frames += 1
            return
        *values, counter = layout.unpack(pdo.data)
        value = values[0] if kind == TEMPERATURE else tuple(values)
        with self._pair_lock:
            whole = self._pairer.feed(kind, counter, value)
        for c, acc, mag, temperature in whole:
            self.samples.put(RawSample(c, acc, mag, temperature, self._clock.now()))
        self.samples.saw(counter)

    def _on_heartbeat(self, state: int) -> None:
        self._last_heartbeat = time.monotonic()
        self._heard.set()
        if state == 0:  # boot-up: the probe restarted, streaming and settings are gone
            self.boot_ups += 1
            if self._streaming:
                self.samples.fail(
                    ProbeRebooted(f"{self.name}: the probe rebooted (boot-up) while streaming")
                )

    def close(self) -> None:
        self._closed = True
        self._heard.set()  # a presence look in another thread ends now (the daemon stopping)
        try:
            with contextlib.suppress(ProbeError):  # best effort: the bus may be gone already
                if self._streaming:
                    self.stop_stream()
        finally:
            self._network.disconnect()
