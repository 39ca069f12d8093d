"""What both submap filters share (:mod:`.submap`, :mod:`.bodyfixed`): their settings (the
EKF's and the submap size), the global map that their local maps join (:mod:`.joining`),
the size threshold (:mod:`.submap_size`), the counters over finished submaps, and the
read-outs in G."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import compose_points
from . import ekf_core as core
from .ekf import EkfSlam
from .ekf_core import ReadingCounts, unique_ids
from .joining import GlobalMap
from .pending_motion import PreparedMotion
from .readout import AnchoredPoses
from .settings import EkfSettings, make_settings
from .submap_size import ReadingsSoFar, grown_submap_size, readings_per_frame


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
                 per_frame: float | ReadingsSoFar | None = None):
        """``submap_size``: every submap's threshold; or ``per_frame`` (the Run's readings a
        frame; or a :class:`~.submap_size.ReadingsSoFar`, the frames' so far, for a filter
        running beside a simulation): each submap's is :func:`grown_submap_size` for the
        global map it starts with (the default rule)."""
        self._template = template  # noise models and geometry for every new submap
        self._per_frame = per_frame
        self._global_at_start = 0  # landmarks in the global map when the current submap started
        self.submap_size = int(submap_size) if per_frame is None else 0  # the current submap's threshold
        self._set_threshold()
        self.glob = GlobalMap(base_pose, base_cov)
        self._done = ReadingCounts()  # of the joined submaps
        self._prepared: PreparedMotion | None = None  # the Run's motion, by prepare()
        self._anchor_version = 0
        self._joins_recorded = 0  # joins whose moved landmarks current_landmarks has reported
        self._reset_local()
        self._anchor_moved()

    @classmethod
    def from_run(cls, run, settings=None):
        return cls._built(run, settings, lambda: readings_per_frame(run))

    @classmethod
    def from_start(cls, run, settings=None):
        """As :meth:`from_run` for a filter that runs beside the simulation of ``run`` (the
        Run as it stands at the start): the default size counts the readings of the frames
        so far, not the whole Run's (which it cannot know), so it can differ from the
        offline default's; a ``submap_size`` set gives the offline result."""
        return cls._built(run, settings, ReadingsSoFar)

    @classmethod
    def _built(cls, run, settings, per_frame):
        """The filter for ``run``: ``per_frame()`` gives the default size's readings a frame."""
        s = make_settings(cls.Settings, settings)
        template = EkfSlam.from_run(run, s)
        if s.submap_size is not None:
            return cls(template, *template.pose_estimate(), submap_size=s.submap_size)
        return cls(template, *template.pose_estimate(), per_frame=per_frame())

    def _readings_a_frame(self) -> float:
        per_frame = self._per_frame
        return per_frame.value if isinstance(per_frame, ReadingsSoFar) else per_frame

    def prepare(self, events) -> None:
        """The Run's motion, computed ahead (:class:`.pending_motion.PreparedMotion`) for
        the pending motion of this and every later local map (``_motion()``)."""
        self._prepared = self._motion().prepared = PreparedMotion(events, self._template.motion_noise)

    def _join_if_full(self, readings: int) -> None:
        """After a frame of ``readings``: join the local map into the global one once it
        holds ``submap_size`` landmarks; the joined rover pose becomes the next submap's base."""
        self._count_frame(readings)
        if self.n_landmarks < self.submap_size:
            return
        self.glob.join(*self._local_map())
        self._start_next_submap(self.glob.n_landmarks)

    def _count_frame(self, readings: int) -> None:
        """A frame of ``readings``: the default size that counts the frames so far follows it."""
        if isinstance(self._per_frame, ReadingsSoFar):
            self._per_frame.add(readings)
            self._set_threshold()

    def _set_threshold(self) -> None:
        """The default rule's threshold for the current submap (a set size stays)."""
        if self._per_frame is not None:
            self.submap_size = grown_submap_size(self._readings_a_frame(), self._global_at_start)

    def _start_next_submap(self, global_landmarks: int) -> None:
        """After a join: count the finished submap, start an empty one and set its threshold
        (the default rule's, for ``global_landmarks`` in the global map now)."""
        self._done.add(self._local_counts())
        self._reset_local()
        self._global_at_start = global_landmarks
        self._set_threshold()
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
