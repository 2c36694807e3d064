"""Job functions the sweep's process-pool tests hand to ``pbvic.sweep.campaign.run_local`` (a module of its own:
the pool's spawned workers import it by name)."""

from __future__ import annotations

import os


def die_on_index_1(job: dict) -> dict:
    """A run whose worker dies below Python (as a segfault in a library would); every other run returns."""
    if job["index"] == 1:
        os._exit(3)
    return {"index": job["index"], "status": "ok", "success": True}
