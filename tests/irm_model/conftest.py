"""Shared maps for the IRM tests.

`ik_map`: the map the IK agreement test needs (1e7 samples at the default resolution, eager, seed 0),
built once and cached under artifacts/irm/test-cache/ keyed by the parameters, the robot model and the
source of the build code, so a change to the voxelization rebuilds it. ~10-30 s to build on 2 cores.
`small_map`: 3e5 samples, built per session in a temporary directory (~1 s), for the unit tests.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

import irm_model.sampling
import irm_model.voxel
from irm_model.grid import DEFAULT_MAP_DIR, GridBackend, GridMap
from irm_model.sampling import BuildConfig, build_grid
from irm_model.storage import FORMAT_VERSION, load_grid, save_grid
from sim.robot import load_robot

IK_MAP_SAMPLES = 10_000_000


@pytest.fixture(scope="session")
def robot():
    return load_robot()


def _cached_map(robot, config: BuildConfig) -> GridMap:
    src = b"".join(Path(m.__file__).read_bytes() for m in (irm_model.voxel, irm_model.sampling))
    key = hashlib.sha256(repr((config, robot.model_hash, FORMAT_VERSION)).encode() + src).hexdigest()[:16]
    path = DEFAULT_MAP_DIR / "test-cache" / f"grid-{config.samples:.0e}-{key}.npz"
    if path.is_file():
        return load_grid(path, robot.model_hash)
    grid_map = GridMap.from_build(build_grid(config, robot), robot.model_hash)
    save_grid(grid_map, path)
    return grid_map


@pytest.fixture(scope="session")
def ik_map(robot) -> GridMap:
    return _cached_map(robot, BuildConfig(samples=IK_MAP_SAMPLES, seed=0, compile=False, progress=False))


@pytest.fixture(scope="session")
def small_map(robot) -> GridMap:
    return GridMap.from_build(
        build_grid(BuildConfig(samples=300_000, seed=1, compile=False, progress=False), robot),
        robot.model_hash,
    )


@pytest.fixture(scope="session")
def grid_backend(ik_map, robot) -> GridBackend:
    return GridBackend(ik_map, robot)


@pytest.fixture(scope="session")
def small_backend(small_map, robot) -> GridBackend:
    return GridBackend(small_map, robot)


@pytest.fixture(scope="session")
def small_map_file(small_map, tmp_path_factory) -> Path:
    return save_grid(small_map, tmp_path_factory.mktemp("irm") / "grid.npz")
