"""Command line: the happy paths and every bad-input case (one line, exit 2, no file)."""

import numpy as np
import pytest
from PIL import Image

from rover_testbed.cli import main
from rover_testbed.run import load_run


def _fails(capsys, argv, out=None, match=""):
    """Run the CLI expecting a bad-input failure that leaves ``out`` untouched."""
    if out is not None:
        out.write_bytes(b"GOOD")
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert "\n" not in err and "Traceback" not in err and err.startswith("rover-testbed: error:")
    assert match in err, err
    if out is not None:
        assert out.read_bytes() == b"GOOD"
        assert [p.name for p in out.parent.iterdir() if p.name.startswith(".")] == []
    return err


def _scenario_file(tmp_path, body, name="s.toml"):
    p = tmp_path / name
    p.write_text('name = "t"\nduration_s = 4.0\n' + body)
    return p


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run.npz"
    assert main(["simulate", "--duration", "6", "--quiet", "--out", str(out)]) == 0
    return out


def test_simulate_writes_a_run_and_prints_a_summary(tmp_path, capsys):
    out = tmp_path / "run.npz"
    assert main(["simulate", "--duration", "6", "--quiet", "--out", str(out)]) == 0
    run = load_run(out)
    assert run.duration == pytest.approx(6.0)
    assert len(run.cam_t) == 4  # t = 0, 2, 4, 6 s at 0.5 Hz
    summary, wrote = capsys.readouterr().out.splitlines()
    seen = len(np.unique(run.cam_landmark))
    assert summary.startswith(f"simulated 6.0 s, drove {np.linalg.norm(np.diff(run.truth_pos, axis=0), axis=1).sum():.1f} m, "
                              f"4 camera frames, {len(run.cam_z)} readings (the terrain hid "
                              f"{run.extra['readings_occluded']} more), {seen}/200 landmarks seen, ")
    assert wrote == f"wrote {out}"


def test_scenarios_lists_presets(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("paper", "rough", "craters", "flat", "slope", "stereo", "figure8", "traverse"):
        assert name in out
    assert "(default)" in out


def test_a_scenario_file_that_names_nothing_is_not_the_papers(tmp_path):
    """Without ``name`` and ``description`` a file is named by its file name and describes
    nothing (it had taken the paper preset's name and words); one that names itself keeps
    its name."""
    from rover_testbed.config import load_scenario

    plain = tmp_path / "mine.toml"
    plain.write_text("duration_s = 200.0\n[landmarks]\ncount = 300\n")
    s = load_scenario(plain)
    assert (s.name, s.description) == ("mine", "")
    assert load_scenario("paper").description.startswith("The paper's experiment")
    named = tmp_path / "other.toml"
    named.write_text('name = "hill"\ndescription = "a hill"\n')
    assert (load_scenario(named).name, load_scenario(named).description) == ("hill", "a hill")


def test_export_truth_tum(small_run, tmp_path):
    out = tmp_path / "truth.tum"
    assert main(["export", str(small_run), "--truth", "--format", "tum", "--out", str(out)]) == 0
    rows = np.loadtxt(out)
    run = load_run(small_run)
    assert rows.shape == (len(run.truth_t), 8)
    np.testing.assert_allclose(rows[:, 1:4], run.truth_pos, atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-8)
    np.testing.assert_allclose(rows[:, 7], run.truth_quat[:, 0], atol=1e-8)  # qw last


def test_tum_rows_hold_the_attitude_itself_in_x_y_z_w_order(tmp_path):
    """Not its inverse, nor the axes shuffled: a yaw of +a about z is qz = +sin(a/2) (TUM's
    ``qx qy qz qw``, from the wxyz quaternions of a Run and of an Estimates' Euler angles)."""
    from rover_testbed.export import write_tum
    from rover_testbed.geometry import euler_to_quat

    euler = np.array([[0.3, 0.0, 0.0], [0.0, 0.4, 0.0], [0.0, 0.0, 0.5], [0.2, -0.3, 1.1]])
    q = euler_to_quat(euler)
    pos = np.arange(12.0).reshape(4, 3)
    rows = np.loadtxt(write_tum(tmp_path / "t.tum", np.arange(4.0), pos, q))
    np.testing.assert_allclose(rows[:, 0], np.arange(4.0))
    np.testing.assert_allclose(rows[:, 1:4], pos)
    np.testing.assert_allclose(rows[:, 4:], q[:, [1, 2, 3, 0]], atol=1e-9)
    np.testing.assert_allclose(rows[:3, 4:7], np.diag(np.sin([0.15, 0.2, 0.25])), atol=1e-9)


@pytest.mark.parametrize("ext", ["obj", "ply", "glb", "npy"])
def test_terrain_export(tmp_path, ext):
    out = tmp_path / f"t.{ext}"
    assert main(["terrain", "rough", "--out", str(out)]) == 0
    if ext == "npy":
        H = np.load(out)
        assert H.shape == (481, 481) and np.ptp(H) > 0.5
    else:
        import trimesh

        mesh = trimesh.load(out, force="mesh")  # as the file has it: trimesh converts no axes
        assert len(mesh.faces) == 2 * 480 * 480
        assert main(["terrain", "rough", "--out", str(tmp_path / "t.npy")]) == 0
        H = np.load(tmp_path / "t.npy")  # the same ground as a grid: row i along y, column j along x
        v = np.asarray(mesh.vertices, dtype=float)
        if ext == "glb":  # glTF is y up: world (x, y, z) is stored as (x, z, -y)
            v = np.column_stack([v[:, 0], -v[:, 2], v[:, 1]])
        assert (mesh.face_normals @ ([0, 1, 0] if ext == "glb" else [0, 0, 1]) > 0).all()  # every face up
        lo, hi = v.min(axis=0), v.max(axis=0)
        res = (hi[0] - lo[0]) / (H.shape[1] - 1)
        assert (hi[1] - lo[1]) / (H.shape[0] - 1) == pytest.approx(res)
        i, j = np.rint((v[:, 1] - lo[1]) / res).astype(int), np.rint((v[:, 0] - lo[0]) / res).astype(int)
        np.testing.assert_allclose(v[:, 2], H[i, j], atol=1e-4)  # each vertex at its grid point's height
        assert len(np.unique(i * H.shape[1] + j)) == H.size


@pytest.mark.parametrize("ext", ["obj", "ply", "glb"])
def test_terrain_export_keeps_the_grid_at_map_grid_coordinates(tmp_path, ext):
    """At UTM-like coordinates (9e6 m) a float32 vertex is 1 m coarse: every format keeps
    the 0.25 m grid (PLY in doubles, glTF relative to an origin in its node)."""
    import trimesh

    (tmp_path / "utm.toml").write_text('[terrain]\npreset = "paper"\n\n[path]\nkind = "circle"\n'
                                       'start_m = [500000.0, 9000000.0]\nradius_m = 20.0\nlap_time_s = 400.0\n')
    out = tmp_path / f"t.{ext}"
    assert main(["terrain", "paper", "--scenario", str(tmp_path / "utm.toml"), "--out", str(out)]) == 0
    v = np.asarray(trimesh.load(out, force="mesh").vertices, dtype=float)
    if ext == "glb":
        v = np.column_stack([v[:, 0], -v[:, 2], v[:, 1]])
    assert abs(v[:, 1].mean() - 9e6) < 100
    assert len(np.unique(np.round(v[:, 0], 3))) == len(np.unique(np.round(v[:, 1], 3))) == 481
    np.testing.assert_allclose(np.diff(np.unique(np.round(v[:, 1], 3))), 0.25, atol=1e-3)


def test_unknown_preset(capsys, tmp_path):
    _fails(capsys, ["simulate", "--terrain", "nope", "--out", str(tmp_path / "r.npz")], tmp_path / "r.npz", "nope")
    _fails(capsys, ["simulate", "--scenario", "nope", "--out", str(tmp_path / "r.npz")], tmp_path / "r.npz", "nope")
    _fails(capsys, ["terrain", "nope", "--out", str(tmp_path / "t.obj")], tmp_path / "t.obj", "nope")


@pytest.mark.parametrize("body, field", [
    ("[camera]\nrange_noise_m = -1.0\n", "camera.range_noise_m"),  # a negative noise
    ("[camera]\nrange_noise_ref_m = -10.0\n", "camera.range_noise_ref_m"),  # a stereo range noise's distance
    ("[camera]\nrange_noise_ref_m = 1e-9\n", "camera.range_noise_ref_m"),  # a range SD of 1e20 m at 10 m
    ("[imu]\nrate_hz = 0\n", "imu.rate_hz"),  # a rate of zero
    ("[camera]\nrate_hz = 0.0\n", "camera.rate_hz"),
    ("[camera]\nrange_nosie_m = 1.0\n", "range_nosie_m"),  # a typo
    ("[camera\n", "TOML"),  # not TOML
    ("[path]\nradius_m = 70.0\n", "leaves the map"),  # a path that leaves the map
    ('[path]\nkind = "waypoints"\nwaypoints_m = [[120.0, 20.0], [400.0, 20.0]]\n', "leaves the map"),
])
def test_bad_scenario_file(capsys, tmp_path, body, field):
    out = tmp_path / "r.npz"
    p = _scenario_file(tmp_path, body)
    _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, field)


def test_unreadable_or_malformed_heightmap(capsys, tmp_path):
    out = tmp_path / "r.npz"
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "missing.npy"\n')
    _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, "no such file")
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "junk.npy"\n')
    _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, "junk.npy")
    np.save(tmp_path / "cube.npy", np.zeros((4, 4, 4)))
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "cube.npy"\n')
    _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, "2-D")
    nan = np.zeros((500, 500))
    nan[3, 3] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "nan.npy"\n')
    _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, "non-finite")
    Image.fromarray(np.zeros((10, 10), np.uint16)).save(tmp_path / "h.png")
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "h.png"\n')
    _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, "size_m")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG broken")
    p = _scenario_file(tmp_path, '[terrain]\nheightmap = "bad.png"\nsize_m = [100.0, 100.0]\nheight_range_m = [0.0, 1.0]\n')
    _fails(capsys, ["simulate", "--scenario", str(p), "--out", str(out)], out, "PNG")


def test_truncated_run_file(capsys, small_run, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(small_run.read_bytes()[:5000])
    out = tmp_path / "t.tum"
    _fails(capsys, ["export", str(bad), "--truth", "--out", str(out)], out, "truncated")


def test_bad_arguments(capsys, tmp_path):
    _fails(capsys, ["simulate", "--seed", "abc"], None, "--seed")
    _fails(capsys, ["frobnicate"], None, "frobnicate")
