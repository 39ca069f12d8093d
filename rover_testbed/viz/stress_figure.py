"""The stress test's figure: how the filters' errors and consistency spread over the cases.

Two panels of empirical distribution functions over the completed cases, one curve per
filter, on log scales: the max 3-D position error of a run (m), and the mean pose NEES of
a run (6 is consistent). A run that diverged counts as beyond every value (its scores
cover only the steps before it stopped, which would make it look good): a filter's curve
then ends below 1, at the fraction of its runs that did not diverge, and its label says
how many did. matplotlib is optional: without it no figure is written.
"""

from __future__ import annotations

import io

import numpy as np

from .figures import DPI, FILTER_COLORS, LINE_STYLES


def distribution(cases: list, name: str, field: str):
    """The empirical distribution of filter ``name``'s ``field`` over ``cases`` (per-case
    entries of a stress report) as a step curve ``(x, y)`` (y the fraction of all the
    cases at or below x; the diverged ones, and those without the score, never arrive),
    and its legend label, which counts both."""
    kept = [c["filters"][name] for c in cases if not c["filters"][name].get("diverged")]
    gone = len(cases) - len(kept)
    vals = np.sort([v for f in kept if (v := f.get(field)) is not None])
    blank = len(kept) - len(vals)  # runs without this score (no step with a NEES): they never arrive either
    said = [f"{gone} of {len(cases)} diverged"] * bool(gone) + [f"{blank} without one"] * bool(blank)
    label = name + (f" ({', '.join(said)})" if said else "")
    if not len(vals):
        return vals, vals, label
    return np.r_[vals[0], vals], np.arange(len(vals) + 1) / len(cases), label


def tick_label(v: float) -> str:
    """A log axis' tick: ``0.5``, ``20``, ``5000``; from 1e4 on (and below 1e-3) short,
    ``2e4`` (``10000`` and ``20000`` side by side ran into each other)."""
    if v == 0 or 1e-3 <= abs(v) < 1e4:
        return f"{v:g}"
    mantissa, exponent = f"{v:.0e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def stress_figure_png(report: dict) -> bytes | None:
    """``stress.png`` of a stress report (:func:`..stress.make_report`), as PNG bytes, or
    None when matplotlib is missing or no case completed."""
    try:
        from matplotlib.figure import Figure
    except ImportError:
        return None
    cases = [c for c in report["per_case"] if "failed" not in c]
    if not cases:
        return None
    fig = Figure(figsize=(10.0, 4.2), layout="constrained")
    ax_err, ax_nees = fig.subplots(1, 2)
    for i, name in enumerate(report["filters"]):
        color, style = FILTER_COLORS[i % len(FILTER_COLORS)], LINE_STYLES[i % len(LINE_STYLES)]
        for ax, field in ((ax_err, "position_error_max_norm_m"), (ax_nees, "nees_pose_mean")):
            x, y, label = distribution(cases, name, field)
            if len(x):
                ax.step(x, y, where="post", color=color, linestyle=style, label=label)
            elif label != name:  # no curve to draw: the label still says why
                ax.plot([], [], color=color, linestyle=style, label=label)
    ax_nees.axvline(6.0, color="#555555", linewidth=0.8, label="6 (consistent)")
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    for ax in (ax_err, ax_nees):  # log: a case gone wrong sits far out, and the bulk stays readable
        ax.set_xscale("log")
        # labels at 1, 2 and 5 of each decade only: matplotlib labels the minor ticks too when
        # the data span less than a decade, and those run into each other
        ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: tick_label(v)))
        ax.xaxis.set_minor_formatter(NullFormatter())
    ax_err.set_xlabel("max 3-D position error of a run (m)")
    ax_nees.set_xlabel("mean pose NEES of a run")
    for ax in (ax_err, ax_nees):
        ax.set_ylabel("fraction of cases")
        ax.set_ylim(0.0, 1.02)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    plan = report["plan"]
    fig.suptitle(f"Stress test: {plan['scenario']}, {plan['duration_s']:g} s, {len(cases)} completed cases"
                 + (", a world each" if plan["new_worlds"] else ""), fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()
