"""More bad input on the command line: output paths, numbers out of range, terrain
parameters, files of the wrong kind or from another Run. Each gives one line, exit 2, and
leaves any existing output as it was."""

import json
import warnings

import numpy as np
import pytest

from rover_testbed import terrain
from rover_testbed.cli import main
from rover_testbed.config import validate
from rover_testbed.errors import InputError
from rover_testbed.npzfile import write_npz
from rover_testbed.run import load_run

from conftest import scenario
from test_cli import _fails, _scenario_file


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A 6 s Run (seed 0), its EKF Estimates, and a Run of another seed."""
    d = tmp_path_factory.mktemp("bad")
    run, est, other = d / "run.npz", d / "ekf.npz", d / "other.npz"
    assert main(["simulate", "--duration", "6", "--quiet", "--out", str(run)]) == 0
    assert main(["slam", str(run), "--filter", "ekf", "--out", str(est)]) == 0
    assert main(["simulate", "--duration", "6", "--seed", "1", "--quiet", "--out", str(other)]) == 0
    world = d / "world.npz"
    assert main(["simulate", "--duration", "6", "--world-seed", "1", "--quiet", "--out", str(world)]) == 0
    return {"run": run, "est": est, "other": other, "world": world}


def test_a_bad_filter_setting_fails_before_the_run_is_simulated_or_saved(capsys, tmp_path):
    saved = tmp_path / "keep.npz"
    for setting, match in [("ekf.speed_sd=-1", "speed_sd"), ("ekf.speed_sd=1e200", "speed_sd"),
                           ("ekf.period=1e-300", "period"), ("submap.submap_size=0", "submap_size"),
                           ("ekf.bogus=1", "bogus")]:
        _fails(capsys, ["run", "--duration", "2", "--quiet", "--save-run", str(saved), "--set", setting], saved, match)


def test_output_paths_that_cannot_be_written(capsys, files, tmp_path):
    a_file = tmp_path / "file.npz"
    a_file.write_bytes(b"GOOD")
    a_dir = tmp_path / "dir.npz"
    a_dir.mkdir()
    run = str(files["run"])
    _fails(capsys, ["simulate", "--duration", "2", "--out", str(a_file / "x.npz")], a_file, "is a file")
    _fails(capsys, ["simulate", "--duration", "2", "--out", "/proc/x.npz"], None, "cannot write")
    _fails(capsys, ["slam", run, "--out", str(a_dir)], a_file, "is a folder")
    _fails(capsys, ["slam", run, "--out", str(tmp_path / "e.txt")], a_file, ".npz")
    _fails(capsys, ["run", "--duration", "2", "--save-run", str(tmp_path / "r.txt")], None, ".npz")
    _fails(capsys, ["figures", run, str(files["est"]), "--out", str(a_file)], a_file, "is a file")
    _fails(capsys, ["figures", run, "--out", str(tmp_path / "f")], None, "at least one Estimates file")
    _fails(capsys, ["table2", "--seeds", "1", "--duration", "2", "--out", str(a_file)], a_file, "is a file")
    _fails(capsys, ["export", run, "--truth", "--out", str(a_dir)], a_file, "must end in .txt or .tum")
    (tmp_path / "folder.tum").mkdir()
    _fails(capsys, ["export", run, "--truth", "--out", str(tmp_path / "folder.tum")], a_file, "is a folder")
    _fails(capsys, ["slam", run, "--filter", "ekf", "--report", str(tmp_path / "other_run.npz")], None,
           "must end in .json")
    _fails(capsys, ["terrain", "flat", "--out", "/proc/t.npy"], None, "cannot write")
    _fails(capsys, ["view", run, "--rrd", str(a_file / "v.rrd")], a_file, "is a file")


def test_an_error_while_writing_is_one_line(capsys, tmp_path, monkeypatch):
    from rover_testbed import run as run_module

    def disk_full(self, path):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(run_module.Run, "save", disk_full)
    err = _fails(capsys, ["simulate", "--duration", "2", "--quiet", "--out", str(tmp_path / "r.npz")], None, "space")
    assert "r.npz" in err


def test_out_of_memory_is_one_line(capsys, tmp_path, monkeypatch):
    import rover_testbed.sim.simulate as sim

    def too_big(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(sim, "simulate", too_big)
    _fails(capsys, ["simulate", "--duration", "2", "--quiet", "--out", str(tmp_path / "r.npz")], None, "out of memory")


def _simulate_fails(capsys, tmp_path, body, match):
    """``simulate`` of a scenario file with ``body`` fails with ``match`` and writes nothing."""
    out = tmp_path / "r.npz"
    return _fails(capsys, ["simulate", "--quiet", "--scenario", str(_scenario_file(tmp_path, body)), "--out", str(out)],
                  out, match)


@pytest.mark.parametrize("argv, match", [
    (["--seed", "-1"], "error: --seed: must be within 0 to 2^63 - 1, got -1"),
    (["--world-seed", "-1"], "error: --world-seed: must be"),
    (["--duration", "0.01"], "error: --duration: must be within 1 to 86400 s"),
    (["--duration", "inf"], "error: --duration: "),
    (["--duration", "1e9"], "error: --duration: "),
    (["--landmarks", "99999999999999"], "error: --landmarks: must be within 0 to 100000"),
    # the simulation steps whole 50 ms ticks: a duration between two is refused, not rounded unsaid
    (["--duration", "1.13"], "error: --duration: 1.13 s is not a whole number of IMU ticks (0.05 s at 20 Hz); "
                             "use 1.1 or 1.15"),
    (["--duration", "999.9999"], "error: --duration: 999.9999 s is not a whole number of IMU ticks (0.05 s at "
                                 "20 Hz); use 999.95 or 1000"),  # long: the tolerance is in ticks, not relative
])
def test_numbers_out_of_range(capsys, tmp_path, argv, match):
    """Named by the option typed, not the scenario field it sets."""
    out = tmp_path / "r.npz"
    _fails(capsys, ["simulate", "--quiet", "--out", str(out)] + argv, out, match)


def test_a_duration_of_whole_ticks_is_taken_as_given(capsys, tmp_path):
    """At the scenario's IMU rate: 1.37 s is 137 ticks at 100 Hz, not a whole number at
    20 Hz; 1.15 s is 23 at 20 Hz, and the summary says the duration simulated."""
    s = scenario(duration_s=1.37)
    with pytest.raises(InputError, match="use 1.35 or 1.4"):
        validate(s)
    s.imu.rate_hz = s.encoders.rate_hz = 100.0
    s.camera.rate_hz = 1.0
    validate(s)  # no error
    out = tmp_path / "r.npz"
    assert main(["simulate", "--duration", "1.15", "--quiet", "--out", str(out)]) == 0
    assert capsys.readouterr().out.startswith("simulated 1.15 s, ")
    assert load_run(out).imu_t[-1] == pytest.approx(1.15)
    bad = tmp_path / "d.toml"
    bad.write_text("duration_s = 2.01\n")
    _fails(capsys, ["simulate", "--scenario", str(bad), "--out", str(out)], out,
           "d.toml: duration_s: 2.01 s is not a whole number of IMU ticks (0.05 s at 20 Hz); use 2 or 2.05")


@pytest.mark.parametrize("body, match", [
    ('[terrain.params]\namplitude_m = "big"\n', "amplitude_m"),
    ("[terrain.params]\nmin_wavelength_m = 0\n", "min_wavelength_m"),
    ("[terrain.params]\nbeta = nan\n", "beta"),
    ('[terrain.params]\nsize_m = "x"\n', "size_m"),
    ("[terrain.params]\nsize_m = [120.0]\n", "size_m"),
    ("[terrain.params]\nresolution_m = 0.011\n", "cells"),
    ('[terrain]\npreset = "rough"\n[terrain.params]\nrock_radius_m = 0.3\n', "rock_radius_m"),
    ('[terrain]\npreset = "craters"\n[terrain.params]\nradius_m = [0.0, 7.0]\n', "radius_m"),
    ('[terrain]\npreset = "slope"\n[terrain.params]\nslope_deg = 90.0\n', "slope_deg"),
    ('[terrain]\nheightmap = "h.png"\nsize_m = ["a", "b"]\nheight_range_m = [0.0, 1.0]\n', "terrain.size_m"),
    ("[path]\nheading_deg = 1e308\n", "heading_deg"),
    ("gravity_m_s2 = 1e30\n", "gravity_m_s2"),
    ("seed = -1\n", "seed"),
    ("[imu]\ngyro_noise_deg_s = 1e300\n", "gyro_noise_deg_s"),
    ("[mast_sensor]\nnoise_deg = 1e300\n", "mast_sensor.noise_deg"),
    ("[camera]\nrange_noise_m = 1e155\n", "range_noise_m"),
    ("[mast_sensor]\nnoise_deg = 400.0\n", "mast_sensor.noise_deg: 400.0 deg is no angle's SD; use <= 180"),
    ("[camera]\nelevation_noise_deg = 181.0\n", "camera.elevation_noise_deg: 181.0 deg"),
    ("[imu]\ngyro_bias_deg_s = [1e300, 0.0, 0.0]\n", "gyro_bias_deg_s"),
    ("[imu]\nrate_hz = 0.5\n[encoders]\nrate_hz = 0.5\n[camera]\nrate_hz = 0.5\n", "imu.rate_hz: must be within"),
    ("[imu]\nrate_hz = 1e-300\n", "imu.rate_hz: must be within"),
    ("[path]\nradius_m = 1e-300\n", "radius_m"),
    ("[path]\nstart_m = [1e13, 1e13]\n", "start_m"),
    ('[terrain]\nheightmap = "flat.npy"\nresolution_m = 1e300\n', "resolution_m"),
    ('[terrain]\nheightmap = "h.png"\nsize_m = [0.0, 0.0]\nheight_range_m = [0.0, 1.0]\n', "positive"),
    ('[terrain]\nheightmap = "h.png"\nsize_m = [9.0, 9.0]\nheight_range_m = [1.0, 0.0]\n', "lo <= hi"),
    # keys the chosen terrain would ignore
    ("[terrain]\nsize_m = [300.0, 300.0]\n", "terrain.size_m: applies to a .png heightmap only and has no effect "
                                            "on a preset; remove it (a preset's own is terrain.params.size_m)"),
    ("[terrain]\nresolution_m = 1.0\n", "(a preset's own is terrain.params.resolution_m)"),
    ("[terrain]\nheight_range_m = [0.0, 50.0]\n", "height_range_m: applies to a .png heightmap only"),
    ('[terrain]\nheightmap = "flat.npy"\nsize_m = [9.0, 9.0]\n', "no effect on a .npy heightmap; remove it"),
    ('[terrain]\nheightmap = "h.png"\nsize_m = [9.0, 9.0]\nheight_range_m = [0.0, 1.0]\nresolution_m = 0.5\n',
     "resolution_m: applies to a .npy heightmap only"),
    ("[camera]\nrange_max_m = 5000.0\n", "camera.range_max_m"),
    # just past a limit, and a boolean where a number goes (TOML's true is not 1)
    ("[path]\nheading_deg = 361.0\n", "path.heading_deg: must be within [-360, 360], got 361.0"),
    ("[camera]\nfov_deg = [90.0, 180.0]\n", "camera.fov_deg: [90.0, 180.0] must be within (0, 360) x (0, 180)"),
    ("[encoders]\nrate_hz = 10.0\n", "encoders.rate_hz: must equal imu.rate_hz (20.0)"),
    ("gravity_m_s2 = true\n", "gravity_m_s2: expected a number, got True"),
    ("[imu]\nrate_hz = false\n", "imu.rate_hz: expected a number, got False"),
])
def test_scenario_values_out_of_range(capsys, tmp_path, body, match):
    _simulate_fails(capsys, tmp_path, body, match)


def test_every_generator_parameter_has_a_range():
    for name in terrain.GENERATORS:
        for param in terrain._parameters(name):
            assert param in terrain.PARAM_RANGES, (name, param)


@pytest.mark.parametrize("text, match", [
    ("generator = \n", "TOML"),
    ('size_m = [50.0, 50.0]\nresolution_m = 0.5\n', "generator"),
    ('generator = "perlin"\nsize_m = [50.0, 50.0]\nresolution_m = 0.5\n', "perlin"),
    ('generator = "flat"\nresolution_m = 0.5\n', "size_m"),
    ('generator = "flat"\nsize_m = [50.0, 50.0]\nresolution_m = 0.5\nbumps = 3\n', "bumps"),
])
def test_a_broken_terrain_preset_file(capsys, tmp_path, monkeypatch, text, match):
    preset = tmp_path / "broken.toml"
    preset.write_text(text)
    monkeypatch.setattr(terrain, "terrain_presets", lambda: {"broken": preset})
    with pytest.raises(InputError, match=match):
        terrain.load_preset_spec("broken")
    _fails(capsys, ["scenarios"], None, match)


def test_files_of_the_wrong_kind(capsys, files, tmp_path):
    npy = tmp_path / "h.npy"
    np.save(npy, np.zeros((3, 3)))
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    for path in (npy, txt):
        _fails(capsys, ["slam", str(path)], None, "not an .npz archive")
        _fails(capsys, ["figures", str(files["run"]), str(path), "--out", str(tmp_path / "f")], None, "not an .npz")


def test_estimates_of_another_run_are_refused_before_any_figure(capsys, files, tmp_path):
    out = tmp_path / "figs"
    _fails(capsys, ["figures", str(files["other"]), str(files["est"]), "--out", str(out)], None, "seed 0")
    assert not out.exists() or not list(out.iterdir())
    err = _fails(capsys, ["view", str(files["other"]), str(files["est"]), "--rrd", str(tmp_path / "v.rrd")], None,
                 "seed 0")
    assert f"{files['est']} (Estimates of 'ekf'): made from a Run with seed 0" in err  # which of the files
    assert not (tmp_path / "v.rrd").exists()
    _fails(capsys, ["figures", str(files["world"]), str(files["est"]), "--out", str(out)], None, "world seed 0")


def _rewrite_run(src, dst, **changes):
    """Write a copy of Run ``src`` with fields replaced, bypassing the Run's own checks."""
    run = load_run(src)
    meta = run.meta()
    meta.update(changes.pop("meta", {}))
    arrays = dict(run.arrays(), **changes)
    write_npz(dst, meta, arrays)
    return dst


def test_crafted_runs_are_refused(capsys, files, tmp_path):
    run = load_run(files["run"])
    cases = [
        ({"cam_landmark": run.cam_landmark + len(run.landmarks)}, "cam_landmark"),
        ({"cam_landmark": run.cam_landmark - 10_000}, "cam_landmark"),
        ({"imu_t": run.imu_t[::-1].copy()}, "imu_t"),
        ({"terrain_heights": np.full_like(run.terrain_heights, np.inf)}, "terrain_heights"),
        # one NaN: the height bound cannot see it (NaN > 10000 is false), the finiteness check must
        ({"terrain_heights": np.where(np.arange(run.terrain_heights.size).reshape(run.terrain_heights.shape) == 7,
                                      np.nan, run.terrain_heights)}, "field 'terrain_heights' holds non-finite values"),
        ({"meta": {"seed": "x"}}, "malformed"),
        ({"meta": {"seed": 1.5}}, "seed and world_seed must be integers"),
        ({"meta": {"world_seed": True}}, "seed and world_seed must be integers"),
        ({"meta": {"seed": 2**70}}, "seed and world_seed must be integers"),
        ({"meta": {"format_version": "1"}}, "Run format version '1', this rover-testbed reads version 1"),
        ({"meta": {"format_version": True}}, "format version True"),
        ({"meta": {"geometry": dict(run.meta()["geometry"], mast_offset=None)}}, "malformed"),
        ({"truth_t": run.truth_t + 1000}, "'imu_t' spans 0.05 to 6 s, outside the truth's 1000 to 1006 s"),
        ({"truth_t": run.truth_t - 1000}, "'truth_t' spans -1000 to -994 s, not within 0 to 86460 s"),
        ({"imu_t": np.r_[run.imu_t[:-1], 1e300], "enc_t": np.r_[run.enc_t[:-1], 1e300]}, "'imu_t' spans"),
        ({"mast_t": run.mast_t[::-1].copy()}, "'mast_t' does not increase"),
        ({"terrain_heights": np.zeros((2, 1))}, "field 'terrain_heights' has shape (2, 1), expected a 2-D grid"),
        ({"terrain_heights": np.full_like(run.terrain_heights, 1e20)}, "heights beyond +-10000 m"),
        ({"terrain_heights": np.zeros((3, 2_000_100))}, "'terrain_heights' holds 3 x 2000100 heights, more than"),
        ({"meta": {"noise": dict(run.meta()["noise"], gyro=1e200)}}, "noise levels must be within 0 to 1000"),
        ({"meta": {"noise": dict(run.meta()["noise"], range=-1.0)}}, "noise levels must be within 0 to 1000"),
        ({"meta": {"geometry": dict(run.meta()["geometry"], wheel_radius=-0.2)}}, "the rover's sizes must be within"),
        ({"meta": {"geometry": dict(run.meta()["geometry"], mast_offset=[0, 0, 1e5])}}, "the rover's sizes must be"),
        # at the edges: an id one past the last, a time repeated, a quaternion 1e-4 off unit
        ({"cam_landmark": np.r_[run.cam_landmark[:-1], len(run.landmarks)]}, "'cam_landmark' refers to landmarks"),
        ({"cam_frame": np.r_[run.cam_frame[:-1], len(run.cam_t)]}, "'cam_frame' refers to camera frames"),
        ({"imu_t": np.r_[run.imu_t[:5], run.imu_t[4:-1]]}, "'imu_t' does not increase"),
        ({"truth_quat": run.truth_quat * (1.0 + 1e-4)}, "'truth_quat' row 0 has norm 1.0001, not 1"),
    ]
    for i, (changes, match) in enumerate(cases):
        bad = _rewrite_run(files["run"], tmp_path / f"bad{i}.npz", **changes)
        _fails(capsys, ["slam", str(bad)], None, match)


def test_a_loop_of_links_or_a_pipe_is_one_line(capsys, files, tmp_path):
    """A loop of symbolic links as an input says so (Path.resolve raises on one); as an
    output it is written over, as any link is; a pipe is not a scenario file."""
    import os

    (tmp_path / "a.npz").symlink_to(tmp_path / "b.npz")
    (tmp_path / "b.npz").symlink_to(tmp_path / "a.npz")
    loop = "a symbolic link that leads to no file (broken, or a loop of links)"
    _fails(capsys, ["slam", str(tmp_path / "a.npz")], None, f"a.npz: {loop}, not a Run file")
    _fails(capsys, ["view", str(files["run"]), str(tmp_path / "a.npz"), "--rrd", str(tmp_path / "v.rrd")], None,
           f"a.npz: {loop}, not an Estimates file")
    (tmp_path / "s.toml").symlink_to(tmp_path / "t.toml")
    (tmp_path / "t.toml").symlink_to(tmp_path / "s.toml")
    _fails(capsys, ["simulate", "--scenario", str(tmp_path / "s.toml")], None, f"s.toml' is {loop}")
    scenario = tmp_path / "hm.toml"
    scenario.write_text(f'[terrain]\nheightmap = "{tmp_path / "a.npz"}"\n')
    _fails(capsys, ["simulate", "--scenario", str(scenario)], None, f"a.npz': {loop}")
    os.mkfifo(tmp_path / "p.toml")
    _fails(capsys, ["simulate", "--scenario", str(tmp_path / "p.toml")], None, "not a regular file (a pipe")
    (tmp_path / "l1.py").symlink_to(tmp_path / "l2.py")
    (tmp_path / "l2.py").symlink_to(tmp_path / "l1.py")
    _fails(capsys, ["slam", str(files["run"]), "--filter", f"{tmp_path / 'l1.py'}:X"], None, f"l1.py is {loop}")
    (tmp_path / "d1").symlink_to(tmp_path / "d2")
    (tmp_path / "d2").symlink_to(tmp_path / "d1")
    _fails(capsys, ["stress", "--seeds", "1", "--out", str(tmp_path / "d1")], None,
           "d1' is a symbolic link that leads nowhere (broken, or a loop of links); give a folder path")
    (tmp_path / "r.json").symlink_to(tmp_path / "q.json")
    (tmp_path / "q.json").symlink_to(tmp_path / "r.json")
    assert main(["slam", str(files["run"]), "--report", str(tmp_path / "r.json"), "--quiet"]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["filters"]["ekf"]["steps"] > 0


def test_an_array_header_claiming_terabytes_is_a_corrupt_file(capsys, tmp_path):
    """Not "out of memory; reduce --duration": the file claims what it does not hold."""
    import io
    import zipfile

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
    meta = io.BytesIO()
    np.save(meta, np.array(json.dumps({"kind": "estimates"})))
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(bomb, "w") as z:
        z.writestr("meta.npy", meta.getvalue())
        z.writestr("t.npy", header.getvalue() + bytes(64))
    for argv in (["export", str(bomb), "--out", str(tmp_path / "x.tum")], ["slam", str(bomb)]):
        _fails(capsys, argv, None, "bomb.npz: an array in it claims more memory than this machine has: a corrupt")


def test_a_setting_given_twice_with_two_values_is_refused(capsys, files):
    _fails(capsys, ["slam", str(files["run"]), "--set", "ekf.period=0.001", "--set", "ekf.period=0.2"], None,
           "--set ekf.period: given twice, as 0.001 and 0.2; give it once")
    _fails(capsys, ["slam", str(files["run"]), "--filter", "submap", "--set", "submap.submap_size=true", "--set",
                    "submap.submap_size=1"], None, "--set submap.submap_size: given twice, as True and 1")  # True == 1


def test_a_file_path_that_ends_in_a_slash_is_refused(capsys, files, tmp_path):
    """Path("t.tum/") is t.tum: the file would be written while the slash said a folder."""
    for argv in (["export", str(files["run"]), "--truth", "--out", f"{tmp_path / 't.tum'}/"],
                 ["simulate", "--duration", "1", "--out", f"{tmp_path / 'q.npz'}/"]):
        _fails(capsys, argv, None, "ends in a slash, which names a folder; give a file path")
    assert list(tmp_path.iterdir()) == []


def test_inputs_nested_too_deeply_are_one_line(capsys, files, tmp_path):
    """Thousands of nested brackets overflow Python's parsers (a RecursionError): a
    scenario file, a Run's meta entry, a --set value and a stress test's case file."""
    deep = "[" * 5000 + "]" * 5000
    scenario = tmp_path / "deep.toml"
    scenario.write_text(f"name = {deep}\n")
    _fails(capsys, ["simulate", "--scenario", str(scenario), "--out", str(tmp_path / "r.npz")], tmp_path / "r.npz",
           "deep.toml: not a scenario (its values are nested too deeply to read)")
    run = load_run(files["run"])
    bad = tmp_path / "deep.npz"
    write_npz(bad, {}, run.arrays())
    with np.load(bad) as z:
        arrays = dict(z)
    arrays["meta"] = np.array(deep)
    np.savez(bad, **arrays)
    _fails(capsys, ["slam", str(bad)], None, "the 'meta' entry is not valid JSON")
    _fails(capsys, ["slam", str(files["run"]), "--set", f"ekf.speed_sd={deep}"], None,
           "--set ekf.speed_sd=...: the value is nested too deeply")
    for depth in (40, 600):  # one that JSON reads but a copy of the settings would overflow on
        _fails(capsys, ["slam", str(files["run"]), "--set", f"ekf.speed_sd={'[' * depth + ']' * depth}"], None,
               "--set ekf.speed_sd=...: the value is nested too deeply")
    scenario.write_text(f"[terrain]\npreset = \"rough\"\n[terrain.params]\nrock_radius_m = {'[' * 400 + ']' * 400}\n")
    for argv in (["simulate", "--scenario", str(scenario), "--out", str(tmp_path / "r.npz")],
                 ["terrain", "paper", "--scenario", str(scenario), "--out", str(tmp_path / "t.npy")]):
        err = _fails(capsys, argv, None, "terrain.params.rock_radius_m: expected [smallest, largest]")
        assert len(err) < 300
    folder = tmp_path / "st"
    assert main(["stress", "--seeds", "1", "--duration", "3", "--filters", "ekf", "--out", str(folder), "--quiet"]) == 0
    (folder / "cases" / "seed_0.json").write_text(deep)
    capsys.readouterr()
    rc = main(["stress", "--report-only", "--out", str(folder)])
    assert rc == 2 and "Traceback" not in capsys.readouterr().err


def test_table2_starts_at_the_given_seed(tmp_path, capsys):
    out = tmp_path / "t2"
    assert main(["table2", "--seeds", "1", "--seed", "3", "--duration", "4", "--quiet", "--out", str(out)]) == 0
    assert json.loads((out / "table2.json").read_text())["seeds"] == [3]


def test_the_rover_leaving_the_ground_stops_the_simulation():
    from rover_testbed.sim.simulate import _check_on_ground

    hm = terrain.Heightmap(np.zeros((11, 11)), (0.0, 0.0), 1.0)
    _check_on_ground(hm, np.array([5.0, 5.0, 0.4]), 1.0)  # on the ground: fine
    with pytest.raises(InputError, match="from the ground"):
        _check_on_ground(hm, np.array([5.0, 5.0, -2.5e25]), 1.0)
    with pytest.raises(InputError, match="left the terrain .* off its planned path.*terrain's slopes"):
        _check_on_ground(hm, np.array([50.0, 5.0, 0.4]), 1.0)


def test_slam_names_its_own_option(capsys, files):
    _fails(capsys, ["slam", str(files["run"]), "--filter", ""], None, "--filter:")


def test_a_valid_minimum_duration_runs(tmp_path):
    out = tmp_path / "r.npz"
    assert main(["run", "--duration", "1", "--quiet", "--save-run", str(out)]) == 0
    assert load_run(out).duration == pytest.approx(1.0)



def test_heights_that_cannot_be_metres(capsys, tmp_path):
    h = np.zeros((481, 481))
    h[0, 0] = 1e300
    np.save(tmp_path / "hm.npy", h)
    out = tmp_path / "r.npz"
    scenario = _scenario_file(tmp_path, '[terrain]\nheightmap = "hm.npy"\n')
    _fails(capsys, ["simulate", "--quiet", "--scenario", str(scenario), "--out", str(out)], out, "hm.npy")


def test_the_ground_check_does_not_wait_for_the_camera(capsys, tmp_path):
    body = '[terrain]\npreset = "slope"\n[terrain.params]\nslope_deg = 60.0\n[camera]\nrate_hz = 0.05\n'
    out = tmp_path / "r.npz"
    p = tmp_path / "steep.toml"
    p.write_text('name = "steep"\nduration_s = 19.0\n' + body)
    _fails(capsys, ["simulate", "--quiet", "--scenario", str(p), "--out", str(out)], out, "the rover")


def test_no_noise_runs_every_filter(tmp_path):
    rep = tmp_path / "r.json"
    assert main(["run", "--no-noise", "--duration", "20", "--quiet", "--report", str(rep)]) == 0
    filters = json.loads(rep.read_text())["filters"]
    for name, fields in filters.items():
        assert not fields["diverged"], name
        assert max(fields["position_error_max_m"]) < 0.05, name


def test_an_output_may_not_overwrite_an_input(capsys, files, tmp_path):
    run = tmp_path / "run.npz"
    run.write_bytes(files["run"].read_bytes())
    before = run.read_bytes()
    _fails(capsys, ["slam", str(run), "--out", str(run)], None, "is also the Run")
    _fails(capsys, ["slam", str(run), "--report", str(run)], None, "must end in .json")  # a report is JSON
    _fails(capsys, ["export", str(run), "--truth", "--out", str(run)], None, "must end in .txt or .tum")
    est = tmp_path / "est.tum"
    est.write_text("not estimates")
    _fails(capsys, ["export", str(est), "--out", str(est)], None, "is also the input")
    assert run.read_bytes() == before
    _fails(capsys, ["run", "--duration", "2", "--save-run", str(tmp_path / "x.npz"), "--report",
                    str(tmp_path / "x.npz")], None, "must end in .json")  # outputs of different kinds


def test_a_terrain_export_may_not_overwrite_the_scenarios_heightmap(capsys, tmp_path):
    hm = tmp_path / "mine.npy"
    np.save(hm, np.zeros((9, 9)))
    before = hm.read_bytes()
    scen = _scenario_file(tmp_path, '[terrain]\nheightmap = "mine.npy"\n')
    _fails(capsys, ["terrain", "paper", "--scenario", str(scen), "--out", str(hm)], None,
           "is also the scenario's terrain file")
    assert hm.read_bytes() == before


def test_estimates_of_another_scenario_with_the_same_seeds(capsys, files, tmp_path):
    flat = tmp_path / "flat.npz"
    assert main(["simulate", "--scenario", "flat", "--duration", "6", "--quiet", "--out", str(flat)]) == 0
    _fails(capsys, ["figures", str(flat), str(files["est"]), "--out", str(tmp_path / "f")], None, "another Run")


def test_a_scenario_name_with_a_newline_survives_the_report(tmp_path):
    p = tmp_path / "n.toml"
    p.write_text('name = "two\\nlines"\ndescription = "bell \\u0007"\nduration_s = 4.0\n')
    rep = tmp_path / "n.json"
    assert main(["run", "--scenario", str(p), "--quiet", "--filters", "ekf", "--report", str(rep)]) == 0
    assert json.loads(rep.read_text())["scenario"] == "two\nlines"


def test_terrain_and_table2_check_their_seeds(capsys, tmp_path):
    out = tmp_path / "t.npy"  # named by the option typed, as simulate names it
    assert _fails(capsys, ["terrain", "flat", "--out", str(out), "--world-seed", "-1"], out) == \
        "rover-testbed: error: --world-seed: must be within 0 to 2^63 - 1, got -1"
    _fails(capsys, ["table2", "--seeds", "2", "--seed", str(2**63 - 1), "--out", str(tmp_path / "t")], None, "2^63")


def test_a_filter_period_longer_than_the_run(capsys, files):
    _fails(capsys, ["slam", str(files["run"]), "--set", "ekf.period=5000"], None, "period")


def test_a_covariance_too_big_for_the_machine_is_refused_up_front(files, monkeypatch):
    import os

    from rover_testbed.slam import run_filter

    real = os.sysconf
    monkeypatch.setattr(os, "sysconf", lambda name: 10 if name == "SC_PHYS_PAGES" else real(name))
    with pytest.raises(InputError, match="GiB"):
        run_filter(load_run(files["run"]), "bodyfixed")


def test_a_failing_final_read_out_marks_the_filter_diverged(files, monkeypatch):
    from rover_testbed.slam import run_filter
    from rover_testbed.slam.ekf_core import FilterDiverged
    from rover_testbed.slam.joining_filter import JoiningFilter

    def fail(self):
        raise FilterDiverged("join produced non-finite values")

    monkeypatch.setattr(JoiningFilter, "landmark_estimates", fail)
    est = run_filter(load_run(files["run"]), "submap")
    assert est.diverged and "final landmark read-out" in est.message and len(est.landmark_ids) == 0


def test_run_checks_the_period_against_the_duration_before_simulating(capsys, tmp_path):
    keep = tmp_path / "keep.npz"
    _fails(capsys, ["run", "--duration", "5", "--quiet", "--filters", "ekf", "--set", "ekf.period=100",
                    "--save-run", str(keep)], keep, "period")


@pytest.mark.parametrize("change, match", [
    (lambda s: setattr(s.imu, "rate_hz", 0), "imu.rate_hz"),
    (lambda s: setattr(s, "duration_s", -5.0), "duration_s"),
    (lambda s: setattr(s, "seed", -1), "seed"),
    (lambda s: setattr(s.path, "kind", "oval"), "path.kind"),
    (lambda s: setattr(s.mast, "tilt_deg", 80.0), "tilt_deg"),
    (lambda s: setattr(s.camera, "range_noise_m", -1.0), "range_noise_m"),
])
def test_simulate_validates_its_scenario(change, match):
    from rover_testbed.config import load_scenario
    from rover_testbed.sim.simulate import simulate

    s = load_scenario("paper")
    s.duration_s = 3.0
    change(s)
    with pytest.raises(InputError, match=match):
        simulate(s)


def test_without_noise_is_a_copy():
    from rover_testbed.config import load_scenario

    s = load_scenario("paper")
    quiet = s.without_noise()
    quiet.terrain.preset, quiet.landmarks.count = "flat", 3
    assert (s.terrain.preset, s.landmarks.count) == ("paper", 200)


def test_without_noise_zeroes_every_noise_and_bias_and_nothing_else():
    """Every setting named for a noise or a bias, whatever table it is in (one added later
    too), is 0 after without_noise(); the rest is as it was."""
    import dataclasses

    from rover_testbed.config import load_scenario

    s = load_scenario("paper")
    s.imu.gyro_bias_deg_s, s.imu.accel_bias_m_s2, s.encoders.noise_deg = [0.1, -0.2, 0.3], [0.01, 0.0, -0.02], 0.5
    s.camera.range_noise_ref_m = 10.0  # the distance a stereo noise is given at: not a noise level
    quiet, zeroed = s.without_noise(), []
    for table in dataclasses.fields(s):
        if not dataclasses.is_dataclass(getattr(s, table.name)):
            continue
        for f in dataclasses.fields(getattr(s, table.name)):
            before, after = getattr(getattr(s, table.name), f.name), getattr(getattr(quiet, table.name), f.name)
            if ("noise" in f.name or "bias" in f.name) and f.name != "range_noise_ref_m":
                assert np.all(np.asarray(after) == 0), f"{table.name}.{f.name}"
                zeroed.append(f.name)
            else:
                assert after == before, f"{table.name}.{f.name}"
    assert len(zeroed) == 9  # gyro, accel and their biases, encoders, mast, range, azimuth, elevation


def _rewrite_estimates(src, dst, meta=None, **arrays):
    from rover_testbed.slam import load_estimates

    est = load_estimates(src)
    write_npz(dst, dict(est.meta(), **(meta or {})), dict(est.arrays(), **arrays))
    return dst


def test_crafted_estimates_are_refused(capsys, files, tmp_path):
    from rover_testbed.slam import load_estimates

    t = load_estimates(files["est"]).t
    cases = [({"meta": {"settings": "x"}}, "malformed"), ({"meta": {"rejected_readings": None}}, "malformed"),
             ({"meta": {"run_seed": "x"}}, "malformed"), ({"meta": {"filter_source": {"spec": 1}}}, "malformed"),
             ({"meta": {"filter_name": "a\x00b"}}, "its filter name 'a\\x00b' is not a filter's"),
             ({"meta": {"filter_name": "x" * 300}}, "is not a filter's"),
             ({"pose": np.full((len(t), 6), 1e300)}, "'pose' holds values beyond 1e+08"),
             ({"t": t[::-1].copy()}, "do not increase"),
             ({"t": np.r_[t[:3], t[2:-1]]}, "do not increase")]  # a time repeated is no step
    for i, (changes, match) in enumerate(cases):
        bad = _rewrite_estimates(files["est"], tmp_path / f"bad{i}.npz", **changes)
        _fails(capsys, ["export", str(bad), "--out", str(tmp_path / "x.tum")], None, match)
        _fails(capsys, ["figures", str(files["run"]), str(bad), "--out", str(tmp_path / "f")], None, match)


def test_runs_with_malformed_geometry_or_noise_are_refused(capsys, files, tmp_path):
    meta = load_run(files["run"]).meta()
    cases = [{"noise": dict(meta["noise"], range="x")}, {"geometry": dict(meta["geometry"], wheel_radius="x")},
             {"geometry": dict(meta["geometry"], mast_offset=[0.1, 0.2])}, {"extra": None},
             {"extra": dict(meta["extra"], mujoco_version=4.2)}, {"extra": dict(meta["extra"], code_sha256=None)}]
    for i, change in enumerate(cases):
        bad = _rewrite_run(files["run"], tmp_path / f"bad{i}.npz", meta=change)
        _fails(capsys, ["slam", str(bad)], None, "malformed")
        _fails(capsys, ["view", str(bad), "--rrd", str(tmp_path / "v.rrd")], None, "malformed")


def test_a_run_whose_scenario_does_not_parse_fails_before_any_output(capsys, files, tmp_path):
    bad = _rewrite_run(files["run"], tmp_path / "bad.npz", meta={"scenario_toml": "not = [toml"})
    keep = tmp_path / "keep.npz"
    _fails(capsys, ["slam", str(bad), "--out", str(keep), "--report", str(tmp_path / "r.json")], keep, "bad.npz")
    assert not (tmp_path / "r.json").exists()


def test_the_mismatch_message_names_the_bad_landmark(capsys, files, tmp_path):
    from rover_testbed.slam import load_estimates

    est = load_estimates(files["est"])
    ids = est.landmark_ids.copy()
    ids[0] = -1
    bad = _rewrite_estimates(files["est"], tmp_path / "e2.npz", landmark_ids=ids)
    _fails(capsys, ["figures", str(files["run"]), str(bad), "--out", str(tmp_path / "f")], None, "landmark -1")


def test_estimates_that_index_past_the_run_are_refused_at_the_edges(capsys, files, tmp_path):
    """A landmark id one past the Run's last, a per-frame record whose frames go back: the
    figures and the recording index the Run with them, so they must stop first."""
    from rover_testbed.slam import load_estimates

    est, n = load_estimates(files["est"]), len(load_run(files["run"]).landmarks)
    assert len(est.seen_frame) > 1 and est.seen_frame[-1] > est.seen_frame[0]
    ids = est.landmark_ids.copy()
    ids[-1] = n
    cases = [({"landmark_ids": ids}, f"estimates landmark {n}, but the Run has landmarks 0..{n - 1}"),
             ({"seen_frame": est.seen_frame[::-1].copy()}, "names camera frames the Run does not have")]
    for i, (changes, match) in enumerate(cases):
        bad = _rewrite_estimates(files["est"], tmp_path / f"edge{i}.npz", **changes)
        _fails(capsys, ["figures", str(files["run"]), str(bad), "--out", str(tmp_path / "f")], None, match)


def test_a_terrain_override_drops_the_other_presets_parameters(tmp_path):
    p = tmp_path / "s5.toml"
    p.write_text('name = "s5"\nduration_s = 2.0\n[terrain]\npreset = "slope"\n[terrain.params]\nslope_deg = 5.0\n'
                 "size_m = [100.0, 100.0]\n")
    rep = tmp_path / "r.json"
    assert main(["run", "--scenario", str(p), "--terrain", "flat", "--quiet", "--filters", "ekf",
                 "--report", str(rep)]) == 0
    out = tmp_path / "t.npy"
    assert main(["terrain", "rough", "--scenario", str(p), "--out", str(out)]) == 0
    assert np.load(out).shape == (401, 401)  # the scenario's grid size stays: 100 m at 0.25 m


def test_a_terrain_override_drops_the_heightmaps_keys_too(tmp_path):
    from PIL import Image

    Image.fromarray(np.zeros((9, 9), np.uint16)).save(tmp_path / "h.png")
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "h.png"\nsize_m = [8.0, 8.0]\nheight_range_m = [0.0, 1.0]\n')
    out = tmp_path / "t.npy"
    assert main(["terrain", "flat", "--scenario", str(p), "--out", str(out)]) == 0  # size_m is the PNG's, not flat's
    assert np.load(out).shape == (481, 481)  # the preset's own 120 m at 0.25 m


@pytest.mark.parametrize("body, match", [
    ("[landmarks]\nmargin_m = -1.0\n", "landmarks.margin_m: must be within"),
    ("[camera]\nrange_min_m = -1.0\n", "camera.range_min_m: must be within"),
    ("[landmarks]\nheight_m = 5000.0\n", "landmarks.height_m: must be within"),
    ("[path]\nlap_time_s = 1e-300\n", "path.lap_time_s"),
    ("[path]\nlap_time_s = 1e300\n", "path.lap_time_s"),
    ("[mast]\npan_period_s = 1e-300\n", "mast.pan_period_s"),
    ('[path]\nkind = "waypoints"\nwaypoints_m = [[100.0, 20.0], [110.0, 20.0]]\nspeed_m_s = 1e300\n', "speed_m_s"),
    ('[path]\nkind = "waypoints"\nwaypoints_m = [[100.0, 20.0], [100.0, 20.0]]\n', "is 0 m long"),  # start 100, 20
])
def test_distances_and_times_out_of_range(capsys, tmp_path, body, match):
    err = _simulate_fails(capsys, tmp_path, body, match)
    assert "noise" not in err and "sensor" not in err  # the hint fits the value


@pytest.mark.parametrize("body, match", [
    ("[path]\nwaypoints_m = [[100.0, 20.0], [110.0, 20.0]]\n", "path.waypoints_m: applies to a waypoints path only"),
    ("[path]\nspeed_m_s = 0.5\n", "path.speed_m_s: applies to a waypoints path only"),
    ('[path]\nkind = "waypoints"\nwaypoints_m = [[100.0, 20.0], [110.0, 20.0]]\nradius_m = 5.0\n',
     "path.radius_m: applies to a circle or figure8 path only and has no effect on path.kind = 'waypoints'"),
    ('[path]\nkind = "waypoints"\nwaypoints_m = [[100.0, 20.0], [110.0, 20.0]]\nlap_time_s = 100.0\n',
     "path.lap_time_s: applies to a circle or figure8 path only"),
    # out of its range too: told to remove it, not to bring it into a range that changes nothing
    ('[path]\nkind = "waypoints"\nwaypoints_m = [[100.0, 20.0], [110.0, 20.0]]\nradius_m = 0.5\n',
     "path.radius_m: applies to a circle or figure8 path only"),
    ("[path]\nspeed_m_s = 5.0\n", "path.speed_m_s: applies to a waypoints path only"),
])
def test_a_path_key_the_path_kind_ignores_is_refused(capsys, tmp_path, body, match):
    _simulate_fails(capsys, tmp_path, body, match)


def test_numpy_arrays_in_a_scenario_are_taken_as_lists():
    """From Python, points as numpy arrays or tuples: validated and stored as the lists
    TOML gives (they had met a truth test or a comparison with the default [] and raised
    numpy's ValueError), and refused in one line where a list would be."""
    from rover_testbed.config import load_scenario, validate

    want = load_scenario("traverse")
    s = load_scenario("traverse")
    s.path.waypoints_m = np.array([[0.0, 0.0], [600.0, 0.0]])
    s.path.start_m = (0.0, 0.0)
    s.terrain.center_m = np.array([300.0, 0.0])
    want.terrain.center_m = [300.0, 0.0]
    assert validate(s).to_toml() == validate(want).to_toml()
    assert type(s.path.waypoints_m[1][0]) is float and type(s.terrain.center_m) is list
    s = load_scenario("paper")
    s.path.waypoints_m = np.array([[0.0, 0.0], [600.0, 0.0]])
    with pytest.raises(InputError, match="path.waypoints_m: applies to a waypoints path only"):
        validate(s)


def test_a_failing_simulation_prints_one_line_even_with_the_progress_bar(capsys, tmp_path):
    p = tmp_path / "steep.toml"
    p.write_text('name = "steep"\nduration_s = 19.0\n[terrain]\npreset = "slope"\n[terrain.params]\n'
                 "slope_deg = 60.0\n[camera]\nrate_hz = 0.05\n")
    out = tmp_path / "r.npz"
    _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, "the rover")  # no --quiet


def test_run_checks_memory_before_saving_the_run(capsys, tmp_path, monkeypatch):
    import os

    real = os.sysconf
    monkeypatch.setattr(os, "sysconf", lambda name: 10 if name == "SC_PHYS_PAGES" else real(name))
    keep = tmp_path / "keep.npz"
    _fails(capsys, ["run", "--duration", "4", "--quiet", "--filters", "ekf", "--save-run", str(keep)], keep, "GiB")


def test_an_output_file_that_is_a_folder_fails_before_any_work(capsys, files, tmp_path):
    out = tmp_path / "t2"
    (out / "table2.md").mkdir(parents=True)
    _fails(capsys, ["table2", "--seeds", "1", "--duration", "4", "--quiet", "--out", str(out)], None, "is a folder")
    assert not (out / "table2.json").exists()
    figs = tmp_path / "figs"
    (figs / "nees.png").mkdir(parents=True)
    _fails(capsys, ["figures", str(files["run"]), str(files["est"]), "--out", str(figs)], None, "is a folder")
    assert [p.name for p in figs.iterdir()] == ["nees.png"]


@pytest.mark.parametrize("name", ["ekf", "bodyfixed"])
def test_table2_with_a_filter_that_diverges_at_once(tmp_path, monkeypatch, name):
    from rover_testbed.slam import FILTERS
    from rover_testbed.slam.ekf_core import FilterDiverged

    def boom(self, *args, **kwargs):
        raise FilterDiverged("x")

    monkeypatch.setattr(FILTERS[name], "predict", boom)
    out = tmp_path / "t2"
    assert main(["table2", "--seeds", "1", "--duration", "5", "--quiet", "--out", str(out)]) == 0
    table = json.loads((out / "table2.json").read_text())
    assert table["filters"][name]["diverged_runs"] == 1
    assert table["filters"][name]["position_error_max_m"]["median"] is None
    assert "nan" not in (out / "table2.md").read_text()


def test_figures_say_which_they_leave_out_for_estimates_without_steps(files, tmp_path, monkeypatch, capsys):
    from rover_testbed.slam import FILTERS
    from rover_testbed.slam.ekf_core import FilterDiverged

    def boom(self, *args, **kwargs):
        raise FilterDiverged("covariance not finite")

    good, est = tmp_path / "good.npz", tmp_path / "gone.npz"
    assert main(["slam", str(files["run"]), "--filter", "ekf", "--out", str(good), "--quiet"]) == 0
    assert main(["figures", str(files["run"]), str(good), "--out", str(tmp_path / "f")]) == 0  # a set with fig07
    monkeypatch.setattr(FILTERS["ekf"], "predict", boom)
    assert main(["slam", str(files["run"]), "--filter", "ekf", "--out", str(est), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["figures", str(files["run"]), str(est), "--out", str(tmp_path / "f")]) == 0
    out = capsys.readouterr().out
    assert "no fig07 / fig08 for 'ekf': its Estimates have no steps (it diverged: " in out
    assert not list((tmp_path / "f").glob("fig07*"))
    assert f"removed {tmp_path / 'f' / 'fig07_position_error_ekf.png'} (an earlier call's: 'ekf' has no steps in " \
           "this one)" in out and "not in this call" not in out


def test_table2_says_which_scenario_and_starts_at_its_seed(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('name = "mine"\nseed = 7\nduration_s = 4.0\n[terrain]\npreset = "flat"\n')
    out = tmp_path / "t2"
    assert main(["table2", "--scenario", str(p), "--seeds", "1", "--quiet", "--out", str(out)]) == 0
    assert json.loads((out / "table2.json").read_text())["seeds"] == [7]
    assert "Scenario `mine`, 4 s, one seed of sensor noise (seed 7); " in (out / "table2.md").read_text()


def test_the_api_refuses_estimates_of_another_run(files, tmp_path):
    from rover_testbed.metrics import summarize
    from rover_testbed.slam import load_estimates
    from rover_testbed.viz import record, write_figures

    other, est = load_run(files["other"]), load_estimates(files["est"])
    with pytest.raises(InputError, match="seed 0"):
        summarize(other, est)
    with pytest.raises(InputError, match="seed 0"):
        write_figures(other, [est], tmp_path / "f")
    with pytest.raises(InputError, match="seed 0"):
        record(other, [est], rrd_path=tmp_path / "r.rrd")
    assert not (tmp_path / "f").exists() and not (tmp_path / "r.rrd").exists()


def test_the_api_takes_numpy_numbers_and_names_wrong_types(files, tmp_path):
    from rover_testbed.config import load_scenario
    from rover_testbed.slam import run_filter

    run = load_run(files["run"])
    assert not run_filter(run, "submap", {"submap_size": np.int64(30), "period": np.float32(0.2)}).diverged
    with pytest.raises(InputError, match="preset name"):
        load_scenario(123)
    with pytest.raises(InputError, match="unknown filter"):
        run_filter(run, ["ekf"])
    a_file = tmp_path / "file.npz"
    a_file.write_bytes(b"GOOD")
    with pytest.raises(InputError, match="is a file"):
        run.save(a_file / "x.npz")


def test_export_of_a_run_without_truth_says_how(capsys, files, tmp_path):
    _fails(capsys, ["export", str(files["run"]), "--out", str(tmp_path / "x.tum")], None, "--truth")


def test_outputs_may_not_overwrite_the_scenario_or_its_heightmap(capsys, tmp_path):
    np.save(tmp_path / "hm.npy", np.zeros((241, 241)))
    p = tmp_path / "mine.toml"
    p.write_text('name = "mine"\nduration_s = 2.0\n[terrain]\nheightmap = "hm.npy"\nresolution_m = 0.5\n')
    text = p.read_text()
    _fails(capsys, ["run", "--scenario", str(p), "--quiet", "--report", str(p)], None, "must end in .json")
    _fails(capsys, ["run", "--scenario", str(p), "--quiet", "--report", str(tmp_path / "hm.npy")], None,
           "must end in .json")
    hm_npz = tmp_path / "hm.npz"  # an output of the same kind as an input is caught by name
    np.savez(hm_npz, heights=np.zeros((241, 241)))
    p.write_text(text.replace("hm.npy", "hm.npz"))
    _fails(capsys, ["run", "--scenario", str(p), "--quiet", "--save-run", str(hm_npz)], None, "terrain file")
    p.write_text(text)
    assert p.read_text() == text and np.load(tmp_path / "hm.npy").shape == (241, 241)


def test_the_period_is_checked_against_the_run_before_it_is_saved(capsys, tmp_path):
    keep = tmp_path / "keep.npz"
    _fails(capsys, ["run", "--duration", "1", "--set", "ekf.period=1.01", "--filters", "ekf", "--quiet",
                    "--save-run", str(keep)], keep, "period")


def test_set_takes_numbers_as_people_write_them(files, tmp_path):
    rep = tmp_path / "r.json"
    from rover_testbed.slam import load_estimates

    est = tmp_path / "e.npz"
    assert main(["slam", str(files["run"]), "--filter", "ekf", "--set", "ekf.period=.4", "--set", "ekf.speed_sd=+0.07",
                 "--report", str(rep), "--out", str(est)]) == 0
    scores = json.loads(rep.read_text())["filters"]["ekf"]
    assert not scores["diverged"]
    e = load_estimates(est)
    assert e.settings["period"] == 0.4 and e.settings["speed_sd"] == 0.07
    assert scores["settings"] == json.loads(json.dumps(e.settings))  # the report says which settings made it
    assert np.diff(e.t)[0] == pytest.approx(0.4)  # the filter did step at that period


def test_a_filter_named_twice_is_run_once(files, tmp_path, capsys):
    out = tmp_path / "e.npz"
    assert main(["slam", str(files["run"]), "--filter", "ekf,ekf", "--out", str(out), "--quiet"]) == 0
    assert "note: --filter names ekf more than once; each filter runs once" in capsys.readouterr().err


def test_a_terrain_override_keeps_the_parameters_its_preset_takes(tmp_path):
    p = tmp_path / "rough30.toml"
    p.write_text('name = "r30"\n[terrain]\npreset = "rough"\n[terrain.params]\nmax_slope_deg = 30.0\n')
    with_params, plain = tmp_path / "a.npy", tmp_path / "b.npy"
    assert main(["terrain", "rough", "--scenario", str(p), "--out", str(with_params)]) == 0
    assert main(["terrain", "rough", "--out", str(plain)]) == 0
    assert np.ptp(np.load(with_params)) > 1.2 * np.ptp(np.load(plain))  # 30 deg of relief, not 20


def test_a_saved_run_loads_whatever_the_current_ranges(files, tmp_path):
    from rover_testbed.config import load_scenario

    s = load_scenario("paper")
    s.duration_s = 0.52  # below today's 1 s minimum, between two ticks: a Run saved by an earlier version
    old = _rewrite_run(files["run"], tmp_path / "old.npz", meta={"scenario_toml": s.to_toml()})
    assert load_run(old).seed == 0


def test_benchmark_scripts_refuse_bad_arguments_in_one_line():
    import subprocess
    import sys
    from pathlib import Path

    scripts = Path(__file__).resolve().parent.parent / "scripts"
    procs = []
    for args in (["bench_filters.py", "paper", "--seeds", "0"], ["bench_filters.py", "paper", "--plot", "x.png"],
                 ["bench_arithmetic.py", "--sizes", "x"], ["bench_arithmetic.py", "--landmarks", "-1"],
                 ["bench_simulate.py", "--scenario", "nope"], ["bench_recording.py", "--repeat", "0"],
                 ["bench_recording.py", "--filters", "ekf,nope"],
                 ["bench_filters.py", "growth", "--plot", "growth.txt"], ["bench_join_order.py", "--seeds", "0"],
                 ["bench_filters.py", "update", "--seeds", "2"], ["bench_filters.py", "breakdown", "--repeat", "2"],
                 ["bench_recording.py", "--duration", "-1"], ["bench_arithmetic.py", "--seed", "-1"]):
        procs.append((args, subprocess.Popen([sys.executable, str(scripts / args[0]), *args[1:]], text=True,
                                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)))  # side by side
    for args, proc in procs:
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, (args, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (args, err)
        if args[1] in ("--duration", "--landmarks", "--seed"):  # the option named as typed, not the scenario's field
            assert f"error: {args[1]}: must be within" in err, (args, err)


def test_a_benchmark_needing_matplotlib_or_egl_says_so_before_its_work(tmp_path):
    """Without matplotlib, --plot is refused at once (not after minutes of runs); without
    EGL, bench_recording --camera-images too, and it leaves no folder behind."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    scripts = Path(__file__).resolve().parent.parent / "scripts"
    no_mpl = ("import sys; sys.modules['matplotlib'] = None; sys.path.insert(0, sys.argv[1]); "
              "import bench_filters as b; sys.argv = ['bench_filters.py'] + sys.argv[2:]; b.run_main(b.main)")
    proc = subprocess.run([sys.executable, "-c", no_mpl, str(scripts), "explore", "--plot", str(tmp_path / "e.png")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stdout == "", proc.stdout  # nothing run
    assert proc.stderr.startswith("bench_filters.py: error: --plot needs matplotlib: ") and "[figures]" in proc.stderr
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "TMPDIR": str(tmp_path)}
    proc = subprocess.run([sys.executable, str(scripts / "bench_recording.py"), "--camera-images"], capture_output=True,
                          text=True, timeout=60, env=env)
    assert proc.returncode == 2 and proc.stdout == "" and "EGL" in proc.stderr and len(proc.stderr.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_the_scripts_end_as_the_command_line_does(monkeypatch, capsys):
    """A user's filter that fails: its trace and one line, exit 2; Ctrl-C: one line, exit
    130; a reader that left: no error."""
    import subprocess
    import sys
    from pathlib import Path

    from rover_testbed.errors import UserFilterFailed

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    monkeypatch.setattr(sys, "argv", ["scripts/bench_x.py"])
    from bench_common import run_main

    def failing(argv):
        raise UserFilterFailed("filter 'bad': predict() raised ValueError: boom", "Traceback: theirs\n")

    def interrupted(argv):
        raise KeyboardInterrupt

    for body, code, err in ((failing, 2, "Traceback: theirs\nbench_x.py: error: filter 'bad': predict() raised "
                                         "ValueError: boom\n"),
                            (interrupted, 130, "bench_x.py: interrupted\n")):
        with pytest.raises(SystemExit) as caught:
            run_main(body)
        assert caught.value.code == code and capsys.readouterr().err == err
    script = Path(__file__).resolve().parent.parent / "scripts" / "bench_filters.py"
    proc = subprocess.Popen([sys.executable, str(script), "update"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    proc.stdout.close()  # `| head` that has read its fill
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 0 and err == ""


def test_a_terrain_override_still_reports_a_misspelt_parameter(capsys, tmp_path):
    p = tmp_path / "typo.toml"
    p.write_text('name = "typo"\nduration_s = 3.0\n[terrain]\npreset = "rough"\n[terrain.params]\nmax_slop_deg = 30.0\n')
    out = tmp_path / "t.npz"
    _fails(capsys, ["simulate", "--scenario", str(p), "--terrain", "rough", "--quiet", "--out", str(out)], out,
           "max_slop_deg")
    _fails(capsys, ["terrain", "rough", "--scenario", str(p), "--out", str(tmp_path / "t.npy")], None, "max_slop_deg")
    _fails(capsys, ["simulate", "--scenario", str(p), "--terrain", "", "--quiet", "--out", str(out)], out, "unknown")


def test_preset_parameters_with_a_heightmap_are_refused(capsys, tmp_path):
    np.save(tmp_path / "h.npy", np.zeros((241, 241)))
    body = '[terrain]\nheightmap = "h.npy"\nresolution_m = 0.5\n[terrain.params]\nbogus = 1\n'
    _simulate_fails(capsys, tmp_path, body, "terrain.params")


def test_a_scenario_is_stored_as_toml_that_reads_back():
    import tomllib

    from rover_testbed.config import load_scenario, validate

    s = load_scenario("paper")
    s.terrain.params = {"my key": 1.5}
    assert tomllib.loads(s.to_toml())["terrain"]["params"] == {"my key": 1.5}
    s.terrain.params = {}
    from rover_testbed.config import parse_scenario

    s.path.radius_m, s.camera.fov_deg = 20.0 + 1.0 / 3.0, [0.1 + 0.2, 60.0]  # 17 significant digits
    assert parse_scenario(s.to_toml(), "run") == s  # every float back to the bit: a Run remakes its world from it
    s.seed, s.landmarks.count, s.imu.rate_hz = np.int64(3), np.int64(10), np.float32(20.0)
    assert tomllib.loads(validate(s).to_toml())["seed"] == 3
    import datetime

    s.name = datetime.date(1979, 5, 27)
    with pytest.raises(InputError, match="name: expected a string, got datetime.date"):
        validate(s)
    s.name, s.terrain.params = "paper", {"when": datetime.date(1979, 5, 27)}
    with pytest.raises(InputError, match="cannot be stored"):
        validate(s)
    s.terrain.params, s.duration_s, s.path = {}, "5", None  # built in Python: the file's one-line errors
    with pytest.raises(InputError, match="duration_s: expected a number, got '5'"):
        validate(s)
    s.duration_s = 5
    with pytest.raises(InputError, match="path: expected a PathConfig, got NoneType"):
        validate(s)


def test_validate_checks_a_scenario_built_in_python_without_changing_it():
    """An integer where a number goes is valid and stays as given: the scenario's text (a
    Run's fingerprint, a stress plan's id) is the same before and after validating it."""
    from rover_testbed.config import load_scenario, validate

    s = load_scenario("paper")
    s.path.radius_m, s.landmarks.margin_m = 20, 25
    text = s.to_toml()
    assert validate(s).to_toml() == text and s.path.radius_m == 20 and type(s.path.radius_m) is int


def test_crafted_runs_that_used_to_load(capsys, files, tmp_path):
    run = load_run(files["run"])
    one_row = {k: getattr(run, k)[:1] for k in ("truth_t", "truth_pos", "truth_quat", "truth_euler", "truth_vel",
                                                  "truth_omega", "truth_wheel_angles", "truth_mast")}
    cases = [
        ({"imu_t": run.imu_t[:0], "imu_gyro": run.imu_gyro[:0], "imu_accel": run.imu_accel[:0]}, "imu_t"),
        ({**one_row}, "truth_t"),
        ({"meta": {"terrain_resolution": 1e-300}}, "terrain_resolution"),
        ({"meta": {"terrain_origin": [1e308, 1e308]}}, "terrain_origin"),
    ]
    for i, (changes, match) in enumerate(cases):
        bad = _rewrite_run(files["run"], tmp_path / f"old{i}.npz", **changes)
        _fails(capsys, ["slam", str(bad)], None, match)


def test_outputs_may_not_overwrite_a_preset(capsys, tmp_path, monkeypatch):
    import shutil

    from rover_testbed import config
    from rover_testbed.config import scenario_presets

    # copies of the presets, so that a regression cannot overwrite the real ones
    paper, terrain_file = tmp_path / "paper.toml", tmp_path / "terrain-paper.toml"
    shutil.copy(scenario_presets()["paper"], paper)
    shutil.copy(terrain.terrain_presets()["paper"], terrain_file)
    monkeypatch.setattr(config, "scenario_presets", lambda: {"paper": paper})
    monkeypatch.setattr(terrain, "terrain_presets", lambda: {"paper": terrain_file})
    before = paper.read_bytes(), terrain_file.read_bytes()
    _fails(capsys, ["run", "--duration", "2", "--quiet", "--filters", "ekf", "--report", str(paper)], None,
           "must end in .json")
    _fails(capsys, ["run", "--duration", "2", "--quiet", "--filters", "ekf", "--report", str(terrain_file)], None,
           "must end in .json")
    assert (paper.read_bytes(), terrain_file.read_bytes()) == before


def test_runs_far_away_or_coarse_still_load(tmp_path):
    far = tmp_path / "far.toml"
    far.write_text('name = "far"\nduration_s = 2.0\n[path]\nstart_m = [-999990.0, 20.0]\n')
    out = tmp_path / "far.npz"
    assert main(["simulate", "--scenario", str(far), "--quiet", "--out", str(out)]) == 0
    assert load_run(out).terrain_origin[0] < -1e6


def test_numpy_numbers_in_a_scenario_are_stored_as_python_numbers(tmp_path):
    from rover_testbed.config import load_scenario
    from rover_testbed.sim.simulate import simulate

    s = load_scenario("paper")
    s.duration_s, s.seed, s.camera.range_noise_m = 2.0, np.int64(3), np.float32(1.0)
    out = simulate(s).save(tmp_path / "a.npz")
    assert load_run(out).seed == 3


def test_a_scenario_that_cannot_be_utf8_is_refused():
    from rover_testbed.config import load_scenario, validate

    s = load_scenario("paper")
    s.name = "bad\udcff"
    with pytest.raises(InputError, match="cannot be stored"):
        validate(s)


def test_valid_inputs_near_the_limits_still_work(files, tmp_path):
    from rover_testbed.config import load_scenario, validate

    s = load_scenario("paper")
    s.path.kind, s.path.waypoints_m = "waypoints", [(100, 20), (120, 20), (120, 35)]  # tuples, from the API
    validate(s)
    s = load_scenario("paper")
    s.path.start_m = [500100.0, 4100020.0]  # map-grid (UTM) coordinates
    s.path.radius_m, s.path.lap_time_s = 5.0, 3600.0  # a slow circle, 9 mm/s
    validate(s)
    big = tmp_path / "big.toml"  # the largest grid: 2000 x 2000 cells
    big.write_text('name = "big"\n[terrain]\npreset = "flat"\n[terrain.params]\nsize_m = [500.0, 500.0]\n'
                   "resolution_m = 0.25\n")
    out = tmp_path / "big.npy"
    assert main(["terrain", "flat", "--scenario", str(big), "--out", str(out)]) == 0
    assert np.load(out).shape == (2001, 2001)


def test_an_old_run_with_a_multiline_description_loads(capsys, files, tmp_path):
    toml = load_run(files["run"]).scenario_toml.replace('description = "', 'description = "two\nlines ', 1)
    old = _rewrite_run(files["run"], tmp_path / "old.npz", meta={"scenario_toml": toml})  # as 39334e1 wrote it
    assert main(["slam", str(old), "--filter", "ekf", "--out", str(tmp_path / "e.npz")]) == 0
    _fails(capsys, ["slam", str(old), "--report", str(tmp_path / "r.json")], None, "its scenario")


def test_abbreviated_options_are_refused(tmp_path, capsys):
    # the commands read which options were typed: an abbreviation (--ou for --out) would
    # slip past those checks, so only whole names are taken
    _fails(capsys, ["stress", "--report-on", "--out", str(tmp_path)], match="unrecognized arguments: --report-on")
    _fails(capsys, ["simulate", "--dur", "5", "--out", str(tmp_path / "r.npz")], match="unrecognized arguments: --dur")


def test_heightmaps_whose_headers_declare_too_many_cells(capsys, tmp_path):
    """A PNG header of 20000 x 20000 pixels (Pillow's decompression-bomb error) or 10000 x
    10000 (its warning), and a .npy header of shape (1, 1e10): refused from the header,
    in one line, before anything is read."""
    import struct
    import zlib

    def png(name, side):
        def chunk(kind, data):
            return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        (tmp_path / name).write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 16, 0, 0, 0, 0))
                                      + chunk(b"IDAT", zlib.compress(b"\0" * 10)) + chunk(b"IEND", b""))

    png("bomb.png", 20000)
    png("big.png", 10000)
    with open(tmp_path / "wide.npy", "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (1, 10**10)})
    png_keys = "size_m = [124.75, 124.75]\nheight_range_m = [0.0, 1.0]\n"
    for body, match in ((f'[terrain]\nheightmap = "bomb.png"\n{png_keys}', "the image is larger than the 4000000 cells"),
                        (f'[terrain]\nheightmap = "big.png"\n{png_keys}', "10000 x 10000 heights is more than"),
                        ('[terrain]\nheightmap = "wide.npy"\n', "expected a 2-D grid of at least 2 x 2 heights, got shape "
                                                                "(1, 10000000000)")):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no warning of Pillow's on the way
            _simulate_fails(capsys, tmp_path, body, match)


def test_a_full_disk_names_the_file_not_the_scenario(capsys, tmp_path, monkeypatch):
    """A file that cannot be written is no fault of the scenario: its line names the file
    only (table2 runs its work inside the scenario's error context)."""
    import errno
    from pathlib import Path

    write_bytes = Path.write_bytes

    def full(self, data):
        if ".table2.json" in self.name:  # the temporary file beside table2.json
            raise OSError(errno.ENOSPC, "No space left on device")
        return write_bytes(self, data)

    monkeypatch.setattr(Path, "write_bytes", full)
    out = tmp_path / "t2"
    err = _fails(capsys, ["table2", "--seeds", "1", "--duration", "2", "--quiet", "--out", str(out)], None,
                 f"rover-testbed: error: cannot write '{out / 'table2.json'}': No space left on device")
    assert "scenario" not in err and not out.exists()  # nor the folder made for it
