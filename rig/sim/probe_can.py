"""The simulated INC-3AM on CAN: a canopen ``LocalNode`` on a python-can bus.

Any python-can interface works; ``virtual`` (the default) is in-process, for tests and
dry runs. Each power-on session joins the bus with a fresh node: boot-up message,
pre-operational, heartbeat every 0x1017 ms; TPDO1…3 per sample while operational; no
SDO answers while stopped. Power-off leaves the bus (silence).
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import os
import struct
import threading

import can
import canopen
from canopen import LocalNode
from canopen.sdo import SdoServer
from canopen.sdo.exceptions import SdoAbortedError

from rig.config import ProbeConfig, SimProbeConfig
from rig.errors import DeviceError
from rig.probe import od as odm
from rig.sim.probe_core import PowerLost, ProbeFirmware, SimProbe, SimSample
from rig.sim.world import World

_XYZ_COUNTER = struct.Struct("<hhhH")
_TEMP_COUNTER = struct.Struct("<hH")
_SDO_INITIATE = (0x40, 0x20)  # upload / download initiate requests (CiA 301 ccs)
_GENERAL_ERROR = 0x08000000
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x81, 0x82
_channels = itertools.count(1)

# python-can's virtual bus deep-copies every frame for each receiver. copy.deepcopy has no
# copier for a bytearray (a frame's data) and falls back to __reduce_ex__, whose slot-name
# lookup cannot be cached on a built-in type and walks its MRO each time: 13 µs of a
# frame's 16. A bytearray's deep copy is bytearray(x), registered as copy registers the
# other built-in types (a qualification streams some 20,000 frames).
copy._deepcopy_dispatch.setdefault(bytearray, lambda x, memo: bytearray(x))  # type: ignore[attr-defined]


class _ProbeSdoServer(SdoServer):
    """canopen's SDO server, silent when the probe is off or NMT-stopped, and "busy"
    while the busy fault lasts."""

    def __init__(self, node: _ProbeNode) -> None:
        super().__init__(0x600 + node.id, 0x580 + node.id, node)
        self._probe_node = node

    def _answering(self) -> bool:
        return self._probe_node.firmware.alive and self._probe_node.nmt.state != "STOPPED"

    def on_request(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self._answering():
            return
        self._probe_node.hw.reply_delay()
        if data[0] & 0xE0 in _SDO_INITIATE and self._probe_node.hw.busy():
            _, self._index, self._subindex = struct.unpack_from("<BHB", data)
            self.abort(odm.ABORT_BUSY)
            return
        super().on_request(can_id, data, timestamp)

    def send_response(self, response: bytes) -> None:
        if self._answering():
            super().send_response(response)


class _ProbeNode(LocalNode):
    """A LocalNode whose objects are the firmware's."""

    def __init__(self, firmware: ProbeFirmware, hw: SimProbe) -> None:
        super().__init__(hw.node_id, firmware.od)
        self.firmware, self.hw = firmware, hw
        self.sdo = _ProbeSdoServer(self)

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        return self.firmware.read_object(index, subindex)

    def set_data(
        self, index: int, subindex: int, data: bytes, check_writable: bool = False
    ) -> None:
        try:
            self.firmware.write_object(index, subindex, bytes(data))
        except PowerLost:
            raise SdoAbortedError(_GENERAL_ERROR) from None  # never sent: the probe is off
        obj = self._find_object(index, subindex)
        for callback in self._write_callbacks:  # 0x1017 restarts the heartbeat
            callback(index=index, subindex=subindex, od=obj, data=data)


class SimCanProbe(SimProbe):
    interface = "can"

    def __init__(
        self,
        world: World,
        settings: SimProbeConfig,
        *,
        can_interface: str = "virtual",
        channel: str | None = None,
        bitrate: int = 250_000,
        node_id: int = odm.DEFAULT_NODE_ID,
        counter_start: int = 0,
    ) -> None:
        self.can_interface = can_interface
        self.channel = channel or f"rig-sim-probe-{os.getpid()}-{next(_channels)}"
        self.bitrate = bitrate
        self.endpoint = f"{can_interface}:{self.channel}"
        self._network: canopen.Network | None = None
        self._node: _ProbeNode | None = None
        self._cob_ids: tuple[int, int, int] = (0, 0, 0)
        super().__init__(world, settings, node_id, counter_start)

    def probe_config(self, base: ProbeConfig | None = None) -> ProbeConfig:
        """The station's probe config pointing at this simulated probe."""
        base = base or ProbeConfig()
        can_config = dataclasses.replace(
            base.can,
            interface=self.can_interface,
            channel=self.channel,
            bitrate=self.bitrate,
            node_id=self.node_id,
        )
        return dataclasses.replace(base, interface="can", can=can_config)

    def _attach(self, firmware: ProbeFirmware) -> None:
        network = canopen.Network()
        network.NOTIFIER_CYCLE = 0.1
        try:
            network.connect(
                interface=self.can_interface, channel=self.channel, bitrate=self.bitrate
            )
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceError(f"simulated probe: cannot open CAN {self.endpoint}: {exc}") from exc
        node = _ProbeNode(firmware, self)
        network[node.id] = node
        network.subscribe(0, lambda can_id, data, t: self._on_nmt(node, data))
        self._cob_ids = tuple(firmware.od[0x1800 + i][1].default & 0x7FF for i in range(3))  # type: ignore[assignment]
        self._network, self._node = network, node
        node.nmt.send_command(NMT_RESET_NODE)  # initialising: the boot-up message
        node.nmt.send_command(0x80)  # pre-operational: the heartbeat starts

    def _detach(self, firmware: ProbeFirmware) -> None:
        network, node = self._network, self._node
        self._network = self._node = None
        if node is not None:
            node.nmt.stop_heartbeat()
        if network is not None:
            network.disconnect()

    def _on_nmt(self, node: _ProbeNode, data: bytes) -> None:
        command, target = data[0], data[1]
        if target not in (0, node.id) or not node.firmware.alive:
            return
        if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            threading.Thread(target=self.reboot, name="sim probe NMT reset", daemon=True).start()
            return
        node.firmware.set_streaming(node.nmt.state == "OPERATIONAL")  # updated by canopen

    def emit(self, sample: SimSample) -> None:
        network = self._network
        if network is None:
            return
        frames = (
            _XYZ_COUNTER.pack(*sample.acc, sample.counter),
            _XYZ_COUNTER.pack(*sample.mag, sample.counter),
            _TEMP_COUNTER.pack(sample.temperature_raw, sample.counter),
        )
        whole = True
        for i, (cob_id, data) in enumerate(zip(self._cob_ids, frames, strict=True)):
            if self.lose(self.faults.drop_rate):
                self.stats.frames_dropped += 1
                whole = whole and i == 2  # without TPDO3 the sample is still whole
                continue
            try:
                network.send_message(cob_id, data)
            except (can.CanError, RuntimeError):
                return  # the bus went away under us (power-off in progress)
            self.stats.frames_sent += 1
        if not whole:
            self.sample_lost(sample)
