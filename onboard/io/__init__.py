"""IO adapters (bus, clock, MAVSDK autopilot, MCAP, sd_notify); may import every layer but control.

They are the real implementations of :mod:`onboard.io.ports`. Each module wraps
one library (MAVSDK, Zenoh, systemd's notify socket, ...) behind a protocol of
:mod:`onboard.io.ports`; frame conversions to and from NED/FRD happen only in
:mod:`onboard.io.mavsdk_autopilot` (docs/design.md §2, §10).
"""
