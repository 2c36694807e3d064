"""The runtime: ``stack`` (the stack and its step), ``processes`` (``pbvic run``), ``service`` (lifecycle,
commands, systemd), and the two offline runners, ``lockstep`` (``pbvic sim``) and ``replay`` (``pbvic replay``).
The wire they talk over is ``pbvic.wire``."""
