"""A process-wide clock of the seconds spent rendering frames (every pixel observation of this process adds to it).

The rollout pools read it around their work, so an estimate's profile can say how much of the env's time was
rendering (``render_s``) rather than physics.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

_RENDER = [0.0]


def render_seconds() -> float:
    """Seconds spent inside :func:`rendering` blocks in this process so far."""
    return _RENDER[0]


@contextmanager
def rendering():
    """Time a frame's rendering into the process-wide clock."""
    t = time.perf_counter()
    try:
        yield
    finally:
        _RENDER[0] += time.perf_counter() - t
