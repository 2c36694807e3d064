"""``pbvic run``'s processes and what they stand on.

* ``supervisor`` — opens the deployment's Zenoh session, starts and watches the other processes, the service.
* ``control_process`` (the 1 ms task on the arm and the F/T sensor) and ``estimation_process`` (the camera
  rate); ``process_io`` — what they share (the JSON-lines protocol with the supervisor, timing messages).
* ``scheduler`` — their periodic loops and timing statistics; ``realtime`` — FIFO priority, memory lock, CPUs.
* ``preflight`` — ``pbvic run --check``.
* ``run_recording`` — the run's ``run.mcap``; ``run_report`` — its summary.
"""
