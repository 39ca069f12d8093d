"""Rerun recordings and static figures of Runs and Estimates (downstream only).

``record`` / ``log_run`` (recording.py), ``LiveLogger`` (live.py) and the viewers (viewer.py)
need rerun-sdk (a dependency); ``write_figures`` needs matplotlib (the ``figures`` extra)
and imports it only when called.
"""

from .live import LiveLogger
from .recording import log_run, make_blueprint, record
from .viewer import spawn_viewer, viewer_url


def write_figures(run, estimates_list, out_dir, **kw):
    """The paper's figures as PNGs; see :func:`rover_testbed.viz.figures.write_figures`."""
    from .figures import write_figures as _write

    return _write(run, estimates_list, out_dir, **kw)


__all__ = ["LiveLogger", "log_run", "make_blueprint", "record", "spawn_viewer", "viewer_url", "write_figures"]
