"""Batched read-outs of the rover pose in G, shared by the three filters.

Every filter's rover pose in G is ``A ⊕ b``: an *anchor* A (a pose in G with its
covariance, fixed until the filter's state changes: at a camera frame, or a join) composed
with the rover's motion b since then (:mod:`.pending_motion`), uncorrelated with A. The
runner asks for a pose at every step; :meth:`AnchoredPoses.pose_later` returns a token
(the anchor's index, b and its covariance) in O(1), and :meth:`AnchoredPoses.resolve_poses`
turns all the tokens into poses and covariances in one vectorised pass at the end.
"""

from __future__ import annotations

import numpy as np

from ..geometry import compose_gaussian


class AnchoredPoses:
    """Mixin: token read-outs of the pose in G.

    A filter provides ``_anchor_key()`` (a value that changes whenever the anchor does),
    ``_anchor_parts()`` (what fixes the current anchor, copied), ``_resolve_anchors(parts)``
    (the anchors' poses (k, 6) and covariances (k, 6, 6) from a list of parts, batched) and
    ``_pose_in_anchor()`` (b (6,) and its covariance (6, 6), not to be written to)."""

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

    pose = property(lambda self: self.pose_estimate()[0], doc="Rover pose in G (6,).")
    pose_cov = property(lambda self: self.pose_estimate()[1], doc="Its covariance (6, 6).")
