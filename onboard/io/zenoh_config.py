"""Zenoh session configuration (DESIGN §6).

Two sources, nothing in between:

- :func:`load_config` — a JSON5 file passed through unchanged (mode, endpoints,
  TLS, access control are the operator's business, not ours);
- :func:`loopback_config` — what SITL and the tests use: a peer with explicit
  endpoints and multicast scouting off, so that nothing leaves the machine and
  no session finds a stranger on the LAN.

:func:`free_tcp_endpoint` hands tests a loopback TCP endpoint that was free a
moment ago (the usual bind-to-port-0 race applies; it is only for tests).
"""

from __future__ import annotations

import json
import logging
import os
import socket
from collections.abc import Sequence

import zenoh

logger = logging.getLogger(__name__)

__all__ = ["ZenohConfigError", "free_tcp_endpoint", "load_config", "loopback_config"]


class ZenohConfigError(ValueError):
    """A Zenoh configuration that cannot be read or that Zenoh refuses; names the source."""

    def __init__(self, source: str, reason: str) -> None:
        super().__init__(f"{source}: {reason}")
        self.source = source
        self.reason = reason


def loopback_config(listen: Sequence[str] = (), connect: Sequence[str] = ()) -> zenoh.Config:
    """A peer-mode config with exactly these endpoints and multicast scouting off.

    ``listen`` empty means *no* listener at all (Zenoh's peer default would be
    every interface on a random port). Endpoints are Zenoh locators such as
    ``tcp/127.0.0.1:7447``. Peers route only their own traffic, so a team in
    tests is a full mesh: each peer listens on its own endpoint and connects to
    the others'.
    """
    for endpoint in (*listen, *connect):
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise ZenohConfigError("loopback_config", f"not a Zenoh locator: {endpoint!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def load_config(path: str | os.PathLike[str]) -> zenoh.Config:
    """The ``zenoh.Config`` in the JSON5 file ``path``, passed through unchanged.

    Raises :class:`ZenohConfigError` (a ``ValueError``) naming the file when it
    cannot be read or Zenoh rejects its content.
    """
    name = os.fspath(path)
    try:
        with open(name, encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise ZenohConfigError(name, f"cannot read Zenoh config: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ZenohConfigError(name, f"Zenoh config is not UTF-8 text: {exc}") from exc
    try:
        conf = zenoh.Config.from_json5(text)
    except Exception as exc:  # zenoh.ZError, or a binding-level ValueError
        raise ZenohConfigError(name, f"invalid Zenoh config: {exc}") from exc
    logger.info("Zenoh config loaded from %s", name)
    return conf


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that is free right now (for tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = int(s.getsockname()[1])
    return f"tcp/{host}:{port}"
