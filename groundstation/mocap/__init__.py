"""The motion-capture bridge: rigid bodies from a MoCap system to ``mocap/<body>``.

- :mod:`~groundstation.mocap.frames` — the system's axes and units to the team's
  world frame (ENU, metres, quaternion [w, x, y, z]);
- :mod:`~groundstation.mocap.bridge` — sans-IO: body map, validity and jump
  gating, capture time, per-body statistics, the status message;
- :mod:`~groundstation.mocap.sources` — where frames come from: libmotioncapture
  (the PyPI package ``motioncapture``: Vicon, OptiTrack, Qualisys, VRPN, mock) or
  a recorded flight (``replay``);
- :mod:`~groundstation.mocap.cli` — ``flycrane-gs mocap``.
"""
