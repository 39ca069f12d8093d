"""The one exception type for bad user input: the CLI prints its message on one line
and exits with status 2."""


class InputError(Exception):
    """Bad input: the message says what was wrong, where, and how to fix it."""
