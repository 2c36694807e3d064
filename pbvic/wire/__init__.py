"""The wire: what pbvic's processes, tools and devices say to each other, and how.

* ``messages`` — the versioned binary messages (arm state, control rows, estimate, status, timing, ...).
* ``bus`` — one publish/subscribe interface, in memory or over Zenoh; ``zenoh_config`` — loopback-safe
  session configs and the credentials.
* ``links`` — what the control and the estimation task exchange over a bus.
* ``timebase`` — one time base across hosts (the robot PC's clock, the estimation host's offset to it).

Below the runtime: drivers, the simulated cell and the telemetry tools import it; it imports none of them.
"""
