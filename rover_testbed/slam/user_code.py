"""A user's filter code, loaded and identified (:mod:`.external` registers and runs it):
a ``FILE.py`` run from the bytes that were hashed, with the modules beside it that it
imports (hashed with it, served from those bytes), or a module by name; the SHA-256 that
identifies the code, the installed packages it imports by version, and the traceback of
the user's own frames when it fails."""

from __future__ import annotations

import functools
import hashlib
import importlib
import os
import sys
import traceback
import types
from pathlib import Path
from typing import NamedTuple

from ..errors import InputError, UserFilterFailed, not_a_file, safe_str
from ..paths import resolved


def check_unchanged(spec: str, where: str, digest: str, sha256: str | None) -> None:
    """UserFilterFailed if ``sha256`` is given and is not ``digest``."""
    if sha256 is not None and digest != sha256:
        raise UserFilterFailed(f"filter '{spec}': {where} changed since this stress test started (its plan "
                               f"holds the code of SHA-256 {sha256[:12]}..., the file now {digest[:12]}...); put "
                               "the old code back to finish it, or use another folder")


def packages_of(module) -> dict:
    """:func:`imported_packages` of a user's module: found when a file was loaded, else
    (a module by name) from its source file ({} without one)."""
    known = getattr(module, "_rover_testbed_packages", None)
    if known is not None:
        return known
    path = getattr(module, "__file__", None)
    try:
        return imported_packages([Path(path).read_bytes()]) if path else {}
    except OSError:
        return {}


def module_digest_of(module) -> str:
    """SHA-256 of a module's source file ("unknown" without one)."""
    path = getattr(module, "__file__", None)
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else "unknown"
    except OSError:
        return "unknown"


def import_target(spec: str, target: str, sha256: str | None = None):
    """``(what identifies it, module, its source's SHA-256)`` for a spec's file path or
    module name (None for a module: the caller hashes its class's file). A file is run from
    the bytes that were hashed, once they are known to be ``sha256`` if that is given,
    with its folder first on ``sys.path`` while it runs (as Python does for a script) so
    that it can import the modules beside it; those it imports (:func:`_siblings`) are
    hashed with it and run from their hashed bytes too, read again at every load."""
    if not (target.endswith(".py") or "/" in target or "\\" in target):
        return target, _import_module(spec, target), None
    path = resolved(Path(target).expanduser())
    if path.is_dir():
        raise InputError(f"filter '{spec}': {target} is a folder; give FILE.py:Class with the path to your filter")
    if not path.is_file():
        odd = not_a_file(path)
        raise InputError(f"filter '{spec}': {f'{target} is {odd}' if odd else f'no file {target}'}; give FILE.py:Class "
                         "with the path to your filter")
    if path.suffix != ".py":
        raise InputError(f"filter '{spec}': {target} is not a .py file; give FILE.py:Class")
    source = path.read_bytes()
    siblings = _siblings(source, path.parent)  # {name: _Source}, found before any of it runs
    digest = _combined_digest(source, siblings)
    where = str(path) + (f" (or a module beside it that it imports: {', '.join(siblings)})" if siblings else "")
    check_unchanged(spec, where, digest, sha256)  # before any of it runs
    key = f"rover_testbed_user_{hashlib.sha256(str(path).encode()).hexdigest()[:12]}"
    known = sys.modules.get(key)
    if known is not None and getattr(known, "_rover_testbed_digest", None) == digest:
        return str(path), known, digest
    module = types.ModuleType(key)
    module.__file__ = str(path)
    folder = str(path.parent)
    for name in siblings:  # loaded again, from the bytes just hashed
        sys.modules.pop(name, None)
    finder = _HashedSiblings(siblings)
    sys.meta_path.insert(0, finder)
    sys.path.insert(0, folder)  # taken off again: the rest of the process imports as before
    sys.modules[key] = module  # before it runs: dataclasses look their module up
    try:
        exec(compile(source, str(path), "exec"), module.__dict__)
    except BaseException as exc:
        del sys.modules[key]
        for name in siblings:  # half-run modules of a failed load are not kept
            sys.modules.pop(name, None)
        _import_failed(spec, exc)
    finally:
        sys.path.remove(folder)
        sys.meta_path.remove(finder)
    _LATER.siblings.update(siblings)
    if siblings and _LATER not in sys.meta_path:
        sys.meta_path.append(_LATER)
    module._rover_testbed_digest = digest  # read again once it or a module beside it changes
    module._rover_testbed_packages = imported_packages([source, *(src.data for src in siblings.values())], siblings)
    return str(path), module, digest


class _Source(NamedTuple):
    """A module beside a user's file: its path, its bytes, and whether it is a package's
    ``__init__.py``."""

    file: str
    data: bytes
    package: bool = False


def _siblings(source: bytes, folder: Path) -> dict:
    """``{name: _Source}`` of the modules beside a user's file that it imports: the names
    of its ``import`` statements (anywhere in it, plain names, not relative ones) that are
    packages (a folder with an ``__init__.py``: every module in it, by its dotted name) or
    ``.py`` files in its folder, and theirs in turn; found in the sources, so the same
    whatever the process has imported. A name the process already holds from another file
    (a standard module of the same name) is what the file gets, so not one of them; nor is
    rover_testbed itself (a filter in the checkout's root)."""
    found: dict = {}
    todo = [source]
    while todo:
        for name in sorted(_import_names(todo.pop())):  # a source that does not parse: running it says why
            if name in found or name == __name__.partition(".")[0]:
                continue
            package = folder / name / "__init__.py"
            file = package if package.is_file() else folder / f"{name}.py"  # a package first, as Python does
            held = getattr(sys.modules.get(name), "__file__", None)
            if not file.is_file() or (held is not None and Path(held).resolve() != file.resolve()):
                continue
            if name in sys.modules and held is None:  # a built-in module of that name
                continue
            modules = _package_modules(folder, name) if file is package else {name: _Source(str(file), b"")}
            for dotted, src in modules.items():
                try:
                    data = Path(src.file).read_bytes()
                except OSError:
                    continue
                found[dotted] = src._replace(data=data)
                todo.append(data)
    return dict(sorted(found.items()))


def _package_modules(folder: Path, name: str) -> dict:
    """``{dotted name: _Source}`` (bytes not read yet) of package ``name`` in ``folder``:
    its ``__init__.py`` files (packages) and the other ``.py`` files of folders that have
    one (a folder without it is not part of the package)."""
    out = {}
    for file in sorted((folder / name).rglob("*.py")):
        parts = file.relative_to(folder).parts
        if any(p.startswith(".") or p == "__pycache__" for p in parts):
            continue
        if not all((folder.joinpath(*parts[:i]) / "__init__.py").is_file() for i in range(1, len(parts))):
            continue
        is_init = parts[-1] == "__init__.py"
        dotted = ".".join(parts[:-1] if is_init else parts[:-1] + (file.stem,))
        out[dotted] = _Source(str(file), b"", is_init)
    return out


def _combined_digest(source: bytes, siblings: dict) -> str:
    """The SHA-256 of a user's file, or with modules beside it that it imports, of its own
    and theirs (a package's ``__init__.py`` marked so)."""
    own = hashlib.sha256(source).hexdigest()
    if not siblings:
        return own
    parts = [f"{own}\n"] + [f"{name}{'/' if src.package else ''}:{hashlib.sha256(src.data).hexdigest()}\n"
                            for name, src in siblings.items()]
    return hashlib.sha256("".join(parts).encode()).hexdigest()


@functools.lru_cache(maxsize=64)
def _import_names(source: bytes) -> frozenset[str]:
    """The top-level names a source's ``import`` statements name (not relative ones);
    cached, as a load reads them for the siblings and again for the packages."""
    import ast

    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):
        return frozenset()
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.partition(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names.add(node.module.partition(".")[0])
    return frozenset(names)


@functools.lru_cache(maxsize=1)
def _distributions_of() -> dict:
    """Top-level import name -> the installed distributions that provide it."""
    from importlib import metadata

    return metadata.packages_distributions()


def imported_packages(sources, local=()) -> dict:
    """``{distribution: version}`` of the installed packages that the ``sources`` (bytes)
    import: the standard library, rover_testbed and the ``local`` module names (the
    modules beside a user's file, hashed with it) left out, and names no installed
    distribution provides (a module found on ``sys.path`` only) too. What a user's filter
    runs on beyond its own code: numpy, scipy, ..."""
    from importlib import metadata

    names = set().union(*(_import_names(src) for src in sources)) if sources else set()
    names -= set(sys.stdlib_module_names) | {__name__.partition(".")[0]} | {n.partition(".")[0] for n in local}
    out = {}
    for name in names:
        for dist in _distributions_of().get(name, ()):
            try:
                version = metadata.version(dist)
            except metadata.PackageNotFoundError:
                continue
            out[dist] = version if isinstance(version, str) else "unknown"  # metadata without a Version
    return dict(sorted(out.items()))


class _HashedSiblings:
    """A meta-path finder: a user's sibling modules are made from the bytes that were
    hashed (not from a cached .pyc, nor from a file edited since). First on the path while
    the user's file runs; afterwards :data:`_LATER`, last on the path (so it shadows no
    installed module), serves them to an import inside a method, when the file's folder is
    no longer on ``sys.path``: the siblings of the filter loaded last, where two share a
    name. A package keeps its folder as its ``__path__``, so what is not hashed in it (a
    compiled extension, a folder without ``__init__.py``, data files) is found as usual."""

    def __init__(self, siblings: dict):
        self.siblings = siblings

    def find_spec(self, name, path=None, target=None):
        import importlib.util

        if name not in self.siblings:
            return None
        src = self.siblings[name]
        spec = importlib.util.spec_from_loader(name, _BytesLoader(src.file, src.data), origin=src.file,
                                               is_package=src.package)
        if src.package:
            spec.submodule_search_locations = [str(Path(src.file).parent)]
        return spec


_LATER = _HashedSiblings({})  # every loaded filter's siblings, for imports inside their methods


class _BytesLoader:
    def __init__(self, file: str, data: bytes):
        self.file, self.data = file, data

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        module.__file__ = self.file
        exec(compile(self.data, self.file, "exec"), module.__dict__)


def _import_module(spec: str, target: str):
    try:
        return importlib.import_module(target)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == target or target.startswith(exc.name + ".")):
            if os.path.isfile(target):  # a file meant, read as a dotted module name (pyproject.toml: module toml)
                raise InputError(f"filter '{spec}': {target} is not a .py file; give FILE.py:Class") from None
            raise InputError(f"filter '{spec}': no module {exc.name}; give FILE.py:Class, or install or add to "
                             "PYTHONPATH the package it is in") from None
        _import_failed(spec, exc)
    except BaseException as exc:
        _import_failed(spec, exc)


def _import_failed(spec: str, exc: BaseException):
    if isinstance(exc, KeyboardInterrupt):  # Ctrl-C while it imports
        raise exc
    hint = ""
    if isinstance(exc, TypeError) and "non-frozen dataclass from a frozen one" in safe_str(exc):
        hint = "; FilterSettings is frozen: decorate your Settings with @dataclasses.dataclass(frozen=True)"
    elif isinstance(exc, ImportError) and "attempted relative import" in safe_str(exc):
        hint = "; a filter file is loaded as a script is: import a module beside it by its name (import helper)"
    raise UserFilterFailed(f"filter '{spec}': importing it raised {type(exc).__name__}: {safe_str(exc)}{hint}",
                           user_trace(exc)) from None


_IMPORTLIB = str(Path(importlib.__file__).parent)


def user_trace(exc: BaseException) -> str:
    """The traceback of ``exc`` from the first frame that is not ours or the import
    machinery's: the user's code."""
    tb = exc.__traceback__
    while tb is not None and _not_theirs(tb.tb_frame.f_code.co_filename):
        tb = tb.tb_next  # None when no frame is theirs (a syntax error: the exception says where)
    return "".join(traceback.format_exception(type(exc), exc, tb))


_PACKAGE = os.path.join(str(Path(__file__).resolve().parents[1]), "")  # rover_testbed/, with its separator


def _not_theirs(filename: str) -> bool:
    """A frame of ours, of the import machinery or of generated code (a dataclass's __init__)."""
    return filename.startswith((_PACKAGE, "<frozen", "<string>", _IMPORTLIB))
