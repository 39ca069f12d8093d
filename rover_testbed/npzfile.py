"""Versioned ``.npz`` files with a JSON ``meta`` entry: the shared reader, writer and
schema check behind Runs and Estimates. Every problem is an InputError of one line."""

from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .errors import InputError, not_a_file, with_article

ESTIMATES_KIND = "rover_testbed.estimates"  # the meta "kind" of an Estimates file (slam/estimates.py)

# schema: field -> (dtype kind "f" | "i", trailing shape or None for a 2-D grid, length group)


def validate_arrays(schema: dict, arrays: dict, where: str, remake: str) -> None:
    """Check presence, dtype, trailing shape, finiteness and shared lengths of ``arrays``."""
    lengths: dict[str, tuple[int, str]] = {}
    for name, (kind, trailing, group) in schema.items():
        if name not in arrays:
            raise InputError(f"{where}: missing field '{name}'; the file is incomplete, {remake}")
        a = np.asarray(arrays[name])
        if a.dtype.kind not in (("f",) if kind == "f" else ("i", "u")):
            raise InputError(f"{where}: field '{name}' has dtype {a.dtype}, expected {'float' if kind == 'f' else 'integer'}")
        if trailing is None:
            if a.ndim != 2 or min(a.shape) < 2:
                raise InputError(f"{where}: field '{name}' has shape {a.shape}, expected a 2-D grid")
            if kind == "f" and not np.all(np.isfinite(a)):
                raise InputError(f"{where}: field '{name}' holds non-finite values")
            continue
        if a.ndim != 1 + len(trailing) or a.shape[1:] != trailing:
            raise InputError(f"{where}: field '{name}' has shape {a.shape}, expected (n{''.join(', ' + str(d) for d in trailing)})")
        if kind == "f" and not np.all(np.isfinite(a)):
            raise InputError(f"{where}: field '{name}' holds non-finite values")
        n = a.shape[0]
        if group in lengths and lengths[group][0] != n:
            other, m = lengths[group][1], lengths[group][0]
            raise InputError(f"{where}: field '{name}' has {n} rows but '{other}' has {m}; they must match")
        lengths.setdefault(group, (n, name))


def write_npz(path, meta: dict, arrays: dict) -> Path:
    """Write ``arrays`` and ``meta`` (as JSON) to ``path`` atomically."""
    path = Path(path)
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, meta=np.array(json.dumps(meta, allow_nan=False)), **arrays)
    return path


def read_npz(path, what: str, remake: str, required=(), version: int | None = None,
             other_kinds=None) -> tuple[dict, dict]:
    """``(meta, arrays)`` of a file written by :func:`write_npz`; ``what`` names the kind
    of file and ``remake`` how to make a good one, for the error messages. ``required``:
    meta keys that must be there; ``version``: the ``format_version`` this code reads;
    ``other_kinds``: {meta ``kind``: message} for files of another kind given instead."""
    path = Path(path)
    a_what = with_article(what)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not {a_what} file; {remake}")
    if not path.is_file():
        odd = not_a_file(path)
        raise InputError(f"{path}: {odd + ', not ' + a_what if odd else 'no such ' + what} file; {remake}")
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
    except OSError as exc:
        raise InputError(f"{path}: cannot read the {what} file ({exc.strerror or exc})") from None
    if magic[:2] != b"PK":  # every .npz is a zip archive
        raise InputError(f"{path}: not {a_what} file (not an .npz archive); {remake}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, zlib.error, OSError, ValueError, EOFError, KeyError) as exc:  # zlib: a damaged byte
        raise InputError(f"{path}: not a readable {what} file ({type(exc).__name__}: {exc}); it may be truncated, {remake}") from None
    except MemoryError:  # an array's header claims more than there is
        raise InputError(f"{path}: an array in it claims more memory than this machine has: a corrupt {what} "
                         f"file, or one too large to read here; {remake}") from None
    if "meta" not in data:
        raise InputError(f"{path}: no 'meta' entry; this is not {a_what} file")
    try:
        meta = json.loads(str(data.pop("meta")))
    except (json.JSONDecodeError, RecursionError):  # or nested too deeply to read
        raise InputError(f"{path}: the 'meta' entry is not valid JSON; the file is corrupt") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: the 'meta' entry is not a table; the file is corrupt")
    if meta.get("kind") in (other_kinds or {}):
        raise InputError(f"{path}: {other_kinds[meta['kind']]}")
    check_meta(meta, path, what, remake, required, version)
    return meta, data


def check_meta(meta: dict, path, what: str, remake: str, required=(), version: int | None = None) -> None:
    """Raise InputError if ``meta`` lacks a ``required`` key or has another format version."""
    missing = [k for k in required if k not in meta]
    if missing:
        raise InputError(f"{path}: meta lacks {', '.join(missing)}; this is not a complete {what} file")
    found = meta.get("format_version")
    if version is not None and (type(found) is not int or found != version):  # not "1", 1.0 or true
        raise InputError(f"{path}: {what} format version {found!r}, this rover-testbed reads "
                         f"version {version}; {remake}")
