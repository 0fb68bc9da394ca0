"""The register map as data: the RS-3 as its datasheet has it, 32-bit codecs, and another
stand described in station.toml with errors that name the key path."""

from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rig import config
from rig.errors import ConfigError
from rig.stand.map import RS3, parse_map


def test_rs3_is_the_datasheet():
    m = RS3
    assert [(a.name, a.base, a.continuous, a.travel_deg) for a in m.axes] == [
        ("azimuth", 0x0100, True, None),
        ("inclination", 0x0200, False, (-95.0, 95.0)),
        ("toolface", 0x0300, True, None),
    ]
    assert m.word_order == "big" and m.unit_deg == 0.001 and m.counts_per_turn == 360_000
    assert (m.registers.stand_status, m.registers.heartbeat, m.registers.firmware) == (0, 1, 2)
    assert m.registers.global_command == 0x0010
    assert m.holding_offsets() == {
        "target": (0, 2), "speed": (2, 2), "accel": (4, 2), "command": (6, 1),
        "inpos_window": (7, 1), "inpos_time": (8, 1),
    }
    assert m.input_offsets() == {
        "actual": (0, 2), "status": (2, 1), "alarm_code": (3, 1), "velocity": (4, 2),
    }
    assert m.input_span() == (0, 6)  # one FC04 reads an axis block
    c, g = m.commands, m.global_commands
    assert (c.move, c.home, c.stop, c.reset) == (1, 2, 3, 4)
    assert (g.start, g.stop, g.reset, g.estop) == (1, 3, 4, 5)
    b = m.status_bits
    assert [b.ready, b.moving, b.in_position, b.homed, b.alarm, b.limit_pos, b.limit_neg,
            b.estop] == list(range(8))
    s = m.stand_status_bits
    assert (s.ready, s.moving, s.alarm, s.estop) == (0, 1, 4, 7)
    assert [m.alarm_meaning(c) for c in (1, 2, 3, 4)] == [
        "over-travel", "stall (following error)", "drive fault", "emergency stop"]
    assert "not homed" in m.exception_meaning(6) and "busy" in m.exception_meaning(6)
    assert "travel" in m.exception_meaning(3)


def test_upper_word_first():
    assert RS3.words(-95_000) == [0xFFFE, 0x8CE8]
    assert RS3.words(359_999) == [0x0005, 0x7E3F]
    assert RS3.value([0xFFFE, 0x8CE8]) == -95_000
    assert RS3.value([0xFFFF, 0xFFFF], signed=False) == 0xFFFF_FFFF


@given(st.integers(-(2**31), 2**31 - 1), st.sampled_from(["big", "little"]))
def test_words_round_trip(value, order):
    m = parse_map({"word_order": order})
    words = m.words(value)
    assert all(0 <= w <= 0xFFFF for w in words)
    assert m.value(words) == value


def test_words_refuse_what_does_not_fit():
    with pytest.raises(ValueError, match="32-bit"):
        RS3.words(2**31)
    with pytest.raises(ValueError, match="32-bit"):
        RS3.words(-1, signed=False)


def test_degrees_and_counts():
    assert RS3.to_counts(12.3456) == 12_346
    assert RS3.to_deg(12_345) == 12.345
    assert parse_map({"unit_deg": 0.0025}).to_deg(3) == 0.0075


def test_another_stand_in_a_table(tmp_path: Path):
    f = tmp_path / "station.toml"
    f.write_text(
        """
[stand.map]
name = "TT-2"
word_order = "little"
unit_deg = 0.01
registers = { global_command = 0x20 }
[stand.map.axes.azimuth]
base = 0x1000
[stand.map.axes.inclination]
base = 0x2000
travel_deg = [-90, 90]
[stand.map.axes.toolface]
base = 0x3000
continuous = false
travel_deg = [-180, 180]
[stand.map.alarms]
7 = "brake fault"
"""
    )
    c = config.load(f)
    m = parse_map(c.stand.map, str(f))
    assert m.name == "TT-2" and m.word_order == "little" and m.counts_per_turn == 36_000
    assert m.registers.global_command == 0x20 and m.registers.firmware == 2  # the rest: RS-3
    assert [a.base for a in m.axes] == [0x1000, 0x2000, 0x3000]
    assert m.axis("toolface").travel_deg == (-180.0, 180.0) and not m.axis("toolface").continuous
    assert m.alarm_meaning(7) == "brake fault"
    assert "not in the TT-2 map" in m.alarm_meaning(1)  # a table replaces the RS-3's alarms
    assert m.words(1) == [1, 0]


@pytest.mark.parametrize(
    ("table", "key", "problem"),
    [
        ("[stand.map.axes.inclination]\ntravel_deg = [90, -90]",
         "stand.map.axes.inclination.travel_deg", "lowest < highest"),
        ("[stand.map.axes.inclination]\ntravel_deg = 95",
         "stand.map.axes.inclination.travel_deg", "[lowest, highest]"),
        ("[stand.map.axes.azimuth]\ntravel_deg = [0, 10]",
         "stand.map.axes.azimuth.travel_deg", "continuous axis has no travel"),
        ("[stand.map.axes.azimuth]\ncontinuous = false",
         "stand.map.axes.azimuth.travel_deg", "needs travel_deg"),
        ("[stand.map.axes.roll]\nbase = 0x400", "stand.map.axes.roll", "unknown key"),
        ("[stand.map.axes.toolface]\nbase = 0x204",
         "stand.map.axes.toolface.base", "both inclination"),
        ("[stand.map]\nword_order = 'middle'", "stand.map.word_order", "'big' or 'little'"),
        ("[stand.map]\nunit_deg = 0.007", "stand.map.unit_deg", "whole number"),
        ("[stand.map]\nflavour = 1", "stand.map.flavour", "unknown key"),
        ("[stand.map.status_bits]\nhomed = 16", "stand.map.status_bits.homed", "0 … 15"),
        ("[stand.map.status_bits]\nhomed = 2", "stand.map.status_bits.homed",
         "2 is already in_position"),
        ("[stand.map.commands]\nstop = 1", "stand.map.commands.stop", "already move"),
        ("[stand.map.alarms]\nbad = 'x'", "stand.map.alarms.bad", "code 1 … 65535"),
        ("[stand.map.axis_registers]\nvelocity = 200", "stand.map.axis_registers",
         "at most 125"),
        ("[stand]\nmap = 'RS-4'", "stand.map", "unknown stand map 'RS-4'"),
        ("[stand]\nmap = 3", "stand.map", "expected a string, got int 3 or expected a table"),
    ],
)
def test_map_errors_name_the_key_path(tmp_path: Path, table, key, problem):
    f = tmp_path / "station.toml"
    f.write_text(table)
    with pytest.raises(ConfigError) as err:
        config.load(f)
    assert err.value.file == str(f)
    assert err.value.key_path == key
    assert problem in err.value.problem
