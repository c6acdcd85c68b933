"""The build: determinism, every sample inside an occupied voxel, the normalization, the accumulator."""

import numpy as np
import pytest
import torch

from irm_model.errors import IrmError
from irm_model.grid import GridMap
from irm_model.sampling import SCORE_FLOOR, BuildConfig, VoxelAccumulator, build_grid, resolve_device
from irm_model.voxel import VoxelSpec
from sim.batch_kinematics import BatchKinematics

SMALL = BuildConfig(samples=50_000, seed=11, chunk=8192, compile=False, progress=False)


@pytest.fixture(scope="module")
def small_build(robot):
    return build_grid(SMALL, robot)


def test_same_seed_same_map(robot, small_build):
    again = build_grid(SMALL, robot)
    np.testing.assert_array_equal(again.cells, small_build.cells)
    np.testing.assert_array_equal(again.score, small_build.score)
    np.testing.assert_array_equal(again.count, small_build.count)
    other = build_grid(BuildConfig(**{**SMALL.__dict__, "seed": 12}), robot)
    assert not np.array_equal(other.cells, small_build.cells)


def test_counts_add_up_and_scores_are_normalized(small_build):
    assert small_build.count.sum() == SMALL.samples
    assert small_build.samples == SMALL.samples
    s = small_build.score.astype(np.float64)
    assert s.max() == pytest.approx(1.0, abs=1e-3)  # the map's best voxel
    assert s.min() == 0.0  # joint 1's gap leaves some azimuths unreachable
    assert np.all(s[s > 0] >= SCORE_FLOOR * (1 - 1e-3))


def test_every_sample_scores_in_its_own_map(robot, small_build):
    """Regenerate the build's samples (same seed, chunking): each one's pose is reachable in the map."""
    grid_map = GridMap.from_build(small_build, robot.model_hash)
    kin = BatchKinematics(robot, dtype=torch.float32, chunk=SMALL.chunk)
    gen = torch.Generator().manual_seed(SMALL.seed)
    q = torch.cat([kin.sample(SMALL.chunk, gen) for _ in range(2)])  # the first two chunks
    state = kin.compute(q)
    T = np.zeros((len(q), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = state.R_armbase_ee.double(), state.p_armbase_ee.double(), 1.0
    s = grid_map.score_armbase(T)
    # joint 1's arc is resolved to one azimuth bin (centre to centre): samples within a bin of its
    # limits may fall just outside it
    w = grid_map.spec.azimuth_res_rad
    inner = (np.abs(q[:, 0].double().numpy()) < robot.q_upper[0] - w).astype(bool)
    assert inner.mean() > 0.95
    assert np.mean(s[inner] > 0) > 0.999  # float32 build vs float64 query: a bin edge may split a few
    # and its score is at least the sample's own normalized manipulability (the voxel keeps the best)
    own = state.manipulability.double().numpy() / small_build.manip_max
    assert np.mean(s[inner] >= own[inner] * (1 - 2e-3) - 1e-6) > 0.999


def test_accumulator_keeps_count_and_best_manipulability(robot):
    spec = VoxelSpec.for_robot(robot, 0.2, np.pi / 2, 8)
    acc = VoxelAccumulator(spec, torch.device("cpu"), 10)
    voxel = torch.tensor([5, 5, 9, 5])
    acc.add(voxel, torch.tensor([0.1, 0.3, 0.2, 0.05]), torch.full((4, 2), 0.5))
    assert acc.count[5] == 3 and acc.count[9] == 1 and acc.count.sum() == 4
    assert acc.manip_best[5] == pytest.approx(0.3) and acc.manip_best[9] == pytest.approx(0.2)
    assert acc.manip_best[0] == -1.0  # empty


def test_bad_build_requests_are_refused(robot):
    with pytest.raises(IrmError, match="samples"):
        build_grid(BuildConfig(samples=0, progress=False), robot)
    with pytest.raises(IrmError, match="valid"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(IrmError, match="CUDA"):
            resolve_device("cuda")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
