"""A monotonic clock that can run faster than real time (the endpoint's and the bridge's `time_scale`).

Durations in configs are vehicle seconds: the bridge's control period, timeouts and intervals, and the
endpoint's physics step. With time_scale s, one wall second is s vehicle seconds; both sides of a flight
must use the same s. Real flights use 1.

Each loop that sleeps on a clock (the endpoint's, the bridge's, the relay's) does so through its own
`Loop`: `loop.wait(until_s)` returns the loop's readable files, or none once vehicle time reaches until_s.
`PacedClock` is the one clock such loops share when they run in one process (the tests, `flightgnn demo
--bridge`): vehicle time still runs at time_scale, but never more than `slack_s` past the loop that is
furthest behind, so on a busy machine the flight slows down instead of one side of it falling behind
(stale telemetry, late control steps, physics that drops time).
"""

from __future__ import annotations

import math
import select
import threading
import time

_HELD_POLL_S = 0.001  # wall seconds between two looks while a loop behind holds the time back


class ScaledClock:
    """now() in vehicle seconds since construction; wall(dt) converts a vehicle duration to wall seconds."""

    def __init__(self, time_scale: float = 1.0):
        if not time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.time_scale = float(time_scale)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.time_scale

    def wall(self, duration_s: float) -> float:
        return max(0.0, duration_s / self.time_scale)

    def loop(self, files=()) -> "Loop":
        """The waits of one loop over `files` (sockets, links: anything with fileno())."""
        return Loop(self, files)


class Loop:
    """One loop's sleeps on a clock; a `with` block (or close()) ends its part in the clock."""

    def __init__(self, clock: ScaledClock, files=()):
        self.clock, self.files = clock, list(files)

    def wait(self, until_s: float) -> list:
        """The readable files, as soon as there are any, or [] at vehicle time `until_s`."""
        return select.select(self.files, [], [], self.clock.wall(until_s - self.clock.now()))[0]

    def close(self) -> None:
        pass

    def __enter__(self) -> "Loop":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def clock_for(time_scale: float, clock: ScaledClock | None = None) -> ScaledClock:
    """`clock` (it must run at `time_scale`), or a new ScaledClock(time_scale)."""
    if clock is None:
        return ScaledClock(time_scale)
    if clock.time_scale != time_scale:
        raise ValueError(f"the clock runs at time_scale {clock.time_scale}, the config says {time_scale}")
    return clock


class PacedClock(ScaledClock):
    """A ScaledClock that never runs more than `slack_s` vehicle seconds ahead of any of its loops.

    A loop has caught up to the time it last woke at; while it sleeps with nothing to read, to the time it
    sleeps until. A loop that was not scheduled at its deadline, or has not read what was sent to it,
    holds the time back until it has: what happens in vehicle time is what an idle machine would do.
    Vehicle time 0 is when the first loop takes part (not construction: a slow start is not a lag).
    Thread-safe; every loop of the flight must take part (`loop()`) and leave (`close()`) when it ends.
    """

    def __init__(self, time_scale: float = 1.0, slack_s: float = 0.01):
        super().__init__(time_scale)
        self.slack_s = float(slack_s)
        self._lock = threading.Lock()
        self._t = 0.0  # the latest vehicle time handed out (time never goes back)
        self._anchor: tuple[float, float] | None = None  # (vehicle, wall) from which it runs at time_scale
        self._loops: list[_PacedLoop] = []

    def now(self) -> float:
        with self._lock:
            return self._advance()[0]

    def loop(self, files=()) -> "_PacedLoop":
        return _PacedLoop(self, files)

    def _advance(self) -> tuple[float, bool]:
        """(vehicle time, whether a loop behind holds it back); the lock is held."""
        wall = time.monotonic()
        if self._anchor is None:
            return self._t, False
        t_anchor, w_anchor = self._anchor
        free = t_anchor + (wall - w_anchor) * self.time_scale
        limit = min((loop._caught_up(free) for loop in self._loops), default=math.inf) + self.slack_s
        if free <= limit:
            self._t = max(self._t, free)
            return self._t, False
        self._t = max(self._t, limit)
        self._anchor = (self._t, wall)  # once released, the time runs on from here, it does not jump
        return self._t, True


class _PacedLoop(Loop):
    def __init__(self, clock: PacedClock, files=()):
        super().__init__(clock, files)
        self._until: float | None = None  # while asleep: the time it sleeps until
        with clock._lock:
            if clock._anchor is None:
                clock._anchor = (0.0, time.monotonic())
            self._woke = clock._advance()[0]
            clock._loops.append(self)

    def _caught_up(self, free: float) -> float:
        """How far this loop has caught up (the clock's lock is held)."""
        if self._until is None:
            return self._woke
        if free > self._woke + self.clock.slack_s and self._has_input():
            return self._woke  # asleep, but something sent to it is still unread
        return self._until

    def _has_input(self) -> bool:
        try:
            return bool(select.select(self.files, [], [], 0)[0])
        except (OSError, ValueError):  # a file closed under us: nothing more to read
            return False

    def wait(self, until_s: float) -> list:
        clock = self.clock
        with clock._lock:
            self._until = until_s
        try:
            while True:
                with clock._lock:
                    now, held = clock._advance()
                due = now >= until_s
                timeout = 0.0 if due else _HELD_POLL_S if held else clock.wall(until_s - now)
                readable = select.select(self.files, [], [], timeout)[0]
                if readable or due:
                    return readable
        finally:
            with clock._lock:
                self._woke, self._until = clock._advance()[0], None

    def close(self) -> None:
        with self.clock._lock:
            if self in self.clock._loops:
                self.clock._loops.remove(self)
