"""SLAM filters: shared motion/camera maths, the event stream, and the filters.

``FILTERS`` maps a built-in filter's name to its class, :func:`filter_class` any filter's
(a user's too, once registered from ``FILE.py:Class`` by :func:`use_filter`, see
:mod:`.external`); :func:`run_filter` runs one over a Run and returns :class:`Estimates`,
the same shape for every filter.

* ``ekf``: standard EKF-SLAM (paper Sec. 3)
* ``submap``: EKF-SLAM with local submaps, sequential map joining (Sec. 4)
* ``bodyfixed``: body-fixed (robocentric) SLAM with local submaps (Sec. 5)
"""

from .bodyfixed import BodyFixedSlam
from .ekf import EkfSlam
from .estimates import Estimates, load_estimates
from .registry import CHOOSE, FILTERS, filter_class, use_filter
from .runner import run_filter
from .submap import SubmapSlam

__all__ = ["CHOOSE", "FILTERS", "BodyFixedSlam", "EkfSlam", "Estimates", "SubmapSlam", "filter_class",
           "load_estimates", "run_filter", "use_filter"]
