"""sd_notify against a real AF_UNIX datagram socket, as systemd listens on one."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.service import sd_notify
from companion.service.sd_notify import Notifier, watchdog_interval


@pytest.fixture
def listener(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(5.0)  # a bound on a failing test, never reached when it passes
    yield sock, str(path)
    sock.close()


def received(sock: socket.socket) -> list[str]:
    return sock.recv(sd_notify.MAX_MESSAGE).decode().split("\n")


def test_each_notification_is_one_datagram(listener: tuple[socket.socket, str]) -> None:
    sock, path = listener
    n = Notifier(path)
    assert n.ready("monitoring 4 motors")
    assert received(sock) == ["READY=1", "STATUS=monitoring 4 motors"]
    assert n.watchdog()
    assert received(sock) == ["WATCHDOG=1"]
    assert n.status("line one\nline two")
    assert received(sock) == ["STATUS=line one line two"]
    assert n.stopping()
    assert received(sock) == ["STOPPING=1"]
    assert (n.sent, n.failures) == (4, 0)
    n.close()


def test_abstract_namespace_socket() -> None:
    name = f"companion-test-{os.getpid()}-{os.urandom(4).hex()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(5.0)
    try:
        n = Notifier("@" + name)
        assert n.watchdog()
        assert received(sock) == ["WATCHDOG=1"]
        n.close()
    finally:
        sock.close()


def test_module_functions_follow_the_environment(
    listener: tuple[socket.socket, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    sock, path = listener
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not sd_notify.ready()  # not under systemd: a no-op
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    assert sd_notify.ready()
    assert received(sock) == ["READY=1"]
    assert sd_notify.watchdog()
    assert received(sock) == ["WATCHDOG=1"]
    assert sd_notify.status("ok")
    assert received(sock) == ["STATUS=ok"]
    assert sd_notify.stopping()
    assert received(sock) == ["STOPPING=1"]
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert not sd_notify.watchdog()


def test_a_vanished_supervisor_is_counted_not_raised(tmp_path: Path) -> None:
    n = Notifier(str(tmp_path / "nobody-listens.sock"))
    assert not n.watchdog()
    assert not n.ready()
    assert (n.sent, n.failures) == (0, 2)
    assert not Notifier("vsock:2:1234").watchdog()  # unsupported form
    assert not Notifier("").watchdog()  # empty = not under systemd
    n.close()


def test_the_socket_coming_back_is_used_again(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    n = Notifier(str(path))
    assert not n.watchdog()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(5.0)
    try:
        assert n.watchdog()
        assert received(sock) == ["WATCHDOG=1"]
    finally:
        sock.close()
        n.close()


def test_watchdog_interval() -> None:
    me = str(os.getpid())
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "5000000"}) == 5.0
    assert watchdog_interval({"WATCHDOG_USEC": "2500000", "WATCHDOG_PID": me}) == 2.5
    assert watchdog_interval({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "-5"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "five"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "100", "WATCHDOG_PID": "x"}) is None
