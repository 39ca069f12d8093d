"""The built-in filters by name (``FILTERS``) and the look-up of any filter's class, a
user's too once registered from ``FILE.py:Class`` (:mod:`.external`)."""

from __future__ import annotations

from .bodyfixed import BodyFixedSlam
from .ekf import EkfSlam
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
