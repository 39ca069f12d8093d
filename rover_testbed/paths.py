"""Where the checkout's data folders are: ``models/``, ``terrains/``, ``scenarios/``.

They live beside the package (the project is installed editable, as the README says);
a missing folder is an InputError that says so, not a traceback later on.
"""

from __future__ import annotations

import functools
import os
import xml.etree.ElementTree as ET
from pathlib import Path

from .errors import InputError

REPO_ROOT = Path(__file__).resolve().parent.parent


def resolved(path) -> Path:
    """``path`` absolute, links followed; a loop of links (which Path.resolve raises on) is
    the link itself: what reading it fails on (and says so), and what a write replaces."""
    try:
        return Path(path).resolve()
    except (RuntimeError, OSError):
        return Path(os.path.abspath(path))


def data_dir(name: str) -> Path:
    """``REPO_ROOT / name``, checked to exist."""
    path = REPO_ROOT / name
    if not path.is_dir():
        raise InputError(f"{path}: missing; rover-testbed reads models/, terrains/ and scenarios/ from its "
                         "checkout, so install it from there with `pip install -e .`")
    return path


@functools.cache
def physics_rate_hz() -> float:
    """The simulator's step rate, 1 / the ``<option timestep>`` of ``models/scene.xml``
    (Hz), read from the MJCF itself so that a scenario is checked against the timestep
    the physics runs at; the file is parsed, not compiled."""
    scene = data_dir("models") / "scene.xml"
    option = ET.parse(scene).getroot().find("option")
    timestep = float(option.get("timestep", 0.002)) if option is not None else 0.002  # MuJoCo's default
    return 1.0 / timestep


def extra_install_hint(extra: str) -> str:
    """The command that installs optional extra ``extra`` into this interpreter, from this
    checkout (an editable install, as the README's)."""
    import shlex
    import sys

    return f"{shlex.quote(sys.executable)} -m pip install -e {shlex.quote(f'{REPO_ROOT}[{extra}]')}"
