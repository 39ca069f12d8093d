"""EKF-SLAM with local submaps (paper Sec. 4): sequential map joining.

Each local submap is a standard EKF-SLAM (:class:`~rover_testbed.slam.ekf.EkfSlam`) whose
frame is the rover's pose when the submap started: the rover starts at its origin with
zero uncertainty (Sec. 4.1, Eq. (38)), uncorrelated with the global map (Eq. (39)), so
prediction and updates touch only the local block (Eqs. (40)-(49)). When the submap holds ``submap_size`` landmarks it joins the global map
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
from ..geometry import compose_gaussian, compose_points
from .ekf import EkfSlam
from . import ekf_core as core
from .ekf_core import ReadingCounts
from .joining import GlobalMap
from .pending_motion import PreparedMotion
from .readout import AnchoredPoses, stack_parts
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


class JoiningFilter(AnchoredPoses):
    """What both submap filters share: the global map, the size threshold, the counters
    summed over finished submaps, and the read-outs in G.

    Read-outs (:class:`~.readout.AnchoredPoses`): the rover pose in G is ``A ⊕ b``, an
    anchor A in G that the local frame fixes (it moves at a join, and at every frame)
    composed with the motion b pending since, uncorrelated with it.

    A subclass keeps its local map and provides ``_reset_local()`` (a new, empty local
    map; the motion prepared for the Run is ``self._prepared``), ``_motion()`` (the local
    map's :class:`~.pending_motion.PendingMotion`), the counters
    ``_local_counts()`` (a :class:`~.ekf_core.ReadingCounts`), ``_local_map()`` (rover pose, ids, landmarks and joint covariance
    in the base frame), ``_local_slots()`` (landmark id -> state index of the local map),
    ``_local_landmarks_in_base(ids)`` (their means and covariances in the base frame) and
    the anchor parts of :class:`~.readout.AnchoredPoses`; it calls
    ``_anchor_moved()`` when the anchor changes."""

    Settings = SubmapSettings

    def __init__(self, template: EkfSlam, base_pose, base_cov, submap_size: int):
        self._template = template  # noise models and geometry for every new submap
        self.submap_size = int(submap_size)
        self.glob = GlobalMap(base_pose, base_cov)
        self._done = ReadingCounts()  # of the joined submaps
        self._prepared: PreparedMotion | None = None  # the Run's motion, by prepare()
        self._anchor_version = 0
        self._reset_local()
        self._anchor_moved()

    @classmethod
    def from_run(cls, run, settings=None):
        s = make_settings(cls.Settings, settings)
        template = EkfSlam.from_run(run, s)
        size = s.submap_size if s.submap_size is not None else default_submap_size(run)
        return cls(template, *template.pose_estimate(), size)

    def prepare(self, events) -> None:
        """The Run's motion, computed ahead (:class:`.pending_motion.PreparedMotion`) for
        the pending motion of this and every later local map (``_motion()``)."""
        self._prepared = self._motion().prepared = PreparedMotion(events, self._template.motion_noise)

    def _join_if_full(self) -> None:
        """Join the local map into the global one once it holds ``submap_size`` landmarks;
        the joined rover pose becomes the next submap's base."""
        if self.n_landmarks < self.submap_size:
            return
        self.glob.join(*self._local_map())
        self._done.add(self._local_counts())
        self._reset_local()
        self._anchor_moved()

    # -- read-outs in G ------------------------------------------------------------------
    def _anchor_moved(self) -> None:
        self._anchor_version += 1

    def _anchor_key(self):
        return self._anchor_version

    @property
    def n_submaps(self) -> int:
        return self.glob.joins + 1

    def _total(self, key: str) -> int:
        return getattr(self._done, key) + getattr(self._local_counts(), key)

    features_added = property(lambda self: self._total("features_added"))
    readings_used = property(lambda self: self._total("readings_used"))
    rejected = property(lambda self: self._total("rejected"))

    def landmark_estimates(self):
        """Global landmarks, with the current submap joined into a copy of the map. The
        filter is left as it was: with motion pending, the local map is read from a copy
        (applying the motion to the live map would move later estimates at second order)."""
        src = self if self._motion().empty else self._copy_local()
        glob = self.glob.copy(room=3 * src.n_landmarks)
        if src.n_landmarks:
            glob.join(*src._local_map())
        return glob.landmark_estimates()

    def current_landmarks(self, ids):
        """``(ids (k,), means (k, 3), covariances (k, 3, 3))`` in G now, of those of ``ids``
        in the local map (``X_B ⊕ m^B``, the base uncorrelated with the local map, Eq. (39))
        or, if not there, in the global map; each once. Does not change the filter."""
        ids = list(dict.fromkeys(int(i) for i in ids))
        local = [i for i in ids if i in self._local_slots()]
        in_glob = set(self.glob.ids)
        rest = [i for i in ids if i not in self._local_slots() and i in in_glob]
        pos, cov = np.zeros((len(local) + len(rest), 3)), np.zeros((len(local) + len(rest), 3, 3))
        if local:
            m_B, cov_B = self._local_landmarks_in_base(local)
            pos[: len(local)], J_B, C = compose_points(self.glob.base, m_B)
            cov[: len(local)] = J_B @ self.glob.base_cov @ np.swapaxes(J_B, 1, 2) + C @ cov_B @ C.T
        if rest:
            g_ids, g_pos, g_cov = self.glob.landmark_estimates()
            at = np.searchsorted(g_ids, rest)
            pos[len(local):], cov[len(local):] = g_pos[at], g_cov[at]
        return np.asarray(local + rest, dtype=np.int64), pos, cov

    def _copy_local(self) -> "JoiningFilter":
        """A copy with its own local map, sharing what a read-out does not write: the
        global map, the template, the Run's prepared motion and the pose tokens' anchors."""
        shared = (self.glob, self._template, self._prepared, self._anchors)
        return copy.deepcopy(self, {id(obj): obj for obj in shared if obj is not None})


class SubmapSlam(JoiningFilter):
    """Sequential map joining over local EKF-SLAM submaps."""

    name = "submap"

    def _reset_local(self) -> None:
        t = self._template
        self.local = EkfSlam(np.zeros(6), np.zeros((6, 6)), t.geom, t.motion_noise, t.R, t.mast_var, t.gate,
                             prepared=self._prepared)

    # the anchor is X_B ⊕ x_R^S, the local rover block as the local EKF last changed it;
    # b is the local EKF's pending motion
    def _anchor_key(self):
        return self._anchor_version, self.local._anchor_key()

    def _anchor_parts(self):
        return (self.glob.base.copy(), self.glob.base_cov.copy()) + self.local._anchor_parts()

    @staticmethod
    def _resolve_anchors(parts):
        return compose_gaussian(*stack_parts(parts, 4))

    def _pose_in_anchor(self):
        return self.local._pose_in_anchor()

    def _local_slots(self) -> dict:
        return self.local.slots

    def _local_landmarks_in_base(self, ids):
        """Means (k, 3) and covariances (k, 3, 3) of local landmarks ``ids`` in the base
        frame: the local EKF's own rows."""
        _, pos, cov = core.landmark_rows(self.local.buf, self.local.slots, ids)
        return pos, cov

    def _local_map(self):
        ids, idx, P = local_block(self.local.P, self.local.slots, np.arange(6))
        return self.local.x[:6].copy(), ids, self.local.x[idx[6:]].reshape(-1, 3), P

    def _local_counts(self) -> ReadingCounts:
        return self.local.counts

    @property
    def n_landmarks(self) -> int:
        return self.local.n_landmarks

    def _motion(self):
        return self.local.motion

    def predict(self, dt, v, omega) -> None:
        self.local.predict(dt, v, omega)

    def update_frame(self, mast, ids, z):
        stats = self.local.update_frame(mast, ids, z)
        self._join_if_full()
        return stats
