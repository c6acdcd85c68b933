"""The IrmBackend contract, run over every backend this suite can construct (the grid; add the others).

`FACTORIES` maps a backend name to a fixture name giving an instance; a backend registered without an
entry here is reported by `test_every_registered_backend_is_covered`.
"""

import math

import numpy as np
import pytest

from irm_model.backend import BaseGrid, IrmBackend, backend_names, get_backend_class, load_backend
from irm_model.errors import IrmError
from sim.robot import make_transform

FACTORIES = {"grid": "small_backend"}
T_EE = make_transform(np.array([1.0, 0.5, 0.8]), np.array([math.pi, 0.0, 0.3]))


@pytest.fixture(params=sorted(FACTORIES))
def backend(request) -> IrmBackend:
    return request.getfixturevalue(FACTORIES[request.param])


def test_every_registered_backend_is_covered():
    assert "grid" in backend_names()
    missing = [n for n in backend_names() if n not in FACTORIES and n != "learned"]
    assert not missing, f"backends without a test factory: {missing}"


def test_registry_and_loader(small_map_file, robot):
    assert get_backend_class("grid").name == "grid"
    with pytest.raises(IrmError, match="valid: .*grid"):
        get_backend_class("nope")
    b = load_backend("grid", small_map_file, robot=robot)
    assert b.name == "grid" and b.robot_hash == robot.model_hash


def test_contract_shapes_and_ranges(backend, robot):
    rng = np.random.default_rng(0)
    b = np.column_stack(
        (rng.uniform(0, 2, 500), rng.uniform(-0.5, 1.5, 500), rng.uniform(-np.pi, np.pi, 500))
    )
    s = backend.score(T_EE, b)
    assert s.shape == (500,) and s.dtype == np.float64 and np.all((0 <= s) & (s <= 1)) and s.max() > 0
    s2, g = backend.score_and_grad(np.broadcast_to(T_EE, (500, 4, 4)), b)
    np.testing.assert_allclose(s2, s)
    assert g.shape == (500, 3) and np.all(np.isfinite(g))
    grid = BaseGrid.around(1.0, 0.5, 1.0, 0.1, 4)
    sl = backend.slice(T_EE, grid)
    assert sl.shape == (10, 10, 4)
    np.testing.assert_allclose(sl.ravel(), backend.score(T_EE, grid.poses()))
    u = backend.union(np.stack((T_EE, T_EE)), grid)
    np.testing.assert_allclose(u, sl)
    c = backend.centroid(T_EE, np.array([0.5, 0.5]), 0.5)
    assert c.valid and c.xy_m.shape == (2,)
    assert backend.robot_hash == robot.model_hash
