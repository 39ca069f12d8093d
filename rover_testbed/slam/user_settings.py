"""The settings every filter of a user's has (:class:`FilterSettings`, subclassed by its
own ``Settings``), and the checks that make ``--set`` values of each field's type and the
settings JSON-able (what Estimates and reports store)."""

from __future__ import annotations

import dataclasses
import numbers
from typing import Mapping

from ..errors import InputError, UserFilterFailed, is_finite_number, safe_str, short_repr
from .settings import MAX_SETTING, build_settings, check_period
from .user_code import user_trace


@dataclasses.dataclass(frozen=True)
class FilterSettings:
    """The settings every filter has; subclass it (a frozen dataclass) to add your own and
    extend :meth:`validate` (raise :class:`~rover_testbed.errors.InputError`). These fields
    are checked whether or not your ``validate`` calls this one."""

    period: float = 0.2  # s, filter period (Table 1): a pose is scored at the end of each
    # m: a surveyed landmark map for a localisation filter (run.prior_map, the true map with
    # this SD of error per axis, its own for each noise seed); None: no map (SLAM)
    prior_map_sd: float | None = None

    def validate(self) -> None:
        check_period(self.period)
        sd = self.prior_map_sd
        if sd is not None and not (is_finite_number(sd) and 0.0 <= sd <= MAX_SETTING):
            raise InputError(f"filter setting 'prior_map_sd' = {sd!r}: must be within 0 to {MAX_SETTING:g} m, or none "
                             "for no prior map")

    @classmethod
    def guarded_settings(cls, settings) -> "FilterSettings":
        """:func:`~.settings.make_settings` for a user's Settings: what its own code raises,
        but InputError and Ctrl-C, becomes UserFilterFailed with its traceback; the period is
        checked; values JSON cannot hold (what Estimates and reports store) are refused."""
        import json

        if isinstance(settings, Mapping):  # --set values: of the fields' types, before its own code sees them
            settings = _typed_values(cls, settings)
        try:
            out = build_settings(cls, settings)
        except (InputError, KeyboardInterrupt):
            raise
        except BaseException as exc:
            raise UserFilterFailed(f"filter settings {cls.__qualname__} raised {type(exc).__name__}: {safe_str(exc)}",
                                   user_trace(exc)) from None
        FilterSettings.validate(out)
        values = out  # what the message shows, as a table once it is one
        try:
            values = dataclasses.asdict(out)  # what the Estimates record (runner.py)
            # as UTF-8 text (a lone surrogate is not), read back with as many keys (1 and "1" are one)
            text = json.dumps(values, allow_nan=False, ensure_ascii=False)
            text.encode("utf-8")
            same = _key_count(json.loads(text)) == _key_count(values)
        except (TypeError, ValueError, RecursionError):  # UnicodeEncodeError is a ValueError
            same = False
        if not same:
            raise InputError(f"filter settings {cls.__qualname__}: {short_repr(values, 300)} holds a value JSON cannot "
                             "store as it is (not a finite number, a valid string, a bool or None; lists and tables "
                             "of them, nested a few deep, with string keys that stay distinct)") from None
        return out


def _key_count(value) -> int:
    """The keys of all the tables in a JSON-like value, counted without recursion."""
    count, todo = 0, [value]
    while todo:
        v = todo.pop()
        if isinstance(v, dict):
            count += len(v)
            todo += list(v.values())
        elif isinstance(v, (list, tuple)):
            todo += list(v)
    return count


_TAKES = {bool: "true or false", int: "an integer", float: "a number", str: 'a string (in JSON quotes: \'"text"\')',
          tuple: "a list (JSON: [1, 2])"}


def _field_kinds(cls) -> dict:
    """Field name -> ``(kind, optional)`` for the Settings fields annotated as one of the
    plain kinds of ``_TAKES`` (``tuple[...]`` too), or that, or None; others are unchecked."""
    import types
    import typing

    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # an annotation that does not resolve: nothing to check against
        return {}
    out = {}
    for f in dataclasses.fields(cls):
        hint = hints.get(f.name)
        args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
        kinds = [typing.get_origin(a) or a for a in args if a is not type(None)]
        if len(kinds) == 1 and kinds[0] in _TAKES:
            out[f.name] = (kinds[0], len(kinds) < len(args))
    return out


_BASE_FIELDS = frozenset(f.name for f in dataclasses.fields(FilterSettings))  # ours: their types are not the user's


def _typed_values(cls, values: Mapping) -> dict:
    """``values`` for fields of Settings ``cls``, each of its field's annotated type (a bool
    for a bool, an integer for an int, a number for a float, a string for a str, a list
    for a tuple, made a tuple); none only where the annotation allows None. Fields of other
    annotations, and unknown names (:func:`~.settings.build_settings` refuses them), pass."""
    out = dict(values)
    kinds = _field_kinds(cls)
    for key, value in values.items():
        if key not in kinds:
            continue
        kind, optional = kinds[key]
        if value is None:
            if not optional:
                fix = "" if key in _BASE_FIELDS else f", or annotate it '{kind.__name__} | None'"
                raise InputError(f"filter setting '{key}' = none: {cls.__qualname__}.{key} is not optional; give "
                                 f"{_TAKES[kind]}{fix}")
            continue
        if kind is tuple and isinstance(value, list):
            out[key] = value = tuple(value)
        if kind in (int, float):  # numpy's numbers too (from Python), never a bool
            ok = isinstance(value, numbers.Integral if kind is int else numbers.Real) and not isinstance(value, bool)
        else:
            ok = isinstance(value, kind)
        if not ok:
            raise InputError(f"filter setting '{key}' = {value!r}: {cls.__qualname__}.{key} takes {_TAKES[kind]}")
    return out
