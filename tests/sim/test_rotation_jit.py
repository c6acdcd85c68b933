"""The kernels' Shepperd quaternion (sim/rotation_jit.py) against its Python reference
(sim.trajectory.shepperd_wxyz): equal to the bit, in each of its four branches and at their edges."""

import numpy as np
import pytest

from sim.rotation_jit import shepperd_wxyz as shepperd_jit
from sim.trajectory import quat_to_matrix, shepperd_wxyz


def _rotations(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return [quat_to_matrix(x) for x in q]


def _edges() -> list[np.ndarray]:
    """Half turns about each axis (trace -1: the diagonal decides), the identity, ties on the diagonal."""
    out = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    c, s = np.cos(2.0 * np.pi / 3.0), np.sin(2.0 * np.pi / 3.0)  # 120 deg about (1, 1, 1): trace 0
    out.append(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    out.append(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
    return out


@pytest.mark.parametrize("R", _rotations(400, 0) + _edges())
def test_the_compiled_shepperd_quaternion_is_the_reference_to_the_bit(R):
    want = shepperd_wxyz(R.tolist())
    got = shepperd_jit(*R.ravel().tolist())
    assert np.array(got).tobytes() == np.array(want).tobytes(), (R, got, want)


def test_every_branch_is_met():
    """The four branches: the trace, then the largest diagonal entry."""
    Rs = _rotations(400, 0) + _edges()
    branches = set()
    for R in Rs:
        tr = np.trace(R)
        branches.add(
            0 if tr > 0 else 1 if R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2] else 2 if R[1, 1] > R[2, 2] else 3
        )
    assert branches == {0, 1, 2, 3}
