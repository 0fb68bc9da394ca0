"""A null-modem cable made of two pseudo-terminals, for simulated serial devices.

A pty has one path (the slave, ``/dev/pts/N``) and one file descriptor without a path (the
master). A simulated device and a client both want a path to open with pyserial, so this
makes two ptys and a relay thread that copies bytes between their masters: what one side
writes to its path, the other side reads from its own. Neither end needs to know.

Ptys ignore baud rate, and some kernels refuse parity settings on them (``tcsetattr``
fails with EINVAL for PARENB), so both ends should open them 8N1.
"""

from __future__ import annotations

import contextlib
import os
import pty
import select
import threading
import tty


class PtyPair:
    def __init__(self, name: str = "pty-pair") -> None:
        self._fds: list[int] = []
        try:
            masters, paths = [], []
            for _ in range(2):
                master, slave = pty.openpty()
                self._fds += [master, slave]
                # raw from the start, and the slave held open: without a reader on the slave
                # side, a master read fails with EIO on Linux.
                tty.setraw(slave)
                masters.append(master)
                paths.append(os.ttyname(slave))
            self._stop_r, self._stop_w = os.pipe()
            self._fds += [self._stop_r, self._stop_w]
        except OSError:
            self._close_fds()
            raise
        self._masters = masters
        self.device_path, self.client_path = paths
        self._thread = threading.Thread(target=self._relay, name=name, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        a, b = self._masters
        peer = {a: b, b: a}
        while True:
            readable, _, _ = select.select([a, b, self._stop_r], [], [])
            if self._stop_r in readable:
                return
            for src in readable:
                try:
                    data = os.read(src, 4096)
                except OSError:
                    return
                while data:
                    data = data[os.write(peer[src], data) :]

    def close(self) -> None:
        if self._thread.is_alive():
            os.write(self._stop_w, b"x")
            self._thread.join(timeout=5)
        self._close_fds()

    def _close_fds(self) -> None:
        for fd in self._fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._fds = []

    def __enter__(self) -> PtyPair:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
