"""Drivers broken on purpose, one integration bug each (see README.md): registered by the
tests in-process with ``rig.plugins.registered(group, PROBES)``."""

PROBES = {
    name: f"rig_probe_broken.probes:{attr}"
    for name, attr in (
        ("ascii-decitesla", "DECITESLA"), ("ascii-nanotesla", "NANOTESLA"),
        ("ascii-undone", "UNDONE"), ("ascii-staged", "STAGED"), ("ascii-rollback", "ROLLBACK"),
        ("ascii-stale", "STALE"), ("ascii-counter8", "COUNTER8"), ("ascii-kelvin", "KELVIN"),
        ("ascii-layout2", "LAYOUT2"), ("ascii-serial", "SERIAL"), ("ascii-timeout", "TIMEOUT"),
        ("ascii-none", "NONE"), ("ascii-1000", "FINE_1000"), ("ascii-noout", "NO_OUTPUT"),
    )
}
STANDS = {"rs3-radians": "rig_probe_broken.stands:RADIANS"}
BROKEN = tuple(n for n in PROBES if n not in ("ascii-1000", "ascii-noout"))
