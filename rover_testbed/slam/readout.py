"""Batched read-outs of the rover pose in G, shared by the three filters.

Every filter's rover pose in G is ``A ⊕ b``: an *anchor* A (a pose in G with its
covariance) composed with the rover's motion b since the anchor was fixed
(:mod:`.pending_motion`), uncorrelated with A. The anchor moves whenever the filter's state
does: at a camera frame, a join, when the pending motion is applied to the state (a read
of EKF-SLAM's ``x`` or ``P``) or, for the body-fixed filter, when the map is compounded.
With no motion pending the pose is A itself.

The runner asks for a pose at every step; :meth:`AnchoredPoses.pose_later` returns a
token (the anchor's index, b and its covariance, or None) in O(1), and
:meth:`AnchoredPoses.resolve_poses` turns all the tokens into poses and covariances in one
vectorised pass at the end.
"""

from __future__ import annotations

import numpy as np

from ..geometry import compose_gaussian


def stack_parts(parts, count: int):
    """The ``count`` fields of a list of anchor parts, each stacked into one array."""
    return tuple(np.array([p[i] for p in parts]) for i in range(count))


class AnchoredPoses:
    """Mixin: token read-outs of the pose in G.

    A filter provides ``_anchor_key()`` (a value that changes whenever the anchor does),
    ``_anchor_parts()`` (what fixes the current anchor, copied), ``_resolve_anchors(parts)``
    (the anchors' poses (k, 6) and covariances (k, 6, 6) from a list of parts, batched) and
    ``_pose_in_anchor()`` (b (6,) and its covariance (6, 6), not to be written to; None
    when no motion is pending)."""

    _anchors: list | None = None
    _anchor_seen = None  # _anchor_key() of the last anchor in _anchors

    def pose_later(self):
        """A token for the rover pose in G now, for :meth:`resolve_poses`."""
        key = self._anchor_key()
        if self._anchors is None:
            self._anchors = []
        if not self._anchors or key != self._anchor_seen:
            self._anchors.append(self._anchor_parts())
            self._anchor_seen = key
        return len(self._anchors) - 1, self._pose_in_anchor()

    def resolve_poses(self, tokens):
        """Poses (K, 6) and covariances (K, 6, 6) in G of K tokens from :meth:`pose_later`."""
        k = np.array([t[0] for t in tokens], dtype=np.int64)
        used, where = np.unique(k, return_inverse=True)
        A, cov_A = self._resolve_anchors([self._anchors[i] for i in used])
        return _compose_pending(A[where], cov_A[where], [t[1] for t in tokens])

    def pose_estimate(self):
        """Rover pose in G (6,) and its covariance (6, 6), now."""
        A, cov_A = self._resolve_anchors([self._anchor_parts()])
        pose, cov = _compose_pending(A, cov_A, [self._pose_in_anchor()])
        return pose[0], cov[0]

    pose = property(lambda self: self.pose_estimate()[0], doc="Rover pose in G (6,).")
    pose_cov = property(lambda self: self.pose_estimate()[1], doc="Its covariance (6, 6).")


def _compose_pending(A, cov_A, pending):
    """``A_i ⊕ b_i`` for the rows whose ``pending[i]`` is ``(b_i, cov_b_i)``; ``A_i`` itself
    where it is None."""
    pose, cov = A.copy(), cov_A.copy()
    rows = np.array([p is not None for p in pending], dtype=bool)
    if rows.any():
        b = np.array([p[0] for p in pending if p is not None]).reshape(-1, 6)
        cov_b = np.array([p[1] for p in pending if p is not None]).reshape(-1, 6, 6)
        pose[rows], cov[rows] = compose_gaussian(A[rows], cov_A[rows], b, cov_b)
    return pose, cov
