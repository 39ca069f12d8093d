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

import numpy as np

from ..geometry import compose_gaussian
from . import ekf_core as core
from .ekf import EkfSlam
from .ekf_core import ReadingCounts
from .joining_filter import JoiningFilter, local_block
from .readout import stack_parts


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
        self._join_if_full(len(ids))
        return stats
