"""A counter's rate over a sliding window: the learner's updates per second for its status
reports, and the env steps per second its progress display shows.

Pure: (time, count) samples of a non-decreasing count in, count per second out. The rate is
the count made between the oldest sample still in the window and the newest, over the seconds
between them, so it falls to 0 within a window when the count stops.
"""

from __future__ import annotations

from collections import deque

RATE_WINDOW_S = 10.0
"""Seconds the learner's `updates_per_s` and the display's env steps per second cover."""


class UpdateRate:
    """Updates per second over the last `window_s` seconds of samples."""

    def __init__(self, window_s: float = RATE_WINDOW_S) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.window_s = window_s
        self._samples: deque[tuple[float, int]] = deque()

    def add(self, t: float, update: int) -> None:
        """Record that at time `t` (seconds, non-decreasing) the learner was at `update`."""
        samples = self._samples
        if samples and t < samples[-1][0]:
            raise ValueError(f"sample times must not decrease: {t} after {samples[-1][0]}")
        samples.append((t, update))
        # keep the newest sample at least window_s old, so the rate spans the whole window
        while len(samples) >= 2 and samples[1][0] <= t - self.window_s:
            samples.popleft()

    def rate(self) -> tuple[float, float]:
        """(updates per second, seconds it was measured over); (0.0, 0.0) before two samples."""
        if len(self._samples) < 2:
            return 0.0, 0.0
        (t0, u0), (t1, u1) = self._samples[0], self._samples[-1]
        span = t1 - t0
        if span <= 0:
            return 0.0, 0.0
        return max(0, u1 - u0) / span, span
