"""The map's orientation erosion (irm_model.grid.erode_orientation) and the robot file's [irm] defaults.

A synthetic map: one (r, z) column whose reachable orientations are a ball about the identity, so which
voxels are inside the set, and by how much, is known without the pass's own code."""

import json
import math
import re

import numpy as np
import pytest
import torch

from irm_model.errors import IrmError
from irm_model.grid import erode_orientation
from irm_model.grid_map import GridMap
from irm_model.storage import load_grid
from irm_model.voxel import VoxelSpec
from services.cli import main
from sim.robot import load_robot

N_BINS = 8  # π/8 cells
BALL_RAD = 1.2  # the reachable set: rotations within this angle of the identity
AZIMUTHS = 4


def _rotation_angle(R: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0))


def _ball_map() -> tuple[GridMap, np.ndarray]:
    """A map whose one (r, z) column is reachable (at azimuth bins 0 and 1 only) at the orientation bins
    whose centre lies within BALL_RAD of the identity; also each occupied cell's centre angle."""
    spec = VoxelSpec(
        position_res_m=0.5,
        orientation_bins_per_axis=N_BINS,
        azimuth_bins=AZIMUTHS,
        r_max_m=1.0,
        z_min_m=0.0,
        z_max_m=0.5,
        q1_lower_rad=-math.pi,
        q1_upper_rad=math.pi,
    )
    column = 1 * spec.nz + 0  # ir = 1, iz = 0
    all_cells = column * spec.n_orientations + np.arange(spec.n_orientations)
    _, _, R = spec.cell_centres(all_cells)
    angle = _rotation_angle(R)
    inside = angle < BALL_RAD
    cells = all_cells[inside]
    score = np.zeros((len(cells), AZIMUTHS), np.float16)
    score[:, :2] = np.linspace(0.2, 1.0, len(cells))[:, None]
    extent = np.tile(np.array([0, 255, 0, 255], np.uint8), (len(cells), 1))
    grid_map = GridMap(spec, "test", cells, score, np.ones(len(cells), np.int64), 0.1, extent)
    return grid_map, angle[inside]


def test_all_six_neighbours_keep_the_inside_and_drop_the_boundary_bin():
    grid_map, angle = _ball_map()
    eroded, stats = erode_orientation(grid_map, 6)
    kept = np.isin(grid_map.cells, eroded.cells)
    bin_rad = math.pi / N_BINS
    # a neighbour lies one bin (0.39 rad) away, in a bin whose centre is within about half a bin's
    # diagonal of it: voxels deeper than two bins are kept, those within a quarter bin of the edge go
    assert kept[angle < BALL_RAD - 2 * bin_rad].all()
    assert not kept[angle > BALL_RAD - 0.25 * bin_rad].any()
    assert 0 < kept.sum() < len(kept)
    assert stats["voxels"] == 2 * len(grid_map.cells) and stats["kept"] == 2 * kept.sum()
    assert stats["removed"] == stats["voxels"] - stats["kept"] and stats["cells_removed"] == (~kept).sum()
    # the kept voxels keep their scores, azimuth by azimuth; the unreached azimuths stay unreached
    np.testing.assert_array_equal(eroded.score, grid_map.score[kept])
    assert eroded.meta["erode_orientation"]["min_neighbours"] == 6


def test_fewer_neighbours_erode_less_and_every_count_is_a_subset():
    grid_map, _ = _ball_map()
    kept = [len(erode_orientation(grid_map, m)[0].cells) for m in range(1, 7)]
    assert kept == sorted(kept, reverse=True) and kept[0] <= len(grid_map.cells) and kept[-1] < kept[0]
    for m in (1, 4):
        assert np.isin(erode_orientation(grid_map, 6)[0].cells, erode_orientation(grid_map, m)[0].cells).all()


def test_a_lone_voxel_has_no_reachable_neighbour_and_goes():
    grid_map, angle = _ball_map()
    centre = int(np.argmin(angle))
    lone = GridMap(
        grid_map.spec,
        "test",
        grid_map.cells[centre : centre + 1],
        grid_map.score[centre : centre + 1],
        grid_map.count[centre : centre + 1],
        0.1,
        grid_map.extent[centre : centre + 1],
    )
    assert len(erode_orientation(lone, 1)[0].cells) == 0


@pytest.mark.parametrize(("kwargs", "message"), [({"min_neighbours": 0}, "1-6"), ({"step_bins": 0.0}, "> 0")])
def test_bad_erosion_settings_are_refused(kwargs, message):
    with pytest.raises(IrmError, match=message):
        erode_orientation(_ball_map()[0], **{"min_neighbours": 6, **kwargs})


def test_the_tiagos_file_asks_for_finer_eroded_maps_and_the_others_for_none():
    tiago = load_robot("tiago")
    assert tiago.irm.erode_orientation == 6 and math.isclose(tiago.irm.angle_res_rad, math.pi / 12)
    for name in ("panda_scout", "ur5_omni"):
        assert load_robot(name).irm.erode_orientation == 0 and load_robot(name).irm.angle_res_rad is None


def test_irm_build_takes_the_robots_defaults_and_the_flags_override_them(capsys, tmp_path):
    torch.set_num_threads(1)
    common = ["irm", "build", "--robot", "tiago", "--samples", "200000", "--no-compile", "--no-progress"]
    out = tmp_path / "tiago.npz"
    assert main([*common, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert math.isclose(summary["angle_res_rad"], math.pi / 12, rel_tol=1e-12)
    assert summary["erode_orientation"]["min_neighbours"] == 6 and summary["erode_orientation"]["removed"] > 0
    grid_map = load_grid(out, load_robot("tiago").model_hash)
    assert grid_map.meta["erode_orientation"]["kept"] == summary["erode_orientation"]["kept"]
    assert grid_map.n_occupied_voxels == summary["erode_orientation"]["kept"]

    plain = tmp_path / "plain.npz"
    assert (
        main(
            [
                *common,
                "--erode-orientation",
                "0",
                "--angle-res",
                str(math.pi / 8),
                "--out",
                str(plain),
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert "erode_orientation" not in summary and math.isclose(summary["angle_res_rad"], math.pi / 8)

    assert main([*common, "--erode-orientation", "7", "--out", str(tmp_path / "bad.npz")]) == 2
    assert "--erode-orientation must be 0 (off) to 6" in capsys.readouterr().err
    assert not (tmp_path / "bad.npz").exists()


def test_irm_train_takes_the_robots_data_scale(capsys, tmp_path):
    """A copy of the Tiago's file with a tiny train_data_scale: `irm train` without --data-scale trains on
    that many examples (the dataset's counts), and --data-scale overrides it."""
    from irm_model.dataset import DatasetConfig
    from irm_model.sampling import build_grid
    from irm_model.storage import save_grid
    from sim.robot import shipped_robots
    from tests.maps import tiny_build_config

    torch.set_num_threads(1)
    text = shipped_robots()["tiago"].read_text()
    robot_file = tmp_path / "tiago_small.toml"
    text = re.sub(r"\ntrain_data_scale = .*", "", text)
    robot_file.write_text(text.replace("\n[irm]\n", "\n[irm]\ntrain_data_scale = 0.002\n"))
    robot = load_robot(robot_file)
    assert robot.irm.train_data_scale == 0.002 and robot.model_hash == load_robot("tiago").model_hash
    map_path = save_grid(
        GridMap.from_build(build_grid(tiny_build_config(100_000), robot), robot.model_hash),
        tmp_path / "m.npz",
    )
    common = ["irm", "train", "--robot", str(robot_file), "--map", str(map_path), "--epochs", "1"]
    common += ["--calib-ik-pairs", "0", "--no-progress", "--json"]
    default = DatasetConfig()
    for flags, scale in (([], 0.002), (["--data-scale", "0.001"], 0.001)):
        assert main([*common, *flags, "--out", str(tmp_path / f"w{scale}.safetensors")]) == 0
        counts = json.loads(capsys.readouterr().out)["dataset"]["config"]
        assert counts["n_voxel"] == int(scale * default.n_voxel) and counts["n_far"] == int(
            scale * default.n_far
        )
