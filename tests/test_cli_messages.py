"""The command line's messages and progress: argparse errors without a doubled prefix,
files of the wrong kind named as such, scenario errors that name their file, strict filter
lists and counts, the terrain export seeded as the scenario, filter progress bars, and
table2's workers deaf to Ctrl-C."""

import errno
import io
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rover_testbed.cli import main
from rover_testbed.run import load_run

from test_cli import _fails, _scenario_file


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("messages")
    run, est = d / "run.npz", d / "ekf.npz"
    assert main(["simulate", "--duration", "6", "--quiet", "--out", str(run)]) == 0
    assert main(["slam", str(run), "--filter", "ekf", "--quiet", "--out", str(est)]) == 0
    return {"run": run, "est": est}


def test_argparse_errors_say_what_once(capsys):
    assert "unrecognized arguments: --nope" in _fails(capsys, ["--nope"])
    assert "give a command: simulate, slam" in _fails(capsys, [])
    err = _fails(capsys, ["simulate", "--seed", "abc"], None, "--seed")
    assert err.count("rover-testbed") == 1 and err.startswith("rover-testbed: error: simulate: ")


def test_filter_lists_have_no_empty_names(capsys, files, tmp_path):
    run = str(files["run"])
    _fails(capsys, ["slam", run, "--filter", "ekf,,submap"], None, "--filter: an empty filter name in 'ekf,,submap'")
    _fails(capsys, ["slam", run, "--filter", "ekf,"], None, "empty filter name")
    _fails(capsys, ["run", "--duration", "2", "--filters", ""], None, "--filters: an empty filter name")


def test_counts_and_paths_out_of_range(capsys, tmp_path):
    t = str(tmp_path / "t")
    _fails(capsys, ["table2", "--seeds", "10001", "--out", t], None, "--seeds: must be 1 to 10000")
    _fails(capsys, ["table2", "--jobs", "257", "--out", t], None, "--jobs: must be 1 to 256")
    _fails(capsys, ["table2", "--timing-runs", "101", "--out", t], None, "--timing-runs: must be 1 to 100")
    _fails(capsys, ["simulate", "--duration", "2", "--out", ""], None, "--out: the path is empty")
    _fails(capsys, ["terrain", "paper", "--out", " "], None, "--out: the path is empty")
    assert not (tmp_path / "t").exists()


def test_files_of_the_wrong_kind_say_which_kind(capsys, files, tmp_path):
    _fails(capsys, ["slam", str(tmp_path)], None, "is a folder, not a Run file")
    folder = tmp_path / "dir.toml"
    folder.mkdir()
    _fails(capsys, ["simulate", "--scenario", str(folder)], None, "is a folder, not a scenario file")
    out = tmp_path / "t.tum"
    _fails(capsys, ["export", str(files["est"]), "--truth", "--out", str(out)], out,
           "an Estimates file, not a Run; drop --truth")
    _fails(capsys, ["slam", str(files["est"])], None, "an Estimates file, not a Run; give the Run")
    out = tmp_path / "r.npz"
    (tmp_path / "junk.npy").write_bytes(b"junk!")
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "junk.npy"\n')
    err = _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, "not a .npy file")
    assert "pickle" not in err
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}, None]), allow_pickle=True)
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "objects.npy"\n')
    _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, "holds Python objects")


def test_errors_from_building_the_world_name_the_scenario_file(capsys, tmp_path):
    p = _scenario_file(tmp_path, '[terrain]\npreset = "slope"\nparams = { slope_deg = 89 }\n', name="steep.toml")
    out = tmp_path / "r.npz"
    for argv in (["simulate", "--out", str(out)], ["terrain", "slope", "--out", str(tmp_path / "t.npy")],
                 ["table2", "--seeds", "1", "--quiet", "--out", str(tmp_path / "t2")]):
        err = _fails(capsys, argv + ["--scenario", str(p)], out, "slope_deg")
        assert err.startswith(f"rover-testbed: error: {p}: terrain.params.slope_deg"), err


def test_a_filter_period_longer_than_the_run_names_its_setting(capsys, files):
    _fails(capsys, ["slam", str(files["run"]), "--set", "ekf.period=100"], None, "--set ekf: filter setting 'period'")


def test_terrain_export_uses_the_scenarios_world_seed(tmp_path, capsys):
    p = _scenario_file(tmp_path, 'world_seed = 5\n[terrain]\npreset = "rough"\n')
    run, heights = tmp_path / "r.npz", tmp_path / "t.npy"
    assert main(["simulate", "--scenario", str(p), "--duration", "2", "--quiet", "--out", str(run)]) == 0
    assert main(["terrain", "rough", "--scenario", str(p), "--out", str(heights)]) == 0
    simulated = load_run(run).terrain_heights
    np.testing.assert_allclose(np.load(heights), simulated, atol=1e-3)  # the Run keeps float32 heights
    assert main(["terrain", "rough", "--scenario", str(p), "--world-seed", "6", "--out", str(heights)]) == 0
    assert np.abs(np.load(heights) - simulated).max() > 0.1
    assert "note:" not in capsys.readouterr().out  # the scenario's own preset: what simulate drives on
    assert main(["terrain", "craters", "--scenario", str(p), "--out", str(heights)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == (
        "note: this is the 'craters' preset placed as scenario 't' places its terrain; "
        "`simulate` drives on the 'rough' preset (or on this one with --terrain craters)")


def test_terrain_without_a_preset_exports_the_scenarios_own_ground(tmp_path, capsys):
    """A heightmap scenario's ground, as simulate drives on it: the Run's heights."""
    np.save(tmp_path / "h.npy", 0.3 * np.add.outer(np.sin(np.linspace(0, 6, 220)), np.cos(np.linspace(0, 5, 230))))
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "h.npy"\nresolution_m = 0.25\n')
    run, heights = tmp_path / "r.npz", tmp_path / "t.npy"
    assert main(["simulate", "--scenario", str(p), "--duration", "2", "--quiet", "--out", str(run)]) == 0
    assert main(["terrain", "--scenario", str(p), "--out", str(heights)]) == 0
    np.testing.assert_allclose(np.load(heights), load_run(run).terrain_heights, atol=1e-5)
    assert "note:" not in capsys.readouterr().out
    _fails(capsys, ["terrain", "--scenario", str(p), "--out", str(tmp_path / "h.npy")], None,
           "is also the scenario's terrain file")


def test_run_says_it_wrote_the_run(tmp_path, capsys):
    saved = tmp_path / "r.npz"
    assert main(["run", "--duration", "3", "--filters", "ekf", "--quiet", "--save-run", str(saved)]) == 0
    assert f"wrote {saved}" in capsys.readouterr().out and saved.exists()


def test_a_filter_run_moves_its_progress_bar_through_every_event(files, monkeypatch):
    from rover_testbed.slam import runner
    from rover_testbed.slam.events import FrameEvent, filter_events

    bars = []

    class Bar:
        def __init__(self, enabled, total, desc, unit):
            self.enabled, self.total, self.desc, self.n, self.closed = enabled, total, desc, 0, False
            bars.append(self)

        def update(self, k):
            assert k > 0
            self.n += k

        def close(self):
            self.closed = True

    monkeypatch.setattr(runner, "progress_bar", lambda *a: Bar(*a) if a[0] else None)
    run = load_run(files["run"])
    quiet = runner.run_filter(run, "bodyfixed")
    shown = runner.run_filter(run, "bodyfixed", progress=True)
    events = list(filter_events(run, 0.2))
    last_frame = max(i for i, ev in enumerate(events) if isinstance(ev, FrameEvent))
    (bar,) = bars
    assert (bar.total, bar.desc, bar.n, bar.closed) == (len(events), "bodyfixed", last_frame + 1, True)
    np.testing.assert_array_equal(shown.pose, quiet.pose)


def _worker_state(i):
    if i:  # the rest are slow: stopping early must not wait for them
        import time

        time.sleep(30.0)
    return signal.getsignal(signal.SIGINT), os.getpid()


def test_workers_ignore_ctrl_c_and_the_parent_does_not():
    import multiprocessing

    from rover_testbed.pool import in_workers

    before, others = signal.getsignal(signal.SIGINT), set(multiprocessing.active_children())
    results = in_workers(_worker_state, [0, 1, 2], 2)
    handler, pid = next(results)
    assert handler == signal.SIG_IGN
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])  # the parent hears it
    assert pid in {c.pid for c in multiprocessing.active_children()}
    workers = set(multiprocessing.active_children()) - others
    assert len(workers) == 2
    results.close()  # the caller stops early (an error, Ctrl-C): the workers go at once
    # stopped by SIGTERM in their 30 s tasks: workers left to finish them would exit with 0
    assert sorted(w.exitcode for w in workers) == [-signal.SIGTERM] * 2
    assert signal.getsignal(signal.SIGINT) is before  # the parent's own, as it was (ignored in a background job)
    assert set(multiprocessing.active_children()) <= others  # stopped and reaped


def _last_first(folder, i):
    """Work ``i``; the first piece finishes last: it waits until the others have left their
    marks in ``folder`` (30 s at most), so the order does not hang on the clock."""
    import time

    if i == 0:
        deadline = time.monotonic() + 30
        while len(list(folder.iterdir())) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    else:
        (folder / str(i)).touch()
    return i


def test_ordered_work_comes_back_in_the_order_given_and_unordered_as_it_finishes(tmp_path):
    """table2 relies on ordered results (its per-seed rows are in seed order whatever the
    workers' speeds); a stress test's cases take them as they come."""
    import functools

    from rover_testbed.pool import in_workers

    for name, ordered, want_last in (("ordered", True, 3), ("unordered", False, 0)):
        folder = tmp_path / name
        folder.mkdir()
        got = list(in_workers(functools.partial(_last_first, folder), [0, 1, 2, 3], 2, ordered=ordered))
        assert got[-1] == want_last and sorted(got) == [0, 1, 2, 3]
        assert not ordered or got == [0, 1, 2, 3]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_PDEATHSIG) is Linux's")
def test_workers_end_when_their_parent_is_killed(tmp_path):
    """A parent killed by SIGKILL (kill -9, the out-of-memory killer) cannot stop its
    workers: they end by themselves instead of waiting for work for ever."""
    import subprocess
    import time

    pids = tmp_path / "pids"
    code = ("import os, sys, time\n"
            "from rover_testbed.pool import in_workers\n"
            "def work(i):\n"
            f"    open({str(pids)!r}, 'a').write(f'{{os.getpid()}}\\n')\n"
            "    time.sleep(60)\n"
            "if __name__ == '__main__':\n"
            "    for _ in in_workers(work, [0, 1], 2): pass\n")
    parent = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not pids.exists() or len(pids.read_text().split()) < 2):
        time.sleep(0.05)
    workers = [int(p) for p in pids.read_text().split()]
    assert len(workers) == 2
    parent.kill()
    parent.wait()

    def alive(pid):
        try:
            return not open(f"/proc/{pid}/stat").read().split()[2] == "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(alive(p) for p in workers):
        time.sleep(0.05)
    left = [p for p in workers if alive(p)]
    for pid in left:  # not to leave them behind when this fails
        os.kill(pid, signal.SIGKILL)
    assert not left


def _main_with_fake_mujoco(tmp_path, fake, argv, pip_lists: bool = True):
    """``main(argv)`` in a fresh Python, in ``tmp_path``, where ``import mujoco`` fails: no
    MuJoCo module (``fake`` None) or a package whose ``__init__`` runs ``fake``.
    ``pip_lists`` False: pip's metadata has no MuJoCo either (not installed at all)."""
    import subprocess
    import sys

    if fake is None:  # no mujoco module
        code = "import sys; sys.modules['mujoco'] = None"
    else:
        (tmp_path / "mujoco").mkdir()
        (tmp_path / "mujoco" / "__init__.py").write_text(fake + "\n")
        code = f"import sys; sys.path.insert(0, {str(tmp_path)!r})"
    if not pip_lists:
        code += ("; from importlib import metadata; _v = metadata.version"
                 "; metadata.version = lambda d: (_ for _ in ()).throw(metadata.PackageNotFoundError(d))"
                 " if d == 'mujoco' else _v(d)")
    code += f"; from rover_testbed.cli import main; sys.exit(main({argv!r}))"
    return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("fake, pip_lists, said", [
    (None, False, "MuJoCo is not installed in this environment; install rover-testbed's dependencies: "),
    # pip records a release whose files are gone: reinstall that release, not the project
    (None, True, "MuJoCo {release} is listed by pip but its module is missing; repair this environment with "),
    # what MuJoCo 4 says after a MuJoCo 3 was upgraded in place (pip install -U mujoco)
    ("raise ImportError(\"The 'mujoco' package is installed, but its core bindings ('mujoco-core') are missing. "
     "Repair your environment with:\\n  pip install --force-reinstall --no-deps mujoco mujoco-core\")", True,
     "MuJoCo cannot be imported (The 'mujoco' package is installed, but its core bindings ('mujoco-core') are "
     "missing); repair this environment with "),
])
def test_a_mujoco_that_cannot_be_imported_gets_one_line_with_its_repair(tmp_path, fake, pip_lists, said):
    import sys
    from importlib import metadata

    release = metadata.version("mujoco")
    done = _main_with_fake_mujoco(tmp_path, fake, ["simulate", "--quiet", "--out", "r.npz"], pip_lists)
    assert done.returncode == 2 and done.stdout == ""
    said = said.format(release=release)
    assert done.stderr.count("\n") == 1 and done.stderr.startswith(f"rover-testbed: error: {said}"), done.stderr
    assert f"{sys.executable} -m pip install" in done.stderr and not (tmp_path / "r.npz").exists()
    if pip_lists:  # the release installed, not whatever is newest: its physics is the one Runs record
        pinned = f"mujoco-core=={release}" if int(release.split(".")[0]) >= 4 else f"mujoco=={release}"
        assert done.stderr.rstrip().endswith(pinned) or f"{pinned} " in done.stderr, done.stderr


@pytest.mark.parametrize("fake, pip_lists, said, error", [
    (None, True, "which cannot be imported", "is listed by pip but its module is missing"),  # files gone
    ("raise ImportError(\"The 'mujoco' package is installed, but its core bindings ('mujoco-core') are missing.\")",
     True, "which cannot be imported", "cannot be imported (The 'mujoco' package"),
    (None, False, "MuJoCo not installed", "MuJoCo is not installed"),
])
def test_version_says_when_mujoco_does_not_import(tmp_path, fake, pip_lists, said, error):
    """A MuJoCo 3 upgraded in place to 4 is still listed by pip as 4.x: --version, where a
    user looks first, says that it does not import, with the line that repairs it, and
    fails as every command then does (it had printed the release as if it worked). Its two
    lines tell the same story: a release pip lists is never "not installed"."""
    import sys

    done = _main_with_fake_mujoco(tmp_path, fake, ["--version"], pip_lists)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert done.stdout.startswith("rover-testbed ") and said in done.stdout and done.stdout.count("\n") == 1
    assert done.stderr.count("\n") == 1 and done.stderr.startswith("rover-testbed: error: MuJoCo ")
    assert error in done.stderr, done.stderr
    assert f"{sys.executable} -m pip install" in done.stderr


def test_an_import_error_that_is_not_mujocos_keeps_its_traceback(monkeypatch, tmp_path):
    """Only a MuJoCo that does not import gets the one line: a bug of ours (whatever its
    message or its path says) keeps its traceback."""
    from rover_testbed import cli

    def broken(args):  # as a checkout under ~/mujoco/ would word a missing name of ours
        raise ImportError("cannot import name 'no_such_helper' from 'rover_testbed.sim.model' "
                          "(/home/u/mujoco/rover-testbed/rover_testbed/sim/model.py)")

    monkeypatch.setattr(cli, "cmd_simulate", broken)
    with pytest.raises(ImportError, match="no_such_helper"):
        main(["simulate", "--quiet", "--out", str(tmp_path / "r.npz")])


def test_a_run_and_its_report_record_the_mujoco_and_code_that_made_it(files, tmp_path):
    import json

    import mujoco

    import numpy

    from rover_testbed.provenance import code_digest

    extra = load_run(files["run"]).extra
    assert extra["mujoco_version"] == mujoco.__version__ and extra["numpy_version"] == numpy.__version__
    assert extra["code_sha256"] == code_digest()
    assert main(["slam", str(files["run"]), "--quiet", "--report", str(tmp_path / "r.json")]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["mujoco"] == mujoco.__version__


def test_version_names_the_mujoco_release(capsys):
    import mujoco

    from rover_testbed import __version__

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code in (0, None)
    assert capsys.readouterr().out == f"rover-testbed {__version__} (MuJoCo {mujoco.__version__})\n"


def test_a_ctrl_c_that_lands_in_a_del_is_not_lost(monkeypatch, capsys):
    """Python drops an exception raised in ``__del__`` (rerun-sdk's streams have one) with a
    traceback: the command line keeps a Ctrl-C that lands there and ends with its line once
    the command returns; other faults there are passed on as before."""
    import rover_testbed.cli as cli

    class Freed:
        def __init__(self, exc):
            self.exc = exc

        def __del__(self):
            raise self.exc

    passed_on = []
    monkeypatch.setattr(sys, "unraisablehook", passed_on.append)  # main() wraps the hook it finds

    def command(args):
        Freed(ValueError("a real fault"))  # freed at once
        Freed(KeyboardInterrupt())

    monkeypatch.setattr(cli, "cmd_scenarios", command)
    assert main(["scenarios"]) == 130
    assert capsys.readouterr().err == "rover-testbed: interrupted\n"
    assert [type(u.exc_value) for u in passed_on] == [ValueError]
    assert sys.unraisablehook == passed_on.append  # restored
    monkeypatch.setattr(cli, "cmd_scenarios", lambda args: Freed(ValueError("again")))
    assert main(["scenarios"]) == 0  # the interrupt is not kept for the next command


class _FailingStdout(io.StringIO):
    """A stdout whose writes fail with ``error`` after the first ``good`` characters."""

    def __init__(self, error: OSError, good: int = 0):
        super().__init__()
        self.error, self.good = error, good

    def write(self, text):
        if self.tell() + len(text) > self.good:
            raise self.error
        return super().write(text)


@pytest.mark.parametrize("error, code", [(BrokenPipeError(errno.EPIPE, "Broken pipe"), 0),
                                         (OSError(errno.ENOSPC, "No space left on device"), 2)])
def test_output_that_cannot_be_written_does_not_stop_the_files(files, tmp_path, monkeypatch, capsys, error, code):
    """`slam ... | head -1`, or a full device on stdout: every file asked for is still
    written. A reader that went away is its own business (the command's exit status); another
    write failure is one line on stderr and exit 2."""
    outs = [tmp_path / "e.npz", tmp_path / "r.json"]
    monkeypatch.setattr(sys, "stdout", _FailingStdout(error, good=10))
    rc = main(["slam", str(files["run"]), "--quiet", "--out", str(outs[0]), "--report", str(outs[1])])
    err = capsys.readouterr().err.strip()
    assert rc == code and all(p.is_file() and p.stat().st_size > 100 for p in outs)
    if code == 0:
        assert err == ""
    else:
        assert err == ("rover-testbed: error: could not write to standard output (No space left on device); "
                       "the files asked for were written")


@pytest.mark.parametrize("argv", [["--version"], ["slam", "--help"], ["--help"]])
def test_help_and_version_to_a_full_device_are_an_error(monkeypatch, capsys, argv):
    """argparse's own output is guarded too: a full stdout is one line and exit 2 (it had
    ended with exit 0 and nothing said); to a good stdout, --help ends as argparse ends it."""
    monkeypatch.setattr(sys, "stdout", _FailingStdout(OSError(errno.ENOSPC, "No space left on device")))
    assert main(argv) == 2
    assert capsys.readouterr().err.strip() == "rover-testbed: error: could not write to standard output (No space left on device)"
    monkeypatch.setattr(sys, "stdout", io.StringIO())
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code in (0, None) and sys.stdout.getvalue().startswith(("usage:", "rover-testbed "))


def test_a_scripts_help_to_a_full_device_is_an_error(monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    monkeypatch.setattr(sys, "argv", ["scripts/bench_x.py"])
    from bench_common import Parser, run_main

    monkeypatch.setattr(sys, "stdout", _FailingStdout(OSError(errno.ENOSPC, "No space left on device")))
    with pytest.raises(SystemExit) as caught:
        run_main(lambda argv: Parser(description="x").parse_args(argv), ["--help"])
    assert caught.value.code == 2
    assert capsys.readouterr().err == "bench_x.py: error: could not write to standard output (No space left on device)\n"


def test_a_reader_that_leaves_at_once(files, tmp_path):
    """A real pipe closed before the command writes: no traceback and no "Exception
    ignored" at exit, the files written, exit status 0."""
    outs = [tmp_path / "e.npz", tmp_path / "r.json"]
    proc = subprocess.Popen([sys.executable, "-m", "rover_testbed.cli", "slam", str(files["run"]), "--quiet",
                             "--out", str(outs[0]), "--report", str(outs[1])],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # the reader gone
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 0 and err == ""
    assert all(p.is_file() and p.stat().st_size > 100 for p in outs)


def test_a_mujoco_gl_that_mujoco_refuses_is_one_line(tmp_path):
    """MuJoCo's import raises on an unknown MUJOCO_GL: every command says so in one line."""
    out = tmp_path / "r.npz"
    proc = subprocess.run([sys.executable, "-m", "rover_testbed.cli", "simulate", "--duration", "2", "--quiet",
                           "--out", str(out)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "MUJOCO_GL": "bogus"})
    assert proc.returncode == 2 and not out.exists()
    assert proc.stderr.strip() == ("rover-testbed: error: MUJOCO_GL='bogus' is not a value MuJoCo takes (egl or "
                                   "osmesa for headless rendering, glfw for a window); set one of them or unset it")


@pytest.mark.parametrize("script", ["bench_simulate.py", "bench_filters.py", "bench_arithmetic.py",
                                    "bench_join_order.py", "bench_recording.py", "compare_runs.py"])
def test_a_mujoco_gl_that_mujoco_refuses_is_one_line_in_the_scripts_too(script):
    scripts = Path(__file__).resolve().parent.parent / "scripts"
    proc = subprocess.run([sys.executable, str(scripts / script), "--help"], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "MUJOCO_GL": "bogus"})
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip() == (f"{script}: error: MUJOCO_GL='bogus' is not a value MuJoCo takes (egl or "
                                   "osmesa for headless rendering, glfw for a window); set one of them or unset it")


def test_a_command_without_any_stdout_still_runs(tmp_path):
    """File descriptor 1 closed at start (Python then has no sys.stdout): the command does
    its work and says nothing, as print() does then."""
    out = tmp_path / "t.npy"
    proc = subprocess.run([sys.executable, "-m", "rover_testbed.cli", "terrain", "flat", "--out", str(out)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=120,
                          preexec_fn=lambda: os.close(1))
    assert proc.returncode == 0 and proc.stderr == "" and out.is_file()
