"""The mission modes of docs/design.md §7: one enum for the state machine and the wire."""

from __future__ import annotations

import enum


class Mode(enum.Enum):
    """Mission modes of docs/design.md §7 (the ``mode`` of every status, by value)."""

    CONNECTING = "CONNECTING"
    IDLE = "IDLE"
    ARMED = "ARMED"
    TAKEOFF = "TAKEOFF"
    HOVER = "HOVER"
    TRACKING = "TRACKING"
    HOLD = "HOLD"
    LANDING = "LANDING"
    ABORT = "ABORT"


#: The modes from which an agent takes part in the coordinated landing (docs/design.md §7):
#: it flies the formation or holds it. The ground station sends a descent only then.
LOWER_FROM: frozenset[Mode] = frozenset({Mode.HOVER, Mode.TRACKING, Mode.HOLD})

#: The modes by their wire names, in state-machine order.
MODE_NAMES: tuple[str, ...] = tuple(m.value for m in Mode)
