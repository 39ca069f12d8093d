"""What the benchmark scripts share on the command line: option types that refuse bad
numbers at parse time, and a runner that turns bad input into one line and exit 2, as
the package's own CLI does."""

from __future__ import annotations

import argparse
import sys

from rover_testbed.errors import InputError


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (and exit 2), as the package's CLI.
    ``doc``: a script's module docstring, whose first paragraph becomes the description."""

    def __init__(self, *args, doc: str | None = None, **kwargs):
        if doc is not None:
            kwargs.setdefault("description", " ".join(doc.split("\n\n")[0].split()))
        super().__init__(*args, **kwargs)

    def error(self, message):
        print(f"{self.prog}: error: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive_ints(text: str) -> list[int]:
    """An argparse type: a comma-separated list of integers >= 1, e.g. ``30,54,80``."""
    items = [t for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError("expected integers >= 1, comma-separated, e.g. 30,54,80")
    return [positive_int(t.strip()) for t in items]


def run_main(main, argv=None) -> None:
    """Run ``main(argv)``; bad input (InputError, an unwritable file) exits 2 with one line."""
    try:
        main(argv)
    except InputError as exc:
        print(f"{sys.argv[0]}: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except OSError as exc:
        where = f"'{exc.filename}': " if exc.filename else ""
        print(f"{sys.argv[0]}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        sys.exit(2)
