import numpy as np
import pytest
from synthetic import make_run

from rover_testbed.errors import InputError
from rover_testbed.slam import load_estimates, run_filter


@pytest.fixture(scope="module")
def est():
    return run_filter(make_run(duration=20.0, add_noise=True, seed=1), "ekf")


def test_round_trip(est, tmp_path):
    path = est.save(tmp_path / "est.npz")
    back = load_estimates(path)
    for name, val in est.arrays().items():
        assert np.array_equal(getattr(back, name), val), name
    assert back.meta() == est.meta()
    assert back.features_in_state_cumulative == est.features_in_state_cumulative > 0


def test_truncated_file_raises_input_error(est, tmp_path):
    path = est.save(tmp_path / "est.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated"):
        load_estimates(path)


def test_wrong_files_raise_input_error(est, tmp_path):
    with pytest.raises(InputError, match="no such Estimates file"):
        load_estimates(tmp_path / "missing.npz")
    run_path = make_run(duration=2.0).save(tmp_path / "run.npz")
    with pytest.raises(InputError, match="not an Estimates file"):
        load_estimates(run_path)
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(InputError):
        load_estimates(tmp_path / "text.npz")


def test_bad_save_keeps_the_old_file(est, tmp_path):
    path = est.save(tmp_path / "est.npz")
    before = path.read_bytes()
    keep, est.pose[0, 0] = est.pose[0, 0], np.nan
    try:
        with pytest.raises(InputError, match="'pose' holds non-finite"):
            est.save(path)
    finally:
        est.pose[0, 0] = keep
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["est.npz"]
