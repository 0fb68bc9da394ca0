"""The INC-3AM as a ``rig.probes`` plugin (entry point ``inc3am``, registered in rig's
``pyproject.toml`` like any other driver). Its settings predate plugins and stay where
they were: ``[probe] interface``, ``[probe.can]``, ``[probe.serial]``; it has no
``[probe.inc3am]`` table."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from calib.model import ProbeCoefficients
    from rig.clock import Clock
    from rig.config import ProbeConfig, StationConfig
    from rig.probe.driver import ProbeDriver
    from rig.sim.probe import SimCanProbe, SimSerialProbe
    from rig.sim.world import World


class Inc3amPlugin:
    name = "inc3am"
    title = "INC-3AM: CANopen (CiA 301) or its framed serial protocol"
    settings = None

    def endpoint(self, config: ProbeConfig) -> str:
        from rig.probe.driver import endpoint

        return endpoint(config)

    def detect_timeout_s(self, config: ProbeConfig) -> float:
        from rig.probe.driver import detect_timeout_s

        return detect_timeout_s(config)

    def open(
        self, config: ProbeConfig, clock: Clock, *, require_present: bool = True
    ) -> ProbeDriver:
        from rig.probe.driver import open_probe

        return open_probe(config, clock, require_present=require_present)

    def simulate(
        self,
        world: World,
        config: StationConfig,
        *,
        can_interface: str = "virtual",
        can_channel: str | None = None,
        **_: Any,
    ) -> SimCanProbe | SimSerialProbe:
        from rig.sim.probe import make_sim_probe

        return make_sim_probe(
            world, config.probe, config.sim.probe, config.records_dir, can_interface,
            can_channel,
        )

    def certificate(self, serial: str, dip_deg: float, total_field_ut: float) -> ProbeCoefficients:
        from rig.sim.probe import certificate
        from rig.sim.world import EarthField

        return certificate(serial, EarthField(dip_deg=dip_deg, total_field_ut=total_field_ut))


DRIVER = Inc3amPlugin()
