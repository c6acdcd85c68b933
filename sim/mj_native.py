"""MuJoCo's C functions for numba-compiled code, called with an `MjModel`'s and an `MjData`'s `_address`.

A per-tick kernel that calls these does the same C calls as the Python bindings (`mujoco.mj_step1(m, d)`
and so on) without a trip through Python per call, so its results are the bindings' to the bit
(tests/sim/test_mj_native.py). The functions are numba external functions: resolved by name in the
libmujoco the `mujoco` package itself loaded (made visible to numba's linker here, at import), so kernels
that call them can be cached on disk (`@njit(cache=True)`), unlike ctypes pointers, which numba bakes in
as addresses and will not cache.

Addresses are valid while the Python objects live: hold the MjModel and MjData for as long as a kernel may
use them. Arrays go in as `ptr(arr.ctypes.data)` (float64, C-contiguous, the size MuJoCo expects: nothing
checks it on this side). The signatures are mujoco.h's of the pinned MuJoCo (4.0.1, constraints/cpu.txt):
a MuJoCo that changes one must change it here (the test calls each against its binding).
"""

from __future__ import annotations

from pathlib import Path

import llvmlite.binding as llvm
import mujoco
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from sim.errors import SimError


def _library() -> str:
    here = Path(mujoco.__file__).parent
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll"):
        found = sorted(here.glob(pattern))
        if found:
            return str(found[0])
    raise SimError(
        f"no MuJoCo shared library beside {mujoco.__file__} (libmujoco.so*, *.dylib or mujoco.dll)"
    )


llvm.load_library_permanently(_library())  # the bindings' own library: its symbols, not a second copy


@intrinsic
def ptr(typingctx: object, address: types.Integer) -> tuple:
    """An address (an int: `MjData._address`, `arr.ctypes.data`) as a C pointer."""
    sig = types.voidptr(types.intp)

    def codegen(context: object, builder: object, signature: object, args: list) -> object:
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return sig, codegen


_V, _I = types.voidptr, types.intc
# (const mjModel* m, mjData* d)
mj_step1 = types.ExternalFunction("mj_step1", types.void(_V, _V))
mj_step2 = types.ExternalFunction("mj_step2", types.void(_V, _V))
mj_kinematics = types.ExternalFunction("mj_kinematics", types.void(_V, _V))
mj_comPos = types.ExternalFunction("mj_comPos", types.void(_V, _V))
mj_crb = types.ExternalFunction("mj_crb", types.void(_V, _V))
mj_comVel = types.ExternalFunction("mj_comVel", types.void(_V, _V))
# (m, d, int flg_acc, mjtNum* result)
mj_rne = types.ExternalFunction("mj_rne", types.void(_V, _V, _I, _V))
# (m, d, mjtNum* jacp, mjtNum* jacr, int site / body)
mj_jacSite = types.ExternalFunction("mj_jacSite", types.void(_V, _V, _V, _V, _I))
mj_jacBody = types.ExternalFunction("mj_jacBody", types.void(_V, _V, _V, _V, _I))
# (m, d, mjtNum* dst): the dense inertia (nv, nv)
mj_fullM = types.ExternalFunction("mj_fullM", types.void(_V, _V, _V))
# (m, d, mjtNum* res, const mjtNum* vec): res = M vec
mj_mulM = types.ExternalFunction("mj_mulM", types.void(_V, _V, _V, _V))
# (mjtNum quat[4], const mjtNum mat[9])
mju_mat2Quat = types.ExternalFunction("mju_mat2Quat", types.void(_V, _V))


@intrinsic
def f64_ptr(typingctx: object, address: types.Integer) -> tuple:
    """An address (an int: `arr.ctypes.data` of a float64 array) as a typed pointer, for `numba.carray`
    and `numba.farray` (views of MjData's arrays and of a caller's buffers inside a kernel)."""
    sig = types.CPointer(types.float64)(types.intp)

    def codegen(context: object, builder: object, signature: object, args: list) -> object:
        return builder.inttoptr(args[0], context.get_value_type(types.CPointer(types.float64)))

    return sig, codegen
