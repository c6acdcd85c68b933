"""Acceptance: the grid map against IK, 1000 seeded random base poses around fixed EE poses.

Of the base poses the map calls reachable (score > 0), IK (16 seeds, 150 iterations) must reach >= 95%
within 1 cm and 0.05 rad; of those it calls unreachable, IK may reach <= 5%. The map: 1e7 samples at the
default resolution (5 cm, π/8, 64 azimuth bins), cached (see conftest.py). Base poses: uniform in a disc
of radius 1.5 m around the EE's (x, y) (every pose that reaches lies within ~1.2 m), yaw uniform.
"""

import math

import numpy as np
import pytest

from irm_model.backend import T_armbase_ee
from irm_model.ik import IkConfig, IkSolver
from sim.robot import make_transform

N_BASES = 1000
EE_POSES = {
    # a table-height pick, gripper down (the paper's linear-path task): the test's main case
    "down": (1.0, 0.5, 0.8, math.pi, 0.0, 0.3),
    # reaching forward at shoulder height, gripper horizontal
    "forward": (0.5, -0.2, 1.0, 0.0, math.pi / 2, 0.0),
}


@pytest.mark.parametrize("name", list(EE_POSES))
def test_map_agrees_with_ik(name, grid_backend, robot):
    ee = EE_POSES[name]
    T = make_transform(np.array(ee[:3]), np.array(ee[3:]))
    rng = np.random.default_rng(20260101)
    rad = 1.5 * np.sqrt(rng.uniform(0, 1, N_BASES))
    ang = rng.uniform(-np.pi, np.pi, N_BASES)
    bases = np.column_stack(
        (ee[0] + rad * np.cos(ang), ee[1] + rad * np.sin(ang), rng.uniform(-np.pi, np.pi, N_BASES))
    )
    reachable = grid_backend.score(T, bases) > 0
    targets = T_armbase_ee(robot.T_base_armbase, np.broadcast_to(T, (N_BASES, 4, 4)), bases)
    ik = IkSolver(robot, IkConfig(n_seeds=16, max_iters=150, tol_pos_m=0.01, tol_rot_rad=0.05))
    ok = ik.solve(targets, seed=5).success
    n_reach = int(reachable.sum())
    assert 100 < n_reach < 900, f"a poor test: {n_reach} of {N_BASES} base poses reachable"
    agree_reach = ok[reachable].mean()
    ik_in_unreach = ok[~reachable].mean()
    print(
        f"{name}: {n_reach} reachable per the map; IK reaches {100 * agree_reach:.1f}% of them and "
        f"{100 * ik_in_unreach:.1f}% of the {N_BASES - n_reach} others"
    )
    assert agree_reach >= 0.95
    assert ik_in_unreach <= 0.05
