"""pbvic: position-based visual impedance control, from the paper's controller to a robot cell."""

from pathlib import Path as _Path

#: the source tree pbvic runs from (its children get it on PYTHONPATH; install-service points the unit at it)
SOURCE_ROOT = _Path(__file__).resolve().parent.parent
