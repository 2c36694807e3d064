"""The CLI when the reader of its output goes away (`pbvic bench | head -1`): exit status 1, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from conftest import sim_env

ROOT = Path(__file__).resolve().parents[1]


def test_a_closed_stdout_ends_the_command_without_a_traceback():
    p = subprocess.Popen([sys.executable, "-m", "pbvic.cli", "bench", "--quick", "--only", "safety_step_us"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
                         env=sim_env())
    p.stdout.close()  # the reader is gone before the JSON document is written
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 1, err
    assert "safety_step_us" in err  # the command ran (its table is on stderr) ...
    assert "Traceback" not in err and "BrokenPipeError" not in err, err  # ... and ended quietly
