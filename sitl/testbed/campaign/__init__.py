"""``flycrane-sitl faults``: the fault matrix on the full stack (docs/design.md §8).

::

    flycrane-sitl faults [--scenario circle|line] [--rows NAME,...] [--team FILE]
                         [--workdir DIR] [--json PATH] [--list]

Each row flies a fresh team — ``flycrane-sitl run`` + N ``flycrane-onboard``
(:class:`sitl.testbed.stack.Stack`) — through arm → take-off → hover → transfer to the
scenario's start → settle → the scenario (the demo's circle or line,
:data:`sitl.testbed.demo.SCENARIOS`), provokes its fault, and judges what happened
from the simulator's ground truth (``sim/truth``) and the agents' statuses as
a ground station receives them. No landing: the row ends 2 s after the
scenario. Rows run one after the other, each in a child process (so a hung
row is killed and the next one starts clean). A row whose team fails before
its fault begins (on a busy machine a starved process can send the team to
HOLD during the transfer) says nothing about the fault: it is run once more,
and the first attempt is kept in the JSON (``earlier_attempts``).

Where a row runs:

``netns``
    The network rows and the autopilot-link cut run on networked test hosts
    (:mod:`sitl.testbed.netns`): each onboard process in its own network namespace,
    peers talking over UDP through the delay relay (:mod:`sitl.testbed.relay`), loss
    and the link cut made by nftables. They need root, iproute2 and nftables;
    without them they are reported **skipped** with the reason (never passed).
``loopback``
    The other rows use the loopback stack (TCP between all peers); they act
    on a process, the simulator or an agent's clock, not on the network.

Rows (:data:`ROWS`; the fault starts when the scenario starts for the network
rows, :data:`FAULT_AT_S` into the scenario for the others):

- ``loss-5``, ``loss-20``: packet loss 5 % / 20 % on every peer link (each
  direction); ``delay-20``: 20 ms ± 5 ms (uniform 15–25 ms, order kept);
  ``delay-50``: 50 ms; ``reorder``: 0.5–4.5 ms, each datagram on its own, so later
  ones overtake (Zenoh's transport drops a datagram older than one it already
  delivered, so on the wire reordering becomes loss of the overtaken message).
- ``kill``: SIGKILL of agent 1; its neighbours must be in HOLD within
  :data:`KILL_HOLD_S` (upper bound: arrival of the first HOLD status), α
  inside its bounds and no robot–robot distance below :data:`MIN_SEPARATION_M`
  until the end; restarted, agent 1 must come back in IDLE or HOLD, never
  TRACKING.
- ``mocap-0.3``, ``mocap-2``: MoCap silent for 0.3 s (rides through: nobody
  leaves TRACKING) / 2 s (every agent in HOLD within ``mocap_timeout_s`` + 0.3 s),
  via the simulator control ``sim/control`` (:mod:`sitl.run`).
- ``mocap-clock``: the MoCap computer's clock 0.3 s behind from the fault on
  (``{"mocap_clock_s": -0.3}``): every agent names the offset in a
  ``mocap_clock`` alert (>= 300 ms) and is in HOLD within ``mocap_timeout_s`` +
  0.3 s, instead of flying on the plan's prediction of the load.
- ``mavlink-cut``: agent 1's MAVLink link dropped for 2 s: the autopilot's
  offboard-loss failsafe holds the vehicle (the simulator logs it), and after
  the cut agent 1 has its autopilot link and fresh telemetry again.
- ``skew-5``, ``skew-50``: agent 1's clock 5 ms / 50 ms behind the others
  (``flycrane-onboard --clock-offset-s``): 5 ms is within what the tick
  alignment tolerates (the demo figures hold, no alert); 50 ms is not, and a
  ``clock_skew`` alert must be in the statuses.
- ``solver-nan``: agent 1's solver returns NaN (``--inject solver-nan``, on at
  SIGUSR1): it flies its shifted plan for ``plan_reuse_s``, then HOLD; nothing
  non-finite reaches a peer.
- ``baseline``: no fault, on the netns hosts (the reference for the others;
  not counted in "survived / tried").

Judged figures. *Demo acceptance* (``loss-5``, ``delay-20``, ``reorder``,
``skew-5``, ``baseline``): the demo's tracking criteria
(:data:`sitl.testbed.demo.TRACKING`: load RMS ≤ 3 cm, max ≤ 6 cm, orientation max ≤ 5°,
no α violation) over the scenario, and nobody in HOLD. *Safe*: from the
scenario's start to the end, every α_i within [α_min, α_max], every pair of
robots at least :data:`MIN_SEPARATION_M` apart and every robot above
:data:`MIN_HEIGHT_M`. *Reported*: the agents' statuses show it (a
``peer_late`` alert, or missed ADMM deadlines). Tracking figures (``rms_pos_m``
…) are over the scenario until the first HOLD, if any.

Table on stdout; ``--json PATH`` writes ``{"rows": [{"fault", "expected",
"observed", "pass", "rms_pos_m", ...}], "survived", "tried", ...}`` (``pass`` is
``null`` for a skipped row, with ``skipped``: the reason). Exit 0 when every
row that ran passed, 1 otherwise.
"""

from sitl.testbed.campaign.runner import main

__all__ = ["main"]
