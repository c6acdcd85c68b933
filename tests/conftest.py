"""Shared pytest set-up: the repository root on sys.path, so tests can `from tests.procs import ...`.

Process helpers for integration tests live in tests/procs.py (see its docstring).
"""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# ProxSuite's plain build, before any test module imports qpsolvers (which imports proxsuite): the MPC's
# solves repeat bit for bit only with it (services/planning/proxsuite_build.py)
import services.planning.qp  # noqa: E402, F401


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a module's tests (`pytestmark = pytest.mark.usefixtures(...)`): with
    small batches on a shared 2-core machine, one is much faster than two."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def small_map_path(tmp_path_factory) -> Path:
    """A small voxel IRM of the default robot (300k samples, 45 degree bins: seconds to build), once per
    test session, for the pipeline tests that need an irm-grid run but not the demo's map."""
    import math

    from irm_model.grid import GridMap
    from irm_model.sampling import BuildConfig, build_grid
    from irm_model.storage import save_grid
    from sim.robot import load_robot

    robot = load_robot()
    cfg = BuildConfig(samples=300_000, seed=0, angle_res_rad=math.pi / 4, azimuth_bins=32, compile=False)
    path = tmp_path_factory.mktemp("irm") / "grid.npz"
    save_grid(GridMap.from_build(build_grid(cfg, robot), robot.model_hash), path)
    return path
