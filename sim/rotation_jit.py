"""Shepperd's quaternion of a rotation matrix, compiled: the one copy the kernels share.

`shepperd_wxyz(r00, ..., r22)` is `sim.trajectory.shepperd_wxyz` (plain Python, the reference, tested equal
to the bit) operation for operation: neither normalized nor of a chosen sign. Each kernel that needs a unit
quaternion normalizes and signs it as the numpy code it reproduces does (services/arm/law_jit.py
`rotation_vector`: plain sums; sim/tick_kernels.py `quat_of_rotation`: numpy's ddot; services/mpc/messages.py:
matrix_to_pose's sign alone), so those steps stay with them.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def shepperd_wxyz(
    r00: float, r01: float, r02: float, r10: float, r11: float, r12: float, r20: float, r21: float, r22: float
) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation matrix (r00 ... r22) by Shepperd's method: the largest of w, x, y, z
    found first, the others divided by it."""
    tr = r00 + r11 + r22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    if r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        return (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    if r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        return (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
    return (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
