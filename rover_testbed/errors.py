"""The one exception type for bad user input (the CLI prints its message on one line and
exits with status 2), and the check every numeric input shares."""

import math
import numbers


class InputError(Exception):
    """Bad input: the message says what was wrong, where, and how to fix it."""


def is_finite_number(value) -> bool:
    """A finite real number (Python's or numpy's), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
