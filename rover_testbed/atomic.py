"""Atomic file writes: write beside the target, then rename over it."""

from __future__ import annotations

import contextlib
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError, OutputError


@contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path in the target's folder; on success rename it to ``path``.

    On any error the temporary file is removed and an existing ``path`` is untouched.
    ``suffix`` keeps writers that look at the extension (numpy, trimesh) happy.
    """
    path = Path(path)
    try:
        if path.is_dir():
            raise InputError(f"cannot write '{path}': it is a folder")
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    except (FileExistsError, NotADirectoryError):
        raise OutputError(f"cannot write '{path}': a part of '{path.parent}' is a file, not a folder") from None
    except OSError as exc:  # a name too long, no permission, a read-only or full file system
        raise OutputError(f"cannot write '{path}': {exc.strerror or exc}") from None
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except OSError as exc:  # a full disk, a vanished folder: say which file
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"cannot write '{path}': {exc.strerror or exc}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_together(files) -> None:
    """Write ``files``, pairs of (path, bytes), as one set: every temporary file is written
    before any is renamed into place (:func:`atomic_path`), so a failure while writing (a
    full disk, Ctrl-C) replaces none of them and the old set stays whole. (The renames
    that follow take microseconds; a Ctrl-C between two of them would still mix the sets.)
    Folders made for them that stay empty after a failure are removed again."""
    files = [(Path(path), data) for path, data in files]
    made = sorted({f for path, _ in files for f in (path.parent, *path.parent.parents) if not f.exists()},
                  key=lambda f: len(f.parts), reverse=True)  # deepest first
    try:
        with contextlib.ExitStack() as stack:
            for path, data in files:
                stack.enter_context(atomic_path(path, suffix=path.suffix)).write_bytes(data)
    except BaseException:
        for folder in made:
            with contextlib.suppress(OSError):
                folder.rmdir()  # only if empty
        raise


def check_writable(path, option: str, folder: bool = False) -> Path:
    """Raise InputError unless ``path`` can be written: a file (``folder=False``) or a
    folder to write files into. Checked before any work, so a long run never ends on a path
    it cannot write. Probes the nearest existing folder by creating a temporary file there
    (permission bits alone do not tell, e.g. for root or on a read-only mount)."""
    path = Path(path)
    if folder and path.is_symlink() and not path.exists():  # a file's is written over, as any link is
        raise InputError(f"{option}: '{path}' is a symbolic link that leads nowhere (broken, or a loop of links); "
                         "give a folder path")
    if folder and path.exists() and not path.is_dir():
        raise InputError(f"{option}: '{path}' is a file, not a folder; give a folder path")
    if not folder and path.is_dir():
        raise InputError(f"{option}: '{path}' is a folder; give a file path")
    where = path if folder else path.parent
    while not where.exists() and where != where.parent:
        where = where.parent
    if not where.is_dir():
        raise InputError(f"{option}: cannot write '{path}': '{where}' is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".rover-testbed-probe.", dir=where)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"{option}: cannot write '{path}' ({exc.strerror or exc}); choose a writable folder") from None
    return path
