"""The deployment tests' own support code: starting daemons that cannot bind port 0."""

from __future__ import annotations

import socket
from collections.abc import Sequence

import pytest

from tests.deploy.support import start_on_free_ports


class FakeDaemon:
    """Binds its ports like nginx does: all of them, or exits saying which is in use."""

    def __init__(self, ports: Sequence[int]) -> None:
        self.ports = list(ports)
        self.sockets: list[socket.socket] = []
        self.output = ""
        try:
            for port in ports:
                s = socket.socket()
                self.sockets.append(s)
                s.bind(("127.0.0.1", port))
                s.listen()
        except OSError as exc:
            self.output = f"[emerg] bind() to 127.0.0.1:{port} failed ({exc.errno}: Address already in use)"
            self.stop()

    def alive(self) -> bool:
        return bool(self.sockets)

    def log(self) -> str:
        return self.output

    def stop(self) -> None:
        for s in self.sockets:
            s.close()
        self.sockets = []


def test_a_port_taken_between_pick_and_bind_is_retried_on_new_ports() -> None:
    squatters: list[socket.socket] = []
    started: list[FakeDaemon] = []

    def start(ports: Sequence[int]) -> FakeDaemon:
        if len(started) < 2:  # someone else binds the picked port first, twice
            squatter = socket.socket()
            squatter.bind(("127.0.0.1", ports[1]))
            squatters.append(squatter)
        started.append(FakeDaemon(ports))
        return started[-1]

    try:
        daemon, ports = start_on_free_ports(start, 2, lambda p: True, "fake", timeout=5)
        assert len(started) == 3 and daemon is started[-1] and daemon.alive()
        assert ports == daemon.ports and ports[1] not in {s.getsockname()[1] for s in squatters}
        daemon.stop()
    finally:
        for s in squatters:
            s.close()


def test_other_failures_are_not_retried() -> None:
    class Broken(FakeDaemon):
        def __init__(self, ports: Sequence[int]) -> None:
            super().__init__(ports)
            self.stop()
            self.output = "[emerg] unknown directive"

    with pytest.raises(AssertionError, match="unknown directive"):
        start_on_free_ports(Broken, 1, lambda p: True, "broken", timeout=5)
    with pytest.raises(AssertionError, match="not up within"):
        start_on_free_ports(FakeDaemon, 1, lambda p: False, "never up", timeout=0.5)
