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
from .submap import SubmapSlam

FILTERS = {"ekf": EkfSlam, "submap": SubmapSlam, "bodyfixed": BodyFixedSlam}


CHOOSE = f"choose one of {', '.join(FILTERS)}, or give your own as FILE.py:Class"


def use_filter(text, sha256: str | None = None) -> str:
    """The name of the filter ``text`` gives: a built-in filter's name, or a user's class as
    ``FILE.py:Class`` / ``module:Class`` or the class itself (loaded and registered; its
    name returned; with ``sha256``, its source file must hash to it)."""
    from ..errors import InputError
    from .external import is_spec, register_filter

    if isinstance(text, type) or is_spec(text):
        return register_filter(text, FILTERS, sha256)
    if filter_class(text) is None:
        raise InputError(f"unknown filter '{text}'; {CHOOSE}")
    return text


def filter_class(name: str):
    """The class of filter ``name``, built-in or registered by :func:`use_filter`; None if
    there is none."""
    from .external import registered_class

    return FILTERS.get(name) or registered_class(name)


from .runner import run_filter  # noqa: E402  (needs FILTERS at call time only)

__all__ = ["FILTERS", "BodyFixedSlam", "EkfSlam", "Estimates", "SubmapSlam", "filter_class", "load_estimates",
           "run_filter", "use_filter"]
