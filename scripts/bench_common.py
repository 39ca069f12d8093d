"""What the benchmark scripts share on the command line: option types that refuse bad
numbers at parse time, and a runner that turns bad input into one line and exit 2, as
the package's own CLI does."""

from __future__ import annotations

import argparse
import os
import sys

from rover_testbed.cli import mujoco_problem
from rover_testbed.cli.guarded_stdout import exit_status, run_guarded
from rover_testbed.errors import InputError, UserFilterFailed, failure_line, one_line


def _leave_if_mujoco_cannot_import() -> None:
    """A MuJoCo that does not import (a MUJOCO_GL it refuses, a broken install) ends the
    script with one line and exit 2, as the CLI says it: the scripts import it (through the
    package) before they parse their options, so this runs when they import this module."""
    why = mujoco_problem()
    if why is not None:
        print(f"{os.path.basename(sys.argv[0])}: error: {why}", file=sys.stderr)
        sys.exit(2)


_leave_if_mujoco_cannot_import()


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (and exit 2), as the package's CLI.
    ``doc``: a script's module docstring, whose first paragraph becomes the description."""

    def __init__(self, *args, doc: str | None = None, **kwargs):
        kwargs.setdefault("allow_abbrev", False)  # whole option names, as the CLI takes them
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
    """Run ``main(argv)`` as the package's command line runs a command: bad input
    (InputError, an unwritable file) exits 2 with one line, a user's filter that fails with
    its traceback and one line (exit 2), Ctrl-C with one line (exit 130); a reader of the
    output that leaves early (``| head``) stops nothing, and is no error."""
    prog = os.path.basename(sys.argv[0])  # as argparse names it in its errors
    _, ended, why = run_guarded(_run_as_the_cli, main, argv, prog)  # ended: argparse's --help, a usage error
    if why is not None and (ended is None or exit_status(ended) == 0):
        _leave(prog, 2, why)
    if ended is not None:
        raise ended


def _run_as_the_cli(main, argv, prog: str) -> None:
    try:
        main(argv)
    except (InputError, UserFilterFailed, OSError) as exc:  # as the package's CLI says them
        _leave(prog, 2, failure_line(exc))
    except MemoryError:
        _leave(prog, 2, "out of memory; use smaller sizes, fewer landmarks or a shorter run")
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        sys.exit(130)


def _leave(prog: str, code: int, line: str) -> None:
    print(f"{prog}: error: {one_line(line)}", file=sys.stderr)
    sys.exit(code)
