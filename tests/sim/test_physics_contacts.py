"""The sim reports robot contacts, which the experiments count as collisions."""

import numpy as np

from sim.physics import SimCore
from sim.scenario import Obstacle, load_scenario


def test_contacts_are_zero_in_free_space_and_counted_against_an_obstacle():
    scenario = load_scenario("linear")
    free = SimCore(scenario.build_model(), scenario.base_start, scenario.q_start)
    assert free.step(None, None).contacts == 0

    ee = free.step(None, None).ee_pos_m
    box = Obstacle(
        name="at_ee", type="box", pos_m=np.array(ee), size_m=np.array([0.1, 0.1, 0.1]), yaw_rad=0.0
    )
    blocked = type(scenario)(
        name="blocked",
        source="test",
        duration_s=1.0,
        base_start=scenario.base_start,
        q_start=scenario.q_start,
        trajectory=scenario.trajectory,
        obstacles=(box,),
    )
    core = SimCore(blocked.build_model(), blocked.base_start, blocked.q_start)
    assert core.step(None, None).contacts > 0
