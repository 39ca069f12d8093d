"""Where the checkout's data folders are: ``models/``, ``terrains/``, ``scenarios/``.

They live beside the package (the project is installed editable, as the README says);
a missing folder is an InputError that says so, not a traceback later on.
"""

from __future__ import annotations

from pathlib import Path

from .errors import InputError

REPO_ROOT = Path(__file__).resolve().parent.parent


def data_dir(name: str) -> Path:
    """``REPO_ROOT / name``, checked to exist."""
    path = REPO_ROOT / name
    if not path.is_dir():
        raise InputError(f"{path}: missing; rover-testbed reads models/, terrains/ and scenarios/ from its "
                         "checkout, so install it from there with `pip install -e .`")
    return path
