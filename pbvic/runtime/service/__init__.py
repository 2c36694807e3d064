"""The service around a deployment: its lifecycle (states and commands), the commands over Zenoh that
``pbvic ctl`` sends, the systemd notify protocol and watchdog, and ``pbvic install-service``."""
