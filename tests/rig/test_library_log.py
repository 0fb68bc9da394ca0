"""The libraries' log lines folded: a silent stand, through the real pymodbus stack, is one
warning per device and cause in the daemon's log, not an ERROR per request."""

import logging
import socket
import threading

import pymodbus.logging as pymodbus_log
import pytest

from rig.clock import VirtualClock
from rig.config import StandConfig
from rig.library_log import FoldLibraryLog, cause, speaking_for
from rig.stand.driver import ModbusStand
from rig.stand.errors import NoAnswer


class Lines(logging.Handler):
    def __init__(self, fold: FoldLibraryLog) -> None:
        super().__init__(logging.DEBUG)
        self.addFilter(fold)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture
def silent_stand():
    """A TCP port that accepts connections and never answers a byte."""
    server = socket.create_server(("127.0.0.1", 0))
    held, stop = [], threading.Event()

    def accept():
        server.settimeout(0.05)
        while not stop.is_set():
            try:
                held.append(server.accept()[0])
            except TimeoutError:
                continue
            except OSError:
                return

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield server.getsockname()[1]
    stop.set()
    thread.join(5)
    for c in held:
        c.close()
    server.close()


def test_a_silent_stand_is_one_warning_per_cause_not_an_error_per_request(silent_stand,
                                                                          monkeypatch):
    # pymodbus drops a line that repeats its last one, process-wide: a stand silent in an
    # earlier test of this worker would leave this one with nothing to fold
    monkeypatch.setattr(pymodbus_log.Log, "last_log_text", "")
    monkeypatch.setattr(pymodbus_log.Log, "repeat_log", False)
    fold = FoldLibraryLog(window_s=1e9, clock=lambda: 0.0)
    lines = Lines(fold)
    root = logging.getLogger()
    root.addHandler(lines)
    try:
        config = StandConfig(host="127.0.0.1", port=silent_stand, timeout_s=0.05, retries=2,
                             retry_backoff_s=0.0)
        for _ in range(4):  # the daemon tries to open it again and again
            with pytest.raises(NoAnswer):
                ModbusStand(config, VirtualClock())
    finally:
        root.removeHandler(lines)
    library = [r for r in lines.records if r.name.startswith("pymodbus")]
    assert library, "pymodbus said nothing: the test would prove nothing"
    device = f"stand at modbus-tcp 127.0.0.1:{silent_stand}"
    assert all(r.levelno == logging.WARNING for r in library)
    assert all(r.getMessage().startswith(device + ": ") for r in library)
    said = [r.getMessage() for r in library]
    assert len(said) == len(set(said))  # each cause once, however many requests failed
    assert len(library) < 12 / 2  # 4 opens × 3 attempts: folded


def test_a_cause_is_said_again_after_the_window_with_the_count_folded_into_it():
    now = [0.0]
    fold = FoldLibraryLog(window_s=60.0, clock=lambda: now[0])
    log = logging.getLogger("pymodbus.logging")

    def said(message: str) -> str | None:
        record = log.makeRecord(log.name, logging.ERROR, __file__, 1, message, (), None)
        return record.getMessage() if fold.filter(record) else None

    with speaking_for("thermal sleeve at modbus-tcp 10.0.0.7:502 device 2"):
        first = said("No response received after 3 retries, 0x01 0x04 0x00 0x10")
        assert first.startswith("thermal sleeve at modbus-tcp 10.0.0.7:502 device 2: No "
                                "response received after N retries")
        assert "0x" not in first  # no frame dumps
        assert said("No response received after 2 retries, 0x01 0x03") is None
        assert said("Repeating....") is None  # pymodbus's own folding counts as one more
        now[0] = 61.0
        again = said("No response received after 3 retries")
        assert "2 more like it before this" in again
    # a line no driver named is the library's own
    assert said("Connection to (10.0.0.8, 502) failed").startswith("pymodbus: Connection")
    other = logging.getLogger("rig.daemon").makeRecord("rig.daemon", logging.ERROR, "", 1,
                                                      "x", (), None)
    assert fold.filter(other) and other.levelno == logging.ERROR  # ours are left alone


def test_the_cause_is_the_message_without_its_numbers_and_dumps():
    assert cause("recv: 0x1 0x3 0x2 0x0 0x5 old_data:  addr=None") == "recv: … old_data: addr=None"
    assert cause("timeout after 1.25 s on 10 frames") == "timeout after N s on N frames"
