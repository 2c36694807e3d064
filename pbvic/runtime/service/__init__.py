"""The service around a deployment: its lifecycle (states and commands), the commands over Zenoh that
``pbvic ctl`` sends, the systemd notify protocol and watchdog, ``pbvic install-service``, and ``certs``
(``pbvic certs make``: a cell's TLS CA and certificates for Zenoh's tls/ endpoints)."""
