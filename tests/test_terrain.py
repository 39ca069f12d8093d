"""Terrain: presets, user heightmaps, MuJoCo's heightfield conventions, landmarks."""

import mujoco
import numpy as np
import pytest
from PIL import Image
from rover_testbed.errors import InputError

from rover_testbed.sim.model import ModelIds, build_model
from rover_testbed.terrain import Heightmap, generate, load_heightmap, place_landmarks, terrain_presets


def test_presets_exist_and_are_seeded():
    assert set(terrain_presets()) >= {"flat", "slope", "paper", "rough", "craters"}
    a, b = generate("rough", 1, (0, 0)), generate("rough", 1, (0, 0))
    assert np.array_equal(a.heights, b.heights)
    assert not np.array_equal(a.heights, generate("rough", 2, (0, 0)).heights)


def test_preset_character():
    assert np.ptp(generate("flat", 0, (0, 0)).heights) == 0
    slope = generate("slope", 0, (0, 0), {"slope_deg": 10.0}).slope_deg()
    assert np.allclose(slope[2:-2, 2:-2], 10.0, atol=1e-6)
    assert np.percentile(generate("paper", 0, (0, 0)).slope_deg(), 99) < 8.0  # gentle
    rough = generate("rough", 0, (0, 0)).slope_deg()
    assert 15.0 < np.percentile(rough, 99.5) < 25.0  # slopes up to about 20 deg
    craters = generate("craters", 0, (0, 0)).heights
    assert craters.min() < -0.3 and craters.max() > 0.2  # bowls and rims


def mujoco_ground(hm):
    """``(x, y) -> z``: the height (m) of the ground MuJoCo collides with, by a ray down
    onto the terrain geom alone (the rover lifted out of the way)."""
    m = build_model(hm)
    d = mujoco.MjData(m)
    d.qpos[0:3] = [0, 0, 500]
    mujoco.mj_forward(m, d)
    m.geom_group[ModelIds.of(m).terrain_geom] = 5
    group = np.array([0, 0, 0, 0, 0, 1], np.uint8)

    def height(x, y):
        dist = mujoco.mj_ray(m, d, np.array([x, y, 50.0]), np.array([0, 0, -1.0]), group, 1, -1, np.zeros(1, np.int32))
        return 50.0 - dist

    return height


def test_heightfield_in_mujoco_matches_the_grid():
    """Rows run along y, data are normalised and scaled by size[2], offset by geom z."""
    hm = generate("rough", 4, (30.0, -10.0))
    ground = mujoco_ground(hm)
    rng = np.random.default_rng(1)
    for i, j in zip(rng.integers(1, 479, 50), rng.integers(1, 479, 50)):
        x = hm.origin[0] + j * hm.resolution
        y = hm.origin[1] + i * hm.resolution
        assert ground(x, y) == pytest.approx(hm.heights[i, j], abs=2e-4)


def test_npy_heightmap(tmp_path):
    H = np.add.outer(np.arange(5) * 0.1, np.zeros(7))  # rises along y (rows)
    np.save(tmp_path / "h.npy", H)
    hm = load_heightmap(tmp_path / "h.npy", (0, 0), resolution_m=1.0)
    assert hm.size == (6.0, 4.0)
    assert hm.height_at(0.0, 2.0) == pytest.approx(0.4)
    assert hm.height_at(0.0, -2.0) == pytest.approx(0.0)


def test_png_heightmap_rows_are_flipped_and_16_bit(tmp_path):
    img = np.zeros((5, 5), np.uint16)
    img[0, :] = 65535  # top row of the image = far (max y) edge of the map
    img[2, 2] = 1  # one 16-bit step survives
    Image.fromarray(img).save(tmp_path / "h.png")
    hm = load_heightmap(tmp_path / "h.png", (0, 0), size_m=(8.0, 8.0), height_range_m=(0.0, 65.535))
    assert hm.heights[-1, 0] == pytest.approx(65.535)
    assert hm.heights[0, 0] == pytest.approx(0.0)
    assert hm.heights[2, 2] == pytest.approx(0.001)
    # an 8-bit PNG (as the README says) spans the range in its 256 levels
    Image.fromarray((img // 257).astype(np.uint8)).save(tmp_path / "h8.png")
    hm8 = load_heightmap(tmp_path / "h8.png", (0, 0), size_m=(8.0, 8.0), height_range_m=(0.0, 2.55))
    assert hm8.heights[-1, 0] == pytest.approx(2.55) and hm8.heights[0, 0] == 0.0 and hm8.heights[2, 2] == 0.0


def test_a_heightmap_too_big_or_too_fine_is_refused_before_it_is_read(tmp_path, monkeypatch):
    from rover_testbed import terrain

    np.save(tmp_path / "h.npy", np.zeros((12, 11)))
    Image.fromarray(np.zeros((12, 11), np.uint16)).save(tmp_path / "h.png")
    monkeypatch.setattr(terrain, "MAX_CELLS", 100)  # 11 x 10 cells

    def no_reading(*args, **kwargs):
        raise AssertionError("the heights were read")

    monkeypatch.setattr(np, "load", no_reading)
    monkeypatch.setattr(Image.Image, "load", no_reading)
    with pytest.raises(InputError, match="11 x 12 heights is more than the 100 cells"):
        load_heightmap(tmp_path / "h.npy", (0, 0))
    with pytest.raises(InputError, match="11 x 12 heights"):
        load_heightmap(tmp_path / "h.png", (0, 0), size_m=(10.0, 11.0), height_range_m=(0.0, 1.0))
    monkeypatch.undo()
    with pytest.raises(InputError, match="grid spacing is 0.001 m.*terrain.size_m"):
        load_heightmap(tmp_path / "h.png", (0, 0), size_m=(0.01, 0.011), height_range_m=(0.0, 1.0))
    # 11 x 12 pixels of 1 m cells span 10 x 11 m; the pixel count is not the size
    with pytest.raises(InputError, match=r"\(1.1 m and 1 m: size_m spans .* use size_m = \[10 d, 11 d\]"):
        load_heightmap(tmp_path / "h.png", (0, 0), size_m=(11.0, 11.0), height_range_m=(0.0, 1.0))
    assert load_heightmap(tmp_path / "h.png", (0, 0), size_m=(10.0, 11.0), height_range_m=(0.0, 1.0)).resolution == 1.0


def test_line_of_sight_in_chunks_and_to_a_target_at_the_eye(monkeypatch):
    from rover_testbed import terrain

    hm = generate("rough", 0, (0, 0))
    rng = np.random.default_rng(3)
    eye = np.array([0.0, 0.0, hm.height_at(0.0, 0.0) + 1.5])
    targets = np.column_stack([rng.uniform(-25, 25, (300, 2)), np.zeros(300)])
    targets[:, 2] = hm.height_at(targets[:, 0], targets[:, 1]) + rng.uniform(0.0, 1.0, 300)
    whole = hm.line_of_sight(eye, targets)
    assert 0 < whole.sum() < 300  # some hidden, some seen: the comparison means something
    monkeypatch.setattr(terrain, "LOS_SAMPLES", 1000)  # a few targets at a time
    np.testing.assert_array_equal(hm.line_of_sight(eye, targets), whole)
    # a target nearer than the end clearance: only the eye is tested, not points behind it
    wall = Heightmap(np.where(np.arange(9)[None, :] < 4, 50.0, 0.0) * np.ones((9, 1)), (-4.0, -4.0), 1.0)  # x < 0
    assert wall.line_of_sight(np.array([0.05, 0.0, 1.0]), np.array([[0.15, 0.0, 0.9]]))[0]


def test_landmarks_sit_on_the_surface():
    hm = generate("craters", 0, (0, 0))
    rng = np.random.default_rng(0)
    L = place_landmarks(hm, rng, 200, (-30, -30), (30, 30), 0.25)
    assert L.shape == (200, 3)
    assert np.all(np.abs(L[:, :2]) <= 30)
    np.testing.assert_allclose(L[:, 2], hm.height_at(L[:, 0], L[:, 1]) + 0.25)


def test_line_of_sight_over_flat_ground():
    hm = Heightmap(np.zeros((41, 41)), (-5.0, -5.0), 0.25)
    eye = np.array([0.0, 0.0, 1.0])
    assert hm.line_of_sight(eye, np.array([[4.0, 4.0, 0.2]]))[0]
    assert not hm.line_of_sight(eye, np.array([[4.0, 4.0, -1.0]]))[0]  # under ground


def test_the_drawn_terrain_is_as_fine_as_the_ground_needs():
    """The Rerun mesh decimates gentle ground and keeps rough ground fine enough that it
    stays within 6 cm of the physics' surface at 999 of 1000 grid points."""
    from rover_testbed.viz.scene import TERRAIN_TOLERANCE_M, mesh_step_for

    gentle, rough = generate("paper", 0, (0.0, 0.0)), generate("rough", 3, (0.0, 0.0))
    x = np.arange(41) * 0.25
    plane = Heightmap(0.1 * x[None, :] + 0.05 * x[:, None], (0.0, 0.0), 0.25)  # interpolation is exact on it
    assert plane.decimation_error(4, 100.0) < 1e-6 and rough.decimation_error(2, 99.9) > 1e-3
    assert mesh_step_for(gentle) == 4
    step = mesh_step_for(rough)
    assert step < 4 and rough.decimation_error(step, 99.9) <= TERRAIN_TOLERANCE_M
    assert rough.decimation_error(step + 1, 99.9) > TERRAIN_TOLERANCE_M


@pytest.mark.parametrize("rise", [2e-7, 1e-3, 0.0])
def test_nearly_level_ground_is_the_ground_mujoco_collides_with(rise):
    """MuJoCo stretches heightfield data to a maximum of 1: ground within a micrometre of
    level (a 1e-7 deg incline, a DEM's rounding) must stay that, not become a 1 m rise."""
    H = np.zeros((41, 41))
    H[20, 20] = rise
    hm = Heightmap(H, (-5.0, -5.0), 0.25)
    ground = mujoco_ground(hm)
    for x, y in [(0.0, 0.0), (0.1, 0.05), (2.0, -3.0)]:
        assert ground(x, y) == pytest.approx(float(hm.height_at(x, y)), abs=1e-9)
