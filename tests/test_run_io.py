"""The dataset: determinism, save/load, validation."""

import json

import numpy as np
import pytest

from rover_testbed.errors import InputError
from rover_testbed.run import load_run
from rover_testbed.sim.simulate import simulate

from conftest import scenario


@pytest.fixture(scope="module")
def short_runs():
    a = simulate(scenario(duration_s=20.0))
    b = simulate(scenario(duration_s=20.0))
    c = simulate(scenario(duration_s=20.0, seed=7))
    return a, b, c


def test_same_seed_gives_the_same_run_bit_for_bit(short_runs, tmp_path):
    a, b, _ = short_runs
    for name, arr in a.arrays().items():
        assert np.array_equal(arr, b.arrays()[name]), name
        assert arr.dtype == b.arrays()[name].dtype
    # and so do the saved files' contents
    pa, pb = a.save(tmp_path / "a.npz"), b.save(tmp_path / "b.npz")
    ra, rb = load_run(pa), load_run(pb)
    for name in ra.arrays():
        assert ra.arrays()[name].tobytes() == rb.arrays()[name].tobytes()
    # the files themselves, byte for byte (a wall time in extra had told them apart)
    assert ra.meta() == rb.meta()
    assert pa.read_bytes() == pb.read_bytes()


def test_another_seed_gives_other_noise_on_the_same_world(short_runs):
    a, _, c = short_runs
    assert np.array_equal(a.truth_pos, c.truth_pos)  # noise does not steer the rover
    assert np.array_equal(a.landmarks, c.landmarks)
    assert not np.array_equal(a.imu_gyro, c.imu_gyro)
    assert not np.array_equal(a.mast_angles, c.mast_angles)


def test_another_world_seed_gives_another_terrain():
    a = simulate(scenario(duration_s=2.0))
    b = simulate(scenario(duration_s=2.0, world_seed=5))
    assert not np.array_equal(a.terrain_heights, b.terrain_heights)
    assert not np.array_equal(a.landmarks, b.landmarks)


def test_save_load_round_trip(short_runs, tmp_path):
    a = short_runs[0]
    r = load_run(a.save(tmp_path / "run.npz"))
    for name, arr in a.arrays().items():
        np.testing.assert_array_equal(getattr(r, name), arr.astype(getattr(r, name).dtype))
    assert r.geometry == a.geometry and r.noise == a.noise
    assert r.scenario_toml == a.scenario_toml and r.seed == a.seed
    for name in ("world_seed", "package_version", "format_version", "terrain_origin", "terrain_resolution", "extra"):
        assert getattr(r, name) == getattr(a, name), name
    assert r.package_version and r.extra["mujoco_version"]  # there to compare
    c = short_runs[2]  # seed 7 in world 0: the two seeds kept apart
    rc = load_run(c.save(tmp_path / "seed7.npz"))
    assert (rc.seed, rc.world_seed) == (c.seed, c.world_seed) == (7, 0)
    from rover_testbed.config import parse_scenario

    assert parse_scenario(r.scenario_toml, "run") == scenario(duration_s=20.0)


def test_truncated_run_file_fails_with_one_line(short_runs, tmp_path):
    path = short_runs[0].save(tmp_path / "run.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated"):
        load_run(path)


def test_a_damaged_byte_fails_with_one_line(short_runs, tmp_path):
    """A damaged byte inside the compressed data (a bad disk, a copy gone wrong) is one line:
    the first byte of a member's deflate stream set to 0xFF (a reserved block type) is
    always a zlib error, the one that once gave a traceback; bytes elsewhere give a CRC or
    header error."""
    import struct
    import zipfile

    path = short_runs[0].save(tmp_path / "run.npz")
    data = path.read_bytes()
    with zipfile.ZipFile(path) as zf:
        at = zf.getinfo("truth_pos.npy").header_offset
    name_len, extra_len = struct.unpack("<HH", data[at + 26 : at + 30])  # the local file header
    deflate_start = at + 30 + name_len + extra_len
    for where, value in ((deflate_start, 0xFF), (len(data) // 3, None), (len(data) // 2, None)):
        bad = bytearray(data)
        bad[where] = value if value is not None else bad[where] ^ 0xFF
        path.write_bytes(bytes(bad))
        with pytest.raises(InputError, match="not a readable Run file") as info:
            load_run(path)
        if value is not None:
            assert "(error: " in str(info.value)  # zlib.error


def test_a_quaternion_that_is_not_unit_is_refused(short_runs, tmp_path):
    path = short_runs[0].save(tmp_path / "run.npz")
    with np.load(path) as npz:
        items = {k: npz[k] for k in npz.files}
    items["truth_quat"] = items["truth_quat"] * 2.0
    np.savez(tmp_path / "q2.npz", **items)
    with pytest.raises(InputError, match="'truth_quat' row 0 has norm 2"):
        load_run(tmp_path / "q2.npz")


def test_wrong_version_and_missing_field_are_rejected(short_runs, tmp_path):
    path = short_runs[0].save(tmp_path / "run.npz")
    with np.load(path) as npz:
        items = {k: npz[k] for k in npz.files}
    meta = json.loads(str(items["meta"]))
    meta["format_version"] = 99
    bad = dict(items, meta=np.array(json.dumps(meta)))
    np.savez(tmp_path / "v99.npz", **bad)
    with pytest.raises(InputError, match="version 99"):
        load_run(tmp_path / "v99.npz")
    missing = {k: v for k, v in items.items() if k != "cam_z"}
    np.savez(tmp_path / "missing.npz", **missing)
    with pytest.raises(InputError, match="cam_z"):
        load_run(tmp_path / "missing.npz")
    wrong = dict(items, imu_gyro=items["imu_gyro"][:-1])
    np.savez(tmp_path / "short.npz", **wrong)
    with pytest.raises(InputError, match="imu_gyro"):
        load_run(tmp_path / "short.npz")
    for field, dtype, expected in (("cam_frame", float, "integer"), ("imu_gyro", np.int64, "float")):
        np.savez(tmp_path / "dtype.npz", **dict(items, **{field: items[field].astype(dtype)}))
        with pytest.raises(InputError, match=f"'{field}' has dtype .*, expected {expected}"):
            load_run(tmp_path / "dtype.npz")


def test_failed_save_leaves_the_old_file(short_runs, tmp_path, monkeypatch):
    path = short_runs[0].save(tmp_path / "run.npz")
    before = path.read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(RuntimeError):
        short_runs[1].save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz"]


def test_filters_give_the_same_estimates_on_the_same_run(short_runs):
    from rover_testbed.slam import run_filter

    run = short_runs[0]
    for name in ("ekf", "submap", "bodyfixed"):
        a, b = run_filter(run, name), run_filter(run, name)
        for field in ("pose", "pose_cov", "landmark_pos", "landmark_cov", "features_added"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), (name, field)


def test_missing_data_folder_is_a_clear_error(monkeypatch, tmp_path):
    from rover_testbed import paths

    monkeypatch.setattr(paths, "REPO_ROOT", tmp_path)
    with pytest.raises(InputError, match="pip install -e"):
        paths.data_dir("models")


def test_estimates_of_format_version_1_still_load(short_runs, tmp_path):
    """Files written before the per-frame landmark record (format 1) load without it."""
    import json

    from rover_testbed.slam import run_filter
    from rover_testbed.slam.estimates import load_estimates

    path = run_filter(short_runs[0], "ekf").save(tmp_path / "est.npz")
    with np.load(path) as npz:
        items = {k: npz[k] for k in npz.files if not k.startswith("seen_")}
    meta = json.loads(str(items["meta"]))
    meta["format_version"] = 1
    np.savez(tmp_path / "v1.npz", **dict(items, meta=np.array(json.dumps(meta))))
    old = load_estimates(tmp_path / "v1.npz")
    assert len(old.seen_frame) == 0 and np.array_equal(old.pose, load_estimates(path).pose)
    np.savez(tmp_path / "v2.npz", **dict(items, meta=np.array(json.dumps(dict(meta, format_version=2)))))
    with pytest.raises(InputError, match="seen_frame"):  # version 2 must have it
        load_estimates(tmp_path / "v2.npz")


def test_an_unwritable_path_is_one_input_error(tmp_path):
    """Whatever the file system says (a name too long, a place nothing may be written),
    writing atomically raises one InputError naming the file and leaves no temp file."""
    from rover_testbed.atomic import atomic_path

    for path in (tmp_path / ("x" * 300 + ".npz"), tmp_path / ("d" * 300) / "f.npz", "/proc/self/nope/f.npz"):
        with pytest.raises(InputError, match="cannot write"):
            with atomic_path(path) as tmp:
                tmp.write_bytes(b"never")
    assert list(tmp_path.iterdir()) == []


def test_a_set_of_files_that_fails_to_write_leaves_neither_them_nor_the_folders_made_for_them(tmp_path, monkeypatch):
    """A full disk on the second file of a set (figures into a new --out): no file, and the
    new folders it made are gone; a folder that was there stays."""
    import contextlib

    from rover_testbed import atomic

    real, calls = atomic.atomic_path, []

    @contextlib.contextmanager
    def second_fails(path, suffix=""):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        with real(path, suffix) as tmp:
            yield tmp

    monkeypatch.setattr(atomic, "atomic_path", second_fails)
    (tmp_path / "there").mkdir()
    out = tmp_path / "there" / "new" / "deeper"
    with pytest.raises(Exception, match="No space left on device"):  # as the writer says it (OutputError)
        atomic.write_together([(out / "a.png", b"a"), (out / "b.png", b"b")])
    assert not (tmp_path / "there" / "new").exists() and (tmp_path / "there").is_dir()
    monkeypatch.setattr(atomic, "atomic_path", real)
    atomic.write_together([(out / "a.png", b"a"), (out / "b.png", b"b")])
    assert (out / "b.png").read_bytes() == b"b"


def test_an_atomic_write_gets_the_mode_a_plain_open_would_not_mkstemps_owner_only(tmp_path):
    """mkstemp makes 0600 files; a result written through atomic_path must be readable as
    one written by open() is (0666 less the umask), so a shared results folder stays usable."""
    import os
    import stat

    from rover_testbed.atomic import atomic_path

    old = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "r.json") as tmp:
            tmp.write_text("{}")
        (tmp_path / "plain.json").write_text("{}")
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "r.json").stat().st_mode)
    assert mode == stat.S_IMODE((tmp_path / "plain.json").stat().st_mode) == 0o644
