"""sd_notify client against a real AF_UNIX datagram socket playing systemd."""

from __future__ import annotations

import os
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from onboard.io.sdnotify import Notifier, format_message


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    """The fake systemd side: a bound datagram socket on a file-system path."""
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield sock, path
    sock.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[socket.socket, str]]:
    """The fake systemd side on a Linux abstract socket (``@name`` in NOTIFY_SOCKET)."""
    name = f"flycrane-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    yield sock, "@" + name
    sock.close()


def test_path_socket_receives_ready_status_watchdog_stopping(
    path_socket: tuple[socket.socket, str],
) -> None:
    server, address = path_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": address})
    assert notifier.enabled
    assert notifier.send(READY=1, STATUS="connected")
    assert server.recv(4096) == b"READY=1\nSTATUS=connected"
    assert notifier.send(WATCHDOG=1)
    assert server.recv(4096) == b"WATCHDOG=1"
    assert notifier.status("tick 42\nsecond line")
    assert server.recv(4096) == b"STATUS=tick 42 second line"
    assert notifier.stopping()
    assert server.recv(4096) == b"STOPPING=1"
    assert notifier.sent == 4
    assert notifier.errors == 0
    notifier.close()


def test_notify_is_fire_and_forget(path_socket: tuple[socket.socket, str]) -> None:
    """``notify`` (what the service calls) returns nothing and delivers the datagram."""
    server, address = path_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": address})
    notifier.notify(READY=1, STATUS="connected")
    assert server.recv(4096) == b"READY=1\nSTATUS=connected"
    Notifier.from_env({}).notify(WATCHDOG=1)  # outside systemd: nothing, no error
    notifier.close()


def test_abstract_socket(abstract_socket: tuple[socket.socket, str]) -> None:
    server, address = abstract_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": address})
    assert notifier.ready("up")
    assert server.recv(4096) == b"READY=1\nSTATUS=up"
    assert notifier.watchdog()
    assert server.recv(4096) == b"WATCHDOG=1"
    notifier.close()


def test_not_under_systemd_is_a_no_op() -> None:
    notifier = Notifier.from_env({})
    assert not notifier.enabled
    assert notifier.send(READY=1) is False
    assert notifier.watchdog_interval_s() is None
    assert notifier.sent == 0
    assert notifier.errors == 0


def test_unsupported_address_is_a_no_op() -> None:
    notifier = Notifier.from_env({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not notifier.enabled
    assert notifier.send(READY=1) is False


def test_missing_listener_is_counted_not_raised(tmp_path: Path) -> None:
    notifier = Notifier.from_env({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert notifier.enabled
    assert notifier.send(WATCHDOG=1) is False
    assert notifier.send(WATCHDOG=1) is False
    assert notifier.errors == 2


def test_full_socket_buffer_never_blocks(path_socket: tuple[socket.socket, str]) -> None:
    """systemd not reading: sends fail fast (EAGAIN) instead of stalling the loop."""
    _server, address = path_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": address})
    results = [notifier.send(STATUS="x" * 1000) for _ in range(10_000)]
    assert results[0] is True
    assert results[-1] is False  # the receive queue filled up and sends were dropped
    assert notifier.errors > 0
    notifier.close()


def test_bad_field_name_is_refused_without_raising(path_socket: tuple[socket.socket, str]) -> None:
    _server, address = path_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": address})
    assert notifier.send(**{"BAD KEY": 1}) is False
    assert notifier.errors == 1
    with pytest.raises(ValueError):
        format_message({"no=pe": 1})


def test_message_format() -> None:
    assert format_message({"ready": True, "STATUS": "ok"}) == b"READY=1\nSTATUS=ok"
    assert format_message({"EXTEND_TIMEOUT_USEC": 5_000_000}) == b"EXTEND_TIMEOUT_USEC=5000000"


def test_watchdog_interval_is_half_the_timeout() -> None:
    env = {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    notifier = Notifier.from_env(env)
    assert notifier.watchdog_timeout_s() == pytest.approx(2.0)
    assert notifier.watchdog_interval_s() == pytest.approx(1.0)
    # WATCHDOG_PID unset: the watchdog is meant for us.
    del env["WATCHDOG_PID"]
    assert Notifier.from_env(env).watchdog_interval_s() == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("usec", "pid"),
    [
        ("2000000", "1"),  # meant for another process (we inherited the variables)
        ("0", None),
        ("-5", None),
        ("soon", None),
        ("2000000", "me"),
    ],
)
def test_watchdog_not_for_us(usec: str, pid: str | None) -> None:
    env = {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": usec}
    if pid is not None:
        env["WATCHDOG_PID"] = pid
    assert Notifier.from_env(env).watchdog_interval_s() is None


def test_unset_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "@flycrane-test")
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    notifier = Notifier.from_env(unset_environment=True)
    assert notifier.enabled
    assert notifier.watchdog_interval_s() == pytest.approx(0.5)
    for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        assert name not in os.environ
