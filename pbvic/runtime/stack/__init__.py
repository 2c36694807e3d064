"""The stack and its step, whatever runs it (lockstep, the real-time processes, the replays).

* ``builder`` — controller, supervisor, estimator and sessions from the configuration.
* ``cell`` — the tool, the object's shape, the estimator's camera, prior and devices of a deployment or scenario.
* ``session`` — one control step per arm cycle, one estimation step per frame; ``tasks`` — the estimation
  task and the start gate they run.
* ``simulation`` — what the runners need from a scenario's simulated cell (estimator camera, duration, checks,
  ground truth).
"""
