"""A fake PX4 autopilot for the SITL: enough of PX4 for the real MAVSDK client.

- :mod:`sitl.px4.autopilot` — the sans-IO core: flight modes, arming checks,
  offboard acceptance and the offboard-loss failsafe, take-off, land, hold.
  It takes ``now_s`` explicitly and drives one :class:`sitl.plants.vehicle.SimVehicle`.
- :mod:`sitl.px4.params` — the PX4 parameters the core exposes over MAVLink.
- :mod:`sitl.px4.mavlink_link` — the MAVLink 2 adapter (pymavlink): a sans-IO
  protocol endpoint plus its asyncio UDP transport.
- :mod:`sitl.px4.realtime` — the real-time loop that steps a plant and ticks
  the autopilots and links from one monotonic clock.
"""
