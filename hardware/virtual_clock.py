"""A clock that only moves when told: the ``clock`` of ``make_simulated_robot`` for runs faster
than real time (benchmarks, calibration plans, tests), the simulator and the driver reading it."""

from __future__ import annotations


class VirtualClock:
    """Callable like ``time.monotonic``; ``t`` [s] is advanced by the caller or by :meth:`sleep`."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = float(t)

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        """``time.sleep`` in virtual time: the clock moves on at once."""
        self.t += max(0.0, dt)
