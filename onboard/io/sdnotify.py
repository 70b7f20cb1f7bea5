"""The systemd ``sd_notify`` protocol, without dependencies.

Under ``Type=notify`` systemd passes the path of a datagram socket in
``$NOTIFY_SOCKET`` and waits for the service to say ``READY=1``; with
``WatchdogSec=`` it also passes ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``) and
kills the service when no ``WATCHDOG=1`` arrives within that time. The
protocol is one ``AF_UNIX`` ``SOCK_DGRAM`` datagram per notification, made of
newline-separated ``KEY=VALUE`` assignments (``sd_notify(3)``).

The onboard service (see ``systemd/README.md``) sends

- ``READY=1`` once the autopilot link and the Zenoh session are up;
- ``WATCHDOG=1`` from the control loop after every tick, so a loop that is
  stuck (not merely a process that is alive) gets restarted;
- ``STATUS=...`` with a one-line human-readable state (``systemctl status``);
- ``STOPPING=1`` when it shuts down.

Everything here is best effort and never raises: outside systemd (no
``$NOTIFY_SOCKET``) a :class:`Notifier` is a no-op, the socket is
non-blocking (a full socket buffer drops the notification instead of
stalling the event loop), and send errors are counted and logged once.

::

    notifier = Notifier.from_env()
    notifier.notify(READY=1, STATUS="connected")
    interval = notifier.watchdog_interval_s()   # None: no watchdog wanted
    ...
    notifier.notify(WATCHDOG=1)
"""

from __future__ import annotations

import logging
import os
import re
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)

#: Keys of the protocol are upper-case ASCII letters, digits and underscores.
_KEY_RE = re.compile(r"^[A-Z][A-Z0-9_]*$")


def _socket_address(value: str) -> str | None:
    """The ``sendto`` address for a ``$NOTIFY_SOCKET`` value, or None if unusable.

    ``/path`` is a file-system socket; ``@name`` is a Linux abstract socket,
    whose address starts with a NUL byte. Other forms (relative paths,
    ``vsock:``) are not supported here.
    """
    if value.startswith("/"):
        return value
    if value.startswith("@") and len(value) > 1:
        return "\0" + value[1:]
    return None


def _format_value(value: object) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    text = str(value)
    # One assignment per line: a newline inside a value would start a new key.
    return text.replace("\r", " ").replace("\n", " ")


def format_message(fields: Mapping[str, object]) -> bytes:
    """Encode ``{"READY": 1, "STATUS": "x"}`` as ``b"READY=1\\nSTATUS=x"``.

    Keys are upper-cased (``ready=True`` is ``READY=1``); booleans become
    ``1``/``0``; newlines inside values become spaces.

    Raises:
        ValueError: a key that is not ``[A-Z][A-Z0-9_]*`` once upper-cased.
    """
    lines = []
    for key, value in fields.items():
        name = key.upper()
        if not _KEY_RE.match(name):
            raise ValueError(f"sd_notify: invalid field name {key!r}")
        lines.append(f"{name}={_format_value(value)}")
    return "\n".join(lines).encode("utf-8")


class Notifier:
    """A sender of ``sd_notify`` datagrams to one notification socket.

    Args:
        address: the ``$NOTIFY_SOCKET`` value (``/path`` or ``@abstract``);
            None (or an unsupported form) makes every call a no-op.
        watchdog_usec: the watchdog timeout systemd enforces [µs], or None.
    """

    def __init__(self, address: str | None, *, watchdog_usec: int | None = None) -> None:
        self._address = _socket_address(address) if address else None
        if address and self._address is None:
            log.warning("NOTIFY_SOCKET=%r is not supported; not notifying systemd", address)
        self._watchdog_usec = watchdog_usec if watchdog_usec and watchdog_usec > 0 else None
        self._sock: socket.socket | None = None
        self.sent = 0
        self.errors = 0
        self._error_logged = False

    @classmethod
    def from_env(
        cls, environ: Mapping[str, str] | None = None, *, unset_environment: bool = False
    ) -> Notifier:
        """A notifier configured from ``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC``, ``$WATCHDOG_PID``.

        The watchdog is ours only if ``$WATCHDOG_PID`` is unset or equals our
        PID (systemd sets it to the main PID; a child that inherited the
        variables must not ping on the parent's behalf).

        Args:
            environ: the environment to read (default ``os.environ``).
            unset_environment: remove the three variables from ``os.environ``
                afterwards so child processes (``mavsdk_server``, the C
                compiler of the code generator) do not inherit them.
        """
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET") or None
        watchdog_usec = _parse_watchdog(env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID"))
        if unset_environment:
            for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(name, None)
        return cls(address, watchdog_usec=watchdog_usec)

    @property
    def enabled(self) -> bool:
        """True when running under a service manager that listens for notifications."""
        return self._address is not None

    def watchdog_timeout_s(self) -> float | None:
        """The watchdog timeout systemd enforces [s], or None if no watchdog is wanted."""
        return None if self._watchdog_usec is None else self._watchdog_usec / 1e6

    def watchdog_interval_s(self) -> float | None:
        """How often to send ``WATCHDOG=1`` [s]: half the timeout (``sd_watchdog_enabled(3)``).

        None when systemd expects no watchdog pings from this process.
        """
        timeout = self.watchdog_timeout_s()
        return None if timeout is None else timeout / 2.0

    def notify(self, **fields: object) -> None:
        """Send one datagram with ``fields`` (e.g. ``READY=1, STATUS="connected"``).

        Best effort: never blocks, never raises (see :meth:`send`).
        """
        self.send(**fields)

    def send(self, **fields: object) -> bool:
        """:meth:`notify`, returning whether the datagram was handed to the kernel.

        False when not under systemd, on a bad field name, or on a send error
        (EAGAIN when systemd's queue is full, no listener, …; counted in
        :attr:`errors`, logged once).
        """
        if self._address is None or not fields:
            return False
        try:
            data = format_message(fields)
        except ValueError as exc:
            self._fail(exc)
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
                )
            self._sock.sendto(data, self._address)
        except OSError as exc:
            self._fail(exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (with an optional ``STATUS=``)."""
        return self.send(READY=1) if status is None else self.send(READY=1, STATUS=status)

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: the keep-alive ping."""
        return self.send(WATCHDOG=1)

    def status(self, text: str) -> bool:
        """``STATUS=text``: one line shown by ``systemctl status``."""
        return self.send(STATUS=text)

    def stopping(self) -> bool:
        """``STOPPING=1``: the service is shutting down."""
        return self.send(STOPPING=1)

    def close(self) -> None:
        """Close the socket (a later :meth:`send` reopens it)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _fail(self, exc: Exception) -> None:
        self.errors += 1
        if not self._error_logged:
            self._error_logged = True
            log.warning("sd_notify failed (further failures are only counted): %s", exc)
        else:
            log.debug("sd_notify failed: %s", exc)


def _parse_watchdog(usec: str | None, pid: str | None) -> int | None:
    """``$WATCHDOG_USEC`` as a positive int if the watchdog is meant for this process."""
    if not usec:
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("ignoring malformed WATCHDOG_USEC=%r", usec)
        return None
    if value <= 0:
        return None
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            log.warning("ignoring malformed WATCHDOG_PID=%r", pid)
            return None
    return value
