"""EKF-SLAM with local submaps (paper Sec. 4): sequential map joining.

Each local submap is a standard EKF-SLAM (:class:`~rover_testbed.slam.ekf.EkfSlam`) whose
frame is the rover's pose when the submap started: the rover starts at its origin with
zero uncertainty (Eq. (39)), and prediction and updates touch only the local block
(Eqs. (40)-(49)). When the submap holds ``submap_size`` landmarks it joins the global map
(:mod:`.joining`, Eqs. (50)-(62)) and a new submap starts at the rover's current pose.

Read-outs for scoring: the global rover pose ``X_B ⊕ x_R^S`` and its covariance at every
step (the anchor of :class:`JoiningFilter` is ``X_B``); ``n_landmarks`` is the size of
the filtered (local) state, the paper's "feature points contained in the state variables
in a single filtering process"; the final landmark estimates are the global map joined
with the last, unfinished submap.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import compose_gaussian
from .ekf import EkfSlam
from .joining import GlobalMap
from .motion import IncrementsAhead
from .settings import EkfSettings, make_settings

# Default threshold: this many camera frames' worth of readings (the median frame's count).
# Measured on the paper scenario (scripts/bench_filters.py submap): with ~17 readings a frame
# the cheapest size was 50 (~3 frames); with 800 landmarks (~70 a frame) it was ~200. A join
# costs O(N^2) in the global map, like one EKF-SLAM frame update, so a submap must span a few
# frames to pay for it (the optimal local map size of Paz and Neira, 2006).
FRAMES_PER_SUBMAP = 3.0
MIN_SUBMAP_SIZE = 10


@dataclass(frozen=True)
class SubmapSettings(EkfSettings):
    """EKF settings plus the submap size threshold: landmarks in a local map before it
    joins the global map. ``None`` (default): ``FRAMES_PER_SUBMAP`` times the median number
    of readings in the Run's camera frames, at least ``MIN_SUBMAP_SIZE``."""

    submap_size: int | None = None

    def validate(self) -> None:
        super().validate()
        k = self.submap_size
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
            raise InputError(f"filter setting 'submap_size' = {k!r}: must be an integer >= 1, or none for the default")


def default_submap_size(run) -> int:
    """``FRAMES_PER_SUBMAP`` frames' worth of readings (median over the Run's frames)."""
    counts = np.bincount(run.cam_frame, minlength=len(run.cam_t))
    seen = counts[counts > 0]
    return max(MIN_SUBMAP_SIZE, int(round(FRAMES_PER_SUBMAP * np.median(seen)))) if len(seen) else MIN_SUBMAP_SIZE


def local_block(P, slots: dict, pose_idx, *, order=None):
    """Ids, state indices and the joint covariance ``[pose, m_1..m_k]`` of a local map
    whose landmarks start at ``slots[id]`` and whose pose sits at ``pose_idx`` (6,)."""
    ids = sorted(slots) if order is None else order
    idx = np.concatenate([np.asarray(pose_idx)] + [np.arange(slots[i], slots[i] + 3) for i in ids])
    return ids, idx, P[np.ix_(idx, idx)]


class JoiningFilter:
    """What both submap filters share: the global map, the size threshold, the counters
    summed over finished submaps, and the read-outs in G.

    Read-outs: the rover pose in G is ``A ⊕ b``, an *anchor* A (a pose in G, fixed until
    the local frame moves: at a join, and for the body-fixed filter at every frame)
    composed with the rover's pose b in the anchor's frame, uncorrelated with it.
    :meth:`pose_later` returns a token (the anchor's index, b and its covariance) and
    :meth:`resolve_poses` turns many tokens into poses in one batched pass; the runner
    records tokens step by step and resolves them at the end. :meth:`pose_estimate` is the
    same for one token.

    A subclass keeps its local map and provides ``_reset_local()``, the counters
    ``_local_counts()``, ``_local_map()`` (rover pose, ids, landmarks and joint covariance
    in the base frame), ``_anchor_parts()`` (what fixes the current anchor, copied),
    ``_resolve_anchors(parts)`` (anchor poses and covariances in G, batched) and
    ``_pose_in_anchor()``; it calls ``_anchor_moved()`` when the anchor changes."""

    Settings = SubmapSettings

    def __init__(self, template: EkfSlam, base_pose, base_cov, submap_size: int):
        self._template = template  # noise models and geometry for every new submap
        self.submap_size = int(submap_size)
        self.glob = GlobalMap(base_pose, base_cov)
        self._done = {"features_added": 0, "readings_used": 0, "rejected": 0}
        self._anchors: list = []  # _anchor_parts() of every anchor a token refers to
        self._ahead = None  # the Run's motion increments, computed by prepare()
        self._reset_local()
        self._anchor_moved()

    @classmethod
    def from_run(cls, run, settings=None):
        s = make_settings(cls.Settings, settings)
        template = EkfSlam.from_run(run, s)
        size = s.submap_size if s.submap_size is not None else default_submap_size(run)
        return cls(template, template.pose, template.pose_cov, size)

    def _join_if_full(self) -> None:
        """Join the local map into the global one once it holds ``submap_size`` landmarks;
        the joined rover pose becomes the next submap's base."""
        if self.n_landmarks < self.submap_size:
            return
        self.glob.join(*self._local_map())
        for key, value in self._local_counts().items():
            self._done[key] += value
        self._reset_local()
        self._anchor_moved()

    # -- read-outs in G ------------------------------------------------------------------
    def _anchor_moved(self) -> None:
        self._anchor_current = False

    def pose_later(self):
        """A token for the rover pose in G now, for :meth:`resolve_poses`."""
        if not self._anchor_current:
            self._anchors.append(self._anchor_parts())
            self._anchor_current = True
        b, cov_b = self._pose_in_anchor()
        return len(self._anchors) - 1, b, cov_b

    def resolve_poses(self, tokens):
        """Poses (K, 6) and covariances (K, 6, 6) in G of K tokens from :meth:`pose_later`."""
        k = np.array([t[0] for t in tokens], dtype=np.int64)
        used, where = np.unique(k, return_inverse=True)
        A, cov_A = self._resolve_anchors([self._anchors[i] for i in used])
        b = np.array([t[1] for t in tokens]).reshape(-1, 6)
        cov_b = np.array([t[2] for t in tokens]).reshape(-1, 6, 6)
        return compose_gaussian(A[where], cov_A[where], b, cov_b)

    def pose_estimate(self):
        """Rover pose in G (6,) and its covariance (6, 6): one token, resolved."""
        pose, cov = self.resolve_poses([self.pose_later()])
        return pose[0], cov[0]

    pose = property(lambda self: self.pose_estimate()[0])
    pose_cov = property(lambda self: self.pose_estimate()[1])

    @property
    def n_submaps(self) -> int:
        return self.glob.joins + 1

    def _total(self, key: str) -> int:
        return self._done[key] + self._local_counts()[key]

    features_added = property(lambda self: self._total("features_added"))
    readings_used = property(lambda self: self._total("readings_used"))
    rejected = property(lambda self: self._total("rejected"))

    def landmark_estimates(self):
        """Global landmarks, with the current submap joined into a copy of the map."""
        glob = copy.deepcopy(self.glob)
        if self.n_landmarks:
            glob.join(*self._local_map())
        return glob.landmark_estimates()


class SubmapSlam(JoiningFilter):
    """Sequential map joining over local EKF-SLAM submaps."""

    name = "submap"

    def _reset_local(self) -> None:
        t = self._template
        self.local = EkfSlam(np.zeros(6), np.zeros((6, 6)), t.geom, t.motion_noise, t.R, t.mast_var, t.gate)

    def _anchor_parts(self):
        return self.glob.base.copy(), self.glob.base_cov.copy()

    @staticmethod
    def _resolve_anchors(parts):
        return np.array([p[0] for p in parts]), np.array([p[1] for p in parts])

    def _pose_in_anchor(self):
        return self.local.pose, self.local.pose_cov  # copies

    def _local_map(self):
        ids, idx, P = local_block(self.local.P, self.local.slots, np.arange(6))
        return self.local.x[:6].copy(), ids, self.local.x[idx[6:]].reshape(-1, 3), P

    def _local_counts(self) -> dict:
        return {key: getattr(self.local, key) for key in self._done}

    @property
    def n_landmarks(self) -> int:
        return self.local.n_landmarks

    def prepare(self, events) -> None:
        """The Run's motion increments, computed ahead for every local submap's EKF."""
        self._ahead = IncrementsAhead.from_events(events, self._template.motion_noise)

    def predict(self, dt, v, omega) -> None:
        self.local.predict(dt, v, omega, self._ahead.increment(dt) if self._ahead is not None else None)

    def update_frame(self, mast, ids, z):
        stats = self.local.update_frame(mast, ids, z)
        self._join_if_full()
        return stats
