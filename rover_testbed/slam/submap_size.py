"""The default submap size: the threshold, in landmarks, at which a local submap joins the
global map (the optimal local map size of Paz and Neira, 2006, measured here: a few
frames' worth of readings, more once the global map is large)."""

from __future__ import annotations

import math

import numpy as np

# Default threshold: this many camera frames' worth of readings (the median frame's count).
# Measured on the paper scenario (scripts/bench_filters.py submap): with ~17 readings a frame
# the cheapest size was 50 (~3 frames); with 800 landmarks (~70 a frame) it was ~200. A join
# costs O(N^2) in the global map, like one EKF-SLAM frame update, so a submap must span a few
# frames to pay for it (the optimal local map size of Paz and Neira, 2006).
FRAMES_PER_SUBMAP = 3.0
MIN_SUBMAP_SIZE = 10
# ... and, once the global map is large, GROWTH * sqrt(r N) for r readings a frame and N
# global landmarks (grown_submap_size): joins then cost more than a few frames repay.
GROWTH = 0.9


def readings_per_frame(run) -> float:
    """The median number of readings in the Run's camera frames that have any (0 if none)."""
    counts = np.bincount(run.cam_frame, minlength=len(run.cam_t))
    seen = counts[counts > 0]
    return float(np.median(seen)) if len(seen) else 0.0


class ReadingsSoFar:
    """The median number of readings of the camera frames given so far that have any (0
    if none): :func:`readings_per_frame` of the Run as it stands, for a filter that runs
    beside a simulation (:mod:`.live_filters`) and cannot read the whole Run's. Kept as a
    histogram: O(largest count) a frame."""

    def __init__(self):
        self._hist: list[int] = [0]  # frames by their count of readings
        self._frames = 0  # frames with readings

    def add(self, readings: int) -> None:
        n = int(readings)
        if n > 0:
            if n >= len(self._hist):
                self._hist.extend([0] * (n + 1 - len(self._hist)))
            self._hist[n] += 1
            self._frames += 1

    def _nth(self, k: int) -> int:
        """The ``k``-th smallest count (from 0)."""
        for n, frames in enumerate(self._hist):
            k -= frames
            if k < 0:
                return n
        raise IndexError(k)

    @property
    def value(self) -> float:
        m = self._frames
        if m == 0:
            return 0.0
        if m % 2:
            return float(self._nth(m // 2))
        return (self._nth(m // 2 - 1) + self._nth(m // 2)) / 2  # as np.median of the counts


def default_submap_size(run) -> int:
    """The default threshold of the first submap (the global map empty):
    ``FRAMES_PER_SUBMAP`` frames' worth of readings (median over the Run's frames). What a
    submap filter starts with (it applies the rule itself, :func:`grown_submap_size`, from
    the Run's :func:`readings_per_frame`); for the benchmarks and tests that report it."""
    return grown_submap_size(readings_per_frame(run), 0)


def grown_submap_size(per_frame: float, global_landmarks: int) -> int:
    """The default threshold of a submap that starts with ``global_landmarks`` (N) in the
    global map, for ``per_frame`` (r) readings a camera frame: the larger of the frames
    rule, ``FRAMES_PER_SUBMAP r`` (at least ``MIN_SUBMAP_SIZE``), and ``ceil(GROWTH
    sqrt(r N))``.

    Cost model (ours, not the paper's): a frame of a local map of m landmarks costs
    O(m^2 r) (its r readings' updates), a join O(N^2 s) for s shared landmarks; the distinct
    landmarks read over F frames grow as about ``r sqrt(F)`` (within 10 % over 1-20 frames
    on the paper's circle, r = 18, and on the traverse, r = 31: ``scripts/bench_filters.py
    submap``; over 40-80 frames, as long as the traverse's largest submaps last, 11-16 %
    fewer), so a submap of m landmarks lasts about (m / r)^2 frames and the cost a frame is
    about ``a m^2 r + b N^2 s r^2 / m^2``, least at ``m^4`` proportional to ``N^2 s r``. In
    exploration the shared landmarks are those still in view when a submap starts, s of
    the order of r (a few frames' worth), which gives m proportional to ``sqrt(r N)``; on a
    second lap s approaches m and the best m is smaller than this. GROWTH = 0.9 is the
    largest that keeps the frames rule (``3 r``) up to N = 9 r / GROWTH^2 landmarks, 200 at
    18 readings a frame, i.e. everywhere on the paper scenario (200 landmarks, its own
    world), whose measured best it is; on the 600 m traverse it about halves the submap
    filters' time (README, "Cost in exploration")."""
    frames_rule = max(MIN_SUBMAP_SIZE, int(round(FRAMES_PER_SUBMAP * per_frame)))
    return max(frames_rule, math.ceil(GROWTH * math.sqrt(max(per_frame, 0.0) * max(global_landmarks, 0))))
