"""What "still covered" looks like to a latched fiducial's clearing test.

``CoverStep`` keeps, over one cover, the latched fiducial's residual (against its
anchor or the others' pose) and the deletion test's statistic for it, both lagged by
the clearing window, so that the window under test is never compared with a summary of
its own frames. ``detector.OcclusionDetector`` uses them to clear a cover whose
reference is off by a fraction of the step (an anchor's bias, the pose's lever-arm
error), and to clear a cover the step test raised by the deletion test once that test
has seen it too. See ``docs/robustness.md``.

Units: mm; levels are χ²-like (dimensionless); frames are counts.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

from .settings import LatchSettings

FloatArray = NDArray[np.float64]


class CoverStep:
    """The mean residual of a latched fiducial over its cover, lagged by one window.

    A residual joins the mean only once it has left the clearing window (``lag``
    frames later), so the window is never tested against a mean of its own frames, and
    the frames of a cover coming off reach it only after the test has seen them.

    Args:
        lag: frames a residual waits: the clearing window's length.
    """

    #: Frames in the mean before it is used.
    MIN_FRAMES = 10
    #: Levels kept of one cover at most (10 s at 200 fps): the median over a cover that
    #: lasts for minutes must not cost a sort of all its frames on every frame.
    MAX_FRAMES = 2000

    def __init__(self, lag: int) -> None:
        self._lag = lag
        self.anchored: bool | None = None
        self._pending: deque[list[float]] = deque()
        self._sum = [0.0, 0.0, 0.0]
        self._n = 0
        self._levels: list[float] = []
        self._full_median: float | None = None
        self._lagged: deque[float] = deque()

    def geometric(self, level: float, latch: LatchSettings) -> float | None:
        """This frame's deletion ``level`` of the latched fiducial as a clearing level,
        or None when the deletion test has not seen this cover.

        It has when the median of its levels over the cover (lagged by a window) is
        above ``2/3 · on_level``; the frame is then quiet below a quarter of that median
        (and below ``off_level``): a level that fell that far is a cover coming off, a
        dip of a covered fiducial's level (the array turning its step out of view) is not.
        """
        self._lagged.append(level)
        if len(self._lagged) > self._lag:
            old = self._lagged.popleft()
            if len(self._levels) < self.MAX_FRAMES:  # a cover's first 10 s say what it is
                self._levels.append(old)
        if len(self._levels) < self.MIN_FRAMES:
            return None
        median = self._full_median
        if median is None:
            median = float(np.median(self._levels))
            if len(self._levels) == self.MAX_FRAMES:  # it changes no more
                self._full_median = median
        if median < 2.0 * latch.on_level / 3.0:
            return None
        return level if level < 0.25 * median else max(level, latch.off_level)

    def reset(self, anchored: bool | None) -> None:
        """Start afresh; ``anchored`` is the reference the residuals are taken against."""
        self.anchored = anchored
        self._pending = deque()
        self._sum = [0.0, 0.0, 0.0]
        self._n = 0

    def start(self) -> None:
        """A new cover: forget everything."""
        self.reset(anchored=None)
        self._levels = []
        self._full_median = None
        self._lagged = deque()

    def push(self, residual_mm: FloatArray) -> None:
        """One frame's residual (3,) mm, NaN if unseen."""
        values: list[float] = residual_mm.tolist()
        self._pending.append(values)
        if len(self._pending) > self._lag:
            old = self._pending.popleft()
            if all(math.isfinite(v) for v in old):
                self._n += 1
                for axis in range(3):
                    self._sum[axis] += old[axis]

    def value(self) -> FloatArray | None:
        """The mean (3,) mm, or None before ``MIN_FRAMES`` frames joined it."""
        if self._n < self.MIN_FRAMES:
            return None
        return np.array(self._sum) / self._n
