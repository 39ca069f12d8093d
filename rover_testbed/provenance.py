"""What made a result: the checkout's own code, its git commit, and the numerics beneath.

The package version alone does not tell two checkouts apart (it changes with releases,
not commits), so results that are meant to be combined across processes and machines
(a stress test's cases) also record :func:`code_digest`, a hash of the files of the
checkout that can change a Run or a filter's estimates, and numpy's version: numpy's
``Generator`` keeps its random streams only within a release ("no compatibility
guarantee" across feature releases, NEP 19), so another numpy may draw other noise from
the same seeds.
"""

from __future__ import annotations

import functools
import hashlib
import subprocess

from .paths import REPO_ROOT

# what a result is made of: the package's Python modules, the MJCF models and the terrain
# presets (scenarios/ is not: a stress plan holds the scenario it runs, resolved; nor is
# viz/, which draws results and makes none)
CODE_PARTS = (("rover_testbed", "*.py"), ("models", "*"), ("terrains", "*"))
NOT_CODE = ("rover_testbed/viz",)


def code_files() -> list:
    """The files :func:`code_digest` covers, sorted by path relative to the checkout
    (hidden files such as editors' swap files and ``__pycache__`` left out)."""
    files = []
    for folder, pattern in CODE_PARTS:
        for path in (REPO_ROOT / folder).rglob(pattern):
            rel = path.relative_to(REPO_ROOT)
            if (path.is_file() and not any(p.startswith(".") or p == "__pycache__" for p in rel.parts)
                    and not any(rel.as_posix().startswith(part + "/") for part in NOT_CODE)):
                files.append(rel)
    return sorted(files, key=lambda p: p.as_posix())


@functools.cache
def code_digest() -> str:
    """:func:`read_code_digest`, read once per process (what a process runs is what it
    imported first)."""
    return read_code_digest()


def read_code_digest() -> str:
    """SHA-256 (hex) over the paths and bytes of :func:`code_files`, read now, with CRLF line
    ends read as LF (a checkout with git's autocrlf): equal in two checkouts of one commit
    wherever they are, different after any edit to them."""
    digest = hashlib.sha256()
    for rel in code_files():
        digest.update(rel.as_posix().encode() + b"\0")
        digest.update(hashlib.sha256((REPO_ROOT / rel).read_bytes().replace(b"\r\n", b"\n")).digest())
    return digest.hexdigest()


def git_commit() -> str | None:
    """The checkout's commit (12 hex digits), with ``+edits`` when the files of
    :data:`CODE_PARTS` differ from it; None without git or outside a git checkout. For
    people to read (which commit to check out), never for telling results apart: that is
    :func:`code_digest`'s job."""
    def git(*args):
        return subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()

    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        edits = git("status", "--porcelain", "--", *(folder for folder, _ in CODE_PARTS))
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+edits" if edits else "") if commit else None


def numpy_version() -> str:
    import numpy

    return numpy.__version__
