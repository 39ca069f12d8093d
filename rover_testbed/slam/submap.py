"""EKF-SLAM with local submaps (paper Sec. 4): sequential map joining.

Each local submap is a standard EKF-SLAM (:class:`~rover_testbed.slam.ekf.EkfSlam`) whose
frame is the rover's pose when the submap started: the rover starts at its origin with
zero uncertainty (Sec. 4.1, Eq. (38)), uncorrelated with the global map (Eq. (39)), so
prediction and updates touch only the local block (Eqs. (40)-(49)). When the submap holds
``submap_size`` landmarks it joins the global map (:mod:`.joining`, Eqs. (50)-(62)) and a
new submap starts at the rover's current pose.

Read-outs for scoring: the global rover pose ``X_B ⊕ x_R^S`` and its covariance at every
step (the anchor of :class:`JoiningFilter` is ``X_B``); ``n_landmarks`` is the size of
the filtered (local) state, the paper's "feature points contained in the state variables
in a single filtering process"; the final landmark estimates are the global map joined
with the last, unfinished submap.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import compose_gaussian, compose_points
from .ekf import EkfSlam
from . import ekf_core as core
from .ekf_core import ReadingCounts, unique_ids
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
# ... and, once the global map is large, GROWTH * sqrt(r N) for r readings a frame and N
# global landmarks (grown_submap_size): joins then cost more than a few frames repay.
GROWTH = 0.9


@dataclass(frozen=True)
class SubmapSettings(EkfSettings):
    """EKF settings plus the submap size threshold: landmarks in a local map before it
    joins the global map. ``None`` (default): ``FRAMES_PER_SUBMAP`` times the median number
    of readings in the Run's camera frames, at least ``MIN_SUBMAP_SIZE``, and for a submap
    that starts with a large global map more (:func:`grown_submap_size`); a number: that
    threshold for every submap."""

    submap_size: int | None = None

    def validate(self) -> None:
        super().validate()
        k = self.submap_size
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
            raise InputError(f"filter setting 'submap_size' = {k!r}: must be an integer >= 1, or none for the default")


def readings_per_frame(run) -> float:
    """The median number of readings in the Run's camera frames that have any (0 if none)."""
    counts = np.bincount(run.cam_frame, minlength=len(run.cam_t))
    seen = counts[counts > 0]
    return float(np.median(seen)) if len(seen) else 0.0


def default_submap_size(run) -> int:
    """The default threshold of the first submap (the global map empty):
    ``FRAMES_PER_SUBMAP`` frames' worth of readings (median over the Run's frames)."""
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


def local_block(P, slots: dict, pose_idx):
    """Ids (sorted), state indices and the joint covariance ``[pose, m_1..m_k]`` of a local
    map whose landmarks start at ``slots[id]`` and whose pose sits at ``pose_idx`` (6,)."""
    ids = sorted(slots)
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
    map's :class:`~.pending_motion.PendingMotion`), the counters ``_local_counts()`` (a
    :class:`~.ekf_core.ReadingCounts`), ``_local_map()`` (rover pose, ids, landmarks and
    joint covariance in the base frame), ``_local_slots()`` (landmark id -> state index of
    the local map),
    ``_local_landmarks_in_base(ids)`` (their means and covariances in the base frame) and
    the anchor parts of :class:`~.readout.AnchoredPoses`; it calls
    ``_anchor_moved()`` when the anchor changes."""

    Settings = SubmapSettings

    def __init__(self, template: EkfSlam, base_pose, base_cov, submap_size: int | None = None,
                 per_frame: float | None = None):
        """``submap_size``: every submap's threshold; or ``per_frame`` (the Run's readings a
        frame): each submap's is :func:`grown_submap_size` for the global map it starts
        with (the default rule)."""
        self._template = template  # noise models and geometry for every new submap
        self._per_frame = per_frame
        # the current submap's threshold
        self.submap_size = int(submap_size) if per_frame is None else grown_submap_size(per_frame, 0)
        self.glob = GlobalMap(base_pose, base_cov)
        self._done = ReadingCounts()  # of the joined submaps
        self._prepared: PreparedMotion | None = None  # the Run's motion, by prepare()
        self._anchor_version = 0
        self._joins_recorded = 0  # joins whose moved landmarks current_landmarks has reported
        self._reset_local()
        self._anchor_moved()

    @classmethod
    def from_run(cls, run, settings=None):
        s = make_settings(cls.Settings, settings)
        template = EkfSlam.from_run(run, s)
        if s.submap_size is not None:
            return cls(template, *template.pose_estimate(), submap_size=s.submap_size)
        return cls(template, *template.pose_estimate(), per_frame=readings_per_frame(run))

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
        self._start_next_submap(self.glob.n_landmarks)

    def _start_next_submap(self, global_landmarks: int) -> None:
        """After a join: count the finished submap, start an empty one and set its threshold
        (the default rule's, for ``global_landmarks`` in the global map now)."""
        self._done.add(self._local_counts())
        self._reset_local()
        if self._per_frame is not None:
            self.submap_size = grown_submap_size(self._per_frame, global_landmarks)
        self._anchor_moved()

    # -- read-outs in G ------------------------------------------------------------------
    def _anchor_moved(self) -> None:
        self._anchor_version += 1

    def _anchor_key(self):
        return self._anchor_version

    @property
    def n_landmarks(self) -> int:
        """Landmarks in the filtered (local) state."""
        return len(self._local_slots())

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
        the filter holds, each once; after a join, every landmark of the global map too (the
        join moved them all, reported once: to the first caller after it). Does not change
        the filter's estimates.

        A landmark only in the local map: ``X_B ⊕ m^B`` (the base uncorrelated with the
        local map, Eq. (39)); only in the global map: its rows there; in both: the local
        estimate fused into the global one by the constraint filter of the join (Eqs.
        (56)-(60)) for that landmark alone, O(1) each. Departure: the join fuses a submap's
        landmarks jointly, with their correlations in the local map; this read-out, for the
        record of the map during a run, takes each landmark on its own."""
        ids = unique_ids(ids)
        if self.glob.joins != self._joins_recorded:  # a join moved every landmark of the global map
            self._joins_recorded = self.glob.joins
            ids = unique_ids(ids + list(self.glob.ids))
        local_slots, glob_slots = self._local_slots(), self.glob.slots()
        local = [i for i in ids if i in local_slots]
        rest = [i for i in ids if i not in local_slots and i in glob_slots]
        pos, cov = np.zeros((len(local) + len(rest), 3)), np.zeros((len(local) + len(rest), 3, 3))
        if local:
            m_B, cov_B = self._local_landmarks_in_base(local)
            m_G, J_B, C = compose_points(self.glob.base, m_B)
            pos[: len(local)] = m_G
            cov[: len(local)] = J_B @ self.glob.base_cov @ np.swapaxes(J_B, 1, 2) + C @ cov_B @ C.T
            both = np.array([i in glob_slots for i in local], dtype=bool)
            if both.any():
                pos[: len(local)][both], cov[: len(local)][both] = self._fused(
                    [i for i in local if i in glob_slots], glob_slots, J_B[both], C @ cov_B[both] @ C.T, m_G[both])
        if rest:
            _, pos[len(local):], cov[len(local):] = core.landmark_rows(self.glob.buf, glob_slots, rest)
        return np.asarray(local + rest, dtype=np.int64), pos, cov

    def _fused(self, ids, glob_slots, J_B, cov_local, m_local):
        """Each global landmark ``m_g`` of ``ids`` with its copy ``m_local = X_B ⊕ m^B`` from
        the local map fused in: the constraint ``m_g - X_B ⊕ m^B = 0`` on ``[X_B, m_g]``
        (joint covariance from the global map) and ``m^B`` (independent, ``cov_local`` its
        covariance carried to G), linearised with ``J_B = d(X_B ⊕ m^B)/dX_B`` (k, 3, 6)."""
        g = self.glob
        _, m_g, P_gg = core.landmark_rows(g.buf, glob_slots, ids)
        rows = np.array([glob_slots[i] for i in ids])[:, None] + np.arange(3)
        P_Bg = g.P[:6][:, rows].transpose(1, 0, 2)  # (k, 6, 3): base x landmark
        # with c = m_g - m_local: B_m = cov(m_g, c), S = cov(c)
        B_m = P_gg - np.swapaxes(P_Bg, 1, 2) @ np.swapaxes(J_B, 1, 2)
        S = (P_gg - J_B @ P_Bg - np.swapaxes(J_B @ P_Bg, 1, 2) + J_B @ g.base_cov @ np.swapaxes(J_B, 1, 2)
             + cov_local)
        try:
            W = np.linalg.solve(S, np.swapaxes(B_m, 1, 2))  # S^-1 B_m^T, (k, 3, 3)
        except np.linalg.LinAlgError:  # a degenerate pair (no noise at all): the global copy alone
            return m_g, P_gg
        W = np.swapaxes(W, 1, 2)  # B_m S^-1
        pos = m_g - (W @ (m_g - m_local)[:, :, None])[:, :, 0]
        cov = P_gg - W @ np.swapaxes(B_m, 1, 2)
        return pos, 0.5 * (cov + np.swapaxes(cov, 1, 2))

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
        self.local = EkfSlam(np.zeros(6), np.zeros((6, 6)), t.geom, t.motion_noise, t.reading_noise, t.mast_var,
                             t.gate, prepared=self._prepared)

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

    def _motion(self):
        return self.local.motion

    def predict(self, dt, v, omega, spans=None) -> None:
        self.local.predict(dt, v, omega, spans)

    def update_frame(self, mast, ids, z):
        stats = self.local.update_frame(mast, ids, z)
        self._join_if_full()
        return stats
