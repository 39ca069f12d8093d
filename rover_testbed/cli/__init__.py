"""Command line: ``rover-testbed simulate | scenarios | export | terrain | ...``.

A thin layer over the library. Bad input raises :class:`InputError` anywhere below; here it
becomes one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import re
import shlex
import sys

from .. import __version__
from ..errors import InputError, NoResult, UserFilterFailed, ViewerStalled, WorkerDied, failure_line, one_line
from .filtering import cmd_figures, cmd_run, cmd_slam, cmd_view
from .guarded_stdout import exit_status, run_guarded
from .simulation import cmd_export, cmd_scenarios, cmd_simulate, cmd_terrain
from .studies import cmd_stress, cmd_table2


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        # whole option names only: the commands read which options were typed (args.argv),
        # and an abbreviation such as --ou for --out would pass unrecognised there
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line, exit 2; main() prints the program's name
        command = self.prog.removeprefix("rover-testbed").strip()
        raise InputError(f"{command + ': ' if command else ''}{message} (see --help)")


def _add_scenario_args(p, *, duration=True, scenario="paper"):
    p.add_argument("--scenario", default=scenario, help=f"preset name or scenario .toml (default: {scenario})")
    p.add_argument("--terrain", help="terrain preset, overriding the scenario's")
    p.add_argument("--seed", type=int, help="sensor-noise seed (default: the scenario's)")
    p.add_argument("--world-seed", type=int, help="terrain and landmark seed (default: the scenario's)")
    if duration:
        p.add_argument("--duration", type=float, help="simulated time in s (default: the scenario's)")
    p.add_argument("--landmarks", type=int, help="number of landmarks (default: the scenario's)")
    p.add_argument("--no-noise", action="store_true", help="switch every sensor noise and bias off")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_run_and_estimates_args(p):
    p.add_argument("run", help="a Run file (.npz)")
    p.add_argument("estimates", nargs="*", help="Estimates files (.npz) to show with it")


def _add_set_arg(p):
    p.add_argument("--set", action="append", metavar="FILTER.KEY=VALUE",
                   help="a filter setting in SI units, e.g. submap.submap_size=80 or ekf.speed_sd=0.1 (repeatable)")


def _add_viewer_args(p):
    p.add_argument("--rrd", help="write a Rerun recording (.rrd)")
    p.add_argument("--spawn", action="store_true", help="open a Rerun viewer and stream to it")
    p.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer (rerun+http://HOST:PORT/proxy)")


class _VersionAction(argparse.Action):
    """``--version``: this package's version and the MuJoCo release its physics runs on
    (looked up only when asked: --help works without MuJoCo). A MuJoCo that pip lists but
    that does not import (a MuJoCo 3 upgraded in place to 4) is named as such, with the
    line and exit status any command gives for it, not as if it worked."""

    def __call__(self, parser, namespace, values, option_string=None):
        release = _pip_mujoco_release()
        fault = mujoco_problem()
        if fault is None:
            import mujoco

            print(f"rover-testbed {__version__} (MuJoCo {getattr(mujoco, '__version__', release)})")
            parser.exit()
        physics = f"MuJoCo {release}, which cannot be imported" if release else "MuJoCo not installed"
        print(f"rover-testbed {__version__} ({physics})")
        parser.exit(2, f"rover-testbed: error: {fault}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="rover-testbed", description="MuJoCo physics testbed for planetary-rover SLAM filters.")
    parser.add_argument("--version", action=_VersionAction, nargs=0, help="show the version and MuJoCo's, and exit")
    # not required=True: argparse would report a missing command before an unknown option
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    p = sub.add_parser("simulate", help="simulate a scenario and write a Run (.npz)")
    _add_scenario_args(p)
    p.add_argument("--out", default="run.npz", help="Run file to write (default: run.npz)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("slam", help="run a filter on a Run; print the scores")
    p.add_argument("run", help="a Run file (.npz)")
    p.add_argument("--filter", default="ekf", help="filter name, or several comma-separated (default: ekf)")
    p.add_argument("--out", help="Estimates file to write (.npz)")
    p.add_argument("--report", help="JSON report to write")
    p.add_argument("--label", help="name the one filter's Estimates (and its column and report entry) so: to compare "
                                   "one filter under two settings in figures and view")
    _add_set_arg(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_slam)

    p = sub.add_parser("run", help="simulate, run the filters on that Run, print a summary table")
    _add_scenario_args(p)
    p.add_argument("--filters", default="ekf,submap,bodyfixed", help="comma-separated filter names (default: all three)")
    p.add_argument("--report", help="JSON report to write")
    p.add_argument("--save-run", help="also write the Run (.npz)")
    p.add_argument("--online", action="store_true",
                   help="run the filters beside the simulation, step by step, and with --spawn or --connect stream "
                        "their estimates as they come; the same results as on the saved Run, except a submap "
                        "filter's default size (it counts the frames so far); built-in filters only")
    _add_set_arg(p)
    _add_viewer_args(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("view", help="record a Run and its Estimates for the Rerun viewer",
                       usage="%(prog)s RUN [EST ...] [--rrd FILE.rrd] [--spawn | --connect URL] [--camera-images] "
                             "(at least one of --rrd, --spawn, --connect)")
    _add_run_and_estimates_args(p)
    _add_viewer_args(p)
    p.add_argument("--camera-images", action="store_true", help="render the mast camera's view at each frame (slow; needs EGL)")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("figures", help="PNG figures like the paper's Figs. 5-14", usage="%(prog)s RUN EST [EST ...] [--out DIR]")
    _add_run_and_estimates_args(p)
    p.add_argument("--out", default="figures", help="output folder (default: figures)")
    p.set_defaults(func=cmd_figures)

    p = sub.add_parser("table2", help="the paper's Table 2 over seeds, all three filters, side by side")
    _add_scenario_args(p)
    p.add_argument("--seeds", type=int, default=5, help="number of noise seeds: S..S+N-1, S from --seed or the scenario (default: 5)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default: 1, for fair timings)")
    p.add_argument("--timing-runs", type=int, default=1,
                   help="time each filter as the best of this many interleaved runs (default: 1)")
    p.add_argument("--new-worlds", action="store_true",
                   help="a world per seed (terrain, rocks, landmarks; a heightmap file's ground stays: the wheel slip differs "
                        "too), so that the runs "
                        "are independent, as the Monte Carlo NEES bounds assume (default: the scenario's one world)")
    p.add_argument("--out", default="table2", help="output folder for table2.md and table2.json (default: table2)")
    p.set_defaults(func=cmd_table2)

    p = sub.add_parser("stress", help="the filters over many seeds, rough terrain by default: resumable, in shards "
                                      "for a cluster")
    _add_scenario_args(p, scenario="rough")
    p.add_argument("--seeds", type=int, default=20, help="number of cases: seeds S..S+N-1, S from --seed or the "
                                                         "scenario (default: 20)")
    p.add_argument("--new-worlds", action="store_true",
                   help="a world (terrain, rocks, landmarks; a heightmap file's ground stays) per case, seeded by its seed; "
                        "else the scenario's world")
    p.add_argument("--filters", default="ekf,submap,bodyfixed", help="comma-separated filter names (default: all three)")
    _add_set_arg(p)
    p.add_argument("--jobs", type=int, help="worker processes (default: the cores, at most 4)")
    p.add_argument("--shard", default="0/1", help="K/N: run share K (counted from 0) of N equal shares of the cases, e.g. one per "
                                                  "cluster job, all writing to one --out (default: 0/1, all)")
    p.add_argument("--out", default="stress", help="folder for the cases and the report (default: stress); "
                                                   "a rerun resumes there")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: rewrite the report from the cases in --out (after the shards are done)")
    p.add_argument("--keep-going", action="store_true",
                   help="a filter of yours (FILE.py:Class) that raises in a case fails that case, with its message, "
                        "instead of stopping the run (with --jobs 1, also one that ends its worker process)")
    p.set_defaults(func=cmd_stress)

    p = sub.add_parser("scenarios", help="list the scenario and terrain presets")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("export", help="write a trajectory in TUM format")
    p.add_argument("file", help="a Run (.npz, with --truth) or an Estimates file")
    p.add_argument("--truth", action="store_true", help="export the Run's true trajectory")
    p.add_argument("--format", default="tum", help="output format (tum)")
    p.add_argument("--out", required=True, help="file to write")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("terrain", help="export a terrain preset, or a scenario's ground, as a mesh or height grid")
    p.add_argument("preset", nargs="?", help="terrain preset name (default: the scenario's own ground, its "
                                             "heightmap file's too)")
    p.add_argument("--out", required=True, help="FILE.obj, .ply, .glb or .npy")
    p.add_argument("--scenario", default="paper", help="scenario that places the map (default: paper)")
    p.add_argument("--world-seed", type=int, help="terrain seed (default: the scenario's)")
    p.set_defaults(func=cmd_terrain)
    parser.commands = list(sub.choices)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM (a batch scheduler's time limit, ``kill``), handled as Ctrl-C is."""


def _terminated(signum, frame):
    raise Terminated


_lost_interrupts: list = []  # Ctrl-C / SIGTERM that landed in a __del__, raised when the command returns


def _unraisable(previous):
    """A ``sys.unraisablehook`` for the command line. Python drops an exception raised in a
    ``__del__`` with a traceback on stderr: a Ctrl-C or SIGTERM that lands in one (rerun-sdk's
    streams have one) would be lost, so it is kept and raised once the command returns
    (raising it from here, or signalling it again, would land in this hook again; a long
    command runs to its end first, where a second Ctrl-C stops it at once); and a
    stream whose construction the interrupt cut short fails in its ``__del__`` (it has no
    ``inner``), which says nothing the interrupt's line does not."""

    def hook(unraisable) -> None:
        exc = unraisable.exc_value
        if isinstance(exc, KeyboardInterrupt):
            _lost_interrupts.append(exc)
            return
        cut_short = (isinstance(exc, AttributeError) and exc.name == "inner"
                     and getattr(unraisable.object, "__qualname__", "") == "RecordingStream.__del__"
                     and getattr(unraisable.object, "__module__", "").startswith("rerun"))
        if not cut_short:
            previous(unraisable)

    return hook


def main(argv=None) -> int:
    import os
    import signal

    # rerun-sdk's own log lines (a stream dropped, a slow flush) would break the one line an
    # error gets; it reads this when first imported, which the commands do lazily
    os.environ.setdefault("RUST_LOG", "error")
    try:
        previous = signal.signal(signal.SIGTERM, _terminated)
    except ValueError:  # not the main thread: signals are the host program's business
        return _main(argv)
    previous_hook, sys.unraisablehook = sys.unraisablehook, _unraisable(sys.unraisablehook)
    try:
        return _main(argv)
    finally:
        signal.signal(signal.SIGTERM, previous)
        sys.unraisablehook = previous_hook


def _attach_dash_values(argv: list) -> list:
    """``--shard -1/2`` -> ``--shard=-1/2``: argparse takes a value that starts with a dash
    and is not a plain number (negative numbers, as in ``--seed -1``, it passes on) for an
    option and answers "expected one argument", instead of letting ``--shard``'s own check
    say what K/N must be."""
    out = list(argv)
    for i in range(len(out) - 1):
        if out[i] == "--shard" and re.match(r"-[0-9]", out[i + 1] or ""):
            out[i : i + 2] = [f"--shard={out[i + 1]}", None]
    return [tok for tok in out if tok is not None]


def _resumes(args) -> str:
    """What a stress run that stopped keeps (its cases so far), for its interrupt line."""
    if getattr(args, "command", None) == "stress" and not getattr(args, "report_only", True):
        return "; the cases finished so far are kept: rerun the same command to resume"
    return ""


def _main(argv) -> int:
    """Run a command with its stdout guarded (:func:`.guarded_stdout.run_guarded`): a reader that went away is its business
    (the exit status is the command's own); another failure to write the output is said on
    stderr, after the command, with exit status 2."""
    code, ended, why = run_guarded(_command, argv)
    if ended is not None:  # argparse's --help and --version (0), a usage error (2)
        code = exit_status(ended)
    if why is not None and code == 0:
        return _leave(2, f"error: {why}" + ("" if ended else "; the files asked for were written"))
    if ended is not None:
        raise ended
    return code


def _command(argv) -> int:
    args = None
    try:
        parser = build_parser()
        argv = list(sys.argv[1:] if argv is None else argv)
        args = parser.parse_args(_attach_dash_values(argv))
        args.argv = argv  # as typed: which options were given
        if args.command is None:
            parser.error(f"give a command: {', '.join(parser.commands)}")
        _lost_interrupts.clear()
        args.func(args)
        if _lost_interrupts:
            raise _lost_interrupts[0]
    # each handler leaves from inside its except block: see _leave
    except ViewerStalled as exc:  # rerun's gRPC client would wait for the viewer without end
        return _leave(2, f"error: {exc}", hard=True)
    # bad input; a user's filter that failed (its traceback, then the line); a file the checks
    # up front could not foresee (a full disk, a vanished folder)
    except (InputError, WorkerDied, UserFilterFailed, OSError) as exc:
        return _leave(2, f"error: {failure_line(exc)}")
    except NoResult as exc:
        return _leave(1, f"error: {exc}")
    except MemoryError:
        return _leave(2, "error: out of memory; reduce --duration, --landmarks or the terrain's size")
    except Terminated:
        return _leave(143, "terminated" + _resumes(args))
    except KeyboardInterrupt:
        return _leave(130, "interrupted" + _resumes(args))
    except BaseException as exc:  # a bug of ours or rerun's: its traceback, and no wait for a viewer
        if isinstance(exc, (ImportError, RuntimeError)) and (fault := mujoco_problem()) is not None:
            return _leave(2, f"error: {fault}")  # MuJoCo itself does not import (or refuses MUJOCO_GL): not ours
        if not _viewer_stream_open():
            raise
        import traceback

        traceback.print_exc()
        return _leave(1, "", hard=True)
    return 0


_BAD_MUJOCO_GL = "invalid value for environment variable MUJOCO_GL"  # mujoco's RuntimeError when it is imported


def _bad_mujoco_gl() -> str:
    import os

    return (f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r} is not a value MuJoCo takes (egl or osmesa for "
            "headless rendering, glfw for a window); set one of them or unset it")


def mujoco_problem() -> str | None:
    """One line for a MuJoCo that this process cannot import (not installed, broken, or a
    ``MUJOCO_GL`` it refuses), with the fix; None if it imports. For the scripts, which
    import it before they parse their options."""
    try:
        return _mujoco_import_fault()
    except RuntimeError as exc:
        if str(exc).startswith(_BAD_MUJOCO_GL):
            return _bad_mujoco_gl()
        raise


def _mujoco_import_fault() -> str | None:
    """One line for a MuJoCo that cannot be imported, with the command that repairs it in
    this interpreter; None if it imports."""
    try:
        import mujoco  # noqa: F401  (tried again: a module whose import failed is not kept)
    except ImportError as exc:
        fault = exc
    else:
        return None
    from ..paths import REPO_ROOT

    pip = f"{shlex.quote(sys.executable)} -m pip"
    if isinstance(fault, ModuleNotFoundError) and fault.name == "mujoco":
        release = _pip_mujoco_release()
        if release is None:
            return f"MuJoCo is not installed in this environment; install rover-testbed's dependencies: {pip} install -e {shlex.quote(str(REPO_ROOT))}"
        return (f"MuJoCo {release} is listed by pip but its module is missing; repair this environment with "
                f"{pip} install {_mujoco_reinstall()}")
    why = str(fault).strip().splitlines()[0] if str(fault).strip() else type(fault).__name__
    why = re.split(r"\.?\s+Repair\b", why)[0].rstrip(":.")  # its own fix is the one below
    return f"MuJoCo cannot be imported ({why}); repair this environment with {pip} install {_mujoco_reinstall()}"


def _pip_mujoco_release() -> str | None:
    """The MuJoCo release pip records in this environment, or None."""
    from importlib import metadata

    try:
        return metadata.version("mujoco")
    except metadata.PackageNotFoundError:
        return None


def _mujoco_reinstall() -> str:
    """pip's arguments that reinstall this environment's MuJoCo at its own release (MuJoCo 4
    split its package in three: a MuJoCo 3 upgraded in place lacks mujoco-core); where pip
    records no MuJoCo release, the range rover-testbed asks for."""
    from importlib import metadata

    release = _pip_mujoco_release()
    major = release.split(".")[0] if release else ""
    if not major.isdigit():
        try:
            ours = [r for r in metadata.requires("rover-testbed") or [] if re.match(r"mujoco\b(?!-)", r)]
        except metadata.PackageNotFoundError:  # run from a source tree, not installed
            ours = []
        return f"--force-reinstall {shlex.quote(ours[0] if ours else 'mujoco')}"
    if int(major) >= 4:
        return "--force-reinstall --no-deps " + " ".join(f"{p}=={release}" for p in ("mujoco", "mujoco-core", "mujoco-studio"))
    return f"--force-reinstall mujoco=={release}"


def _leave(code: int, line: str, hard: bool = False) -> int:
    """Say ``line`` (if any) and return ``code``; with a Rerun viewer's stream still open
    (or ``hard``), end the process here with ``os._exit``: rerun-sdk waits for that viewer
    when the stream is freed (as the traceback that holds it goes, at the end of the except
    block) and at exit, without end if the viewer took the connection but not the data."""
    import os

    if line:
        print(f"rover-testbed: {one_line(line)}", file=sys.stderr)
    if hard or _viewer_stream_open():
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError):  # a reader gone (BrokenPipeError): nothing more to say
                stream.flush()
        os._exit(code)
    return code


def _viewer_stream_open() -> bool:
    viewer = sys.modules.get("rover_testbed.viz.viewer")  # not imported: no stream
    return viewer is not None and viewer.viewer_stream_open()
