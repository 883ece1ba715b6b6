"""The rendered force's fade (pure): a linear ramp of its gain towards 0 or 1.

The gain goes to 0 when the master stops commanding (deadman released, clutched, silent,
the robot stopped) or the force has no information, and back to 1 when it commands again:
a force never appears or vanishes in one period at the handle.
"""

from __future__ import annotations

FADE_S = 0.2
"""A full fade (1 to 0 or 0 to 1) takes this long [s]."""


def fade(level: float, dt: float, *, on: bool, duration: float = FADE_S) -> float:
    """The gain after ``dt`` [s] moving towards 1 (``on``) or 0 at ``1 / duration`` per second."""
    step = max(0.0, float(dt)) / duration if duration > 0 else 1.0
    return min(1.0, level + step) if on else max(0.0, level - step)
