"""A Run as a time-ordered stream of filter events.

Two event kinds, consumed in order by every filter:

* :class:`PredictEvent`: integrate the motion model over ``(t_start, t_end]``. The filter
  period (0.2 s, Table 1) sets the step grid; a camera frame between two grid times splits
  that step into two predictions, so a frame is always processed at its own time.
  ``record`` is True at grid times: that is where a filter step ends and an estimate row
  is written.
* :class:`FrameEvent`: one camera frame: its time, the mast reading [pan, tilt] (rad),
  the landmark ids (known association) and readings [range, azimuth, elevation].

At equal times a prediction comes before the frame. An online source (a running
simulator) can yield the same events; the filters cannot tell the difference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from .motion import StepInput, encoder_speeds, inputs_between, step_times

_TOL = 1e-9


@dataclass(frozen=True)
class PredictEvent:
    """Predict over ``step`` (ends at ``t``); ``record``: a filter step ends here."""

    t: float
    step: StepInput
    record: bool


@dataclass(frozen=True)
class FrameEvent:
    """Camera frame ``index`` at time ``t`` (s): mast reading (2,) rad, landmark ids (m,),
    readings ``z`` (m, 3) [m, rad, rad]."""

    t: float
    index: int
    mast: np.ndarray
    ids: np.ndarray
    z: np.ndarray


def _on_grid(times: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Which ``times`` lie on the sorted ``grid`` (within 1 ns)."""
    if len(grid) < 2:
        return np.abs(times - grid[0]) <= _TOL
    i = np.clip(np.searchsorted(grid, times), 1, len(grid) - 1)
    return np.minimum(np.abs(times - grid[i - 1]), np.abs(times - grid[i])) <= _TOL


def step_edges(grid: np.ndarray, cam: np.ndarray) -> np.ndarray:
    """The filter steps' edges (s): the ``grid`` times and the camera-frame times ``cam``
    within it that are not on it (such a frame splits its step). Offline and live alike."""
    cam = np.asarray(cam, dtype=float)
    return np.unique(np.concatenate([grid, cam[~_on_grid(cam, grid)]])) if len(cam) else np.unique(grid)


def frame_events(run) -> list[FrameEvent]:
    """All camera frames of a Run, in time order."""
    by_frame = np.argsort(run.cam_frame, kind="stable")
    bounds = np.searchsorted(run.cam_frame[by_frame], np.arange(len(run.cam_t) + 1))
    out = []
    for k in np.argsort(run.cam_t, kind="stable"):
        sel = by_frame[bounds[k] : bounds[k + 1]]
        out.append(FrameEvent(float(run.cam_t[k]), int(k), np.asarray(run.mast_angles[k], dtype=float),
                              run.cam_landmark[sel], run.cam_z[sel]))
    return out


def filter_events(run, period: float = 0.2) -> Iterator[PredictEvent | FrameEvent]:
    """Yield the Run's events in time order (see module doc).

    Frames at or before the start are processed first; frames after the last step are
    dropped (no readings to predict to them).
    """
    if period <= 0:
        raise ValueError(f"filter period must be > 0 s, got {period}")
    grid = step_times(run, period)
    frames = [f for f in frame_events(run) if f.t <= grid[-1] + _TOL]
    # edges: grid times plus frame times that are not on the grid
    edges = step_edges(grid, [f.t for f in frames if f.t > grid[0] + _TOL])
    on_grid = _on_grid(edges, grid)
    v = encoder_speeds(run.enc_t, run.enc_angles, run.geometry.wheel_radius)
    steps = inputs_between(edges, run.imu_t, run.imu_gyro, run.enc_t, v)

    fi = 0
    while fi < len(frames) and frames[fi].t <= edges[0] + _TOL:
        yield frames[fi]
        fi += 1
    for step, rec in zip(steps, on_grid[1:]):
        yield PredictEvent(step.t_end, step, bool(rec))
        while fi < len(frames) and frames[fi].t <= step.t_end + _TOL:
            yield frames[fi]
            fi += 1
