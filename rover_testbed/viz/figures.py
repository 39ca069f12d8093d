"""Static figures in the manner of the paper's (PNG, matplotlib's Agg canvas).

:func:`write_figures` writes, into ``out_dir``:

=================================  =========================================================
file                               content (paper figure)
=================================  =========================================================
fig05_trajectory_3d.png            true and estimated paths on the terrain (Fig. 5)
fig06_map_<filter>.png             top view: paths, true landmarks, estimates with 3-sigma
                                   ellipses of their x-y covariance (Figs. 6, 10)
fig07_position_error_<filter>.png  x, y, z errors with +-3-sigma bounds (Figs. 7, 11)
fig08_attitude_error_<filter>.png  roll, pitch, yaw errors with +-3-sigma (Figs. 8, 12)
fig09_landmark_cov_trace.png       the map's landmark covariance trace over time (Fig. 9),
                                   and each landmark's final trace against its first sight
fig13_pose_sigma.png               per-step global SD of horizontal position, height and
                                   yaw (Fig. 13 shows the local submap's)
fig14_features_in_state.png        cumulative features added and landmarks in the state
                                   (Fig. 14), every filter
nees.png                           pose NEES with its 95 % chi-square bounds
=================================  =========================================================

matplotlib is an optional extra (``figures``; the error without it gives the install command); it is imported only here,
and only the object API is used (no pyplot, no global backend switch).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic import write_together
from ..errors import InputError, expect_path
from ..metrics import pose_errors
from .recording import landmark_first_seen, map_over_time

_TRUTH = "#1a9e3a"
_PLANNED = "#9a9a9a"
_LANDMARK = "#d4a400"
FILTER_COLORS = ("#e0502a", "#3c82eb", "#c846c8", "#f09620", "#28beb4")
LINE_STYLES = ("-", "--", ":", "-.")  # filters whose curves coincide stay apart
MARKERS = ("o", "s", "^", "D", "v")
DPI = 130


def filter_line(i: int, lw: float = 1.1) -> dict:
    """Line keywords for the ``i``-th filter of a figure: its colour and dash, and wider
    lines under narrower ones, so that filters whose curves coincide (the submap and
    body-fixed filters often do) both stay visible."""
    return {"color": FILTER_COLORS[i % len(FILTER_COLORS)], "ls": LINE_STYLES[i % len(LINE_STYLES)],
            "lw": lw * (1.0 + 0.6 * max(0, 2 - i)), "zorder": 3 + i}


def filter_points(i: int, size: float = 12.0) -> dict:
    """Scatter keywords for the ``i``-th filter: its colour and marker, larger marks under
    smaller ones (see :func:`filter_line`)."""
    return {"color": FILTER_COLORS[i % len(FILTER_COLORS)], "marker": MARKERS[i % len(MARKERS)],
            "s": size * (1.0 + 1.0 * max(0, 2 - i)), "zorder": 3 + i}


def _mpl():
    try:
        import matplotlib  # noqa: F401
        from matplotlib.figure import Figure
    except ImportError:
        from ..paths import extra_install_hint

        raise InputError(f"figures need matplotlib: {extra_install_hint('figures')}") from None
    return Figure


def _save(fig, path: Path):
    """``(path, PNG bytes)``: :func:`write_figures` writes them once all are drawn."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": WRITER})  # ours: remove_stale_figures
    return path, buf.getvalue()


def _check(estimates_list) -> list:
    ests = list(estimates_list)
    names = [e.filter_name for e in ests]
    if len(set(names)) != len(names):
        raise InputError(f"figures: filter names {names} repeat; give each filter once")
    for n in names:
        if not n or "/" in n or n.startswith("."):
            raise InputError(f"figures: filter name '{n}' can't be part of a file name")
    return ests


PER_FILTER = ("fig06_map_*.png", "fig07_position_error_*.png", "fig08_attitude_error_*.png")
WRITER = "rover-testbed figures"  # the PNG's Software text: a figure of ours


def write_figures(run, estimates_list, out_dir) -> list[Path]:
    """Write the figures listed in the module doc for ``run`` and every Estimates in
    ``estimates_list`` into ``out_dir`` (created if needed), each file atomically; returns
    their paths (:func:`remove_stale_figures` then clears an earlier call's others)."""
    from ..slam.estimates import expect_run_and_estimates

    ests = _check(expect_run_and_estimates(run, estimates_list, "write_figures", matching="figures"))
    out = expect_path(out_dir, "write_figures: out_dir")
    if not ests:
        raise InputError("write_figures: no Estimates; the figures compare estimates with the truth: give at least one")
    Figure = _mpl()
    errs = [pose_errors(run, e) if len(e.t) else None for e in ests]
    paths = [_fig_trajectory_3d(Figure, run, ests, out / "fig05_trajectory_3d.png")]
    for i, (e, pe) in enumerate(zip(ests, errs)):
        c = FILTER_COLORS[i % len(FILTER_COLORS)]
        paths.append(_fig_map(Figure, run, e, c, out / f"fig06_map_{e.filter_name}.png"))
        if pe is not None:
            paths.append(_fig_errors(Figure, e, pe, c, out / f"fig07_position_error_{e.filter_name}.png", attitude=False))
            paths.append(_fig_errors(Figure, e, pe, c, out / f"fig08_attitude_error_{e.filter_name}.png", attitude=True))
    paths.append(_fig_landmark_trace(Figure, run, ests, out / "fig09_landmark_cov_trace.png"))
    paths.append(_fig_pose_sigma(Figure, ests, out / "fig13_pose_sigma.png"))
    paths.append(_fig_features(Figure, ests, out / "fig14_features_in_state.png"))
    paths.append(_fig_nees(Figure, ests, errs, out / "nees.png"))
    # all drawn: now write them, so a failure leaves no partial set behind
    for path, _ in paths:
        if path.is_dir():
            raise InputError(f"figures: '{path}' is a folder; remove it or choose another --out")
    write_together(paths)  # a full disk on the fourth leaves the old set whole
    return [path for path, _ in paths]


def remove_stale_figures(out_dir, written) -> list[Path]:
    """Remove the per-filter figures in ``out_dir`` that are not among ``written`` (an
    earlier call's, of filters not in this one), so the folder holds one set; returns
    them. Only figures this module wrote go (their PNG says so): a file of the user's with
    a figure's name, or one written by a version before that mark, stays."""
    keep = {Path(p) for p in written}
    stale = sorted(p for pattern in PER_FILTER for p in Path(out_dir).glob(pattern)
                   if p not in keep and p.is_file() and _written_here(p))
    for p in stale:
        p.unlink()
    return stale


def figure_filter(path) -> str | None:
    """The filter name in a per-filter figure's file name (``fig07_position_error_ekf.png``:
    ``ekf``), or None for another file."""
    name = Path(path).name
    for pattern in PER_FILTER:
        prefix = pattern.split("*")[0]
        if name.startswith(prefix) and name.endswith(".png"):
            return name[len(prefix):-len(".png")]
    return None


def _written_here(path: Path) -> bool:
    """Whether ``path`` is a PNG that :func:`write_figures` wrote (its Software text)."""
    from PIL import Image, UnidentifiedImageError  # matplotlib's own dependency

    try:
        with Image.open(path) as im:
            return im.format == "PNG" and im.info.get("Software") == WRITER
    except (OSError, UnidentifiedImageError, ValueError):  # not an image, or unreadable: not ours
        return False


def _subtitle(run) -> str:
    return f"{run.duration:.0f} s run, seed {run.seed}, world seed {run.world_seed}"


def _legend(ax, **kw):
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, framealpha=0.85, **kw)


# -- Fig. 5 -------------------------------------------------------------------------------------

def _fig_trajectory_3d(Figure, run, ests, path: Path) -> tuple[Path, bytes]:
    from matplotlib import cm

    fig = Figure(figsize=(9.0, 7.0))
    ax = fig.add_subplot(projection="3d", computed_zorder=False)  # paths drawn over the surface
    H = np.asarray(run.terrain_heights, dtype=float)
    x0, y0 = run.terrain_origin
    res = run.terrain_resolution
    pts = [run.truth_pos[:, :2]] + [e.pose[:, :2] for e in ests if len(e.t)]
    lo = np.min([p.min(axis=0) for p in pts], axis=0) - 8.0
    hi = np.max([p.max(axis=0) for p in pts], axis=0) + 8.0
    j0, j1 = (np.clip(np.array([lo[0], hi[0]]) - x0, 0, None) / res).astype(int)
    i0, i1 = (np.clip(np.array([lo[1], hi[1]]) - y0, 0, None) / res).astype(int)
    sub = H[i0:i1 + 1, j0:j1 + 1]
    step = max(1, int(np.ceil(max(sub.shape) / 60)))
    sub = sub[::step, ::step]
    X, Y = np.meshgrid(x0 + (j0 + np.arange(sub.shape[1]) * step) * res, y0 + (i0 + np.arange(sub.shape[0]) * step) * res)
    ax.plot_surface(X, Y, sub, cmap=cm.gist_earth, vmin=sub.min() - 0.6 * (np.ptp(sub) + 1e-9), vmax=sub.max() + 0.3 * np.ptp(sub),
                    linewidth=0, antialiased=True, alpha=0.9, rcount=sub.shape[0], ccount=sub.shape[1], zorder=1)
    lift = 0.05
    for i, e in enumerate(ests):
        if len(e.t):
            ax.plot(e.pose[:, 0], e.pose[:, 1], e.pose[:, 2] + lift, label=e.filter_name,
                    **{**filter_line(i, 1.3), "zorder": 10 + i})
    # the truth over the filters and thinner than any: at this scale their lines cover it otherwise
    ax.plot(run.truth_pos[:, 0], run.truth_pos[:, 1], run.truth_pos[:, 2] + lift, color=_TRUTH, lw=1.0, label="truth",
            zorder=10 + len(ests))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    zr = float(sub.max() - sub.min())
    span = float(max(hi - lo))
    ax.set_box_aspect((float(hi[0] - lo[0]), float(hi[1] - lo[1]), max(0.25 * span, 5 * zr)))
    ax.set_title(f"Rover trajectory on the terrain (height exaggerated)\n{_subtitle(run)}", fontsize=11)
    _legend(ax, loc="upper left")
    fig.tight_layout()
    return _save(fig, path)


# -- Figs. 6, 10 ------------------------------------------------------------------------------

def _fig_map(Figure, run, est, color, path: Path) -> tuple[Path, bytes]:
    from matplotlib.patches import Ellipse

    fig = Figure(figsize=(8.0, 7.5))
    ax = fig.add_subplot()
    if len(run.path) >= 2:
        ax.plot(run.path[:, 0], run.path[:, 1], color=_PLANNED, lw=1.0, ls="--", label="planned path")
    ax.plot(run.truth_pos[:, 0], run.truth_pos[:, 1], color=_TRUTH, lw=1.8, label="true path")
    if len(est.t):
        ax.plot(est.pose[:, 0], est.pose[:, 1], color=color, lw=1.3, label=f"{est.filter_name} estimate")
    ax.scatter(run.landmarks[:, 0], run.landmarks[:, 1], s=14, marker="^", color=_LANDMARK, edgecolors="k",
               linewidths=0.3, label="true landmarks", zorder=3)
    ids = np.asarray(est.landmark_ids, dtype=int)
    if len(ids):
        P = np.asarray(est.landmark_cov)[:, :2, :2]
        vals, vecs = np.linalg.eigh(P)
        for m, v, w in zip(est.landmark_pos, np.clip(vals, 0, None), vecs):
            ang = np.degrees(np.arctan2(w[1, 1], w[0, 1]))
            ax.add_patch(Ellipse(m[:2], 6 * np.sqrt(v[1]), 6 * np.sqrt(v[0]), angle=ang, fill=False, color=color,
                                 lw=0.7, alpha=0.8))
        ax.scatter(est.landmark_pos[:, 0], est.landmark_pos[:, 1], s=8, marker="+", color=color, lw=0.8,
                   label=f"estimated landmarks, 3σ ellipses ({len(ids)})", zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, lw=0.3, alpha=0.6)
    status = " (diverged)" if est.diverged else ""
    ax.set_title(f"{est.filter_name}{status}: true and estimated paths and landmarks\n{_subtitle(run)}", fontsize=11)
    _legend(ax, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncols=3)
    fig.tight_layout()
    return _save(fig, path)


# -- Figs. 7, 8, 11, 12 ----------------------------------------------------------------------

def _fig_errors(Figure, est, pe, color, path: Path, *, attitude: bool) -> tuple[Path, bytes]:
    fig = Figure(figsize=(9.0, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    cols = range(3, 6) if attitude else range(3)
    labels = ("roll", "pitch", "yaw") if attitude else ("x", "y", "z")
    unit = "deg" if attitude else "m"
    scale = np.degrees(1.0) if attitude else 1.0
    for ax, j, lab in zip(axes, cols, labels):
        e, s = pe.error[:, j] * scale, pe.sigma3[:, j] * scale
        ax.fill_between(pe.t, -s, s, color=color, alpha=0.12, lw=0)
        ax.plot(pe.t, s, color=color, lw=0.9, ls="--", label="±3σ")
        ax.plot(pe.t, -s, color=color, lw=0.9, ls="--")
        ax.plot(pe.t, e, color="k", lw=1.1, label="error (estimate − truth)")
        ax.axhline(0.0, color="0.5", lw=0.5)
        ax.set_ylabel(f"{lab} error ({unit})")
        ax.grid(True, lw=0.3, alpha=0.6)
    axes[0].legend(fontsize=8, loc="upper left", ncols=2)
    axes[-1].set_xlabel("time (s)")
    what = "Attitude" if attitude else "Position"
    status = " (diverged)" if est.diverged else ""
    fig.suptitle(f"{what} error of {est.filter_name}{status} with 3σ bounds", fontsize=12)
    fig.tight_layout()
    return _save(fig, path)


# -- Fig. 9 ----------------------------------------------------------------------------------

def map_trace_over_time(run, est):
    """``(times, traces)``: the sum of the traces of the landmark covariances (m^2) in each
    map the recording shows (:func:`~.recording.map_over_time`: after each camera frame,
    each landmark at its latest recorded estimate; at the last step the final map), the
    paper's Fig. 9; None for Estimates without the per-frame record."""
    if not len(est.seen_frame) or not len(est.t):
        return None
    times, _, _, cov, rows, counts = map_over_time(run, est, landmark_first_seen(run))
    traces = np.trace(cov, axis1=1, axis2=2)[rows]
    return times, np.bincount(np.repeat(np.arange(len(times)), counts), weights=traces, minlength=len(times))


def _fig_landmark_trace(Figure, run, ests, path: Path) -> tuple[Path, bytes]:
    fig = Figure(figsize=(9.0, 8.0))
    ax_t, ax_f = fig.subplots(2, 1)
    first = landmark_first_seen(run)
    any_drawn = False  # a positive trace for the log axis to span
    for i, e in enumerate(ests):
        series = map_trace_over_time(run, e)
        if series is not None:
            ax_t.step(*series, where="post", label=e.filter_name, **filter_line(i))
        ids = np.asarray(e.landmark_ids, dtype=int)
        if len(ids):
            tr = np.trace(np.asarray(e.landmark_cov), axis1=1, axis2=2)
            drawn = tr > 0  # a log axis: a trace <= 0 (a user filter's broken covariance) is said, not drawn
            left = "" if drawn.all() else f"; {int(np.sum(~drawn))} with a trace <= 0 not drawn"
            any_drawn |= bool(drawn.any())
            ax_f.scatter(first[ids][drawn], tr[drawn], alpha=0.8, label=f"{e.filter_name} ({len(ids)} landmarks{left})",
                         **filter_points(i))
    ax_t.set_xlabel("time (s)")
    ax_t.set_ylabel("sum of landmark covariance traces (m²)")
    ax_t.set_title("Trace of the landmarks' covariance in the map over time (Fig. 9): a new landmark raises it,\n"
                   "seeing one again lowers it (each landmark as last read)", fontsize=10)
    if any_drawn:
        ax_f.set_yscale("log")
    ax_f.set_xlabel("time the landmark was first seen (s)")
    ax_f.set_ylabel("trace of final covariance (m²)")
    ax_f.set_title("Each landmark's final covariance trace", fontsize=10)
    for ax, what in ((ax_t, "no filter recorded its map per frame"), (ax_f, "no filter estimated landmarks")):
        ax.grid(True, which="both", lw=0.3, alpha=0.6)
        if ax.get_legend_handles_labels()[0]:
            _legend(ax, loc="best")
        else:  # an empty panel says why
            ax.text(0.5, 0.5, what, transform=ax.transAxes, ha="center", va="center", color="0.4")
    fig.tight_layout()
    return _save(fig, path)


# -- Fig. 13 ----------------------------------------------------------------------------------

def _fig_pose_sigma(Figure, ests, path: Path) -> tuple[Path, bytes]:
    """The paper's Fig. 13 shows the body-fixed filter's local-map SD of position and
    azimuth; Estimates hold the global pose covariance, so this is that one's, of every
    filter: horizontal position sqrt(var x + var y), height, and yaw."""
    fig = Figure(figsize=(9.0, 8.0))
    axes = fig.subplots(3, 1, sharex=True)
    for i, e in enumerate(ests):
        if not len(e.t):
            continue
        sd_axis = np.sqrt(np.clip(np.diagonal(e.pose_cov, axis1=1, axis2=2), 0, None))
        horizontal = np.hypot(sd_axis[:, 0], sd_axis[:, 1])  # sqrt(var x + var y), without overflow near 1e308
        for ax, sd in zip(axes, (horizontal, sd_axis[:, 2], np.degrees(sd_axis[:, 5]))):
            ax.plot(e.t, sd, label=e.filter_name, **filter_line(i))
    for ax, label in zip(axes, ("horizontal position σ (m)", "height σ (m)", "yaw (azimuth) σ (deg)")):
        ax.set_ylabel(label)
        ax.grid(True, lw=0.3, alpha=0.6)
        _legend(ax, loc="upper left")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Pose standard deviations per step, global (the paper's Fig. 13: the local submap's)", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


# -- Fig. 14 ----------------------------------------------------------------------------------

def _fig_features(Figure, ests, path: Path) -> tuple[Path, bytes]:
    fig = Figure(figsize=(9.0, 5.5))
    ax = fig.add_subplot()
    for i, e in enumerate(ests):
        if not len(e.t):
            continue
        line = filter_line(i)
        ax.step(e.t, e.features_added, where="post", alpha=0.45, label=f"{e.filter_name}: features added (cumulative)",
                **{**line, "lw": 1.8 * line["lw"], "ls": "-"})
        ax.step(e.t, e.landmarks_in_state, where="post", label=f"{e.filter_name}: landmarks in state", **line)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("count")
    ax.grid(True, lw=0.3, alpha=0.6)
    ax.set_title("Features in the state: cumulative insertions and current state size", fontsize=11)
    _legend(ax, loc="upper left")
    fig.tight_layout()
    return _save(fig, path)


def _fig_nees(Figure, ests, errs, path: Path) -> tuple[Path, bytes]:
    fig = Figure(figsize=(9.0, 5.0))
    ax = fig.add_subplot()
    bounds = None
    for i, (e, pe) in enumerate(zip(ests, errs)):
        if pe is None:
            continue
        ok = np.isfinite(pe.nees)
        ax.plot(pe.t[ok], pe.nees[ok], label=e.filter_name, **filter_line(i, 1.0))
        bounds = pe.nees_bounds
    if bounds is not None:
        for b in bounds:
            ax.axhline(b, color="k", lw=0.9, ls="--")
        ax.axhspan(*bounds, color="0.5", alpha=0.12, label=f"95% bounds, χ²(6): [{bounds[0]:.2f}, {bounds[1]:.2f}]")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("pose NEES (6 dof)")
    ax.grid(True, which="both", lw=0.3, alpha=0.6)
    ax.set_title("Pose NEES per step (consistent filter: inside the band)", fontsize=11)
    _legend(ax, loc="upper left")
    fig.tight_layout()
    return _save(fig, path)
